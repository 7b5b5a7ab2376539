"""What both closed loops share: the static ``LoopConfig``, the ``Params`` / ``Draw`` pytrees,
the recorded ``Record`` and ``Probe``, and the ``Loop`` interface (init / step / record / probe).

Pytrees kept apart (STYLE): ``LoopConfig`` (static, hashable), ``Params`` (gains + controller
settings, tunable/differentiable), ``Draw`` (the drawn truth and initial estimates), and each
loop's ``LoopState`` (dynamic). Everything is for ONE draw; batch with ``jax.vmap`` outside.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..control.cascade import DynamicGains, DynamicSettings
from ..control.controller import ControllerOptions, ControllerSettings, Gains, InitialEstimates
from ..plants.contact import sensor_noise
from ..plants.dynamic import DynamicTruth
from ..plants.kinematic import KinematicTruth
from ..robot import kinematics
from . import metrics
from .sampling import Timing


def step_counts(duration: float, dt: float, record_every: int) -> tuple[int, int]:
    """(records, steps) of a horizon: round(duration / dt) steps, cut to whole record periods
    (validation requires that record_every divides the steps, so nothing is cut then)."""
    n_records = int(round(duration / dt)) // record_every
    return n_records, n_records * record_every


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static configuration: anything here changes the compiled program."""

    controller: ControllerOptions = ControllerOptions()
    integrator: str = "rk4"
    dt: float = 1e-3
    duration: float = 30.0
    record_every: int = 10        # one record (and one sigma_min(J_hat)) every this many steps
    steady_start: float = 15.0    # start of the steady-state window of the metrics [s]
    settle: float = 1.0           # the window starts this long after first contact at the earliest [s]
    min_window: float = 0.0       # a shorter steady-state window flags "too_short" [s]
    sensor_noise: bool = False    # draw force-sensor noise each step
    sigma_singular: float = 1e-3  # sigma_min(J_hat) below this flags "singular"
    sigma_margin: float = 1e-2    # sigma_min(J_hat) below this is penalised by the tuning objective
    cost_start: float = 0.5       # the tuning objective's integrals start here [s]
    contact_loss_s: float = 0.02  # time out of contact after first contact that flags "contact_lost"
    plant: str = "kinematic"      # "kinematic" (eq. 5, loop.kinematic) or the cascade's "chain" / "mjx"
    plant_integrator: str = "euler"  # MuJoCo integrator of the dynamic plant's step
    plant_contact: str = "spring"    # mjx plant: SPEC §3 spring via xfrc_applied, or MuJoCo's "native"
    reference_accel: str = "jvp"  # cascade: theta_r_ddot by "jvp" or "filtered" (control.cascade)
    torque_limit: bool = False    # cascade: clip the joint torques
    rate_limit: tuple | None = None   # rated |theta_dot_i| [rad/s] (None: none): the kinematic plant
                                      # clips its joint rates to it, the cascade counts the time above it
    joint_range: tuple | None = None  # ((lo, hi), ...) of the joints [rad] (None: none): leaving it
                                      # flags joint_limit
    dynamics: Any = None          # dynamic plants: the arm's rigid bodies (plants.arm.Dynamics); None:
                                  # the kinematic plant (a dynamic plant built with None: the paper arm's)
    differentiable: bool = False  # the tuner's program: the step's own adjoint and a differentiable
                                  # sigma_min(J_hat)
    adjoint: str = "rk4"          # differentiable kinematic RK4 step's reverse mode: "rk4" the discrete
                                  # adjoint (loop.kinematic), "autodiff" JAX's through the stage scan
    realistic: bool = False       # the realistic loop (loop.realistic, loop.cascade): the controller sampled
                                  # every control period (Draw.timing), its command delayed and held, the
                                  # joints' velocity lag and the force sensor's bias and filter
    max_delay: int = 0            # the delay line's length - 1 [control periods] (loop.sampling)
    joint_friction: bool = False  # dynamic plants: step the draw's joint damping and Coulomb friction
                                  # (DynamicTruth.joint, plants.friction); False: the model's damping
    guard: str = "period"         # the non-finite guard (step_guarded): "period" once per record period
                                  # (the forward programs), "step" every step (always, when differentiable)

    @property
    def robot(self):
        """The arm's structure (:class:`jaxhybrid.robot.model.Robot`): the controller's, which is
        the plant's (the truth differs in the values of a_k only)."""
        return self.controller.robot

    @property
    def n_records(self) -> int:
        return step_counts(self.duration, self.dt, self.record_every)[0]

    @property
    def n_steps(self) -> int:
        return step_counts(self.duration, self.dt, self.record_every)[1]

    @property
    def horizon(self) -> float:
        """The simulated time n_steps * dt [s] (the tuning cost's 1/T)."""
        return self.n_steps * self.dt


