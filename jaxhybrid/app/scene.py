"""The true scene of a config as a MuJoCo model: the arm with its TRUE kinematic parameters and
the true contact surface as a static geom named ``surface`` (the masses and inertias are the
model file's: the scene is for viewing and posing). One rule for ``export-mjcf`` (the
file) and for ``animate``/``view`` (the compiled model they pose with the recorded angles)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..loop import scenario


class TrueScene(NamedTuple):
    mjcf: str                # the MJCF text (meshes stay referenced by their files)
    qpos_index: tuple        # qpos address of each chain joint, base to tool
    base: str | None         # the base body whose frame is b (None: the world)
    surface: tuple           # (kind, center (3,), axis (3,), radius) in b


def surface_of(cfg: dict) -> tuple:
    """The true surface of a resolved config: (kind, center, axis, radius) in the base frame b."""
    _, _, draw = scenario.build(cfg)
    srf = draw.truth.contact.surface
    return (srf.kind, np.asarray(srf.center, float), np.asarray(srf.axis, float), float(srf.radius))


def true_scene(cfg: dict) -> TrueScene:
    """The resolved config's true arm and surface (:class:`TrueScene`)."""
    from ..robot.model import mjcf_with
    surface = surface_of(cfg)
    links = np.asarray(cfg["scenario"]["links"], float)
    loaded = scenario.robot_of(cfg)
    return TrueScene(mjcf_with(loaded, links, surface), tuple(loaded.qpos_index), loaded.base_name, surface)


def true_model(cfg: dict):
    """(mujoco.MjModel, :class:`TrueScene`) of the config; a model file's meshes resolve from its
    own folder (compiled from its MjSpec, not from the written text)."""
    sc = true_scene(cfg)
    from ..robot.model import spec_with
    return spec_with(scenario.robot_of(cfg), np.asarray(cfg["scenario"]["links"], float), sc.surface).compile(), sc
