"""The dynamic plant of paper §5 (eq. 36): the arm's rigid-body dynamics under joint torques
and the SPEC §3 contact force, with two backends behind one interface.

* ``chain``: the pure-JAX serial chain of :mod:`jaxhybrid.plants.chain` (CPU-fast);
* ``mjx``: MuJoCo XLA (:mod:`jaxhybrid.plants.mjx_plant`) on the same MJCF.

Both step like ``mj_step`` (sampled data): the joint torque and the tool force are held over
one step; the force is the spring + friction model at the state being stepped, applied at the
tool (``xfrc_applied`` for MJX, J_p^T f for the chain). The measurement is exact forward
kinematics of the true model plus force-sensor noise, as for the kinematic plant.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .. import kinematics
from ..signals import Measurement
from . import arm, chain
from .contact import ContactTruth, contact_force

BACKENDS = ("chain", "mjx")
PLANT_INTEGRATORS = ("euler", "rk4")


class DynamicTruth(NamedTuple):
    a_k: jax.Array        # (3,) true link lengths [m]
    masses: jax.Array     # (6,) true link masses [kg] (inertias follow, see plants.arm)
    contact: ContactTruth
    noise_std: jax.Array  # () force-sensor noise std per axis [N]
    theta0: jax.Array     # (6,) initial joint angles [rad]


class DynamicPlantState(NamedTuple):
    q: jax.Array      # (6,) joint angles
    qd: jax.Array     # (6,) joint rates
    noise: jax.Array  # (3,) force-sensor noise held over the step
    mjx: Any = None   # mjx.Data for the mjx backend (q, qd above stay in sync with it)


def init(backend: str, truth: DynamicTruth, mx=None) -> DynamicPlantState:
    z = jnp.zeros(6, truth.theta0.dtype)
    data = None
    if backend == "mjx":
        from . import mjx_plant
        data = mjx_plant.init(mx, truth.theta0, z)
    return DynamicPlantState(truth.theta0, z, jnp.zeros(3, truth.theta0.dtype), data)


def observe(truth: DynamicTruth, state: DynamicPlantState):
    """Measurements at the plant state, and the contact truth (for the force and the metrics)."""
    fr = kinematics.frames(state.q, truth.a_k)
    p = fr.origins[-1]
    p_dot = jax.jvp(lambda q: kinematics.tool_position(q, truth.a_k), (state.q,), (state.qd,))[1]
    c = contact_force(truth.contact, p, p_dot)
    meas = Measurement(theta=state.q, theta_dot=state.qd, p=p, R_be=fr.R_be, f=c.f + state.noise)
    return meas, c


def mjx_model(truth: DynamicTruth, mx):
    """The draw's MJX model for the spring contact: the shared model with this draw's lengths
    and masses swapped in. A plain replace is exact here: the smooth path (no constraint rows)
    reads none of the constants mj_setConst derives (tests/test_mjx_plant.py), and it keeps
    the per-step cost at zero (mjx_plant.with_parameters would redo them every step)."""
    cm = arm.chain_model(truth.a_k, truth.masses)
    body = lambda old, new: old.at[1:].set(new.astype(old.dtype))  # row 0 is the world body
    return mx.replace(body_mass=body(mx.body_mass, cm.mass), body_inertia=body(mx.body_inertia, cm.body_inertia),
                      body_ipos=body(mx.body_ipos, cm.body_ipos), body_pos=body(mx.body_pos, cm.body_pos),
                      site_pos=mx.site_pos.at[0].set(cm.site_pos.astype(mx.site_pos.dtype)))


def step(backend: str, integrator: str, dt: float, truth: DynamicTruth, state: DynamicPlantState,
         tau, f_on_surface, mx=None) -> DynamicPlantState:
    """One mj_step with tau and the contact force held; the robot feels -f_on_surface."""
    if backend == "chain":
        q, qd = chain.step(arm.chain_model(truth.a_k, truth.masses), state.q, state.qd, tau, dt,
                           f_ext_tool=-f_on_surface, integrator=integrator)
        return state._replace(q=q, qd=qd)
    from . import mjx_plant
    data = mjx_plant.step(mjx_model(truth, mx), state.mjx, tau, -f_on_surface)
    return state._replace(q=data.qpos, qd=data.qvel, mjx=data)
