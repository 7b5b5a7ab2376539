"""The physics of the sampled Slotine-Li step rule: the controller's own joint inertias
diag M_hat(theta0) at its initial beliefs (MuJoCo C, no compile), and the largest K_d per joint
that keeps dt (K_d / M_ii + Lambda_d) <= 1 (validation, and the box of a tuned K_d)."""
from __future__ import annotations

import numpy as np

from ...loop.scenario import dynamics_of, nominal_beliefs, robot_of
from ...plants.arm import mujoco_model_at
from ...robot import model as robot_model

def slotine_li_k_d_max(dt: float, Lambda_d, M_ii) -> np.ndarray:
    """The largest K_d per joint with dt (K_d / M_ii + Lambda_d) <= 1: the sampled Slotine–Li
    step bound (validation, and the box of a tuned K_d)."""
    return np.maximum((1.0 / dt - np.asarray(Lambda_d, float)) * M_ii, 0.0)


def slotine_li_inertia(cfg: dict) -> np.ndarray:
    """diag M_hat(theta0): the controller's own joint inertias at its initial beliefs (MuJoCo C)."""
    import mujoco
    links_hat, masses_hat = nominal_beliefs(cfg)
    loaded = robot_of(cfg)
    m = mujoco_model_at(dynamics_of(cfg), loaded, robot_model.compile_loaded(loaded), links_hat, masses_hat)
    d = mujoco.MjData(m)
    d.qpos[list(loaded.qpos_index)] = cfg["scenario"]["theta0"]
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)  # MuJoCo 4's signature (the pinned range)
    return np.diag(M)[[int(m.jnt_dofadr[m.body_jntadr[b]]) for b in loaded.body_ids]]
