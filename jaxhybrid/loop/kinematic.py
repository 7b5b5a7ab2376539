"""The closed loop of the kinematic scheme, plant plus adaptive controller, as pure functions.

``init(config, params, draw) -> LoopState`` and ``step(config, params, draw, state) -> LoopState``
compose the stages the way the paper's block diagram does: measure -> contact switch ->
controller -> plant, integrated as one ODE (the plant theta_dot = u, eq. 5, with the
controller's continuous state). :data:`LOOP` is this module as a :class:`~jaxhybrid.loop.base.Loop`.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..control import controller
from ..plants.kinematic import KinematicPlant, KinematicPlantState
from . import integrators, metrics
from .base import (Draw, Loop, LoopConfig, Params, Probe, Record, keep, make_record, probe_from, range_margin,
                   rate_limited, rate_load, step_ok, step_start)



def plant(config: LoopConfig) -> KinematicPlant:
    return KinematicPlant(config.robot)


class LoopState(NamedTuple):
    plant: KinematicPlantState
    ctrl: controller.ControllerState
    k: jax.Array  # step index
    acc: metrics.Accumulators


def init(config: LoopConfig, params: Params, draw: Draw) -> LoopState:
    ps = plant(config).init(draw.truth)
    meas0, _ = plant(config).observe(draw.truth, ps)
    cs = controller.init(params.settings, draw.est0, meas0, config.controller)
    return LoopState(ps, cs, jnp.zeros((), jnp.int32), metrics.init_accumulators(ps.theta.dtype))


def _field(config, params, draw, ps, cs):
    def field(X, t):
        theta, ode = X
        meas, contact = plant(config).observe(draw.truth, ps._replace(theta=theta))
        d_ode, out = controller.rates(config.controller, params.gains, params.settings,
                                      cs._replace(ode=ode), meas, t)
        return (rate_limited(config, out.u)[0], d_ode), (meas, contact, out)
    return field


def _begin(config: LoopConfig, params: Params, draw: Draw, state: LoopState):
    """A step's start: (t, the plant state held over the step, the controller state after the
    contact switch, whether it switched)."""
    t, ps = step_start(config, draw, state, state.plant.theta.dtype)
    meas0, _ = plant(config).observe(draw.truth, ps)
    cs, switched = controller.detect_contact(config.controller, params.settings, state.ctrl, meas0)
    return t, ps, cs, switched


def _end(config: LoopConfig, params: Params, draw: Draw, state: LoopState, t, ps, cs, switched, X_new, aux):
    """A step's end from the integrated X_new = (theta, controller ODE) and the signals at its
    start (aux): the projection, the non-finite guard, the friction direction and the metrics."""
    theta_new, ode_new = X_new
    ode_new = controller.project(params.settings, ode_new)
    _, contact, out = aux

    ok = step_ok(config, state.acc, (theta_new, ode_new))
    theta_new, ode_new = keep(ok, (theta_new, ode_new), (ps.theta, cs.ode))
    u, rate_saturated = rate_limited(config, out.u)  # the rates the plant took at the step's start
    sampled = plant(config).step(draw.truth, ps, u, contact, config.dt)  # the friction direction's v_tool

    acc = metrics.update(config, params.settings, state.acc, t, cs, switched, contact, out, ok,
                         sigma_norm=jnp.full((), jnp.nan, theta_new.dtype),
                         rate_saturated=rate_saturated, range_margin=range_margin(config, ps.theta),
                         load=rate_load(config, out.u))
    ps = ps._replace(theta=theta_new, v_tool=keep(ok, sampled.v_tool, ps.v_tool))
    return LoopState(ps, cs._replace(ode=ode_new), state.k + 1, acc)


def step(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> LoopState:
    if own_adjoint(config):
        return _step_adjoint(config, params, draw, state)
    if config.integrator == "rk4":
        return step_with_slopes(config, params, draw, state)[0]
    # "euler"; "sampled" holds u over the step, which for theta_dot = u is exact and equal
    t, ps, cs, switched = _begin(config, params, draw, state)
    X_new, aux = integrators.euler(_field(config, params, draw, ps, cs), (ps.theta, cs.ode), t, config.dt)
    return _end(config, params, draw, state, t, ps, cs, switched, X_new, aux)


def own_adjoint(config: LoopConfig) -> bool:
    """Whether :func:`step` runs with its own reverse mode (:func:`_step_adjoint`): the tuner's
    RK4 programs, unless ``config.adjoint`` asks for JAX's."""
    return config.differentiable and config.integrator == "rk4" and config.adjoint == "rk4"


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _step_adjoint(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> LoopState:
    """The tuner's RK4 step (:func:`integrators.rk4_slopes`, the stages as a scan) with a
    hand-composed reverse mode: the forward pass keeps the step's input state and its four stage
    slopes; the backward pass takes the VJPs of the step's start and end, and the discrete RK4
    adjoint (:func:`integrators.rk4_vjp`). The field is evaluated five times per step in the
    backward pass (once for the first stage's signals, which the step's end read, and one VJP per
    stage, the four in one scan, so the field's VJP is traced once), the step is not recomputed as
    a whole, and no residual is stacked per leaf."""
    return _step_adjoint_fwd(config, params, draw, state)[0]


def step_with_slopes(config: LoopConfig, params: Params, draw: Draw, state: LoopState):
    """(the new state, the step's RK4 slopes K): the tuner's RK4 step (:func:`integrators.rk4_slopes`,
    the stages as a scan) with what its reverse mode :func:`step_vjp` takes besides the input state."""
    t, ps, cs, switched = _begin(config, params, draw, state)
    X_new, aux, K = integrators.rk4_slopes(_field(config, params, draw, ps, cs), (ps.theta, cs.ode), t, config.dt)
    return _end(config, params, draw, state, t, ps, cs, switched, X_new, aux), K


def step_vjp(config: LoopConfig, params: Params, draw: Draw, state: LoopState, K, ct, flags=None):
    """(params_bar, state_bar): the VJP of :func:`step_with_slopes`'s new state at ``state``
    (whose slopes were K) for the cotangent ``ct``. The VJPs of the step's start and end, and
    the discrete RK4 adjoint (:func:`integrators.rk4_vjp`); the draw is not differentiated.
    ``flags``: (params, state) as pytrees of bools, the leaves differentiated
    (:func:`integrators.flagged_vjp`; the others' cotangents are zeros); None: all."""
    vjp_of = integrators.flagged_vjp
    p_f, s_f = (None, None) if flags is None else flags
    ps_f, cs_f = (None, None) if flags is None else (s_f.plant, s_f.ctrl)  # _begin keeps each leaf's dependence
    every = lambda tree: jax.tree_util.tree_map(lambda _: True, tree)
    (t, ps, cs, switched), vjp_begin = vjp_of(lambda p, s: _begin(config, p, draw, s), (params, state), flags)
    X = (ps.theta, cs.ode)
    consts_f = None if flags is None else (p_f, ps_f, cs_f)
    field_of = lambda c: _field(config, c[0], draw, c[1], c[2])
    _, aux = field_of((params, ps, cs))(X, t)  # the first stage's signals, which the step's end read
    X_new = integrators.rk4_increment(X, K, config.dt)
    _, vjp_end = vjp_of(lambda p, s, ps_, cs_, Xn, ax: _end(config, p, draw, s, t, ps_, cs_, switched, Xn, ax),
                        (params, state, ps, cs, X_new, aux),
                        None if flags is None else (p_f, s_f, ps_f, cs_f, every(X_new), every(aux)))
    p_end, s_end, ps_end, cs_end, X_new_bar, aux_bar = vjp_end(ct)
    X_bar, (p_rk, ps_rk, cs_rk) = integrators.rk4_vjp(field_of, (params, ps, cs), X, t, config.dt, K, X_new_bar,
                                                       aux_bar, consts_f)
    theta_bar, ode_bar = X_bar
    ps_bar = integrators.tree_add(ps_end, ps_rk)
    ps_bar = ps_bar._replace(theta=ps_bar.theta + theta_bar)
    cs_bar = integrators.tree_add(cs_end, cs_rk)
    cs_bar = cs_bar._replace(ode=integrators.tree_add(cs_bar.ode, ode_bar))
    t_bar = jnp.zeros_like(t)
    sw_bar = np.zeros(jnp.shape(switched), jax.dtypes.float0)
    p_begin, s_begin = vjp_begin((t_bar, ps_bar, cs_bar, sw_bar))
    return (integrators.tree_add(integrators.tree_add(p_end, p_rk), p_begin), integrators.tree_add(s_end, s_begin))


def _step_adjoint_fwd(config, params, draw, state):
    new, K = step_with_slopes(config, params, draw, state)
    return new, (params, draw, state, K)


def _step_adjoint_bwd(config, res, ct):
    params, draw, state, K = res
    params_bar, state_bar = step_vjp(config, params, draw, state, K, ct)
    return params_bar, None, state_bar


_step_adjoint.defvjp(_step_adjoint_fwd, _step_adjoint_bwd)


def record(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Record:
    dtype = state.plant.theta.dtype
    t = state.k.astype(dtype) * config.dt
    field = _field(config, params, draw, state.plant, state.ctrl)
    _, (meas, contact, out) = field((state.plant.theta, state.ctrl.ode), t)
    zeros = jnp.zeros_like(out.u)
    return make_record(config, t, meas, contact, out, state.ctrl.ode, state.ctrl.in_contact, zeros, zeros)


def probe(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Probe:
    del params, draw  # Unused: the probe reads the measurement and the estimates only.
    return probe_from(config, state.k, state.plant.theta, state.ctrl.ode)


def estimates(state: LoopState) -> controller.ControllerODE:
    return state.ctrl.ode


def guarded(state: LoopState):
    """The leaves the non-finite guard checks: the joint angles and the controller's ODE state."""
    return state.plant.theta, state.ctrl.ode


LOOP = Loop(init, step, record, probe, estimates, guarded, own_adjoint, step_with_slopes, step_vjp)
