"""The closed loop of the dynamic cascade (paper §5): dynamic plant + kinematic hybrid controller
+ adaptive Slotine–Li, as pure functions with the :class:`~jaxhybrid.loop.base.Loop` interface.

Sampled data with MuJoCo's semantics (SPEC §7: "for the MJX plant use MuJoCo's
integrators"): at the start of each step the controller reads the measurement, sets the
torque (held over the step, like ``ctrl``) and advances its own state by explicit Euler; the
plant takes one ``mj_step`` (``LoopConfig.plant_integrator``: MuJoCo's semi-implicit Euler or
RK4) with the torque and the contact force of the state being stepped. The ``chain`` and
``mjx`` backends therefore run the same discrete loop and agree to round-off.

With ``LoopConfig.realistic`` (the realistic loop, docs/robots.md) the controller acts at its
samples only (every control period of ``Draw.timing``, explicit Euler over the period), its
torque goes through the delay line (:mod:`jaxhybrid.loop.sampling`) and the force sensor adds
its bias and filter; at a period of one step, no delay and an ideal sensor it is this loop bit
for bit in float64 (tested; in float32 XLA may fuse the two programs differently, round-off).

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
from ..plants.contact import filter_gain, sensor_reading
from . import metrics, sampling
from .base import (Draw, Loop, LoopConfig, Params, Probe, Record, keep, make_record, probe_from, range_margin,
                   rate_limited, rate_load, select_tree, step_ok, step_start)


class LoopState(NamedTuple):
    plant: dynamic.DynamicPlantState
    ctrl: cascade.CascadeState
    k: jax.Array
    acc: metrics.Accumulators
    line: jax.Array | None = None      # the realistic loop: the delay line of torques, newest first
    f_sensor: jax.Array | None = None  # the realistic loop: the force sensor's last output


def options(config: LoopConfig) -> cascade.CascadeOptions:
    return cascade.CascadeOptions(kinematic=config.controller, reference_accel=config.reference_accel,
                                  torque_limit=config.torque_limit)


def plant(config: LoopConfig) -> Plant:
    """The dynamic plant of ``config.plant``: the pure-JAX chain or MJX."""
    if config.plant == "chain":
        return dynamic.ChainPlant(config.plant_integrator, config.dynamics, config.joint_friction)
    return dynamic.MjxPlant(config.plant_integrator, float(config.dt), config.plant_contact, config.dynamics,
                            config.controller.surface, config.joint_friction)


def init(config: LoopConfig, params: Params, draw: Draw) -> LoopState:
    dtype = draw.truth.theta0.dtype
    pl = plant(config)
    ps = pl.init(draw.truth)
    meas0, _ = pl.observe(draw.truth, ps)
    line = f_sensor = None
    if config.realistic:  # the filter starts at the first reading
        f_sensor = meas0.f + meas0.R_be @ draw.truth.sensor.bias
        meas0 = meas0._replace(f=f_sensor)
        line = jnp.zeros((config.max_delay + 1,) + ps.q.shape, dtype)
    cs = cascade.init(options(config), params.gains, params.settings, draw.est0, meas0)
    return LoopState(ps, cs, jnp.zeros((), jnp.int32), metrics.init_accumulators(dtype), line, f_sensor)


def _reading(config: LoopConfig, draw: Draw, state: LoopState, ps):
    """(measurement, contact truth) at the plant state: with the realistic loop, the force sensor's
    bias and filter applied to the force (plants.contact.sensor_reading)."""
    meas, contact = plant(config).observe(draw.truth, ps)
    if config.realistic:
        alpha = filter_gain(draw.truth.sensor.tau, config.dt).astype(meas.f.dtype)
        meas = meas._replace(f=sensor_reading(draw.truth.sensor, meas.f, meas.R_be, state.f_sensor, alpha))
    return meas, contact


def step(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> LoopState:
    dtype = state.plant.q.dtype
    t, ps = step_start(config, draw, state, dtype)
    pl = plant(config)
    meas, contact = _reading(config, draw, state, ps)
    opts = options(config)
    cs, switched = cascade.detect_contact(opts, params.settings, state.ctrl, meas)
    if config.realistic:  # the controller acts at its samples only, and holds in between (loop.sampling)
        sample, every, d = sampling.schedule(draw.timing, config.dt, config.max_delay, state.k)
        cs = select_tree(sample, cs, state.ctrl)
        switched = switched & sample
        periods = every.astype(dtype)
    (d_kin, d_dyn), out = cascade.rates(opts, params.gains, params.dgains, params.settings, params.dsettings,
                                        cs, meas, t)
    axpy = lambda x, dx: jax.tree_util.tree_map(lambda a, b: a + config.dt * b, x, dx)
    if config.realistic:  # explicit Euler over the control period
        axpy = lambda x, dx: jax.tree_util.tree_map(lambda a, b: a + periods * (config.dt * b), x, dx)
    cs_new = cs._replace(kin=cs.kin._replace(ode=axpy(cs.kin.ode, d_kin)), dyn=axpy(cs.dyn, d_dyn))
    cs_new = cascade.project(params.settings, cs_new)
    tau, line = out.tau, state.line
    if config.realistic:
        cs_new = select_tree(sample, cs_new, cs)
        line = jnp.where(sample, sampling.push(state.line, out.tau, state.k == 0), state.line)
        tau = sampling.applied(line, d)
    ps_new = pl.step(draw.truth, ps, tau, contact, config.dt)

    ok = step_ok(config, state.acc, (ps_new.q, ps_new.qd, cs_new.kin.ode, cs_new.dyn))
    ps_new = keep(ok, ps_new, ps)
    cs_new = cs_new._replace(kin=cs_new.kin._replace(ode=keep(ok, cs_new.kin.ode, cs.kin.ode)),
                             dyn=keep(ok, cs_new.dyn, cs.dyn))
    sigma_norm = metrics.norm(out.sigma)  # a zero derivative at sigma = 0 (a law at rest commands u = 0)
    acc = metrics.update(config, params.settings, state.acc, t, cs.kin, switched, contact, out.kin, ok,
                         sigma_norm=sigma_norm, tau_abs_max=jnp.max(jnp.abs(tau)),
                         saturated=(jnp.any(jnp.abs(tau) >= params.dsettings.torque_limit)
                                    if config.torque_limit else None),
                         rate_saturated=rate_limited(config, meas.theta_dot)[1],
                         range_margin=range_margin(config, meas.theta),
                         load=_load(config, params, tau, meas.theta_dot))
    if config.realistic:
        return LoopState(ps_new, cs_new, state.k + 1, acc, keep(ok, line, state.line), meas.f)
    return LoopState(ps_new, cs_new, state.k + 1, acc)


def _load(config: LoopConfig, params: Params, tau, theta_dot):
    """The actuators' load (loop.metrics.update): max |tau_i| / limit_i (with the torque limit) and
    the rate load (loop.base.rate_load), or None where neither is compiled in."""
    loads = [jnp.max(jnp.abs(tau) / params.dsettings.torque_limit)] if config.torque_limit else []
    rate = rate_load(config, theta_dot)
    loads += [] if rate is None else [rate]
    return None if not loads else loads[0] if len(loads) == 1 else jnp.maximum(*loads)


def record(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Record:
    dtype = state.plant.q.dtype
    t = state.k.astype(dtype) * config.dt
    meas, contact = _reading(config, draw, state, state.plant)
    (_, _), out = cascade.rates(options(config), params.gains, params.dgains, params.settings,
                                params.dsettings, state.ctrl, meas, t)
    return make_record(config, t, meas, contact, out.kin, state.ctrl.kin.ode, state.ctrl.kin.in_contact,
                       out.sigma, out.tau)


def probe(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Probe:
    del params, draw  # Unused: the probe reads the measurement and the estimates only.
    return probe_from(config, state.k, state.plant.q, state.ctrl.kin.ode)


def estimates(state: LoopState):
    return state.ctrl.kin.ode


def guarded(state: LoopState):
    """The leaves the non-finite guard checks: the joints' q and qd and the controller's state."""
    return state.plant.q, state.plant.qd, state.ctrl.kin.ode, state.ctrl.dyn


LOOP = Loop(init, step, record, probe, estimates, guarded)
