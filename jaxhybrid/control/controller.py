"""The adaptive hybrid pose/force controller of paper §4, composed from its laws.

``init(settings, est0, meas0) -> ControllerState`` and
``rates(options, gains, settings, state, meas, t) -> (ControllerODE rates, ControlOutput)``:
the closed loop integrates the continuous part (``state.ode``) together with the
plant, and applies the discrete contact switch with :func:`detect_contact`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..robot import kinematics, model
from ..robot.linalg import cross, dot, mm, mtm, mv, normalize
from ..robot.measurement import Measurement
from ..surface import Surface, constraint_frame, inward_normal, surface_ahead_of
from . import adaptation, force, frame, hybrid, ik, pose, task

HYBRID_LAWS = ("orientation", "classical")
FORCE_LAWS = ("mrac", "fixed")
ERROR_FEEDS = ("decoupled", "coupled")
ESTIMATORS = ("nominal", "force")
IK_MODES = ("inverse", "dls")


@dataclasses.dataclass(frozen=True)
class ControllerOptions:
    """Static structure of the controller (changing it recompiles). The hybrid law's variant,
    eqs. (30)-(32) or the classical (19)-(20), is not here: it is ControllerSettings.orientation_terms,
    so the paper's law and the classical one run the same compiled program."""

    force_law: str = "mrac"          # eqs. (23)-(28); "fixed": eq. (22)
    e_h: str = "decoupled"           # e_h = P_p e_p; "coupled": - phi_hat eps_f n_in too
    estimator: str = "nominal"       # §4.5 (b); "force": §4.5 (a)
    normal_filter: str = "second_order"  # estimator (a)'s filter: frame.NORMAL_FILTERS
    ik: str = "inverse"              # eq. (29); "dls": damped least squares
    robot: model.Robot = dataclasses.field(default_factory=model.paper)  # the arm's structure (a_k's meaning)
    approach: tuple = (1.0, 0.0, 0.0)  # unit direction from p(0) to the surface: placement and task plane
    surface: str = "cylinder"          # the surface's kind (surface.KINDS), nominal and true
    task: task.TaskSpec = task.TaskSpec()  # the path and the force profile (control.task)
    law: Any = None  # None: the paper's law (force_law, settings.orientation_terms); else a control.law.Law


class Gains(NamedTuple):
    """Tunable gains (SI units, SPEC §1)."""

    K_p: jax.Array      # (3,) position gain, diagonal in b [1/s]
    K_o: jax.Array      # (3,) orientation gain, diagonal in e [1/s]
    K_f: jax.Array      # () fixed force law gain (22) [m s^-1 N^-1]
    Gamma_p: jax.Array  # (3, 3) kinematic adaptation gain (18), SPD
    gamma_f: jax.Array  # () compliance adaptation gain (28) [m N^-3]
    Lambda: jax.Array   # () force reference model rate (23) [1/s]
    law: Any = ()       # the gains of ControllerOptions.law (a dict of arrays; () for the paper's law)


class ControllerSettings(NamedTuple):
    """Numeric settings the controller knows but nobody tunes."""

    f_d: jax.Array                # desired normal force [N]
    phi_min: jax.Array            # projection bounds of phi_hat [m/N]
    phi_max: jax.Array
    contact_threshold: jax.Array  # f_n that ends the approach phase [N]
    tau_v: jax.Array              # velocity filter time constant [s]
    tau_n: jax.Array              # normal filter time constant, estimator (a) [s]
    gate_speed: jax.Array         # speed gate of estimator (a) [m/s]
    sigma_mod: jax.Array          # sigma-modification rate [1/s] (0: off)
    dead_zone: jax.Array          # dead zone on eps_f [N] (0: off)
    dls_damping: jax.Array        # damping of the DLS inverse [-]
    nominal_radius: jax.Array     # NOMINAL surface: radius [m],
    nominal_gap: jax.Array        # gap ahead of the measured p(0) [m],
    nominal_axis_tilt_deg: jax.Array  # (2,) axis tilt about base x then z [deg]
    task_radius: jax.Array        # r [m]
    task_omega: jax.Array         # w [rad/s]
    orientation_terms: jax.Array  # () 1: the hybrid law (30)-(32) with its terms c_p, c_f; 0: the
                                  # classical (19)-(20) (controller.hybrid_law; HYBRID_LAWS)
    null_gain: jax.Array | None = None   # k_0 of the null-space posture term (n > 6) [1/s]
    theta_rest: jax.Array | None = None  # (n,) its rest posture [rad]


