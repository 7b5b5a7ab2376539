"""A recorded run, loaded from its run folder as the renderer needs it.

The run folder of ``reproduce`` holds the resolved config (``config.toml``) and the recorded
signals (``timeseries.npz``, one sample per ``integrator.record_every`` steps): :func:`load_recording`
reads one run of it as a :class:`Recording`; :func:`frame_indices` says which record instant each
video frame shows.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import ConfigError, RunError, did_you_mean


class Recording(NamedTuple):
    """One recorded run, as the renderer needs it (arrays over the record instants)."""

    name: str
    cfg: dict          # the resolved config of the run folder
    t: np.ndarray      # (T,) [s]
    theta: np.ndarray  # (T, n) measured joint angles [rad]
    p: np.ndarray      # (T, 3) tool position in b [m]
    p_d: np.ndarray    # (T, 3) desired position in b [m]
    f: np.ndarray      # (T, 3) measured force on the surface, in b [N]
    f_n: np.ndarray    # (T,) measured normal force [N]
    f_d: np.ndarray    # (T,) desired normal force [N]
    xi: np.ndarray     # (T, 3) tangential position error [m]
    e_qv: np.ndarray   # (T,) |e_qv|, the attitude error's vector part
    n_true: np.ndarray  # (T, 3) the true surface normal at the tool, in b


# The signals a recording needs per run, in timeseries.npz as RUN/NAME.
SIGNALS = ("t", "theta", "p", "p_d", "f", "f_n_meas", "f_d", "xi", "e_q", "n_true")


def load_recording(run_dir: str | Path, run: str | None = None) -> Recording:
    """Run ``run`` (default: the first, ``paper`` for reproduce's folder) of a reproduce run
    folder; a folder that is not one, an unknown run, and a damaged folder (a truncated or
    foreign timeseries.npz, a signal missing from it, a config.toml that is not valid TOML or not
    a valid config) are a :class:`RunError` naming the file and how to rewrite it."""
    from . import config as config_mod
    run_dir = Path(run_dir)
    ts_path, cfg_path = run_dir / "timeseries.npz", run_dir / "config.toml"
    redo = f"`jaxhybrid reproduce --out {run_dir}` (with the run's --config) writes it again"
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run folder", field="RUN_DIR")
    if not (ts_path.is_file() and cfg_path.is_file()):
        raise RunError(f"{run_dir}: not a reproduce run folder (it needs timeseries.npz and config.toml; "
                       f"`jaxhybrid reproduce --out {run_dir}` writes them)", field="RUN_DIR")
    import zipfile
    if not zipfile.is_zipfile(ts_path):  # else numpy takes any other bytes for a pickle
        raise RunError(f"{ts_path}: damaged or not a recording (not an .npz archive: truncated, or another "
                       f"file); {redo}", field="RUN_DIR")
    try:
        with np.load(ts_path, allow_pickle=False) as z:
            series = {k: z[k] for k in z.files}
    except Exception as exc:  # a truncated or foreign file: zip, npy header, pickled objects
        why = " ".join(f"{type(exc).__name__}: {exc}".split())
        raise RunError(f"{ts_path}: damaged or not a recording ({why}); {redo}", field="RUN_DIR") from None
    runs = list(dict.fromkeys(k.split("/", 1)[0] for k in series))
    if not runs:
        raise RunError(f"{ts_path}: damaged or not a recording (no runs in it); {redo}", field="RUN_DIR")
    name = runs[0] if run is None else run
    if name not in runs:
        raise RunError(f"--run {name!r}: not in {run_dir}" + did_you_mean(name, runs, "{!r}")
                       + f"; runs there: {', '.join(runs)}", field="--run")
    if f"{name}/theta" not in series:
        raise RunError(f"{run_dir}: recorded by an older jaxhybrid (no joint angles in timeseries.npz); run "
                       f"`jaxhybrid reproduce` again to record them", field="RUN_DIR")
    missing = [f"{name}/{k}" for k in SIGNALS if f"{name}/{k}" not in series]
    if missing:
        raise RunError(f"{ts_path}: damaged or not a recording (no {', '.join(missing)}); {redo}", field="RUN_DIR")
    try:
        cfg = config_mod.resolve(config_mod.load_toml(cfg_path, field="RUN_DIR", what="run folder file"))
    except ConfigError as e:
        msg = str(e) if str(cfg_path) in str(e) else f"{cfg_path}: {e}"
        raise RunError(f"{msg} (the run's config snapshot); {redo}", field="RUN_DIR") from None
    try:
        s = {k.split("/", 1)[1]: np.asarray(v, float) for k, v in series.items() if k.startswith(name + "/")}
        return Recording(name=name, cfg=cfg, t=s["t"], theta=s["theta"], p=s["p"], p_d=s["p_d"], f=s["f"],
                         f_n=s["f_n_meas"], f_d=s["f_d"], xi=s["xi"],
                         e_qv=np.linalg.norm(s["e_q"][:, 1:], axis=1), n_true=s["n_true"])
    except (TypeError, ValueError, IndexError) as exc:  # signals of the wrong type or shape
        raise RunError(f"{ts_path}: damaged or not a recording ({type(exc).__name__}: {exc}); {redo}",
                       field="RUN_DIR") from None


def frame_indices(t: np.ndarray, fps: float, speed: float) -> np.ndarray:
    """The record instant shown in each frame: the last one at or before the frame's time
    (frame k shows time t[0] + k speed / fps), to the end of the run."""
    n = int(np.floor((t[-1] - t[0]) * fps / speed + 1e-9)) + 1
    times = t[0] + np.arange(n) * speed / fps
    return np.clip(np.searchsorted(t, times + 1e-9, side="right") - 1, 0, len(t) - 1)
