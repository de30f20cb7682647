"""``tse-fb calibrate RUN_DIR_OR_LOG``: the robot, the registration and the mocap delay from a run.

Reads the static poses of a calibration run (:mod:`tse_fb.calibration`) and
the delay from its motion (:mod:`tse_fb.mocap_delay`), and writes into
``--out`` (default ``RUN_DIR/calibration/``): ``robot.toml``,
``mocap2base.toml``, ``config.toml`` (the input config pointing at both),
``calibration.json`` and ``report.png``; each file is loaded back to check it.
``--delay-only`` estimates the delay alone, from any jog or closed-loop run.
"""
from __future__ import annotations

import json

import time
from pathlib import Path

import numpy as np

from .config import ConfigError, dumps_toml, from_mapping, read_toml
from .frames import RigidTransform
from .geometry import Geometry
from .sysconfig import SystemConfig, write_config
from .logs import write_line

# paths in a system config, made absolute when the calibrated config is written elsewhere
_PATH_KEYS = (("drives", "plant_file"), ("control", "gains_file"), ("control", "plan_file"))


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN_DIR_OR_LOG", help="a run folder (log.mcap, config.toml) or an MCAP log")
    p.add_argument("--robot", help="the nominal robot TOML (default: the config's robot)")
    p.add_argument("--config", help="the system config of the run (default: RUN_DIR/config.toml)")
    p.add_argument("--out", help="output folder (default: RUN_DIR/calibration/)")
    p.add_argument("--delay-only", action="store_true", help="estimate the mocap delay only")


def _inputs(args):
    run = Path(args.run)
    run_dir = run if run.is_dir() else run.parent
    cfg_path = Path(args.config) if args.config else run_dir / "config.toml"
    if not cfg_path.exists():
        raise ConfigError(f"no system config at {str(cfg_path)!r}: the run's config (its [mocap.mocap2base] and "
                          f"prefix) is needed to read the log; pass --config")
    cfg = SystemConfig(cfg_path)
    geom = Geometry.from_toml(args.robot) if args.robot else cfg.robot()
    table = cfg.data.get("mocap", {}).get("mocap2base")
    if table is None:
        raise ConfigError(f"{str(cfg_path)!r} has no [mocap.mocap2base]: the transform the bridge applied is needed "
                          f"to recover Motive's markers")
    m2b = from_mapping(RigidTransform, table, "mocap.mocap2base")
    prefix = cfg.data.get("zenoh", {}).get("prefix")
    return run, run_dir, cfg, geom, m2b, prefix


def _mocap_error(cfg):
    """``[mocap.error]`` of the config (the fit's measurement model; off when absent)."""
    from .mocap_error import MocapError
    table = cfg.data.get("mocap", {}).get("error")
    return None if table is None else from_mapping(MocapError, table, "mocap.error")