class InitialEstimates(NamedTuple):
    a_hat: jax.Array    # (3,) a_hat_k(0) [m]
    k_hat_s: jax.Array  # () k_hat_s(0) [N/m]; phi_hat(0) = 1 / k_hat_s(0)
    a_hat_d: jax.Array | None = None  # (66,) a_hat_d(0), the cascade's dynamic estimate (§5)


class ControllerODE(NamedTuple):
    """The controller's continuous state."""

    a_hat: jax.Array  # (3,) kinematic estimate
    phi_hat: jax.Array  # () compliance estimate 1/k_hat_s
    f_m: jax.Array    # () force reference model (23)
    z_v: jax.Array    # (3,) filtered-derivative state of the measured p
    n_f: jax.Array    # (3,) normal filter state, estimator (a)
    n_r: jax.Array    # (3,) its rate state n_f' (the second-order filter's), estimator (a); 0 otherwise
    law: Any = ()     # the continuous state of ControllerOptions.law (control.law); () for the paper's law


class ControllerState(NamedTuple):
    ode: ControllerODE
    in_contact: jax.Array  # () bool, latched at first contact
    p0: jax.Array          # (3,) measured p(0)
    R0: jax.Array          # (3, 3) measured R_be(0), held during the approach
    R_bs0: jax.Array       # (3, 3) nominal approach frame
    R_se: jax.Array        # (3, 3) desired tool attitude in the constraint frame
    phi_0: jax.Array       # () phi_hat(0), the sigma-modification's anchor
    surface: Surface       # the NOMINAL surface, placed from the measured p(0)


class ControlOutput(NamedTuple):
    u: jax.Array       # (n,) joint-velocity command
    v_h: jax.Array     # (3,) hybrid translational command in b
    v_o: jax.Array     # (3,) orientation command in e
    v_f: jax.Array     # () force command along n_in
    e_p: jax.Array     # (3,) position error p_d - p
    e_q: jax.Array     # (4,) orientation error quaternion
    p_d: jax.Array     # (3,)
    R_bs: jax.Array    # (3, 3) constraint frame in use
    f_n: jax.Array     # () measured normal force along n_in
    eps_f: jax.Array   # () f_n - f_m
    J_hat: jax.Array   # (6, n)
    f_d: jax.Array     # () desired normal force at t [N]


def desired_attitude_in_frame(R_bs0, R0):
    """R_se with the tool z axis on n_in and the tool x/y axes as at t = 0 (turning with s)."""
    M = mtm(R_bs0, R0)
    e3 = jnp.array([0.0, 0.0, 1.0], R0.dtype)
    # Tool x projected on the tangent plane; if it lies along n_in, use tool y turned by -90 deg.
    x_from_x = M[:, 0] - M[2, 0] * e3
    x_from_y = cross(M[:, 1] - M[2, 1] * e3, e3)
    x = normalize(jnp.where(dot(x_from_x, x_from_x) > 1e-6, x_from_x, x_from_y))
    return jnp.stack([x, cross(e3, x), e3], axis=1)


def init(settings: ControllerSettings, est0: InitialEstimates, meas0: Measurement,
         options: ControllerOptions | None = None) -> ControllerState:
    options = ControllerOptions() if options is None else options
    state = _common_init(settings, est0, meas0, options)
    return state if options.law is None else options.law.init_state(options, settings, state, meas0)


def _common_init(settings, est0, meas0, options) -> ControllerState:
    """What every law's state starts from (:func:`init`): the nominal surface and frames from the
    measured p(0) and R_be(0), the estimates at their initial values."""
    dtype = meas0.p.dtype
    # The nominal surface is placed from the MEASURED p(0) (the position sensor), per draw.
    cyl = surface_ahead_of(options.surface, meas0.p, settings.nominal_radius, settings.nominal_gap,
                           jnp.zeros(3, dtype), settings.nominal_axis_tilt_deg, options.approach,
                           task.tangent_basis(options.approach)[0])
    R_bs0 = constraint_frame(inward_normal(cyl, meas0.p), cyl.hint)
    phi0 = 1.0 / jnp.asarray(est0.k_hat_s, dtype)
    ode = ControllerODE(a_hat=jnp.asarray(est0.a_hat, dtype), phi_hat=phi0,
                        f_m=jnp.zeros((), dtype), z_v=meas0.p, n_f=R_bs0[:, 2],
                        n_r=jnp.zeros(3, dtype))
    return ControllerState(ode, jnp.zeros((), bool), meas0.p, meas0.R_be, R_bs0,
                           desired_attitude_in_frame(R_bs0, meas0.R_be), phi0, cyl)


