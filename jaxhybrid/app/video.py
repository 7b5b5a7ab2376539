"""``jaxhybrid animate`` and ``jaxhybrid view``: a recorded run, seen.

The run folder of ``reproduce`` holds the resolved config (``config.toml``) and the recorded
signals (``timeseries.npz``, one sample per ``integrator.record_every`` steps). The true scene
(:mod:`jaxhybrid.app.scene`: the arm with its true parameters, the true surface) is posed with
the recorded joint angles and drawn by MuJoCo's own renderer, offscreen; on top of MuJoCo's
scene each frame adds the desired path (green), the path so far (orange) and the measured
contact force as an arrow (red, pointing into the surface at the tool tip, ``FORCE_SCALE`` m
per newton of the run's largest desired force), and the time and the errors as text.

MP4 goes through ``imageio-ffmpeg`` (its wheel ships an ffmpeg binary), GIF through Pillow
(matplotlib's own dependency) where ffmpeg is missing or a ``.gif`` is asked for. On a machine
without a display, MuJoCo renders with EGL (``MUJOCO_GL=egl``, set by ``import jaxhybrid``
when no display is there and libEGL is found) or with OSMesa (``MUJOCO_GL=osmesa``).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import ConfigError, DisplayError, RunError, did_you_mean
from ..files import commit, write_atomic

PATH_COLOR = (0.1, 0.7, 0.2, 1.0)     # the desired path
TRACE_COLOR = (1.0, 0.55, 0.0, 1.0)   # the path so far
FORCE_COLOR = (0.9, 0.1, 0.1, 1.0)    # the measured contact force
FORCE_SCALE = 0.12                    # arrow length [m] at the run's largest desired force
PATH_SEGMENTS = 160                   # segments of each drawn path (MuJoCo's scene holds 10,000 geoms)
PATH_WIDTH = 3.0                      # width of the path lines [px]
ARROW_WIDTH = 0.012                   # thickness of the force arrow [m]
VIEW_ELEVATIONS = (-25.0, -40.0, -10.0, -55.0)  # [deg] the camera's candidate elevations, in order
VIEW_POSES = (0.4, 0.6, 0.8, 1.0)  # the fractions of the run whose arm poses may hide the path
VIEW_LIFT = 0.005  # [m] off the surface: the path points the camera must see
SIZE = (640, 480)
FPS = 30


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


def _gl_hint() -> str:
    return ("on a machine without a display, MuJoCo renders offscreen with EGL (Debian/Ubuntu: apt install "
            "libegl1; then MUJOCO_GL=egl) or OSMesa (apt install libosmesa6; MUJOCO_GL=osmesa)")


class Painter:
    """The true scene, posed and decorated frame by frame (one MuJoCo model and data)."""

    def __init__(self, rec: Recording):
        import mujoco
        from .scene import true_model
        self.mj = mujoco
        self.rec = rec
        self.model, sc = true_model(rec.cfg)
        self.data = mujoco.MjData(self.model)
        self.qpos = np.asarray(sc.qpos_index)
        mujoco.mj_forward(self.model, self.data)
        if sc.base is None:
            self.R_wb, self.p_wb = np.eye(3), np.zeros(3)
        else:
            b = self.model.body(sc.base).id
            self.R_wb, self.p_wb = self.data.xmat[b].reshape(3, 3).copy(), self.data.xpos[b].copy()
        self.path_w = self.world(rec.p_d)
        self.trace_w = self.world(rec.p)
        self.force_scale = FORCE_SCALE / max(float(np.max(np.abs(rec.f_d))), 1e-9)

    def world(self, x_b: np.ndarray) -> np.ndarray:
        return x_b @ self.R_wb.T + self.p_wb

    def pose(self, k: int) -> None:
        self.data.qpos[self.qpos] = self.rec.theta[k]
        self.mj.mj_kinematics(self.model, self.data)

    def camera(self):
        """A free camera that sees the path: of 48 views around the scene (12 azimuths, 4
        elevations), the one that sees most of the desired path: the sum over path points (lifted
        VIEW_LIFT off the surface) hidden neither by the arm nor by the surface or the floor
        (MuJoCo's ray casts against the model, the arm posed at the VIEW_POSES of the run) of the cosine
        between the line of sight and the surface normal, so that face-on beats grazing; ties go
        to the first in the order of VIEW_ELEVATIONS."""
        mj = self.mj
        cam = mj.MjvCamera()
        self.pose(int(0.75 * (len(self.rec.t) - 1)))
        pts = np.vstack([self.path_w, self.trace_w, self.data.xpos[1:]])
        lo, hi = pts.min(0), pts.max(0)
        cam.lookat[:] = 0.5 * (0.5 * (lo + hi) + self.path_w.mean(0))
        cam.distance = float(np.linalg.norm(hi - lo)) + 0.16
        every = max(1, len(self.path_w) // 40)
        n_out = -(self.rec.n_true[::every] @ self.R_wb.T)  # n_true points into the surface
        targets = self.path_w[::every] + VIEW_LIFT * n_out  # just outside the surface
        groups = np.ones(6, np.uint8)
        hit = np.zeros(1, np.int32)
        best = (-1, 0.0, 0.0)
        poses = [int(f * (len(self.rec.t) - 1)) for f in VIEW_POSES]
        for el in VIEW_ELEVATIONS:
            for az in np.arange(0.0, 360.0, 30.0):
                e, a = np.radians(el), np.radians(az)
                eye = cam.lookat - cam.distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
                seen = 0.0
                for k in poses:
                    self.pose(k)
                    for q, n in zip(targets, n_out):
                        d = np.linalg.norm(q - eye)
                        r = mj.mj_ray(self.model, self.data, eye, (q - eye) / d, groups, 1, -1, hit)
                        if r < 0 or r > d - 0.01:  # nothing in between: seen, the better the more face-on
                            seen += max(0.0, float(n @ (eye - q)) / d)
                if seen > best[0]:
                    best = (seen, az, el)
        cam.azimuth, cam.elevation = float(best[1]), float(best[2])
        return cam

    def _segment(self, scn, a, b, rgba, width=PATH_WIDTH, kind=None) -> None:
        """One connector geom from a to b: a line ``width`` pixels wide, or ``kind`` (an arrow
        ``width`` metres thick)."""
        if scn.ngeom >= scn.maxgeom:
            return
        kind = self.mj.mjtGeom.mjGEOM_LINE if kind is None else kind
        g = scn.geoms[scn.ngeom]
        self.mj.mjv_initGeom(g, kind, np.zeros(3), np.zeros(3), np.zeros(9), np.asarray(rgba, np.float32))
        self.mj.mjv_connector(g, kind, width, np.asarray(a, float), np.asarray(b, float))
        scn.ngeom += 1

    def decorate(self, scn, k: int) -> None:
        """Add the desired path, the path so far and the force arrow of instant ``k`` to ``scn``
        (an mjvScene: the renderer's, or the viewer's user scene)."""
        step = max(1, len(self.path_w) // PATH_SEGMENTS)
        pd = self.path_w[::step]
        for a, b in zip(pd[:-1], pd[1:]):
            self._segment(scn, a, b, PATH_COLOR)
        tr = np.vstack([self.trace_w[:k + 1:step], self.trace_w[k:k + 1]])
        for a, b in zip(tr[:-1], tr[1:]):
            if np.linalg.norm(b - a) > 1e-9:
                self._segment(scn, a, b, TRACE_COLOR)
        f_w = self.rec.f[k] @ self.R_wb.T
        if np.linalg.norm(f_w) * self.force_scale > 1e-3:
            tip = self.trace_w[k]
            self._segment(scn, tip, tip + self.force_scale * f_w, FORCE_COLOR, ARROW_WIDTH,
                          kind=self.mj.mjtGeom.mjGEOM_ARROW)

    def caption(self, k: int) -> list[str]:
        r = self.rec
        return [f"{r.name}   t = {r.t[k]:6.2f} s",
                f"|xi| = {1e3 * np.linalg.norm(r.xi[k]):6.3f} mm   f_n - f_d = {r.f_n[k] - r.f_d[k]:+7.3f} N   "
                f"|e_qv| = {r.e_qv[k]:.1e}",
                "green: desired path   orange: path so far   red: measured force"]


def _font(size: int):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the bitmap font only
        return ImageFont.load_default()


def _overlay(img: np.ndarray, lines: list[str]) -> np.ndarray:
    from PIL import Image, ImageDraw
    im = Image.fromarray(img).convert("RGBA")
    box = Image.new("RGBA", im.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(box)
    font = _font(max(11, img.shape[0] // 32))
    step = int(1.35 * font.size) if hasattr(font, "size") else 14
    width = max(draw.textlength(text, font=font) for text in lines)
    draw.rectangle((0, 0, width + 16, 8 + step * len(lines)), fill=(0, 0, 0, 150))
    for i, text in enumerate(lines):
        draw.text((8, 5 + i * step), text, fill=(255, 255, 255, 255), font=font)
    return np.asarray(Image.alpha_composite(im, box).convert("RGB"))


def _renderer(model, height: int, width: int):
    import mujoco
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as e:  # no GL context: the message says what to install
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise DisplayError(f"MuJoCo cannot render (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}: {first}); "
                           f"{_gl_hint()}") from None


def check_can_render() -> None:
    """Open (and close) a small offscreen context: a DisplayError saying what to install where
    MuJoCo cannot render (~1 s; before a command's long work)."""
    import mujoco
    _renderer(mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>"), 16, 16).close()


def frames(rec: Recording, size=SIZE, fps: float = FPS, speed: float = 1.0, segmentation: bool = False,
           indices=None):
    """The rendered frames (H, W, 3) uint8, one per video frame (:func:`frame_indices`; or one
    per record instant in ``indices``), with the text overlay; with ``segmentation`` the (H, W, 2)
    object id/type images instead (no overlay), for tests."""
    import mujoco
    painter = Painter(rec)
    width, height = size
    model = painter.model
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    renderer = _renderer(model, height, width)
    if segmentation:
        renderer.enable_segmentation_rendering()
    cam = painter.camera()
    try:
        for k in frame_indices(rec.t, fps, speed) if indices is None else indices:
            painter.pose(int(k))
            renderer.update_scene(painter.data, camera=cam)
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                renderer.scene.flags[flag] = 0  # 2-3x the frame's time in software GL (Mesa)
            if not segmentation:
                painter.decorate(renderer.scene, int(k))
            img = renderer.render()
            yield img.copy() if segmentation else _overlay(img, painter.caption(int(k)))
    finally:
        renderer.close()


def ffmpeg_exe() -> str | None:
    try:
        import imageio_ffmpeg
        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return None


def write_video(path: Path, images, fps: float, size) -> Path:
    """Write the frames to ``path`` (.mp4 with ffmpeg, else .gif beside it); returns the path
    written. Written to a temporary name and renamed, so a cut run leaves no half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".mp4" and ffmpeg_exe() is None:
        path = path.with_suffix(".gif")
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        if path.suffix.lower() == ".mp4":
            import imageio_ffmpeg
            import warnings
            w = imageio_ffmpeg.write_frames(str(tmp), tuple(size), fps=fps, codec="libx264", pix_fmt_in="rgb24",
                                            pix_fmt_out="yuv420p", quality=7, macro_block_size=8,
                                            ffmpeg_log_level="error")
            with warnings.catch_warnings():  # ffmpeg is a child process that execs at once:
                warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)  # JAX's fork warning is moot
                w.send(None)
            for img in images:
                w.send(np.ascontiguousarray(img))
            w.close()
        else:
            from PIL import Image
            ims = [Image.fromarray(img).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for img in images]
            ims[0].save(tmp, format="GIF", save_all=True, append_images=ims[1:], duration=round(1000 / fps), loop=0)
        commit(tmp, path)  # fsync, rename, fsync the folder
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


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
