"""The closed loop of the dynamic cascade (paper §5): dynamic plant + kinematic hybrid controller
+ adaptive Slotine–Li, as pure functions with the :class:`~jaxhybrid.loop.base.Loop` interface.

Sampled data with MuJoCo's semantics (SPEC §7: "for the MJX plant use MuJoCo's
integrators"): at the start of each step the controller reads the measurement, sets the
torque (held over the step, like ``ctrl``) and advances its own state by explicit Euler; the
plant takes one ``mj_step`` (``LoopConfig.plant_integrator``: MuJoCo's semi-implicit Euler or
RK4) with the torque and the contact force of the state being stepped. The ``chain`` and
``mjx`` backends therefore run the same discrete loop and agree to round-off.

``LoopConfig.plant_contact = "native"`` (mjx only) replaces the spring by MuJoCo's own contact
(plants.dynamic): the draw's model is built once in :func:`init` and carried in the plant
state, and the sensor reads the contact force of the previous step's forward pass.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..control import cascade
from ..plants import dynamic
from ..plants.base import Plant
from . import metrics
from .base import (Draw, Loop, LoopConfig, Params, Probe, Record, make_record, out_of_range, probe_from,
                   rate_limited, step_start)


class LoopState(NamedTuple):
    plant: dynamic.DynamicPlantState
    ctrl: cascade.CascadeState
    k: jax.Array
    acc: metrics.Accumulators


def options(config: LoopConfig) -> cascade.CascadeOptions:
    return cascade.CascadeOptions(kinematic=config.controller, reference_accel=config.reference_accel,
                                  torque_limit=config.torque_limit)


def plant(config: LoopConfig) -> Plant:
    """The dynamic plant of ``config.plant``: the pure-JAX chain or MJX."""
    if config.plant == "chain":
        return dynamic.ChainPlant(config.plant_integrator, config.dynamics)
    return dynamic.MjxPlant(config.plant_integrator, float(config.dt), config.plant_contact, config.dynamics,
                            config.controller.surface)


def init(config: LoopConfig, params: Params, draw: Draw) -> LoopState:
    dtype = draw.truth.theta0.dtype
    pl = plant(config)
    ps = pl.init(draw.truth)
    meas0, _ = pl.observe(draw.truth, ps)
    cs = cascade.init(options(config), params.gains, params.settings, draw.est0, meas0)
    return LoopState(ps, cs, jnp.zeros((), jnp.int32), metrics.init_accumulators(dtype))


def step(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> LoopState:
    dtype = state.plant.q.dtype
    t, ps = step_start(config, draw, state, dtype)
    pl = plant(config)
    meas, contact = pl.observe(draw.truth, ps)
    opts = options(config)
    cs, switched = cascade.detect_contact(opts, params.settings, state.ctrl, meas)
    (d_kin, d_dyn), out = cascade.rates(opts, params.gains, params.dgains, params.settings, params.dsettings,
                                        cs, meas, t)
    axpy = lambda x, dx: jax.tree_util.tree_map(lambda a, b: a + config.dt * b, x, dx)
    cs_new = cs._replace(kin=cs.kin._replace(ode=axpy(cs.kin.ode, d_kin)), dyn=axpy(cs.dyn, d_dyn))
    cs_new = cascade.project(params.settings, cs_new)
    ps_new = pl.step(draw.truth, ps, out.tau, contact, config.dt)

    ok = metrics.all_finite((ps_new.q, ps_new.qd, cs_new.kin.ode, cs_new.dyn)) \
        & ~metrics.failed(state.acc, metrics.NON_FINITE)
    keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)
    ps_new = keep(ps_new, ps)
    cs_new = cs_new._replace(kin=cs_new.kin._replace(ode=keep(cs_new.kin.ode, cs.kin.ode)),
                             dyn=keep(cs_new.dyn, cs.dyn))
    sigma_norm = jnp.sqrt(jnp.sum(out.sigma * out.sigma))
    acc = metrics.update(config, params.settings, state.acc, t, cs.kin, switched, contact, out.kin, ok,
                         sigma_norm=sigma_norm, tau_abs_max=jnp.max(jnp.abs(out.tau)),
                         saturated=(jnp.any(jnp.abs(out.tau) >= params.dsettings.torque_limit)
                                    if config.torque_limit else None),
                         rate_saturated=rate_limited(config, meas.theta_dot)[1],
                         out_of_range=out_of_range(config, meas.theta))
    return LoopState(ps_new, cs_new, state.k + 1, acc)


def record(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Record:
    dtype = state.plant.q.dtype
    t = state.k.astype(dtype) * config.dt
    meas, contact = plant(config).observe(draw.truth, state.plant)
    (_, _), out = cascade.rates(options(config), params.gains, params.dgains, params.settings,
                                params.dsettings, state.ctrl, meas, t)
    return make_record(config, t, meas, contact, out.kin, state.ctrl.kin.ode, state.ctrl.kin.in_contact,
                       out.sigma, out.tau)


def probe(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Probe:
    del params, draw  # Unused: the probe reads the measurement and the estimates only.
    return probe_from(config, state.k, state.plant.q, state.ctrl.kin.ode)


def estimates(state: LoopState):
    return state.ctrl.kin.ode


LOOP = Loop(init, step, record, probe, estimates)
