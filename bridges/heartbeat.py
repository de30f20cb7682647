"""CiA 301 heartbeats and the drives' reaction to a lost master (CiA 402 0x6007).

Both directions are watched. The master produces a heartbeat (0x700 + its node id, state
OPERATIONAL) from its SYNC cycle, so a dead *or stalled* cycle stops it; each drive consumes it
(0x1016) and, when it misses it for the consumer time, reacts: 0x6007 abort connection option
code 3 = quick stop (CiA 402: the drive ramps down at the quick-stop deceleration 0x6085 under
power and then does what 0x605A says; 2 "disable voltage" would drop the power stage at once and
let the slides coast), and 0x1029:1 communication error = 0 (NMT pre-operational: process data
stops, so a master that comes back cannot move the drive before it starts it again). Each drive
produces its own heartbeat (0x1017), which the master watches.

Times: consumer time = ``CONSUMER_FACTOR`` x producer period, in both directions. The Copley
EDS shipped here (rev 6, 2009) lists 0x1017 but not 0x1016, 0x1029 or 0x6007: the master asks
the drive itself and refuses to start, naming the node and the object, if it lacks one (see
docs/drives.md, "Heartbeats").
"""
from __future__ import annotations

import struct

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

CONSUMER_HEARTBEAT_TIME = 0x1016   # sub n: (producer node id << 16) | consumer time (ms)
PRODUCER_HEARTBEAT_TIME = 0x1017   # ms, 0: off
ERROR_BEHAVIOUR = 0x1029           # sub 1: communication error -> 0 pre-op, 1 no change, 2 stopped
ABORT_CONNECTION_OPTION = 0x6007   # 0 none, 1 fault, 2 disable voltage, 3 quick stop

CONSUMER_FACTOR = 3                # consumer time = 3 producer periods
COMM_ERROR_PRE_OPERATIONAL = 0
ABORT_QUICK_STOP = 3
EMCY_HEARTBEAT = 0x8130            # CiA 301: life guard or heartbeat error
ABORT_NO_OBJECT = 0x06020000       # CiA 301 SDO abort: object does not exist

NMT_STATE_NAMES = {0: "boot-up", 4: "stopped", 5: "operational", 127: "pre-operational"}


def consumer_entry(producer_id: int, consumer_time_s: float) -> int:
    """The 0x1016 sub-entry that watches ``producer_id`` for ``consumer_time_s``."""
    ms = consumer_time_ms(consumer_time_s)
    if not 1 <= producer_id <= 127:
        raise ValueError(f"heartbeat producer node id {producer_id} is not in 1..127")
    return (producer_id << 16) | ms


def consumer_time_ms(producer_period_s: float, factor: int = 1) -> int:
    """A heartbeat time in whole ms (1..65535), from seconds."""
    ms = int(round(producer_period_s * factor * 1e3))
    if not 1 <= ms <= 0xFFFF:
        raise ValueError(f"heartbeat time {producer_period_s * factor:g} s is not 1..65535 ms")
    return ms


def add_objects(od: canopen.ObjectDictionary, consumers: int = 2) -> None:
    """Add 0x1016, 0x1029 and 0x6007 to an object dictionary (the simulated drive's, as a
    firmware that has them). Defaults: nothing watched, and no reaction (0x6007 = 0)."""
    if CONSUMER_HEARTBEAT_TIME not in od:
        arr = ODArray("Consumer heartbeat time", CONSUMER_HEARTBEAT_TIME)
        n = ODVariable("Number of entries", CONSUMER_HEARTBEAT_TIME, 0)
        n.data_type, n.access_type, n.default = canopen.objectdictionary.UNSIGNED8, "ro", consumers
        arr.add_member(n)
        for sub in range(1, consumers + 1):
            v = ODVariable(f"Consumer heartbeat time {sub}", CONSUMER_HEARTBEAT_TIME, sub)
            v.data_type, v.access_type, v.default = canopen.objectdictionary.UNSIGNED32, "rw", 0
            arr.add_member(v)
        od.add_object(arr)
    if ERROR_BEHAVIOUR not in od:
        rec = ODRecord("Error behaviour", ERROR_BEHAVIOUR)
        n = ODVariable("Number of entries", ERROR_BEHAVIOUR, 0)
        n.data_type, n.access_type, n.default = canopen.objectdictionary.UNSIGNED8, "ro", 1
        rec.add_member(n)
        v = ODVariable("Communication error", ERROR_BEHAVIOUR, 1)
        v.data_type, v.access_type, v.default = canopen.objectdictionary.UNSIGNED8, "rw", 0
        v.min, v.max = 0, 2
        rec.add_member(v)
        od.add_object(rec)
    if ABORT_CONNECTION_OPTION not in od:
        v = ODVariable("Abort connection option code", ABORT_CONNECTION_OPTION, 0)
        v.data_type, v.access_type, v.default = canopen.objectdictionary.INTEGER16, "rw", 0
        v.min, v.max = -32768, 3
        od.add_object(v)


# raw SDO values, independent of the master's EDS (which may not list the object)
_U8, _U16, _U32, _I16 = struct.Struct("<B"), struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<h")
OBJECT_FORMATS = {CONSUMER_HEARTBEAT_TIME: _U32, PRODUCER_HEARTBEAT_TIME: _U16, ERROR_BEHAVIOUR: _U8,
                  ABORT_CONNECTION_OPTION: _I16}

__all__ = ["CONSUMER_HEARTBEAT_TIME", "PRODUCER_HEARTBEAT_TIME", "ERROR_BEHAVIOUR", "ABORT_CONNECTION_OPTION",
           "CONSUMER_FACTOR", "ABORT_QUICK_STOP", "COMM_ERROR_PRE_OPERATIONAL", "EMCY_HEARTBEAT",
           "consumer_entry", "consumer_time_ms", "add_objects", "OBJECT_FORMATS", "NMT_STATE_NAMES"]
