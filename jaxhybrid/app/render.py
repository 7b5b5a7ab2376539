"""A recorded run drawn: the true scene posed frame by frame, the camera, the rendered frames.

The true scene (:mod:`jaxhybrid.app.scene`: the arm with its true parameters, the true surface) is
posed with the recorded joint angles and drawn by MuJoCo's own renderer, offscreen; on top of
MuJoCo's scene each frame adds the desired path on the surface (green: p_d projected onto the true
surface, the tangential part the controller tracks; along the normal it tracks force), the path so
far (orange) and the measured contact force as an opaque arrow outside the surface, beside the tool
tip (the tool would hide it: ``ARROW_OFFSET`` across the line of sight), pointing into the surface
(red, ``FORCE_SCALE`` m at the run's largest desired force), and the time and the errors as text.

On a machine without a display, MuJoCo renders with EGL (``MUJOCO_GL=egl``, set by ``import jaxhybrid``
when no display is there and libEGL is found) or with OSMesa (``MUJOCO_GL=osmesa``).
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import DisplayError
from .recording import Recording, frame_indices

PATH_COLOR = (0.1, 0.7, 0.2, 1.0)     # the desired path
TRACE_COLOR = (1.0, 0.55, 0.0, 1.0)   # the path so far
FORCE_COLOR = (0.9, 0.1, 0.1, 1.0)    # the measured contact force
FORCE_SCALE = 0.12                    # arrow length [m] at the run's largest desired force
PATH_SEGMENTS = 160                   # segments of each drawn path (MuJoCo's scene holds 10,000 geoms)
PATH_WIDTH = 3.0                      # width of the path lines [px]
ARROW_WIDTH = 0.012                   # thickness of the force arrow [m]
ARROW_OFFSET = 0.05                   # the arrow beside the tool tip, across the line of sight [m]
VIEW_ELEVATIONS = (-25.0, -40.0, -10.0, -55.0)  # [deg] the camera's candidate elevations, in order
VIEW_POSES = (0.4, 0.6, 0.8, 1.0)  # the fractions of the run whose arm poses may hide the path
VIEW_LIFT = 0.005  # [m] off the surface: the path points the camera must see
SIZE = (640, 480)
FPS = 30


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
        from types import SimpleNamespace
        from .figures import on_surface
        kind, center, axis, radius = sc.surface
        self.path_w = self.world(on_surface(SimpleNamespace(kind=kind, center=center, axis=axis, radius=radius),
                                            rec.p_d))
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
        e, a = np.radians(cam.elevation), np.radians(cam.azimuth)
        self.eye = cam.lookat - cam.distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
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
        f_w = self.rec.f[k] @ self.R_wb.T  # the force the tool exerts on the surface: into it
        if np.linalg.norm(f_w) * self.force_scale > 1e-3:
            end = self.trace_w[k] + self.arrow_offset(k, f_w)
            self._segment(scn, end - self.force_scale * f_w, end, FORCE_COLOR, ARROW_WIDTH,
                          kind=self.mj.mjtGeom.mjGEOM_ARROW)

    def arrow_offset(self, k: int, f_w: np.ndarray) -> np.ndarray:
        """Where the force arrow stands beside the tool tip: the force is along the tool's axis, so
        an arrow at the tip would be hidden inside the tool; it is moved ARROW_OFFSET sideways, across
        the camera's line of sight (:meth:`camera`; none before a camera was chosen), and stays
        outside the surface (-f points out of it) with its head at the surface."""
        eye = getattr(self, "eye", None)
        if eye is None:
            return np.zeros(3)
        side = np.cross(f_w, eye - self.trace_w[k])
        n = np.linalg.norm(side)
        return ARROW_OFFSET * side / n if n > 1e-12 else np.zeros(3)

    def caption(self, k: int) -> list[str]:
        r = self.rec
        return [f"{r.name}   t = {r.t[k]:6.2f} s",
                f"|xi| = {1e3 * np.linalg.norm(r.xi[k]):6.3f} mm   f_n - f_d = {r.f_n[k] - r.f_d[k]:+7.3f} N   "
                f"|e_qv| = {r.e_qv[k]:.1e}",
                f"green: desired path on the surface   orange: path so far   red: measured force "
                f"({self.force_scale:.3g} m/N)"]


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


