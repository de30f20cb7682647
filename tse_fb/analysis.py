"""``tse-fb analyze``: the paper's kinematic analysis of the TSE, as figures and CSV data.

- ``gear_ratios_z``: translational and rotational spatial gear ratios (eq 18, 31-32)
  along the centre line from the collapsed to the extended hard stop (the paper's Fig. 8).
- ``ellipsoids_z914``: translational Jacobian ellipsoids over an x-y grid at
  z = 914.40 mm (Fig. 9). For unit slide motion |dq| = 1 the plate moves within
  an ellipsoid whose semi-axes are the gear ratios, along J_t's right singular vectors.
- ``workspace_xy`` and ``workspace_reach``: the reachable x-y region (level plate) at
  several heights, and the reach in x, y and in roll, pitch, yaw alone, along z.

Everything is computed in SI units; the figures show mm and degrees.
"""
from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

import numpy as np

from . import kinematics as kin
from .geometry import Geometry
from .logs import write_line

Z_ELLIPSOIDS = 0.9144
"""Height of the paper's Fig. 9 plane (914.40 mm)."""
CHECKED_Z = (0.32385, 0.9144, 1.17316, 1.5, 1.61925)
"""Heights of the table in docs/kinematics.md, "Checked values", always among the Fig. 8 samples."""


def add_arguments(parser):
    parser.add_argument("--robot", metavar="ROBOT.toml", default=None,
                        help="robot geometry ([robot] table); default the reference robot")
    parser.add_argument("--out", metavar="DIR", default="out/analysis", help="output folder (default out/analysis)")
    parser.add_argument("--z-samples", type=int, default=200, help="heights along the centre line (Fig. 8)")
    parser.add_argument("--ellipsoid-grid", type=int, default=7, help="grid points per axis at z = 914.40 mm (Fig. 9)")
    parser.add_argument("--rays", type=int, default=180, help="rays from the centre line per x-y workspace outline")
    parser.add_argument("--heights", type=float, nargs="+", default=None, metavar="Z_M",
                        help="heights (m) of the x-y workspace map; default six across the range")


# ---------------------------------------------------------------------------
# Computations (return arrays; no files)
# ---------------------------------------------------------------------------
def height_range(geom: Geometry) -> tuple[float, float]:
    """Lowest and highest centre-line plate height (m) allowed by the alpha stops and slide travel.

    On the centre line all six slides are equal, w = sqrt(3) s (eq 11), and
    alpha follows from w = 2 l0 cos(alpha) (eq 5).
    """
    s_collapsed = min(geom.slide_max, 2 * geom.l0 * math.cos(geom.alpha_min) / math.sqrt(3))
    s_extended = max(geom.slide_min, 2 * geom.l0 * math.cos(geom.alpha_max) / math.sqrt(3))
    p = kin.forward(np.array([[s_collapsed] * 6, [s_extended] * 6]), geom)
    return float(p[0, 2]), float(p[1, 2])


def centre_line_gear_ratios(geom: Geometry, n: int = 200):
    """Gear ratios along the centre line (Fig. 8).

    Returns
    -------
    z : ndarray (m,), heights, including ``CHECKED_Z`` that lie in range
    s : ndarray (m,), the common slide displacement
    gamma_t, gamma_r : ndarray (m, 3), ascending (m/m, rad/m)
    vertical : ndarray (m,), the translational ratio whose direction is (closest to) z
    """
    z_lo, z_hi = height_range(geom)
    z = np.linspace(z_lo, z_hi, n)
    z = np.unique(np.concatenate([z, [c for c in CHECKED_Z if z_lo <= c <= z_hi]]))
    P = np.zeros((z.size, 6))
    P[:, 2] = z
    q = kin.inverse(P, geom)
    gt, gr = kin.gear_ratios(P, geom)
    _, _, vt = np.linalg.svd(kin.inverse_jacobian(P, geom)[..., :, :3])
    k = np.argmax(np.abs(vt[:, :, 2]), axis=1)  # rows of vt are the directions, singular values descending
    vertical = 1.0 / np.linalg.svd(kin.inverse_jacobian(P, geom)[..., :, :3], compute_uv=False)[np.arange(z.size), k]
    return z, q[:, 0], gt, gr, vertical


