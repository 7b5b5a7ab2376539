"""The closed loop of the kinematic scheme, plant plus adaptive controller, as pure functions.

``init(config, params, draw) -> LoopState`` and ``step(config, params, draw, state) -> LoopState``
compose the stages the way the paper's block diagram does: measure -> contact switch ->
controller -> plant, integrated as one ODE. :func:`rollout` scans it. Everything is for
ONE draw; batch with ``jax.vmap`` outside (see :mod:`jaxhybrid.simulate`).

Pytrees kept apart (STYLE): ``LoopConfig`` (static), ``Params`` (gains + controller
settings, tunable/differentiable), ``Draw`` (the drawn truth and initial estimates),
``LoopState`` (dynamic).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import integrators, kinematics, metrics
from .control import controller
from .control.cascade import DynamicGains, DynamicSettings
from .control.controller import ControllerOptions, ControllerSettings, Gains, InitialEstimates
from .plants import kinematic as plant
from .plants.contact import sensor_noise
from .plants.kinematic import KinematicTruth


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static configuration: anything here changes the compiled program."""

    controller: ControllerOptions = ControllerOptions()
    integrator: str = "rk4"
    dt: float = 1e-3
    duration: float = 30.0
    record_every: int = 10        # one record (and one sigma_min(J_hat)) every this many steps
    steady_start: float = 15.0    # start of the steady-state window of the metrics [s]
    sensor_noise: bool = False    # draw force-sensor noise each step
    sigma_singular: float = 1e-3  # sigma_min(J_hat) below this flags "singular"
    sigma_margin: float = 1e-2    # sigma_min(J_hat) below this is penalised by the tuning objective
    cost_start: float = 0.5       # the tuning objective's integrals start here [s]
    contact_loss_s: float = 0.02  # time out of contact after first contact that flags "contact_lost"
    plant: str = "kinematic"      # "kinematic" (eq. 5, this module) or the cascade's "chain" / "mjx"
    plant_integrator: str = "euler"  # MuJoCo integrator of the dynamic plant's step
    plant_contact: str = "spring"    # mjx plant: SPEC §3 spring via xfrc_applied, or MuJoCo's "native"
    reference_accel: str = "jvp"  # cascade: theta_r_ddot by "jvp" or "filtered" (control.cascade)
    torque_limit: bool = False    # cascade: clip the joint torques
    differentiable: bool = False  # the tuner's program: RK4 stages as a scan (integrators.rk4_rolled,
                                  # its gradient compiles 2x faster) and a differentiable sigma_min(J_hat)

    @property
    def n_records(self) -> int:
        return int(round(self.duration / self.dt)) // self.record_every

    @property
    def n_steps(self) -> int:
        return self.n_records * self.record_every


class Params(NamedTuple):
    gains: Gains
    settings: ControllerSettings
    dgains: DynamicGains | None = None        # the cascade's Slotine–Li gains (§5)
    dsettings: DynamicSettings | None = None


class Draw(NamedTuple):
    truth: KinematicTruth
    est0: InitialEstimates
    key: jax.Array  # uint32[2] sensor-noise key


class LoopState(NamedTuple):
    plant: plant.KinematicPlantState
    ctrl: controller.ControllerState
    k: jax.Array  # step index
    acc: metrics.Accumulators


def init(config: LoopConfig, params: Params, draw: Draw) -> LoopState:
    ps = plant.init(draw.truth)
    meas0, _ = plant.observe(draw.truth, ps, ps.theta)
    cs = controller.init(params.settings, draw.est0, meas0)
    return LoopState(ps, cs, jnp.zeros((), jnp.int32), metrics.init_accumulators(ps.theta.dtype))


def _field(config, params, draw, ps, cs):
    def field(X, t):
        theta, ode = X
        meas, contact = plant.observe(draw.truth, ps, theta)
        d_ode, out = controller.rates(config.controller, params.gains, params.settings,
                                      cs._replace(ode=ode), meas, t)
        return (out.u, d_ode), (meas, contact, out)
    return field


