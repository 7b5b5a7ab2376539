"""``jaxhybrid animate`` and ``jaxhybrid view``: a recorded run, seen.

The commands: a run of a reproduce run folder (:mod:`jaxhybrid.app.recording`) drawn by MuJoCo's own
renderer, offscreen (:mod:`jaxhybrid.app.render`), and written as MP4 or GIF
(:mod:`jaxhybrid.app.encode`) or a PNG still, or replayed in MuJoCo's interactive viewer.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DisplayError
from ..files import write_atomic
from .encode import write_video
from .recording import load_recording
from .render import FPS, SIZE, Painter, frames


def check_settings(out: str | Path | None, size, fps: float, speed: float, still: float | None = None) -> None:
    """The animate settings, checked before anything is read or rendered."""
    if still is not None:
        if out is not None and Path(out).suffix.lower() != ".png":
            raise ConfigError(f"--out {out}: a still (--still) is written as PNG: the name must end in .png",
                              field="--out")
        if not still >= 0:
            raise ConfigError(f"--still {still!r}: the time of the still must be >= 0 s", field="--still")
    elif out is not None and Path(out).suffix.lower() not in (".mp4", ".gif"):
        raise ConfigError(f"--out {out}: the video's file name must end in .mp4 or .gif", field="--out")
    w, h = size
    if not (16 <= w <= 3840 and 16 <= h <= 2160) or w % 2 or h % 2:
        raise ConfigError(f"--size {w}x{h}: width and height must be even, in [16, 3840] x [16, 2160]", field="--size")
    if not 1 <= fps <= 120:  # also refuses nan
        raise ConfigError(f"--fps {fps!r}: must be in [1, 120]", field="--fps")
    if not 0.05 <= speed <= 100:
        raise ConfigError(f"--speed {speed!r}: must be in [0.05, 100] (times real time)", field="--speed")


def animate(run_dir: str | Path, run: str | None = None, out: str | Path | None = None, size=SIZE,
            fps: float = FPS, speed: float = 1.0, still: float | None = None) -> Path:
    """Render run ``run`` of a reproduce run folder to ``out`` (default ``RUN_DIR/RUN.mp4``);
    returns the file written (a .gif where ffmpeg is missing). ``still``: one frame, at the
    last record instant at or before ``still`` seconds, as a PNG (default ``RUN_DIR/RUN_tT.png``)."""
    check_settings(out, size, fps, speed, still)
    rec = load_recording(run_dir, run)
    if still is not None:
        if still > rec.t[-1]:
            raise ConfigError(f"--still {still!r}: after the run's end ({rec.t[-1]:.2f} s)", field="--still")
        from PIL import Image
        k = int(np.searchsorted(rec.t, still + 1e-9, side="right") - 1)
        (img,) = frames(rec, size, indices=[k])
        path = Path(out) if out is not None else Path(run_dir) / f"{rec.name}_t{rec.t[k]:g}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, lambda fh: Image.fromarray(img).save(fh, format="PNG", optimize=True))
        return path
    path = Path(out) if out is not None else Path(run_dir) / f"{rec.name}.mp4"
    return write_video(path, frames(rec, size, fps, speed), fps, size)


def has_display() -> bool:
    return sys.platform != "linux" or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def view(run_dir: str | Path, run: str | None = None, speed: float = 1.0) -> None:
    """Replay the run in MuJoCo's interactive viewer (needs a display), in real time times
    ``speed``, looping until the window is closed."""
    import time
    check_settings(None, SIZE, FPS, speed)
    rec = load_recording(run_dir, run)
    if not has_display():
        raise DisplayError("no display (DISPLAY and WAYLAND_DISPLAY are unset): `jaxhybrid view` opens a window; "
                           "`jaxhybrid animate RUN_DIR` writes a video instead")
    import mujoco.viewer
    painter = Painter(rec)
    with mujoco.viewer.launch_passive(painter.model, painter.data) as v:
        cam = painter.camera()  # the 48-view search once; the viewer starts from its view
        v.cam.lookat[:], v.cam.distance = cam.lookat, cam.distance
        v.cam.azimuth, v.cam.elevation = cam.azimuth, cam.elevation
        while v.is_running():
            t0 = time.perf_counter()
            for k in range(len(rec.t)):
                if not v.is_running():
                    return
                with v.lock():
                    painter.pose(k)
                    v.user_scn.ngeom = 0
                    painter.decorate(v.user_scn, k)
                v.sync()
                lag = (rec.t[k] - rec.t[0]) / speed - (time.perf_counter() - t0)
                if lag > 0:
                    time.sleep(lag)
