"""The native contact's stiffness measured in MuJoCo C: a calibration tool, outside the step.

:func:`measure_stiffness` presses the tool quasi-statically into the surface of a
``mjx_model.configure(..., contact="native")`` model and fits k_s = df/d(depth): the check, in
MuJoCo C, of the stiffness ``mjx_model.contact_solref`` derives (``mjx_model.to_mujoco`` gives
the C model of one MJX draw).
"""
from __future__ import annotations

import copy
from typing import NamedTuple

import mujoco
import numpy as np

from .mjx_model import SITE, SURFACE, TIP

__all__ = ["measure_stiffness", "StiffnessMeasurement"]

_DSBL = mujoco.mjtDisableBit


# --------------------------------------------------------------------------------------------
# measuring the native contact stiffness (MuJoCo C)


class StiffnessMeasurement(NamedTuple):
    k_s: float            # slope of force against depth (least squares) [N/m]
    applied: np.ndarray   # pushing forces [N]
    force: np.ndarray     # settled normal contact forces [N]
    depth: np.ndarray     # settled penetration depths -dist [m]


def measure_stiffness(mj_native: mujoco.MjModel, qpos0, forces=(5.0, 10.0, 20.0), *,
                      ramp_s: float = 0.3, hold_s: float = 0.3, max_hold_s: float = 5.0,
                      speed_tol: float = 1e-6, joint_damping: float = 2.0, site: str = SITE,
                      tip: str = TIP, surface: str = SURFACE) -> StiffnessMeasurement:
    """Press the tool quasi-statically into the surface in MuJoCo C and fit k_s = df/d(depth).

    ``mj_native`` comes from ``configure(..., contact="native")``; ``qpos0`` puts the tip near
    the surface (it may start a few mm away). Gravity is switched off and joint damping added
    (neither enters the contact parameters), and each push (ramped over ``ramp_s``) acts at
    the tool site along the current inward normal, so the only other force is the contact's.
    Each level is held for at least ``hold_s`` and until the joints move slower than
    ``speed_tol`` [rad/s] (RuntimeError after ``max_hold_s``); the contact force and depth are
    then read from the settled state.
    """
    m = copy.deepcopy(mj_native)
    m.opt.disableflags |= int(_DSBL.mjDSBL_GRAVITY)
    m.opt.disableflags &= ~int(_DSBL.mjDSBL_EULERDAMP)
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    m.dof_damping[:] = joint_damping
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
    b = int(m.site_bodyid[sid])
    g_tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, tip)
    g_srf = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, surface)
    dt = m.opt.timestep
    n_ramp, n_hold, n_max = (int(round(t / dt)) for t in (ramp_s, hold_s, max_hold_s))
    f6 = np.zeros(6)
    out_f, out_d = [], []
    f_prev = 0.0
    for F in forces:
        for k in range(n_ramp + n_max):
            mujoco.mj_kinematics(m, d)
            axis = d.geom_xmat[g_srf].reshape(3, 3)[:, 2]
            rel = d.geom_xpos[g_srf] - d.geom_xpos[g_tip]
            if m.geom_type[g_srf] == mujoco.mjtGeom.mjGEOM_PLANE:
                n_in = -axis  # into the half-space below the plane's z
            else:  # a capsule's or cylinder's axis is projected out; a sphere's centre direction
                n_in = rel if m.geom_type[g_srf] == mujoco.mjtGeom.mjGEOM_SPHERE else rel - (rel @ axis) * axis
                n_in = n_in / np.linalg.norm(n_in)
            f = (f_prev + (F - f_prev) * min(1.0, (k + 1) / n_ramp)) * n_in
            d.xfrc_applied[:] = 0.0
            d.xfrc_applied[b, :3] = f
            d.xfrc_applied[b, 3:] = np.cross(d.site_xpos[sid] - d.xipos[b], f)
            mujoco.mj_step(m, d)
            if k >= n_ramp + n_hold and np.abs(d.qvel).max() < speed_tol:
                break
        else:
            raise RuntimeError(f"no equilibrium within {max_hold_s} s at {F} N")
        mujoco.mj_forward(m, d)  # contact of the settled state
        if d.ncon != 1:
            raise RuntimeError(f"expected one contact while pressing, got {d.ncon}")
        mujoco.mj_contactForce(m, d, 0, f6)
        out_f.append(f6[0])
        out_d.append(-d.contact.dist[0])
        f_prev = F
    force, depth = np.array(out_f), np.array(out_d)
    A = np.stack([depth, np.ones_like(depth)], axis=1)
    k_fit = float(np.linalg.lstsq(A, force, rcond=None)[0][0])
    return StiffnessMeasurement(k_fit, np.asarray(forces, float), force, depth)