def detect_contact(options: ControllerOptions, settings: ControllerSettings,
                   state: ControllerState, meas: Measurement):
    """The discrete switch at first contact (SPEC §3): f_n > threshold latches the mode,
    the reference model starts from f_m = f_n, both adaptations switch on."""
    del options  # Unused: the switch is the same for every law; kept for a uniform stage signature.
    f_n = dot(state.R_bs0[:, 2], meas.f)
    switch = (~state.in_contact) & (f_n > settings.contact_threshold)
    ode = state.ode._replace(f_m=jnp.where(switch, f_n, state.ode.f_m))
    return state._replace(ode=ode, in_contact=state.in_contact | switch), switch


def constraint_frame_estimate(options, settings, state, meas, p_dot):
    """(R_bs, omega_s, n_f_dot, n_r_dot): approach frame before contact, the estimator after."""
    ode = state.ode
    if options.estimator == "nominal":
        R_c, w_c = frame.nominal_frame(state.surface, meas.p, p_dot)
        n_f_dot, n_r_dot = jnp.zeros_like(ode.n_f), jnp.zeros_like(ode.n_r)
    else:
        n_f_dot, n_r_dot = frame.force_normal_rate(ode.n_f, ode.n_r, meas.f, p_dot, settings.tau_n,
                                                   settings.gate_speed, settings.contact_threshold,
                                                   options.normal_filter)
        n_f_dot = jnp.where(state.in_contact, n_f_dot, 0.0)
        n_r_dot = jnp.where(state.in_contact, n_r_dot, 0.0)
        R_c, w_c = frame.force_frame(ode.n_f, n_f_dot, state.surface.hint)
    R_bs = jnp.where(state.in_contact, R_c, state.R_bs0)
    omega_s = jnp.where(state.in_contact, w_c, 0.0)
    return R_bs, omega_s, n_f_dot, n_r_dot


class Signals(NamedTuple):
    """What every law computes first from the measurement, its state and t (:func:`signals`)."""

    p_dot: jax.Array    # (3,) the filtered measured tool velocity (p - z_v) / tau_v [m/s]
    R_bs: jax.Array     # (3, 3) the constraint frame in use [t1, t2, n_in] (§4.5; the approach frame before contact)
    omega_s: jax.Array  # (3,) its body rate, R_bs_dot = R_bs Q(omega_s) [rad/s]
    n_f_dot: jax.Array  # (3,) estimator (a)'s filter rates (0 for the nominal estimator)
    n_r_dot: jax.Array
    f_n: jax.Array      # () the measured normal force along n_in [N]
    f_d: jax.Array      # () the desired normal force at t and its rate (§6) [N], [N/s]
    f_d_dot: jax.Array
    p_d: jax.Array      # (3,) the desired path at t and its velocity (§6) [m], [m/s]
    p_d_dot: jax.Array


def signals(options: ControllerOptions, settings: ControllerSettings, state: ControllerState, meas: Measurement,
            t) -> Signals:
    """The velocity filter, the constraint frame (§4.5), the measured normal force and the task's
    references (§6) at (state, meas, t): the part of :func:`rates` that is the same for every law."""
    with jax.named_scope("velocity_filter"):  # lagged measured velocity (breaks the c_p loop)
        p_dot = (meas.p - state.ode.z_v) / settings.tau_v
    with jax.named_scope("constraint_frame_sec4.5"):
        R_bs, omega_s, n_f_dot, n_r_dot = constraint_frame_estimate(options, settings, state, meas, p_dot)
        f_n = dot(R_bs[:, 2], meas.f)
    with jax.named_scope("task_sec6"):
        f_d, f_d_dot = task.desired_force(options.task, settings.f_d, t)
        p_d, p_d_dot = task.reference(options.task, state.p0, t, settings.task_radius, settings.task_omega,
                                      options.approach)
    return Signals(p_dot, R_bs, omega_s, n_f_dot, n_r_dot, f_n, f_d, f_d_dot, p_d, p_d_dot)


def desired_attitude(state: ControllerState, R_bs):
    """R_d: the tool attitude R_bs R_se in the constraint frame after contact, R_be(0) before (§6)."""
    return jnp.where(state.in_contact, mm(R_bs, state.R_se), state.R0)


