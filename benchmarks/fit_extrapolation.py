"""Does data from the upper range support a model that describes the robot near the bottom?

``python benchmarks/fit_extrapolation.py [--plant FILE] [--z-low 0.56] [--offset-mm 40] [--seed 1] [--no-leads]``

The nominal model has no pose for the doubled plant's encoders below about 0.5 m (docs/estimator.md,
plausibility). This fits L, l0 and d of each scissor and the six leads (15 parameters; registration, sag,
compliance, slide angles and marker offsets not fitted; ``--no-leads``: the nine link parameters only) to static poses of a simulated robot from the centre
height down to ``--z-low`` (40 heights; at each the centre and, with ``--offset-mm``, offsets of that size
along +x, +y and -x), measured with 0.1 mm / 0.1 mrad of noise (the plate's true pose, as a calibrated
mocap's pose fit would give it), and prints the fitted model's error (pose from the robot's encoders minus the
true pose) below the data, down to 0.4 m. Kinematics only, no loop.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bridges.plant import Plant, PlantConfig  # noqa: E402
from tse_fb import kinematics  # noqa: E402
from tse_fb.geometry import CENTRE_POSE, Geometry  # noqa: E402


def open_limits(g: Geometry) -> Geometry:
    """No alpha stops or slide travel: the fit needs the model's poses, not a reach check."""
    return dataclasses.replace(g, alpha_min=0.01, alpha_max=1.55, slide_min=-0.5, slide_max=0.5)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plant", default=str(REPO / "configs" / "plant_doubled_error.toml"))
    ap.add_argument("--z-low", type=float, default=0.56, help="lowest height of the data (m)")
    ap.add_argument("--offset-mm", type=float, default=40.0, help="x-y offsets at each height (0: centre only)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-leads", action="store_true", help="fit the link parameters only (leads held at 0)")
    a = ap.parse_args()
    try:
        pc = PlantConfig.from_toml(a.plant)
    except (OSError, ValueError) as exc:
        print(f"fit_extrapolation: cannot read --plant {a.plant!r}: {exc}", file=sys.stderr)
        return 2
    nominal = open_limits(Geometry.reference())
    plant = Plant(pc, kinematics.inverse(np.asarray(CENTRE_POSE), Geometry.reference()))
    truth = open_limits(pc.true_geometry(pc.robot()))
    ref = plant.lead_reference_m

    def encoders(p):  # the robot's encoders at true pose p (Plant.true_slides inverted, the load undone)
        s = kinematics.inverse(pc.undeflect(p), truth)
        return ref + (s - plant.zero_offset - ref) / (1.0 + plant.lead)

    o = a.offset_mm * 1e-3
    shifts = ((0.0, 0.0),) + (((o, 0.0), (0.0, o), (-o, 0.0)) if o > 0 else ())
    P = np.array([[dx, dy, z, 0.0, 0.0, 0.0] for z in np.linspace(CENTRE_POSE[2], a.z_low, 40) for dx, dy in shifts])
    Q = np.array([encoders(p) for p in P])
    rng = np.random.default_rng(a.seed)
    meas = P + rng.normal(0.0, 1e-4, P.shape)  # 0.1 mm and 0.1 mrad
    th = np.radians([0.0, 240.0, 120.0])
    u = np.stack([np.cos(th), np.sin(th), np.zeros(3)], axis=1)

    def model(x):
        e = nominal.scissors
        base = np.asarray(e.base_offset_m) + x[6:9, None] * u
        return dataclasses.replace(nominal, scissors=dataclasses.replace(
            e, L_m=tuple(x[0:3]), l0_m=tuple(x[3:6]), base_offset_m=tuple(map(tuple, base))))

    def slides(x, q):
        return ref + (q - ref) * (1.0 + x[9:15])

    w = np.array([1.0, 1.0, 1.0, 0.1, 0.1, 0.1])  # rad weighed as 0.1 m

    def residuals(x):
        g, out = model(x), []
        for q, m, p in zip(Q, meas, P):
            try:
                f = kinematics.forward(slides(x, q), g, guess=p)
            except ValueError:  # no pose: a large, smooth-enough penalty
                f = p + 0.05
            out.append((f - m) * w)
        return np.concatenate(out)

    free = np.array([True] * 9 + [not a.no_leads] * 6)

    def free_residuals(y):
        x = np.zeros(15)
        x[free] = y
        return residuals(x)

    sol = least_squares(free_residuals, np.zeros(int(free.sum())), diff_step=1e-4,
                        x_scale=np.array([0.01] * 3 + [0.001] * 3 + [0.005] * 3 + [0.05] * 6)[free])
    x = np.zeros(15)
    x[free] = sol.x
    print(f"data: {len(P)} poses, {CENTRE_POSE[2]:.2f} -> {a.z_low:.2f} m, offsets {a.offset_mm:g} mm; "
          f"fit RMS {np.sqrt(np.mean(sol.fun ** 2)) * 1e3:.3f} mm")
    print(f"fitted L {np.round(x[0:3] * 1e3, 1)} mm (plant {pc.L_error_m}), l0 {np.round(x[3:6] * 1e3, 2)} mm "
          f"(plant {pc.l0_error_m}), d {np.round(x[6:9] * 1e3, 1)} mm (plant {pc.d_error_m}); leads {np.round(x[9:], 3)} "
          f"(plant {list(pc.lead_error)})")
    print("| true pose | nominal model error | fitted model error |\n|---|---|---|")
    g = model(x)
    for z in (a.z_low, 0.5, 0.45, 0.4):
        for p in ([0.0, 0.0, z, 0.0, 0.0, 0.0], [0.05, 0.0, z, 0.0, 0.0, 0.05]):
            p = np.asarray(p)
            q = encoders(p)
            cells = []
            for gm, qm in ((nominal, q), (g, slides(x, q))):
                try:
                    e = kinematics.forward(qm, gm, guess=p) - p
                    cells.append(f"{np.linalg.norm(e[:3]) * 1e3:.2f} mm, {np.linalg.norm(e[3:]) * 1e3:.2f} mrad")
                except ValueError:
                    cells.append("no pose")
            print(f"| z {z:.2f} m, x {p[0] * 1e3:.0f} mm, yaw {p[5] * 1e3:.0f} mrad | {cells[0]} | {cells[1]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