def ellipsoid_grid(geom: Geometry, n: int = 7, z: float = Z_ELLIPSOIDS, half_width: float | None = None):
    """Translational Jacobian ellipsoids on an n x n x-y grid at height z (Fig. 9).

    Returns
    -------
    X, Y : ndarray (n, n), grid (m)
    ok : ndarray (n, n) of bool, reachable with a level plate
    gamma_t : ndarray (n, n, 3), semi-axes, ascending (m/m); NaN where unreachable
    axes : ndarray (n, n, 3, 3), axes[..., :, k] is the unit direction of gamma_t[..., k]
    """
    if half_width is None:
        reach = xy_reach(geom, np.array([z]))[0]
        half_width = 0.8 * float(np.min(reach))
    g = np.linspace(-half_width, half_width, n)
    X, Y = np.meshgrid(g, g, indexing="xy")
    P = np.zeros((n, n, 6))
    P[..., 0], P[..., 1], P[..., 2] = X, Y, z
    ok = kin.reachable(P, geom)
    gt = np.full((n, n, 3), np.nan)
    axes = np.full((n, n, 3, 3), np.nan)
    if ok.any():
        J = kin.inverse_jacobian(P[ok], geom)[..., :, :3]
        _, sv, vt = np.linalg.svd(J)
        gt[ok] = 1.0 / sv  # ascending, matches kin.gear_ratios
        axes[ok] = np.swapaxes(vt, -1, -2)
    return X, Y, ok, gt, axes


TILT_SEARCH = math.radians(90.0)
"""Rotational reach is searched up to 90 deg: the model has no ball-joint or collision limits."""
TRANSLATION_SEARCH = 0.6
"""Translational reach is searched up to 0.6 m from the centre line."""


def ray_reach(geom: Geometry, base: np.ndarray, direction: np.ndarray, t_max: float, step: float,
              iters: int = 40) -> np.ndarray:
    """Connected reach along rays: the largest t with base + t'*direction reachable for all t' <= t.

    The ray is walked in steps of ``step`` to the first unreachable sample, then the
    boundary is refined by bisection. Batched: base and direction are (n, 6).

    Returns
    -------
    t : ndarray (n,)
        Reach in the unit of ``direction`` (m or rad); NaN if the base pose is out of
        reach, ``t_max`` if the whole searched ray is reachable.
    """
    base = np.asarray(base, dtype=float)
    direction = np.broadcast_to(np.asarray(direction, dtype=float), base.shape)
    ts = np.arange(0.0, t_max + 0.5 * step, step)
    ok = kin.reachable(base[:, None, :] + ts[None, :, None] * direction[:, None, :], geom)
    first_bad = np.where(ok.all(axis=1), ts.size, np.argmin(ok, axis=1))
    out = np.full(base.shape[0], np.nan)
    full = first_bad == ts.size
    out[full] = ts[-1]
    edge = (first_bad > 0) & ~full
    lo = ts[first_bad[edge] - 1]
    hi = ts[first_bad[edge]]
    b, d = base[edge], direction[edge]
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        good = kin.reachable(b + mid[:, None] * d, geom)
        lo = np.where(good, mid, lo)
        hi = np.where(good, hi, mid)
    out[edge] = lo
    return out


_REACH_DIRS = {"x+": (0, 1.0), "x-": (0, -1.0), "y+": (1, 1.0), "y-": (1, -1.0),
               "roll+": (3, 1.0), "roll-": (3, -1.0), "pitch+": (4, 1.0), "pitch-": (4, -1.0),
               "yaw+": (5, 1.0), "yaw-": (5, -1.0)}


def xy_reach(geom: Geometry, z: np.ndarray) -> np.ndarray:
    """Reach (m) from the centre line along +x, -x, +y, -y with a level plate; shape (len(z), 4)."""
    return reach_along_z(geom, z, ("x+", "x-", "y+", "y-"))


def reach_along_z(geom: Geometry, z: np.ndarray, names=tuple(_REACH_DIRS)) -> np.ndarray:
    """Connected reach from the centre-line pose at each height along each named single-axis direction.

    Translations (m) with a level plate, rotations (rad) about the plate centre alone,
    searched up to ``TRANSLATION_SEARCH`` and ``TILT_SEARCH``.
    Returns shape (len(z), len(names)); NaN where the centre-line pose itself is out of reach.
    """
    z = np.asarray(z, dtype=float)
    base = np.zeros((z.size, 6))
    base[:, 2] = z
    out = np.empty((z.size, len(names)))
    for k, name in enumerate(names):
        axis, sign = _REACH_DIRS[name]
        d = np.zeros(6)
        d[axis] = sign
        if axis < 3:
            out[:, k] = ray_reach(geom, base, d, TRANSLATION_SEARCH, 1e-3)
        else:
            out[:, k] = ray_reach(geom, base, d, TILT_SEARCH, math.radians(0.25))
    return out


