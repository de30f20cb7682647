"""The edges to the world: NatNet (mocap) in, CANopen (drives) out, and their simulated counterparts."""