class Params(NamedTuple):
    gains: Gains
    settings: ControllerSettings
    dgains: DynamicGains | None = None        # the cascade's Slotine–Li gains (§5)
    dsettings: DynamicSettings | None = None


class Draw(NamedTuple):
    truth: KinematicTruth | DynamicTruth  # the kinematic plant's truth, or the dynamic plants' (+ masses)
    est0: InitialEstimates
    key: jax.Array  # uint32[2] sensor-noise key
    timing: Timing | None = None  # the control period and delay (the realistic loop, LoopConfig.realistic)


class Record(NamedTuple):
    """Signals stored every ``record_every`` steps (the paper's figures)."""

    t: jax.Array
    theta: jax.Array       # (n,) measured joint angles [rad] (what `jaxhybrid animate` poses the true arm with)
    p: jax.Array
    p_d: jax.Array
    e_p: jax.Array
    xi: jax.Array          # tangential position error in the TRUE surface frame [m]
    f_n: jax.Array         # true normal force [N]
    f_n_meas: jax.Array    # measured normal force along the estimated normal [N]
    f: jax.Array           # (3,) measured force the tool exerts on the surface, in b [N]
    f_d: jax.Array         # desired normal force at t [N] (the task's force profile)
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
    sigma: jax.Array       # (n,) Slotine–Li virtual velocity error (41); 0 for the kinematic plant
    tau: jax.Array         # (n,) joint torque (42); 0 for the kinematic plant


def make_record(config: LoopConfig, t, meas, contact, out, ode, in_contact, sigma, tau) -> Record:
    """The Record of either loop from its kinematic law's output ``out`` and ODE state ``ode``."""
    return Record(t=t, theta=meas.theta, p=meas.p, p_d=out.p_d, e_p=out.e_p,
                  xi=metrics.tangential_error(contact, out), f_n=contact.f_n, f_n_meas=out.f_n, f=meas.f,
                  f_d=out.f_d, e_q=out.e_q, u=out.u, v_h=out.v_h, v_o=out.v_o,
                  v_f=out.v_f, a_hat=ode.a_hat, k_hat_s=1.0 / ode.phi_hat, n_hat=out.R_bs[:, 2],
                  n_true=contact.n_in, tool_z=meas.R_be[:, 2],
                  sigma_min=metrics.sigma_min(out.J_hat, config.differentiable),
                  in_contact=in_contact, sigma=sigma, tau=tau)


class Probe(NamedTuple):
    """The estimates and sigma_min(J_hat) at a record instant, without the controller's field
    (what a sweep keeps at the record rate: the settle times need the estimates' history)."""

    t: jax.Array
    a_hat: jax.Array
    k_hat_s: jax.Array
    sigma_min: jax.Array


def probe_from(config: LoopConfig, k, theta, ode) -> Probe:
    """Probe at step k from the measured joint angles and the controller's ODE state."""
    J_hat = kinematics.jacobian(kinematics.chain(config.robot, theta), ode.a_hat, theta.dtype)
    return Probe(k.astype(theta.dtype) * config.dt, ode.a_hat, 1.0 / ode.phi_hat,
                 metrics.sigma_min(J_hat, config.differentiable))