def xy_outline(geom: Geometry, z: float, n_rays: int = 180) -> tuple[np.ndarray, np.ndarray]:
    """Outline of the reachable x-y region of the level plate at height z, along rays from the centre line.

    Returns
    -------
    azimuth : ndarray (n_rays,), rad
    reach : ndarray (n_rays,), m (NaN if the centre-line pose is out of reach)
    """
    az = np.linspace(0.0, 2 * math.pi, n_rays, endpoint=False)
    base = np.zeros((n_rays, 6))
    base[:, 2] = z
    d = np.zeros((n_rays, 6))
    d[:, 0], d[:, 1] = np.cos(az), np.sin(az)
    return az, ray_reach(geom, base, d, TRANSLATION_SEARCH, 1e-3)


# ---------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------
def _write_csv(path: Path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([f"{v:.12g}" if isinstance(v, float) else v for v in r])


def _plot_gear_ratios(path, z, gt, gr, vertical):
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    # On the centre line two translational ratios are equal (horizontal) and one is vertical.
    horizontal = np.where(np.isclose(gt[:, 0], vertical), gt[:, 1], gt[:, 0])
    a.plot(z * 1e3, vertical, label="vertical (z)")
    a.plot(z * 1e3, horizontal, label="horizontal (x, y)")
    a.set_yscale("log")
    a.set_xlabel("plate height z (mm)")
    a.set_ylabel("translational gear ratio |dX|/|dq|")
    a.set_title("Translational gear ratios along the centre line (Fig. 8)")
    for k, lab in enumerate(("smallest", "middle", "largest")):
        b.plot(z * 1e3, gr[:, k], label=lab)
    b.set_yscale("log")
    b.set_xlabel("plate height z (mm)")
    b.set_ylabel("rotational gear ratio |dΘ|/|dq| (rad/m)")
    b.set_title("Rotational gear ratios along the centre line")
    for ax in (a, b):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _plot_ellipsoids(path, X, Y, ok, gt, axes, z):
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    n = X.shape[0]
    spacing = (X[0, 1] - X[0, 0]) if n > 1 else 0.01
    any_ok = bool(ok.any())
    scale_h = 0.45 * spacing / np.nanmax(gt[..., :2]) if any_ok else 1.0  # horizontal sections fit the grid
    scale_3d = 0.45 * spacing / np.nanmax(gt) if any_ok else 1.0
    vmin, vmax = (np.nanmin(gt[..., 2]), np.nanmax(gt[..., 2])) if any_ok else (0.0, 1.0)
    cmap = plt.get_cmap("viridis")

    def colour(v):
        return cmap((v - vmin) / (vmax - vmin + 1e-12))

    fig = plt.figure(figsize=(12, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    uu, vv = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
    sphere = np.stack([np.cos(uu) * np.sin(vv), np.sin(uu) * np.sin(vv), np.cos(vv)], axis=-1)
    for i, j in zip(*np.nonzero(ok)):
        e = sphere @ (axes[i, j] * (gt[i, j] * scale_3d)).T  # columns of axes*gamma are the semi-axes
        ax3.plot_surface((X[i, j] + e[..., 0]) * 1e3, (Y[i, j] + e[..., 1]) * 1e3, (z + e[..., 2]) * 1e3,
                         color=colour(gt[i, j, 2]), linewidth=0, alpha=0.85, shade=True)
    ax3.set_xlabel("x (mm)")
    ax3.set_ylabel("y (mm)")
    ax3.set_zlabel("z (mm)")
    ax3.set_title(f"Translational Jacobian ellipsoids at z = {z * 1e3:.2f} mm (Fig. 9)\n"
                  f"semi-axes = gear ratios x {scale_3d * 1e3:.3g} mm")
    ax2 = fig.add_subplot(1, 2, 2)
    for i in range(n):
        for j in range(n):
            if not ok[i, j]:
                ax2.plot(X[i, j] * 1e3, Y[i, j] * 1e3, "x", color="0.6")
                continue
            A = axes[i, j]
            kh = np.argsort(np.abs(A[2]))[:2]  # the two axes nearest the x-y plane
            ang = math.degrees(math.atan2(A[1, kh[0]], A[0, kh[0]]))
            ax2.add_patch(Ellipse((X[i, j] * 1e3, Y[i, j] * 1e3), 2e3 * gt[i, j, kh[0]] * scale_h,
                                  2e3 * gt[i, j, kh[1]] * scale_h, angle=ang, color=colour(gt[i, j, 2])))
    fig.colorbar(plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(vmin, vmax)), ax=ax2,
                 label="largest (vertical) gear ratio")
    ax2.set_aspect("equal")
    ax2.set_xlim((X.min() - spacing) * 1e3, (X.max() + spacing) * 1e3)
    ax2.set_ylim((Y.min() - spacing) * 1e3, (Y.max() + spacing) * 1e3)
    ax2.set_xlabel("x (mm)")
    ax2.set_ylabel("y (mm)")
    ax2.set_title(f"Horizontal semi-axes x {scale_h * 1e3:.3g} mm (x: out of reach)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _plot_workspace(path, outlines, zr, reach, names):
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(1, 3, figsize=(16, 5))
    colours = plt.get_cmap("plasma")(np.linspace(0.05, 0.85, max(len(outlines), 1)))
    for (z, az, r), col in zip(outlines, colours):
        x = np.append(r * np.cos(az), r[0] * np.cos(az[0]))
        y = np.append(r * np.sin(az), r[0] * np.sin(az[0]))
        a.plot(x * 1e3, y * 1e3, color=col, label=f"z = {z * 1e3:.1f} mm")
    a.set_aspect("equal")
    a.set_xlabel("x (mm)")
    a.set_ylabel("y (mm)")
    a.set_title("Reachable x-y region, level plate")
    a.legend(fontsize=8)
    for k, name in enumerate(names):
        axis = _REACH_DIRS[name][0]
        style = "-" if name.endswith("+") else "--"
        if axis < 3:
            b.plot(zr * 1e3, reach[:, k] * 1e3, style, label=name)
        else:
            c.plot(zr * 1e3, np.degrees(reach[:, k]), style, label=name)
    b.set_xlabel("plate height z (mm)")
    b.set_ylabel("reach from the centre line (mm)")
    b.set_title("Translational reach, level plate")
    c.set_xlabel("plate height z (mm)")
    c.set_ylabel("reach (deg)")
    c.set_title(f"Rotational reach, one angle at a time, x = y = 0\n"
                f"(searched to {math.degrees(TILT_SEARCH):.0f} deg; the model has no ball-joint limits)",
                fontsize=10)
    for ax in (b, c):
        ax.legend(fontsize=8, ncol=2)
    for ax in (a, b, c):
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def run(geom: Geometry, out: Path, z_samples=200, ellipsoid_grid_n=7, rays=180, heights=None,
        progress=True) -> dict[str, Path]:
    """Compute everything and write figures and CSV files into ``out``; returns the written paths."""
    import matplotlib

    matplotlib.use("Agg")
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    z_lo, z_hi = height_range(geom)
    if heights is None:
        heights = np.linspace(z_lo, z_hi, 8)[1:-1]
        if z_lo < Z_ELLIPSOIDS < z_hi:
            heights = np.unique(np.append(heights, Z_ELLIPSOIDS))
    heights = np.asarray(heights, dtype=float)
    steps = ["gear ratios along z", "ellipsoids", "reach along z"] + [f"x-y outline z={h:.3f} m" for h in heights]
    steps.append("figures")
    bar = tqdm(total=len(steps), desc="tse-fb analyze", unit="step", disable=not progress, file=sys.stderr)

    def step(name):
        bar.set_postfix_str(name, refresh=True)

    step(steps[0])
    z, s, gt, gr, vertical = centre_line_gear_ratios(geom, z_samples)
    files["gear_ratios_z.csv"] = out / "gear_ratios_z.csv"
    _write_csv(files["gear_ratios_z.csv"],
               ["z_m", "s_m", "gamma_t1", "gamma_t2", "gamma_t3", "gamma_t_vertical",
                "gamma_r1_rad_per_m", "gamma_r2_rad_per_m", "gamma_r3_rad_per_m"],
               [[float(z[i]), float(s[i]), *map(float, gt[i]), float(vertical[i]), *map(float, gr[i])]
                for i in range(z.size)])
    bar.update()

    step(steps[1])
    X, Y, ok, gte, axes = ellipsoid_grid(geom, ellipsoid_grid_n)
    files["ellipsoids_z914.csv"] = out / "ellipsoids_z914.csv"
    rows = [[float(X[i, j]), float(Y[i, j]), Z_ELLIPSOIDS, int(ok[i, j]), *map(float, gte[i, j]),
             *map(float, axes[i, j].T.reshape(9))]
            for i in range(X.shape[0]) for j in range(X.shape[1])]
    _write_csv(files["ellipsoids_z914.csv"],
               ["x_m", "y_m", "z_m", "reachable", "gamma_t1", "gamma_t2", "gamma_t3",
                "v1x", "v1y", "v1z", "v2x", "v2y", "v2z", "v3x", "v3y", "v3z"], rows)
    bar.update()

    step(steps[2])
    zr = np.linspace(z_lo, z_hi, max(z_samples // 4, 5))
    names = tuple(_REACH_DIRS)
    reach = reach_along_z(geom, zr, names)
    files["workspace_reach.csv"] = out / "workspace_reach.csv"
    head = ["z_m"] + [n.replace("+", "_pos").replace("-", "_neg") + ("_m" if n[0] in "xy" else "_rad")
                      for n in names]
    _write_csv(files["workspace_reach.csv"], head, [[float(zr[i]), *map(float, reach[i])] for i in range(zr.size)])
    bar.update()

    outlines = []
    rows = []
    for h in heights:
        step(f"x-y outline z={h:.3f} m")
        az, r = xy_outline(geom, float(h), rays)
        outlines.append((float(h), az, r))
        rows.extend([float(h), float(a_), float(r_), float(r_ * math.cos(a_)), float(r_ * math.sin(a_))]
                    for a_, r_ in zip(az, r))
        bar.update()
    files["workspace_xy.csv"] = out / "workspace_xy.csv"
    _write_csv(files["workspace_xy.csv"], ["z_m", "azimuth_rad", "reach_m", "x_m", "y_m"], rows)

    step("figures")
    files["gear_ratios_z.png"] = out / "gear_ratios_z.png"
    _plot_gear_ratios(files["gear_ratios_z.png"], z, gt, gr, vertical)
    files["ellipsoids_z914.png"] = out / "ellipsoids_z914.png"
    _plot_ellipsoids(files["ellipsoids_z914.png"], X, Y, ok, gte, axes, Z_ELLIPSOIDS)
    files["workspace.png"] = out / "workspace.png"
    _plot_workspace(files["workspace.png"], outlines, zr, reach, names)
    bar.update()
    bar.close()

    lines = ["| z (mm) | s (mm) | translational gear ratios | rotational gear ratios (rad/m) |",
             "|---|---|---|---|"]
    for c in CHECKED_Z:
        k = np.flatnonzero(np.isclose(z, c, rtol=0, atol=1e-12))
        if k.size:
            i = k[0]
            lines.append(f"| {c * 1e3:.2f} | {s[i] * 1e3:.6f} | {', '.join(f'{v:.3f}' for v in gt[i])} | "
                         f"{', '.join(f'{v:.3f}' for v in gr[i])} |")
    files["summary.md"] = out / "summary.md"
    files["summary.md"].write_text(
        f"# TSE kinematic analysis\n\nCentre-line height range {z_lo * 1e3:.2f} .. {z_hi * 1e3:.2f} mm "
        f"(alpha hard stops and slide travel).\n\n" + "\n".join(lines) + "\n")
    return files


def main(args) -> int:
    geom = Geometry.from_toml(args.robot) if args.robot else Geometry.reference()
    for name in ("z_samples", "ellipsoid_grid", "rays"):
        if getattr(args, name) < 2:
            write_line(f"tse-fb analyze: --{name.replace('_', '-')} must be at least 2, got {getattr(args, name)}")
            return 2
    files = run(geom, Path(args.out), args.z_samples, args.ellipsoid_grid, args.rays, args.heights)
    print(files["summary.md"].read_text())
    print("wrote " + ", ".join(str(p) for p in files.values()))
    return 0
