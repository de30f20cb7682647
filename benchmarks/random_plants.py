"""Robots nobody wrote down: the paper jog, closed loop, on seeded random plants (programs.loopsim, simulated clock).

    .venv/bin/python benchmarks/random_plants.py [--seeds 1-8] [--plan experiments/paper_jog.toml] [--out FILE.json]

The shipped plants have one sign each for their errors; a lab's robot has its own. Each seed draws every
parameter the plant schema has, up to the doubled plant's size (configs/plant_doubled_error.toml), with random
signs: a common L (+-20 mm), l0 (+-1 mm) and d (+-6 mm) error plus per-scissor differences (+-1, +-0.1 and
+-0.5 mm: a robot's three scissors are made alike), slide intersections (+-0.5 mm), slide yaw (+-2 mrad) and tilt
(+-1 mrad), leads (+-8 %), zeros (+-60 um), backlash (0-15 um), sag (0-8 mm at the reference height, exponent 1-5)
and lateral compliance. No marker misplacement: that is an absolute error only a calibration finds (the loop
drives the markers onto the target), not a test of the loop. The controller and estimator run with the shipped
configs/sim.toml, never told the plant. Prints one JSON row per seed: settled within 0.1 mm of the truth, within
0.5 s, RMS and max final error against the truth, the slowest settle, whether the plan completed.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bridges.plant import DEFAULT_PLANT_FILE, PlantConfig  # noqa: E402
from programs.loopsim import run  # noqa: E402
from tse_fb.plan import Plan  # noqa: E402


def random_plant(seed: int) -> PlantConfig:
    """A plant with every schema error drawn (see the module docstring), from the default plant's payload."""
    rng = np.random.default_rng(1000 + seed)

    def u(a):
        return float(rng.uniform(-a, a))

    L, l0, d = u(0.020), u(0.001), u(0.006)
    return dataclasses.replace(
        PlantConfig.from_toml(DEFAULT_PLANT_FILE),
        L_error_m=tuple(L + u(0.001) for _ in range(3)), l0_error_m=tuple(l0 + u(1e-4) for _ in range(3)),
        d_error_m=tuple(d + u(5e-4) for _ in range(3)),
        base_offset_m=tuple(tuple(u(5e-4) for _ in range(3)) for _ in range(3)),
        slide_yaw_error_rad=tuple(u(0.002) for _ in range(3)),
        slide_pitch_error_rad=tuple(u(0.001) for _ in range(3)), slide_roll_error_rad=tuple(u(0.001) for _ in range(3)),
        lead_error=tuple(u(0.08) for _ in range(6)), zero_offset_m=tuple(u(6e-5) for _ in range(6)),
        backlash_m=tuple(float(rng.uniform(0.0, 15e-6)) for _ in range(6)),
        sag_at_ref_m=float(rng.uniform(0.0, 0.008)), sag_exponent=float(rng.uniform(1.0, 5.0)),
        lateral_compliance=(float(rng.uniform(0.0, 0.02)), float(rng.uniform(0.0, 0.04))))


def seeds_arg(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seeds_arg, default=seeds_arg("1-8"))
    ap.add_argument("--plan", default=str(REPO / "experiments" / "paper_jog.toml"))
    ap.add_argument("--out", help="write the rows as a JSON list")
    args = ap.parse_args()
    plan = Plan.from_toml(args.plan)
    rows = []
    for seed in args.seeds:
        s = run(plan, 100.0, seed=seed, plant=random_plant(seed))
        steps = s["steps"]
        mm = (lambda v: None if v is None else round(v * 1e3, 4))
        row = {"seed": seed, "completed": bool(s.get("plan_completed")), "not_as_planned": s.get("not_as_planned", ""),
               "steps": len(steps), "settled": s["steps_settled"],
               "within_0.5_s": sum(1 for x in steps if x.get("settle_s") is not None and x["settle_s"] <= 0.5),
               "rms_mm": mm(s["rms_final_error_truth_m"]), "max_mm": mm(s["max_final_error_truth_m"]),
               "slowest_settle_s": s.get("max_settle_s") and round(s["max_settle_s"], 3)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    ok = sum(r["completed"] and r["settled"] == r["steps"] for r in rows)
    print(f"{ok}/{len(rows)} plants: plan completed and every step settled within 0.1 mm of the truth; "
          f"within 0.5 s: {sum(r['within_0.5_s'] for r in rows)}/{sum(r['steps'] for r in rows)} steps")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    return 0 if ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
