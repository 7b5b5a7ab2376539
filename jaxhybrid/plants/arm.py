"""The arm's true rigid-body parameters per draw, in JAX (the MJCF of :mod:`jaxhybrid.robot.mjcf`).

A Monte-Carlo draw changes the link lengths and the link masses. The structure of the model
(joint axes, body rotations, which offsets are zero) does not change with them, so it is read
once from the MuJoCo model at the paper's lengths (numpy leaves: folded into the compiled
program) and only the fields that vary are traced: ``body_pos``, ``site_pos``, ``mass``,
``body_ipos`` and ``body_inertia`` -- the same formulas as :func:`jaxhybrid.robot.mjcf.link_inertial`
(solid cylinders; tests compare them with the compiled MJCF).
"""
from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from ..robot import mjcf
from ..robot.kinematics import DH_A, DH_D, LINKS_PAPER, N_JOINTS
from .chain import ChainModel, chain_from_mujoco

# A link whose DH row has no length is a hub (structural, not a numeric test on the draw).
_HUB = np.array([not (DH_A[i].any() or DH_D[i].any()) for i in range(N_JOINTS)])


@functools.lru_cache(maxsize=4)
def structure(dtype_name: str = "float64") -> ChainModel:
    """The constant part of the model (numpy leaves) from the MJCF at the paper's lengths."""
    import mujoco
    m = mujoco.MjModel.from_xml_string(mjcf.arm_mjcf(LINKS_PAPER))
    return chain_from_mujoco(m, np.dtype(dtype_name))


def offsets(links):
    """(6, 3) fixed offsets (a_i, 0, d_i) of the DH rows at link lengths ``links``."""
    a = jnp.asarray(DH_A, links.dtype) @ links
    d = jnp.asarray(DH_D, links.dtype) @ links
    return jnp.stack([a, jnp.zeros_like(a), d], axis=1)


def chain_model(links, masses) -> ChainModel:
    """The true ChainModel of a draw: the constant structure with traced lengths and masses."""
    dtype = links.dtype
    base = structure(np.dtype(dtype).name)
    off = offsets(links)
    r = jnp.asarray(mjcf.LINK_RADII, dtype)
    L = jnp.where(_HUB, 2.0 * r, jnp.sqrt(jnp.sum(off * off, axis=1)))
    i_perp = masses * (3.0 * r * r + L * L) / 12.0
    i_ax = masses * r * r / 2.0
    ipos = jnp.where(_HUB[:, None], 0.0, 0.5 * off)
    body_pos = jnp.concatenate([jnp.zeros((1, 3), dtype), off[:-1]], axis=0)
    return base._replace(body_pos=body_pos, site_pos=off[-1], mass=masses, body_ipos=ipos,
                         body_inertia=jnp.stack([i_perp, i_perp, i_ax], axis=1))


def dynamic_parameters(links, masses):
    """(66,) the arm's parameter vector a_d of :mod:`jaxhybrid.control.dynamic` (eq. 37) at link
    lengths ``links`` and masses ``masses``: per body (m, m c, I_o [xx, xy, xz, yy, yz, zz],
    armature), c the COM and I_o the inertia about the body origin, both in the body frame."""
    cm = chain_model(links, masses)
    Ri = jnp.asarray(cm.body_irot, links.dtype)
    I_com = jnp.einsum("bij,bj,bkj->bik", Ri, cm.body_inertia, Ri)
    c = cm.body_ipos
    m = cm.mass
    eye = jnp.eye(3, dtype=links.dtype)
    I_o = I_com + m[:, None, None] * (jnp.sum(c * c, axis=1)[:, None, None] * eye - c[:, :, None] * c[:, None, :])
    upper = jnp.stack([I_o[:, 0, 0], I_o[:, 0, 1], I_o[:, 0, 2], I_o[:, 1, 1], I_o[:, 1, 2], I_o[:, 2, 2]], axis=1)
    arm_ = jnp.broadcast_to(jnp.asarray(cm.dof_armature, links.dtype), m.shape)
    return jnp.concatenate([m[:, None], m[:, None] * c, upper, arm_[:, None]], axis=1).reshape(-1)
