"""Benchmark tse_fb.kinematics against a straightforward scipy.optimize.fsolve solution.

Run from the repository root:  python benchmarks/bench_kinematics.py [--quick]

The fsolve baseline solves the same equations (eq 4, 13, 17) written plainly in
numpy: inverse = fsolve on the six slides from the centre slides, inverse Jacobian =
central differences of that inverse, forward = fsolve on the six pose numbers from
the centre pose; both at xtol = 1e-12 and with fsolve's own finite-difference
Jacobian. Single-pose times are medians of individually timed calls; batch
figures are poses per second, best of several runs of one call (tse_fb) or of a Python
loop over the poses (fsolve).
Prints a markdown table.
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import fsolve

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tse_fb import kinematics as kin  # noqa: E402
from tse_fb.geometry import CENTRE_POSE, Geometry  # noqa: E402

GEOM = Geometry.reference()
SQ3 = math.sqrt(3.0)
TH = np.radians([0.0, 240.0, 120.0])
U = np.stack([np.cos(TH), np.sin(TH), np.zeros(3)], axis=1)
XL = np.stack([np.sin(TH), -np.cos(TH), np.zeros(3)], axis=1)


# --- the plain numpy + fsolve baseline ---------------------------------------------------------
def _rot(a):
    cr, sr, cp, sp, cy, sy = math.cos(a[0]), math.sin(a[0]), math.cos(a[1]), math.sin(a[1]), math.cos(a[2]), \
        math.sin(a[2])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


def _local_apexes(p, g=GEOM):
    R = _rot(p[3:])
    n, t = R[:, 0], R[:, 1]
    C = np.stack([p[:3] + g.lt * n, p[:3] - g.lt * (SQ3 / 2 * t + 0.5 * n), p[:3] + g.lt * (SQ3 / 2 * t - 0.5 * n)])
    D = C - g.d * U
    return np.sum(D * XL, axis=1), np.sum(D * U, axis=1), C[:, 2]


def _residual(q, x, y, z, g=GEOM):
    sA, sB = q[0::2], q[1::2]
    r = np.empty(6)
    r[0::2] = sA ** 2 - SQ3 * (sA + sB) * x - sB ** 2 - (sA - sB) * y  # eq 13
    r[1::2] = (g.L ** 2 - sA ** 2 + sA * (SQ3 * x + y) + g.c * (sA ** 2 + sA * sB + sB ** 2)
               - x ** 2 - y ** 2 - z ** 2)  # eq 17
    return r


Q_CENTRE = kin.inverse(CENTRE_POSE, GEOM)


def fsolve_inverse(p):
    x, y, z = _local_apexes(p)
    return fsolve(_residual, Q_CENTRE, args=(x, y, z), xtol=1e-12)


def fsolve_inverse_jacobian(p, h=1e-6):
    J = np.empty((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        J[:, j] = (fsolve_inverse(p + e) - fsolve_inverse(p - e)) / (2 * h)
    return J


def fsolve_forward(q):
    return fsolve(lambda p: _residual(q, *_local_apexes(p)), np.array(CENTRE_POSE), xtol=1e-12)


# --- timing -------------------------------------------------------------------------------------------
def median_us(fn, args_list, repeat=1):
    ts = []
    for _ in range(repeat):
        for a in args_list:
            t0 = time.perf_counter_ns()
            fn(a)
            ts.append(time.perf_counter_ns() - t0)
    return float(np.median(ts)) / 1e3


def throughput(fn, arg, n, repeat=5):
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(arg)
        best = min(best, time.perf_counter() - t0)
    return n / best


def sample(n, seed=0):
    rng = np.random.default_rng(seed)
    out, have = [], 0
    while have < n:
        m = 4 * n
        p = np.column_stack([rng.uniform(-0.1, 0.1, m), rng.uniform(-0.1, 0.1, m), rng.uniform(0.35, 1.6, m),
                             rng.uniform(-0.3, 0.3, (m, 3))])
        p = p[kin.reachable(p, GEOM)]
        out.append(p)
        have += len(p)
    return np.concatenate(out)[:n]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples (a smoke run)")
    args = ap.parse_args(argv)
    n_single = 300 if args.quick else 3000
    n_batch = 100_000 if args.quick else 1_000_000
    n_fwd = 20_000 if args.quick else 100_000
    n_fs = 30 if args.quick else 200

    t0 = time.perf_counter()
    P = sample(max(n_batch, n_single), seed=1)
    Q = kin.inverse(P, GEOM)
    kin.inverse_jacobian(P[:2], GEOM)
    kin.forward(Q[:2], GEOM)
    kin.forward(Q[:kin.FORWARD_PARALLEL_MIN_BATCH], GEOM)
    warm = time.perf_counter() - t0

    # The baseline solves the same problem: check it agrees before timing it.
    for k in range(5):
        assert np.allclose(fsolve_inverse(P[k]), Q[k], atol=1e-9), "fsolve inverse disagrees"
        assert np.allclose(fsolve_forward(Q[k]), P[k], atol=1e-8), "fsolve forward disagrees"

    Ps, Qs = list(P[:n_single]), list(Q[:n_single])
    rows = []
    inv_us = median_us(lambda p: kin.inverse(p, GEOM), Ps, repeat=3)
    inv_fs = median_us(fsolve_inverse, Ps[:n_fs])
    rows.append(("single-pose inverse (median)", f"{inv_us:.2f} us", f"{inv_fs:.1f} us", inv_fs / inv_us, "<= 30 us"))
    jac_us = median_us(lambda p: kin.inverse_jacobian(p, GEOM), Ps, repeat=3)
    jac_fs = median_us(fsolve_inverse_jacobian, Ps[:max(n_fs // 10, 5)])
    rows.append(("single-pose inverse_jacobian (median)", f"{jac_us:.2f} us", f"{jac_fs:.0f} us", jac_fs / jac_us,
                 "<= 60 us"))
    fwd_us = median_us(lambda q: kin.forward(q, GEOM), Qs, repeat=3)
    fwd_fs = median_us(fsolve_forward, Qs[:n_fs])
    rows.append(("single-pose forward (median)", f"{fwd_us:.2f} us", f"{fwd_fs:.0f} us", fwd_fs / fwd_us,
                 "<= 150 us, >= 20x fsolve"))
    Pb = P[:n_batch]
    inv_rate = throughput(lambda a: kin.inverse(a, GEOM), Pb, n_batch)
    Pf = P[:n_fs]
    inv_fs_rate = throughput(lambda a: [fsolve_inverse(p) for p in a], Pf, n_fs, repeat=3)
    rows.append((f"batch inverse ({n_batch:,} poses)", f"{inv_rate / 1e6:.2f} M poses/s",
                 f"{inv_fs_rate:.0f} poses/s", inv_rate / inv_fs_rate, ">= 2 M/s, >= 1000x fsolve"))
    import numba

    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    inv_rate1 = throughput(lambda a: kin.inverse(a, GEOM), Pb, n_batch)
    numba.set_num_threads(threads)
    rows.append((f"batch inverse, one thread ({n_batch:,} poses)", f"{inv_rate1 / 1e6:.2f} M poses/s",
                 f"{inv_fs_rate:.0f} poses/s", inv_rate1 / inv_fs_rate, ""))
    Qf = Q[:n_fwd]
    fwd_rate = throughput(lambda a: kin.forward(a, GEOM), Qf, n_fwd, repeat=3)
    fwd_fs_rate = throughput(lambda a: [fsolve_forward(q) for q in a], Q[:n_fs], n_fs, repeat=3)
    rows.append((f"batch forward ({n_fwd:,} poses)", f"{fwd_rate / 1e3:.0f} k poses/s", f"{fwd_fs_rate:.0f} poses/s",
                 fwd_rate / fwd_fs_rate, ""))

    # Accuracy on the same poses, for the record.
    F = kin.forward(Qf, GEOM)
    rt = float(np.max(np.abs(F - P[:n_fwd])))

    cpu = platform.processor() or platform.machine()
    print(f"Kinematics benchmark: {os.cpu_count()} cores ({cpu}), Python {platform.python_version()}, "
          f"numpy {np.__version__}; warm-up incl. numba cache load {warm:.1f} s\n")
    print("| operation | tse_fb.kinematics | scipy fsolve | speed-up | target |")
    print("|---|---|---|---|---|")
    for name, ours, base, ratio, target in rows:
        print(f"| {name} | {ours} | {base} | {ratio:,.0f}x | {target} |")
    print(f"\nforward(inverse(p)) round trip over {n_fwd:,} poses: max error {rt:.1e} (m, rad)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
