"""The arm as a MuJoCo MJX plant: one state stepped by ``mjx``, ``jax.vmap`` outside (SPEC §5).

The closed loop is sampled-data: at each sample it computes the measurement and the contact
force from the current (q, qd) with its own kinematics, then holds the joint torque ``tau``
and the tool force ``f_tool`` over one MuJoCo step. This module gives it that step, on a model
built by :mod:`jaxhybrid.plants.mjx_model` (``mjx_model.model``, ``contact="spring"`` or ``"native"``):

* :func:`init` -> ``mjx.Data``; :func:`step`, :func:`forward`; :func:`astype_floats`.
* ``contact="native"``: :func:`native_contact_force` reads MuJoCo's own contact force back
  (``native_stiffness.measure_stiffness`` measures its stiffness in MuJoCo C).

Frames and units: SI; world frame = base frame b. ``f_tool`` (3,) is the force ON THE ROBOT at
the tool site (the negative of the force the tool exerts on the surface, contact.py's ``f``).

How inputs are applied. ``tau`` goes to ``ctrl`` of the model's gear-1 joint motors (validated
in ``mjx_model.model``: one unclamped motor per joint, gain 1, no bias, no activation), so
``qfrc_actuator = tau`` exactly, ``actuator_force`` logs it, and ``qfrc_applied`` stays free
for other disturbances. ``f_tool`` becomes the tool body's ``xfrc_applied`` = [f, (p_site -
x_com) x f]: MuJoCo applies xfrc at the body COM ``xipos``. At the start of a step the
kinematics in ``data`` belong to the previous state (mjx.step advances qpos after its last
forward pass), so the wrench is written inside :func:`forward`, after ``fwd_position`` has
computed ``site_xpos`` and ``xipos`` of the state being evaluated. With Euler this is exactly
``mj_step`` with that xfrc; with RK4 every stage re-evaluates the wrench, i.e. the force stays
at the moving tool site, as in ``chain.step(..., integrator="rk4")`` (C's RK4 would hold the
COM wrench of the first stage instead: an O(h^2) difference, measured in the tests).

Integrators (MJX 3.17 implements EULER, RK4 and IMPLICITFAST; not IMPLICIT): ``"euler"`` uses
``mjx.euler`` after this forward pass, ``"rk4"`` is the classical RK4 of mjx / MuJoCo C
written over :func:`forward` (four forward passes). With zero joint damping (and no joint
friction, which sets the damping per step) ``mjx_model.configure`` sets ``mjDSBL_EULERDAMP``:
MuJoCo C then skips the implicit-damping refactorisation, MJX would redo it for nothing; the
numbers are the same. Derived fields of the returned Data (qacc,
xpos, site_xpos, efc_force, ...) describe the state at the START of the step.

Speed (2-core CPU, float32, Euler, lax.scan of 100 steps): ~0.9e5 env-steps/s at batch 1 and
~1.6-1.8e5 at batch 16-64 with the project's CPU codegen flag (devices.CPU_CODEGEN_FLAGS);
XLA's default fusion emitters run MJX 20-100x slower here (1-3e3 env-steps/s). The chain
plant is 3-9x faster than MJX on CPU.

Models the step cannot run (sensors, actuator activation, ctrl/force clamping, ...) are refused
by ``mjx_model.configure`` (ValueError).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from .mjx_model import SITE, TIP

__all__ = ["init", "astype_floats", "forward", "step", "native_contact_force"]


# --------------------------------------------------------------------------------------------
# stepping (one state; vmap outside)


def init(mx: mjx.Model, qpos, qvel) -> mjx.Data:
    """Data at (qpos, qvel), in the float dtype of the model (make_data follows JAX's default,
    float64 whenever x64 is on, even for a float32 model); derived fields are filled by the
    first forward/step."""
    dtype = mx.body_mass.dtype
    d = astype_floats(mjx.make_data(mx), dtype)
    return d.replace(qpos=jnp.asarray(qpos, dtype), qvel=jnp.asarray(qvel, dtype))


def astype_floats(tree, dtype):
    """``tree`` (an mjx.Model or mjx.Data) with every floating leaf in ``dtype``, integers kept.

    MJX creates some arrays in JAX's default float dtype, float64 whenever x64 is on (after a
    float64 run in the same process), even for a float32 model: this keeps a float32 plant
    float32."""
    return jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                                  tree)



def _ids(mx: mjx.Model, site: str):
    sid = mjx.name2id(mx, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        raise ValueError(f"no site named {site!r}")
    return sid, int(mx.site_bodyid[sid])


def _tool_wrench(mx: mjx.Model, d: mjx.Data, f_tool, site: str) -> jax.Array:
    """xfrc_applied carrying only f_tool at the tool site, from d's current kinematics."""
    sid, b = _ids(mx, site)
    f = jnp.asarray(f_tool, d.xipos.dtype)
    torque = jnp.cross(d.site_xpos[sid] - d.xipos[b], f)
    return jnp.zeros_like(d.xfrc_applied).at[b].set(jnp.concatenate([f, torque]))