def step(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> LoopState:
    dtype = state.plant.theta.dtype
    t = state.k.astype(dtype) * config.dt
    ps = state.plant
    if config.sensor_noise:
        ps = ps._replace(noise=sensor_noise(draw.key, draw.truth.noise_std, state.k, dtype))
    meas0, _ = plant.observe(draw.truth, ps, ps.theta)
    cs, switched = controller.detect_contact(config.controller, params.settings, state.ctrl, meas0)

    field = _field(config, params, draw, ps, cs)
    X = (ps.theta, cs.ode)
    if config.integrator == "rk4":
        rk4 = integrators.rk4_rolled if config.differentiable else integrators.rk4
        X_new, aux = rk4(field, X, t, config.dt)
    else:  # "euler"; "sampled" holds u over the step, which for theta_dot = u is exact and equal
        X_new, aux = integrators.euler(field, X, t, config.dt)
    theta_new, ode_new = X_new
    ode_new = controller.project(params.settings, ode_new)
    _, contact, out = aux

    ok = metrics.all_finite((theta_new, ode_new)) & ~metrics.failed(state.acc, metrics.NON_FINITE)
    theta_new = jnp.where(ok, theta_new, ps.theta)
    ode_new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), ode_new, cs.ode)
    v_tool = plant.tool_velocity(draw.truth, ps.theta, out.u)

    acc = metrics.update(config, params.settings, state.acc, t, cs, switched, contact, out, ok,
                         sigma_norm=jnp.full((), jnp.nan, dtype))
    ps = ps._replace(theta=theta_new, v_tool=jnp.where(ok, v_tool, ps.v_tool))
    return LoopState(ps, cs._replace(ode=ode_new), state.k + 1, acc)


class Record(NamedTuple):
    """Signals stored every ``record_every`` steps (the paper's figures)."""

    t: jax.Array
    p: jax.Array
    p_d: jax.Array
    e_p: jax.Array
    xi: jax.Array          # tangential position error in the TRUE surface frame [m]
    f_n: jax.Array         # true normal force [N]
    f_n_meas: jax.Array    # measured normal force along the estimated normal [N]
    e_q: jax.Array
    u: jax.Array
    v_h: jax.Array
    v_o: jax.Array
    v_f: jax.Array
    a_hat: jax.Array
    k_hat_s: jax.Array
    n_hat: jax.Array
    n_true: jax.Array
    tool_z: jax.Array      # tool z axis R_be[:, 2] (the approach axis) in b
    sigma_min: jax.Array
    in_contact: jax.Array
    sigma: jax.Array       # (6,) Slotine–Li virtual velocity error (41); 0 for the kinematic plant
    tau: jax.Array         # (6,) joint torque (42); 0 for the kinematic plant


def record(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Record:
    dtype = state.plant.theta.dtype
    t = state.k.astype(dtype) * config.dt
    field = _field(config, params, draw, state.plant, state.ctrl)
    _, (meas, contact, out) = field((state.plant.theta, state.ctrl.ode), t)
    ode = state.ctrl.ode
    return Record(t=t, p=meas.p, p_d=out.p_d, e_p=out.e_p, xi=metrics.tangential_error(contact, out),
                  f_n=contact.f_n, f_n_meas=out.f_n, e_q=out.e_q, u=out.u, v_h=out.v_h, v_o=out.v_o,
                  v_f=out.v_f, a_hat=ode.a_hat, k_hat_s=1.0 / ode.phi_hat, n_hat=out.R_bs[:, 2],
                  n_true=contact.n_in, tool_z=meas.R_be[:, 2],
                  sigma_min=metrics.sigma_min(out.J_hat, config.differentiable),
                  in_contact=state.ctrl.in_contact, sigma=jnp.zeros_like(out.u), tau=jnp.zeros_like(out.u))


class Probe(NamedTuple):
    """The estimates and sigma_min(J_hat) at a record instant, without the controller's field
    (what a sweep keeps at the record rate: the settle times need the estimates' history)."""

    t: jax.Array
    a_hat: jax.Array
    k_hat_s: jax.Array
    sigma_min: jax.Array


def probe_from(config: LoopConfig, k, theta, ode) -> Probe:
    """Probe at step k from the measured joint angles and the controller's ODE state."""
    J_hat = kinematics.jacobian(kinematics.chain(theta), ode.a_hat, theta.dtype)
    return Probe(k.astype(theta.dtype) * config.dt, ode.a_hat, 1.0 / ode.phi_hat,
                 metrics.sigma_min(J_hat, config.differentiable))


def probe(config: LoopConfig, params: Params, draw: Draw, state: LoopState) -> Probe:
    del params, draw  # Unused: the probe reads the measurement and the estimates only.
    return probe_from(config, state.k, state.plant.theta, state.ctrl.ode)


def record_period(config: LoopConfig, params: Params, draw: Draw, step_fn, observe_fn):
    """The scan body of one record period of any loop: observe (a Record or a Probe, both with
    sigma_min), fold sigma_min(J_hat) into the metrics, then ``record_every`` steps."""
    def period(state, _):
        obs = observe_fn(config, params, draw, state)
        state = state._replace(acc=metrics.observe_sigma(config, state.acc, obs.sigma_min, obs.t))
        state = jax.lax.fori_loop(0, config.record_every, lambda i, s: step_fn(config, params, draw, s), state)
        return state, obs
    return period


def rollout(config: LoopConfig, params: Params, draw: Draw):
    """Run the whole horizon: returns (final LoopState, Record time series)."""
    return jax.lax.scan(record_period(config, params, draw, step, record), init(config, params, draw), None,
                        length=config.n_records)