def select_tree(c, new, old):
    """jnp.where(c, new, old) leaf by leaf over two pytrees of one structure (a held or kept state)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(c, a, b), new, old)


GUARDS = ("period", "step")  # LoopConfig.guard


def step_guarded(config: LoopConfig) -> bool:
    """Whether the non-finite guard acts every step (:func:`step_ok`): the differentiable programs
    (a held step keeps NaN out of the reverse pass, where a later select would not) and
    ``config.guard == "step"``; otherwise once per record period (:func:`period_guard`), which
    spares the step a select on every state leaf (docs/performance.md)."""
    return config.differentiable or config.guard == "step"


def step_ok(config: LoopConfig, acc, new):
    """The per-step non-finite guard: whether a step's new state (``new``: the leaves the loop
    guards) is finite and the draw had not failed before. ``True`` (a Python constant: no select
    compiled) where the record period guards instead (:func:`step_guarded`)."""
    if not step_guarded(config):
        return True
    return metrics.all_finite(new) & ~metrics.failed(acc, metrics.NON_FINITE)


def keep(ok, new, old):
    """``new`` where ``ok`` (:func:`step_ok`), else ``old``, leaf by leaf; ``new`` itself where
    ``ok`` is the constant True."""
    return new if ok is True else select_tree(ok, new, old)


def period_guard(config: LoopConfig, guarded: Callable, start, end):
    """The non-finite guard of one record period (the forward programs, :func:`step_guarded`): a
    draw whose state at the period's end is not finite (``guarded(state)``: the leaves its loop
    guards), or that had failed before, is held at the period's ``start`` state with its step
    count advanced and NON_FINITE flagged; from then on every period ends where it started.
    Where the step guards itself, ``end`` unchanged."""
    if step_guarded(config):
        return end
    ok = metrics.all_finite(guarded(end)) & ~metrics.failed(start.acc, metrics.NON_FINITE)
    held = start._replace(k=end.k, acc=start.acc._replace(flags=start.acc.flags | metrics.NON_FINITE))
    return select_tree(ok, end, held)


def rate_limited(config: LoopConfig, theta_dot):
    """(theta_dot clipped to the rated speeds, whether one is at or above its speed); the rates
    unchanged and None without rated speeds (``config.rate_limit``)."""
    if config.rate_limit is None:
        return theta_dot, None
    lim = jnp.asarray(config.rate_limit, theta_dot.dtype)
    return jnp.clip(theta_dot, -lim, lim), jnp.any(jnp.abs(theta_dot) >= lim)


def rate_load(config: LoopConfig, theta_dot):
    """max_i |theta_dot_i| / rated speed_i (1 at the rated speed); None without rated speeds."""
    if config.rate_limit is None:
        return None
    return jnp.max(jnp.abs(theta_dot) / jnp.asarray(config.rate_limit, theta_dot.dtype))


def range_margin(config: LoopConfig, theta):
    """min_i min(theta_i - lo_i, hi_i - theta_i) / w_i over the limited joints, w_i = hi_i - lo_i
    (1 rad where one side is unlimited): negative exactly when a joint angle is outside its range
    (``config.joint_range``; the joint_limit flag and margin, loop.metrics); None without ranges."""
    if config.joint_range is None:
        return None
    limited = [i for i, r in enumerate(config.joint_range) if np.isfinite(r).any()]
    lo, hi = (np.asarray([config.joint_range[i][k] for i in limited]) for k in (0, 1))
    width = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    th = theta[np.asarray(limited)]
    lo, hi, width = (jnp.asarray(x, theta.dtype) for x in (lo, hi, width))
    return jnp.min(jnp.minimum(th - lo, hi - th) / width)


def step_start(config: LoopConfig, draw: Draw, state, dtype):
    """(t = k dt, the plant state with this step's force-sensor noise, held over the step): what
    every step of either loop starts from."""
    t = state.k.astype(dtype) * config.dt
    ps = state.plant
    if config.sensor_noise:
        ps = ps._replace(noise=sensor_noise(draw.key, draw.truth.noise_std, state.k, dtype))
    return t, ps


class Loop(NamedTuple):
    """A closed loop as pure functions of (config, params, draw[, state]) (optax's pair style):

    * ``init(config, params, draw) -> state``;
    * ``step(config, params, draw, state) -> state``: one time step dt;
    * ``record(config, params, draw, state) -> Record``: the signals at the state;
    * ``probe(config, params, draw, state) -> Probe``: the estimates and sigma_min(J_hat) only;
    * ``estimates(state) -> ControllerODE``: the kinematic controller's ODE state (a_hat_k, phi_hat);
    * ``guarded(state)``: the state leaves the non-finite guard checks.

    Each state is a NamedTuple with ``acc`` (the metrics' accumulators) and ``k`` (the step)."""

    init: Callable[..., Any]
    step: Callable[..., Any]
    record: Callable[..., Record]
    probe: Callable[..., Probe]
    estimates: Callable[[Any], Any]
    guarded: Callable[[Any], Any]  # state -> the leaves the non-finite guard checks (step_ok, period_guard):
                                   # the plant's and the controller's continuous state
    own_adjoint: Callable[[LoopConfig], bool] = lambda config: False  # step has its own reverse mode:
                                                                       # the rollout runs it (loop.rollout)
    step_with_slopes: Callable[..., Any] | None = None  # (config, params, draw, state) -> (state, K): the step
                                                         # and what its reverse mode takes
    step_vjp: Callable[..., Any] | None = None  # (config, params, draw, state, K, ct) -> (params_bar, state_bar)
