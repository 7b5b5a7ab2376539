"""The realistic loop of the kinematic scheme (issue 31): the controller of paper §4 as the
digital controller a real arm runs, on the kinematic plant of eq. (5) with the joints' own lag.

Per plant step dt (``LoopConfig.dt``), in the order a real loop runs them:

1. the force sensor reads the contact force with its noise, its bias (a constant offset in the
   tool's frame) and its first-order low-pass filter (:func:`~jaxhybrid.plants.contact.sensor_reading`);
2. at a sample (every control period, ``Draw.timing``: :mod:`jaxhybrid.loop.sampling`) the
   controller takes the measurement, applies its contact switch, computes its command u and
   advances its own state by explicit Euler over the period (the adaptation laws (18), (28)
   and the filters as a digital controller discretises them); between samples it holds;
3. the command enters the delay line and the actuators apply the one computed d samples ago,
   clipped to the rated joint speeds;
4. the joints follow it with their first-order velocity lag (per joint, exact for the held
   command: :meth:`~jaxhybrid.plants.kinematic.KinematicPlant.step_lagged`).

At a period of one step, no delay, no lag and an ideal sensor this is the kinematic loop with
``integrator.method = "euler"`` (:mod:`jaxhybrid.loop.kinematic`) bit for bit (tested). The
metrics read the true contact at every plant step and the controller's errors at the step's
measurement. :data:`LOOP` is this module as a :class:`~jaxhybrid.loop.base.Loop`.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..control import controller
from ..plants.contact import filter_gain, sensor_reading
from ..plants.kinematic import KinematicPlantState
from . import metrics, sampling
from .base import (Draw, Loop, LoopConfig, Params, Record, keep, make_record, range_margin, rate_limited,
                   rate_load, select_tree, step_ok, step_start)
from . import kinematic
from .kinematic import plant


class LoopState(NamedTuple):
    plant: KinematicPlantState
    ctrl: controller.ControllerState
    k: jax.Array            # plant step index
    acc: metrics.Accumulators
    rate: jax.Array         # (n,) the joints' actual rates theta_dot (their velocity lag's state)
    line: jax.Array         # (max_delay + 1, n) the delay line, newest command first (loop.sampling)
    f_sensor: jax.Array     # (3,) the force sensor's last output (its filter's state)


def _reading(config: LoopConfig, draw: Draw, ps, y_prev):
    """(measurement with the sensor's output as f, contact truth) at the plant state ``ps``."""
    raw, contact = plant(config).observe(draw.truth, ps)
    alpha = filter_gain(draw.truth.sensor.tau, config.dt).astype(raw.f.dtype)
    return raw._replace(f=sensor_reading(draw.truth.sensor, raw.f, raw.R_be, y_prev, alpha)), contact


def init(config: LoopConfig, params: Params, draw: Draw) -> LoopState:
    ps = plant(config).init(draw.truth)
    raw, _ = plant(config).observe(draw.truth, ps)
    y0 = raw.f + raw.R_be @ draw.truth.sensor.bias  # the filter starts at the first reading
    meas0 = raw._replace(f=y0)
    cs = controller.init(params.settings, draw.est0, meas0, config.controller)
    n = ps.theta.shape[0]
    dtype = ps.theta.dtype
    return LoopState(ps, cs, jnp.zeros((), jnp.int32), metrics.init_accumulators(dtype),
                     jnp.zeros(n, dtype), jnp.zeros((config.max_delay + 1, n), dtype), y0)


def step(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> LoopState:
    dtype = state.plant.theta.dtype
    t, ps = step_start(config, draw, state, dtype)
    meas, contact = _reading(config, draw, ps, state.f_sensor)
    sample, every, d = sampling.schedule(draw.timing, config.dt, config.max_delay, state.k)

    cs, switched = controller.detect_contact(config.controller, params.settings, state.ctrl, meas)
    cs = select_tree(sample, cs, state.ctrl)
    switched = switched & sample
    d_ode, out = controller.rates(config.controller, params.gains, params.settings, cs, meas, t)
    periods = every.astype(dtype)  # the control period is periods * dt
    ode = controller.project(params.settings,
                             jax.tree_util.tree_map(lambda x, dx: x + periods * (config.dt * dx), cs.ode, d_ode))
    line = jnp.where(sample, sampling.push(state.line, out.u, state.k == 0), state.line)
    applied = sampling.applied(line, d)
    u, rate_saturated = rate_limited(config, applied)
    ps_new, rate = plant(config).step_lagged(draw.truth, ps, state.rate, u, config.dt)

    ode = select_tree(sample, ode, cs.ode)
    ok = step_ok(config, state.acc, (ps_new.theta, rate, ode))
    acc = metrics.update(config, params.settings, state.acc, t, cs, switched, contact, out, ok,
                         sigma_norm=jnp.full((), jnp.nan, dtype), rate_saturated=rate_saturated,
                         range_margin=range_margin(config, ps.theta),
                         load=rate_load(config, applied))
    return LoopState(keep(ok, ps_new, ps), cs._replace(ode=keep(ok, ode, cs.ode)), state.k + 1, acc,
                     keep(ok, rate, state.rate), keep(ok, line, state.line), meas.f)


def record(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Record:
    dtype = state.plant.theta.dtype
    t = state.k.astype(dtype) * config.dt
    meas, contact = _reading(config, draw, state.plant, state.f_sensor)
    _, out = controller.rates(config.controller, params.gains, params.settings, state.ctrl, meas, t)
    zeros = jnp.zeros_like(out.u)
    out = out._replace(u=state.line[0])  # the newest command: what the controller last sent
    return make_record(config, t, meas, contact, out, state.ctrl.ode, state.ctrl.in_contact, zeros, zeros)


# The probe and the estimates read the same fields as the kinematic loop's.
def guarded(state: LoopState):
    """The leaves the non-finite guard checks: the joint angles and rates and the controller's ODE state."""
    return state.plant.theta, state.rate, state.ctrl.ode


LOOP = Loop(init, step, record, kinematic.probe, kinematic.estimates, guarded)