def joint_rates(options: ControllerOptions, settings: ControllerSettings, J_hat, v_k, theta):
    """Eq. (29): the joint rates u of the twist v_k = (v, omega) in b through J_hat (6 x n): its
    inverse, or damped least squares (``options.ik``); for n > 6 the minimum-norm solution plus
    the null-space posture term k_0 (theta_rest - theta) (:func:`ik.redundant_joint_velocity`)."""
    damping = settings.dls_damping if options.ik == "dls" else jnp.zeros((), J_hat.dtype)
    if options.robot.n == 6:
        return ik.joint_velocity(J_hat, v_k, damping)
    return ik.redundant_joint_velocity(J_hat, v_k, damping, settings.null_gain * (settings.theta_rest - theta))


def rates(options: ControllerOptions, gains: Gains, settings: ControllerSettings,
          state: ControllerState, meas: Measurement, t, joint_rate=None):
    """The controller's vector field and its commands at (state, meas, t): one call per law of
    §4, each under a ``jax.named_scope`` with its equation numbers (profiles and HLO show them).

    ``joint_rate``: the theta_dot in the regressor Y_p of (18)/(43). None: u, exact for the
    kinematic plant (theta_dot = u); the cascade passes the measured theta_dot."""
    if options.law is not None:
        return options.law.rates(options, gains, settings, state, meas, t, joint_rate)
    ode = state.ode
    contact = state.in_contact
    dtype = meas.p.dtype
    p_dot, R_bs, omega_s, n_f_dot, n_r_dot, f_n, f_d, f_d_dot, p_d, p_d_dot = signals(options, settings, state, meas, t)
    n_in = R_bs[:, 2]
    with jax.named_scope("force_eq22-28"):
        v_f, phi_dot, f_m_dot, eps_f = force.force_law(
            options.force_law, gains.Lambda, gains.gamma_f, gains.K_f, ode.phi_hat, ode.f_m, f_n, f_d,
            settings.phi_min, settings.phi_max, settings.sigma_mod, state.phi_0, settings.dead_zone, contact,
            f_d_dot)
    with jax.named_scope("position_eq9"):
        v_p, e_p = pose.position_law(gains.K_p, p_d, p_d_dot, meas.p)
    with jax.named_scope("hybrid_eq30-32"):
        v_h = hybrid.hybrid_velocity(R_bs, omega_s, v_p, v_f, e_p, ode.f_m * n_in - meas.f, ode.phi_hat,
                                     settings.orientation_terms)
    with jax.named_scope("orientation_eq10"):
        R_d = desired_attitude(state, R_bs)
        v_o, e_q = pose.orientation_law(gains.K_o, meas.R_be, R_d, mv(R_bs, omega_s))
    with jax.named_scope("inverse_kinematics_eq29"):  # with the estimated Jacobian J(theta, a_hat_k)
        chain = kinematics.chain(options.robot, meas.theta)  # one chain for J_hat and Y_p
        J_hat = kinematics.jacobian(chain, ode.a_hat, dtype)
        u = joint_rates(options, settings, J_hat, jnp.concatenate([v_h, mv(meas.R_be, v_o)]), meas.theta)
    with jax.named_scope("kinematic_adaptation_eq18"):
        Y_p = kinematics.velocity_regressor(chain, u if joint_rate is None else joint_rate, dtype)
        a_dot = adaptation.kinematic_adaptation(options.e_h, gains.Gamma_p, Y_p, R_bs, e_p, ode.phi_hat, eps_f,
                                                contact)

    d_ode = ControllerODE(a_hat=a_dot, phi_hat=phi_dot, f_m=f_m_dot, z_v=p_dot, n_f=n_f_dot, n_r=n_r_dot)
    out = ControlOutput(u=u, v_h=v_h, v_o=v_o, v_f=v_f, e_p=e_p, e_q=e_q, p_d=p_d, R_bs=R_bs,
                        f_n=f_n, eps_f=eps_f, J_hat=J_hat, f_d=jnp.asarray(f_d, dtype))
    return d_ode, out


def project(settings: ControllerSettings, ode: ControllerODE) -> ControllerODE:
    """Keep phi_hat inside [phi_min, phi_max] after a discrete step (the projection's state part)."""
    return ode._replace(phi_hat=jnp.clip(ode.phi_hat, settings.phi_min, settings.phi_max))
