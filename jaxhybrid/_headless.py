"""Before MuJoCo is imported: on Linux without a display, let MuJoCo render offscreen with EGL
(or OSMesa) instead of GLFW, which needs a window system. A ``MUJOCO_GL`` the user set is kept;
where neither library is found nothing is set, and ``jaxhybrid animate`` says what to install."""
from __future__ import annotations

import ctypes.util
import os
import sys


def choose_gl() -> str | None:
    """The MUJOCO_GL this process renders with, set here where it was unset and no display is
    there (None: left to MuJoCo)."""
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    if sys.platform != "linux" or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    if "mujoco" in sys.modules:  # too late: MuJoCo chose its context when it was imported
        return None
    for lib, gl in (("EGL", "egl"), ("OSMesa", "osmesa")):
        if ctypes.util.find_library(lib):
            os.environ["MUJOCO_GL"] = gl
            return gl
    return None