def main(args) -> int:
    from . import calibration as cb
    from .calibration_log import calibration_samples, log_path
    from .mocap_delay import delay_from_log

    t_start = time.perf_counter()
    run, run_dir, cfg, geom, m2b, prefix = _inputs(args)
    log_path(run)
    if args.delay_only:
        print(delay_from_log(run, geom, prefix).text())
        return 0

    samples = calibration_samples(run, prefix=prefix, unrecorded_mocap2base=m2b)
    cal = cb.fit(samples, geom, mocap_error=_mocap_error(cfg))
    # the delay on the calibrated model: the logged markers re-registered, the slides through the fitted
    # lead and zero (samples.mocap2base is the transform the bridge applied)
    delay, delay_why = None, ""
    try:
        delay = delay_from_log(run, cal.geometry, prefix,
                               remap=_compose(cal.registration, samples.mocap2base.inverse()),
                               slides=lambda q: _calibrated_slides(q, geom.actuators, cal.geometry.actuators))
    except ConfigError as exc:
        delay_why = str(exc)
    out = Path(args.out) if args.out else run_dir / "calibration"
    out.mkdir(parents=True, exist_ok=True)
    g = cb.write_geometry(cal, out / "robot.toml")
    reg = cal.registration
    m2b_table = {"rotation": [list(r) for r in reg.rotation], "translation_m": list(reg.translation_m)}
    (out / "mocap2base.toml").write_text(dumps_toml({"mocap": {"mocap2base": m2b_table}}))
    if from_mapping(RigidTransform, read_toml(out / "mocap2base.toml")["mocap"]["mocap2base"],
                    "mocap.mocap2base") != reg:
        raise cb.CalibrationError(f"{str(out / 'mocap2base.toml')!r} does not load back as the fitted registration")
    data = dict(cfg.data)
    data.pop("robot", None)
    data["robot_file"] = str((out / "robot.toml").resolve())
    for section, key in _PATH_KEYS:
        value = data.get(section, {}).get(key)
        if value:
            data[section] = dict(data[section])
            data[section][key] = str(cfg.resolve(value).resolve())
    data["mocap"] = dict(data.get("mocap", {}))
    data["mocap"]["mocap2base"] = m2b_table
    write_config(data, out / "config.toml")
    back = SystemConfig(out / "config.toml")
    if back.robot() != g:
        raise cb.CalibrationError(f"{str(out / 'config.toml')!r} does not load back with the calibrated robot")

    summ = cb.summary(cal)
    summ["source"] = samples.source
    summ["left_out"] = samples.left_out
    summ["skipped_steps"] = [list(s) for s in samples.skipped]
    summ["delay"] = ({"tau_s": delay.tau_s, "used_delay_s": delay.used_delay_s, "fixed_stamps": delay.fixed_stamps,
                      "config_key": delay.key, "config_value_s": delay.value_s, "frames": delay.frames}
                     if delay else {"none": delay_why})
    summ["seconds"] = time.perf_counter() - t_start
    (out / "calibration.json").write_text(json.dumps(summ, indent=1, default=float))
    json.loads((out / "calibration.json").read_text())
    _plot(cal, samples, out / "report.png")

    print(f"calibrated from {samples.n} static poses ({len(cal.fit_idx)} fit, {len(cal.val_idx)} validation) "
          f"in {summ['seconds']:.1f} s")
    print(f"marker residual RMS: before {cal.before_rms_m * 1e3:.3f} mm, fit {cal.fit_rms_m * 1e3:.4f} mm, "
          f"validation {cal.val_rms_m * 1e3:.4f} mm (max {cal.val_max_m * 1e3:.4f}); condition {cal.condition:.3g}")
    other = {k: v for k, v in cal.held.items() if v != "gauge"}
    if other:
        write_line("calibrate: held at nominal (the poses do not determine them): "
                   + "; ".join(f"{k}: {v}" for k, v in other.items()))
    if samples.left_out:
        print("left out: " + ", ".join(f"{v} {k}" for k, v in samples.left_out.items()))
    if cal.outliers:
        print(f"outlier poses (down-weighted by the robust loss): {cal.outliers}")
    print(delay.text() if delay else f"mocap delay: not estimated ({delay_why})")
    print(f"wrote {out}/robot.toml, mocap2base.toml, config.toml, calibration.json, report.png")
    return 0


def _compose(a: RigidTransform, b: RigidTransform) -> RigidTransform:
    """``a`` after ``b``."""
    return RigidTransform(tuple(map(tuple, (a.R @ b.R).tolist())), tuple((a.R @ b.t + a.t).tolist()))


def _calibrated_slides(q, nominal, calibrated) -> np.ndarray:
    """Slides (m) that the drives report with ``nominal`` actuators, read with the ``calibrated`` ones."""
    counts = np.asarray(nominal.zero_counts) + q * np.asarray(nominal.direction) * np.asarray(nominal.counts_per_m)
    return (counts - np.asarray(calibrated.zero_counts)) * np.asarray(calibrated.direction) / np.asarray(
        calibrated.counts_per_m)


def _plot(cal, samples, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    before = np.linalg.norm(cal.residual_before, axis=2).max(axis=1) * 1e3
    ax[0].semilogy(np.arange(samples.n), before, ".", color="0.6", label="before (nominal)")
    ax[0].semilogy(cal.fit_idx, np.linalg.norm(cal.residual_fit, axis=2).max(axis=1) * 1e3, ".", label="fit")
    if len(cal.val_idx):
        ax[0].semilogy(cal.val_idx, np.linalg.norm(cal.residual_val, axis=2).max(axis=1) * 1e3, "x",
                       label="validation (held out)")
    ax[0].set(xlabel="pose", ylabel="largest marker residual (mm)", title="residual per pose")
    ax[0].legend(fontsize=8)
    z = samples.markers_motive_m.mean(axis=1) @ cal.registration.R.T + cal.registration.t
    for k, name in enumerate("xyz"):
        ax[1].plot(z[cal.fit_idx, 2], cal.residual_fit[:, :, k].mean(axis=1) * 1e3, ".", label=f"{name} (fit)")
        ax[2].plot(z[:, 2], cal.residual_before[:, :, k].mean(axis=1) * 1e3, ".", label=name)
    if len(cal.val_idx):
        ax[1].plot(np.repeat(z[cal.val_idx, 2], 3), cal.residual_val.mean(axis=1).reshape(-1) * 1e3, "kx", ms=4,
                   label="validation, x y z")
    ax[1].set(xlabel="plate height z (m)", ylabel="mean marker residual (mm)", title="after, per axis")
    ax[2].set(xlabel="plate height z (m)", ylabel="mean marker residual (mm)", title="before, per axis")
    for a in ax[1:]:
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    if not path.exists() or path.stat().st_size == 0:
        raise ConfigError(f"{str(path)!r} was not written")


__all__ = ["add_arguments", "main"]

