"""`tse-fb analyze` on a coarse grid: files written, CSV values against docs/kinematics.md, "Checked values"."""
import csv
import subprocess
import sys

import numpy as np

from conftest import REPO, subprocess_env


def read_csv(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return rows


def test_analyze_writes_figures_and_checked_values(tmp_path):
    out = tmp_path / "analysis"
    r = subprocess.run([sys.executable, "-m", "tse_fb", "analyze", "--robot", str(REPO / "configs/robot_reference.toml"),
                        "--out", str(out), "--z-samples", "12", "--ellipsoid-grid", "3", "--rays", "12",
                        "--heights", "0.9144", "1.3"],
                       capture_output=True, text=True, env=subprocess_env(), timeout=240)
    assert r.returncode == 0, r.stderr
    for name in ("gear_ratios_z.png", "ellipsoids_z914.png", "workspace.png", "gear_ratios_z.csv",
                 "ellipsoids_z914.csv", "workspace_reach.csv", "workspace_xy.csv", "summary.md"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "gear_ratios_z.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = read_csv(out / "gear_ratios_z.csv")
    row = next(r for r in rows if abs(float(r["z_m"]) - 0.9144) < 1e-12)  # the checked table's row
    assert abs(float(row["s_m"]) * 1e3 - 38.704286) < 5e-7
    np.testing.assert_allclose([float(row[f"gamma_t{k}"]) for k in (1, 2, 3)], [2.389, 2.389, 21.292], atol=5e-4)
    assert abs(float(row["gamma_t_vertical"]) - 21.292) < 5e-4
    z = np.array([float(r["z_m"]) for r in rows])
    assert np.all(np.diff(z) > 0) and z[0] < 0.32385 and z[-1] > 1.61925  # collapsed .. extended
    ell = read_csv(out / "ellipsoids_z914.csv")
    assert len(ell) == 9
    centre = next(r for r in ell if abs(float(r["x_m"])) < 1e-12 and abs(float(r["y_m"])) < 1e-12)
    assert centre["reachable"] == "1" and abs(float(centre["gamma_t3"]) - 21.292) < 5e-4
    assert abs(abs(float(centre["v3z"])) - 1.0) < 1e-9  # the large axis is vertical
    xy = read_csv(out / "workspace_xy.csv")
    assert len(xy) == 24 and all(float(r["reach_m"]) > 0 for r in xy)
    assert "38.704286" in (out / "summary.md").read_text()


def test_analyze_bad_robot_file_is_one_line_error(tmp_path):
    bad = tmp_path / "robot.toml"
    bad.write_text("[robot]\nL = 1.651\n")
    r = subprocess.run([sys.executable, "-m", "tse_fb", "analyze", "--robot", str(bad), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, env=subprocess_env(), timeout=120)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "robot." in r.stderr