def forward(mx: mjx.Model, data: mjx.Data, tau=None, f_tool=None, *, site: str = SITE) -> mjx.Data:
    """mjx.forward with ctrl = tau and the tool force written after the position stage.

    The stages are mjx.forward's (position, velocity, actuation, acceleration, constraint
    solver when the model has constraint rows), less sensors. ``tau=None`` keeps data.ctrl;
    ``f_tool=None`` applies no tool force (xfrc_applied zero).
    """
    d = data if tau is None else data.replace(ctrl=jnp.asarray(tau, data.ctrl.dtype))
    d = mjx.fwd_position(mx, d)
    if f_tool is None:
        d = d.replace(xfrc_applied=jnp.zeros_like(d.xfrc_applied))
    else:
        d = d.replace(xfrc_applied=_tool_wrench(mx, d, f_tool, site))
    d = mjx.fwd_velocity(mx, d)
    d = mjx.fwd_actuation(mx, d)
    d = mjx.fwd_acceleration(mx, d)
    if d._impl.efc_J.size == 0:
        return d.replace(qacc=d.qacc_smooth)
    return mjx.solve(mx, d)


def step(mx: mjx.Model, data: mjx.Data, tau, f_tool, *, site: str = SITE) -> mjx.Data:
    """One MuJoCo step of ``mx.opt.timestep`` with tau (6,) [N m] and f_tool (3,) [N, world
    frame, on the robot at the tool site] held over it; the model's integrator (euler | rk4)."""
    integ = mx.opt.integrator
    if integ == mjx.IntegratorType.EULER:
        return mjx.euler(mx, forward(mx, data, tau, f_tool, site=site))
    if integ != mjx.IntegratorType.RK4:
        raise ValueError(f"unsupported integrator {integ!r} (model() accepts euler and rk4)")
    h = mx.opt.timestep
    q0, v0 = data.qpos, data.qvel  # hinge chain (validated): qpos integrates linearly
    d1 = forward(mx, data, tau, f_tool, site=site)

    def stage(carry, cw):  # a scan, so the three later forward passes compile once
        kv, ka, dq, dv = carry
        c, w = cw[0], cw[1]
        kv = v0 + c * h * ka
        ka = forward(mx, d1.replace(qpos=q0 + c * h * carry[0], qvel=kv), site=site,
                     f_tool=f_tool).qacc
        return (kv, ka, dq + w * kv, dv + w * ka), None

    cw = jnp.array([[0.5, 2.0], [0.5, 2.0], [1.0, 1.0]], v0.dtype)
    (_, _, dq, dv), _ = jax.lax.scan(stage, (v0, d1.qacc, v0, d1.qacc), cw)
    return d1.replace(qpos=q0 + (h / 6.0) * dq, qvel=v0 + (h / 6.0) * dv,
                      time=data.time + h, qacc_warmstart=d1.qacc)


def native_contact_force(mx: mjx.Model, data: mjx.Data, *, tip: str = TIP) -> jax.Array:
    """Force (3,) the tool exerts on the surface [N, world frame] in ``data``'s last forward
    pass (after :func:`step`: the state at the start of that step). Zero without contact rows.

    MuJoCo's contact frame has the normal (row 0) pointing from geom1 to geom2 and the contact
    force acts on geom2 along it; efc_force of a frictionless or elliptic contact is that force
    in the contact frame. The force on the surface is +frame^T f when the tip is geom1.
    """
    con = data._impl.contact
    g_tip = mjx.name2id(mx, mujoco.mjtObj.mjOBJ_GEOM, tip)
    if con.dist.shape[0] == 0 or data._impl.efc_force.shape[0] == 0:
        return jnp.zeros(3, data.qpos.dtype)
    if mx.opt.cone != mjx.ConeType.ELLIPTIC and np.any(con.dim > 1):
        raise ValueError("pyramidal frictional contacts are not decoded; use configure()")
    total = jnp.zeros(3, data.qpos.dtype)
    for i in range(con.dist.shape[0]):
        adr, dim = int(con.efc_address[i]), int(con.dim[i])
        if adr < 0:
            continue
        f_local = data._impl.efc_force[adr:adr + dim]
        f_world = con.frame[i, :dim].T @ f_local
        sign = jnp.where(con.geom[i, 0] == g_tip, 1.0, -1.0)
        total = total + sign * f_world
    return total

