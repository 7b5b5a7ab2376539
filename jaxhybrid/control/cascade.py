"""The cascade of paper §5: the kinematic hybrid controller (§4) feeding a modified Slotine–Li
adaptive dynamic controller (eqs. 41–47), with the signs of SPEC §5.

The kinematic law's joint-velocity command u is the desired joint velocity,
theta_d_dot = u, integrated into theta_d (a controller state). Then (41)

    theta_tilde = theta - theta_d,  theta_r_dot = u - Lambda_d theta_tilde,
    sigma = theta_dot - theta_r_dot,

and the torque is (42) tau = Y_d a_hat_d - K_d sigma + Y_s a_hat_k, with the adaptation
(43) a_hat_k_dot = (18) - Gamma_s Y_s^T sigma and (44) a_hat_d_dot = -Gamma_d Y_d^T sigma.
(43) has one gain Gamma_k for both terms; in SI units Y_s^T sigma (N x rad/s) is ~10^3 times
Y_p^T e_p (m/s x m), so the paper's Gamma_p = 20 on the static term drives a_hat_k off by
metres within 0.5 s of contact. The static term has its own gain Gamma_s here.

theta_r_ddot = u_dot - Lambda_d (theta_dot - u) needs u_dot, the time derivative of the
kinematic law along the closed loop. ``reference_accel = "jvp"`` takes it with ``jax.jvp``
of the kinematic law along the derivative of everything it reads, each from what the
controller knows: theta -> measured theta_dot, p -> its filtered derivative (the one the law
already uses), R_be -> [J_o theta_dot]x R_be, f -> a filtered derivative of the measured
force (time constant tau_v), its own state -> its own rates, t -> 1. ``"filtered"`` instead
differentiates u with a first-order filter (one more state, no jvp).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..robot.linalg import mm, mv, skew
from ..robot.measurement import Measurement
from . import controller, dynamic
from . import law as law_mod
from .controller import ControllerOptions, ControllerSettings, ControllerState, Gains

REFERENCE_ACCELS = ("jvp", "filtered")


@dataclasses.dataclass(frozen=True)
class CascadeOptions:
    """Static structure of the cascade (changing it recompiles)."""

    kinematic: ControllerOptions = ControllerOptions()
    reference_accel: str = "jvp"
    torque_limit: bool = False  # clip |tau_i| <= DynamicSettings.torque_limit


class DynamicGains(NamedTuple):
    """Tunable gains of the Slotine–Li loop."""

    K_d: jax.Array       # (n,) diagonal damping gain (42) [N m s/rad]
    Lambda_d: jax.Array  # (n,) diagonal reference rate (41) [1/s]
    Gamma_d: jax.Array   # (11 n,) diagonal dynamic adaptation gain (44)
    Gamma_s: jax.Array   # (n_k, n_k) gain of the static term of (43), -Gamma_s Y_s^T sigma


class DynamicSettings(NamedTuple):
    gravity: jax.Array       # (3,) gravity in the base frame, known to the controller [m/s^2]
    torque_limit: jax.Array  # (n,) |tau_i| bound [N m] (used with CascadeOptions.torque_limit)
    tau_u: jax.Array         # () time constant of the "filtered" u derivative [s]


class CascadeODE(NamedTuple):
    theta_d: jax.Array  # (n,) desired joint trajectory, theta_d_dot = u
    a_hat_d: jax.Array  # (11 n,) dynamic parameter estimate (44)
    z_f: jax.Array      # (3,) filtered-derivative state of the measured force
    z_u: jax.Array      # (n,) filtered-derivative state of u ("filtered" reference_accel)


class CascadeState(NamedTuple):
    kin: ControllerState
    dyn: CascadeODE


class CascadeOutput(NamedTuple):
    kin: controller.ControlOutput
    tau: jax.Array          # (6,) joint torque (42)
    sigma: jax.Array        # (6,) virtual velocity error (41)
    theta_r_dot: jax.Array  # (6,)
    theta_r_ddot: jax.Array  # (6,)


def init(options: CascadeOptions, gains: Gains, settings: ControllerSettings,
         est0: controller.InitialEstimates, meas0: Measurement) -> CascadeState:
    """theta_d(0) = theta(0); the derivative filters start at their inputs (f(0), u(0)), so
    the first step sees no artificial rate."""
    kin = controller.init(settings, est0, meas0, options.kinematic)
    dtype = meas0.p.dtype
    u0 = (jnp.zeros_like(meas0.theta) if _torque_law(options) is not None
          else _kinematic_law(options, gains, settings, kin, meas0, jnp.zeros((), dtype))[1].u)
    dyn = CascadeODE(theta_d=meas0.theta, a_hat_d=jnp.asarray(est0.a_hat_d, dtype), z_f=meas0.f, z_u=u0)
    return CascadeState(kin, dyn)


def detect_contact(options: CascadeOptions, settings: ControllerSettings, state: CascadeState,
                   meas: Measurement):
    kin, switched = controller.detect_contact(options.kinematic, settings, state.kin, meas)
    return state._replace(kin=kin), switched


def _kinematic_law(options, gains, settings, kin_state, meas, t):
    # Y_p of (43) with the measured joint rate (in the kinematic scheme theta_dot = u).
    return controller.rates(options.kinematic, gains, settings, kin_state, meas, t, joint_rate=meas.theta_dot)


def reference_velocity(u, Lambda_d, theta, theta_d):
    """Eqs. (45)-(47) with (41): theta_r_dot = J_hat^+ v_k - Lambda_d e, with J_hat^+ v_k = u the
    kinematic law's joint-velocity command (29), theta_d_dot = u and e = theta - theta_d."""
    return u - Lambda_d * (theta - theta_d)


def virtual_velocity_error(theta_dot, theta_r_dot):
    """Eq. (41): sigma = theta_dot - theta_r_dot (= e_dot + Lambda_d e)."""
    return theta_dot - theta_r_dot


def reference_acceleration(u_dot, Lambda_d, theta_dot, u):
    """The time derivative of (47): theta_r_ddot = u_dot - Lambda_d (theta_dot - u)."""
    return u_dot - Lambda_d * (theta_dot - u)


def rates(options: CascadeOptions, gains: Gains, dgains: DynamicGains, settings: ControllerSettings,
          dsettings: DynamicSettings, state: CascadeState, meas: Measurement, t):
    """The cascade's vector field and its torque at (state, meas, t): one call per law of §5,
    each under a ``jax.named_scope`` with its equation numbers. A torque-level law of
    ``options.kinematic.law`` (control.law) sets the torque itself instead (:func:`torque_law_rates`)."""
    if _torque_law(options) is not None:
        return torque_law_rates(options, gains, dgains, settings, dsettings, state, meas, t)
    kin, dyn = state.kin, state.dyn
    with jax.named_scope("force_rate_filter"):
        f_dot = (meas.f - dyn.z_f) / settings.tau_v
    d_kin, out = _kinematic_law(options, gains, settings, kin, meas, t)  # §4, with eq. (45)'s J_hat^+ v_k = u
    u = out.u
    with jax.named_scope("reference_velocity_eq41_47"):
        theta_r_dot = reference_velocity(u, dgains.Lambda_d, meas.theta, dyn.theta_d)
        sigma = virtual_velocity_error(meas.theta_dot, theta_r_dot)
    with jax.named_scope("static_term_eq43"):
        # (43): the kinematic law's (18) plus the static term, gated by contact like (18) (f = 0
        # before contact anyway). Formed before the jvp: it is part of the state's derivative.
        a_hat_k = kin.ode.a_hat
        robot = options.kinematic.robot
        Y_s = dynamic.static_regressor(meas.theta, meas.f, robot=robot)
        static = jnp.where(kin.in_contact, dynamic.static_rate(dgains.Gamma_s, Y_s, sigma), 0.0)
        d_kin = d_kin._replace(a_hat=d_kin.a_hat + static)

    with jax.named_scope("reference_acceleration_eq47"):
        if options.reference_accel == "jvp":
            omega = mv(out.J_hat[3:], meas.theta_dot)

            def law(theta, p, R_be, f, ode, tt):
                m = meas._replace(theta=theta, p=p, R_be=R_be, f=f)
                return _kinematic_law(options, gains, settings, kin._replace(ode=ode), m, tt)[1].u

            # d_kin.z_v is the filtered p_dot the law itself uses (controller.rates).
            primals = (meas.theta, meas.p, meas.R_be, meas.f, kin.ode, t)
            tangents = (meas.theta_dot, d_kin.z_v, mm(skew(omega), meas.R_be), f_dot, d_kin, jnp.ones_like(t))
            u_dot = jax.jvp(law, primals, tangents)[1]
            z_u_dot = jnp.zeros_like(dyn.z_u)
        else:
            u_dot = (u - dyn.z_u) / dsettings.tau_u
            z_u_dot = u_dot
        theta_r_ddot = reference_acceleration(u_dot, dgains.Lambda_d, meas.theta_dot, u)

    with jax.named_scope("slotine_li_eq37_42"):  # the regressor at the controller's own a_hat_k
        Y_d = dynamic.slotine_li_regressor(robot, meas.theta, meas.theta_dot, theta_r_dot, theta_r_ddot,
                                           a_hat_k, dsettings.gravity)
        tau = dynamic.torque(Y_d, dyn.a_hat_d, dgains.K_d, sigma, Y_s, a_hat_k,
                             dynamic.static_offset(robot, meas.theta, meas.f))
    with jax.named_scope("dynamic_adaptation_eq44"):
        a_d_dot = dynamic.dynamic_rate(dgains.Gamma_d, Y_d, sigma)
    if options.torque_limit:
        with jax.named_scope("torque_limit"):
            # While a joint saturates the law is not what (42) says: hold both adaptations
            # (no wind-up of a_hat on an error the torque could not act on).
            clipped = jnp.any(jnp.abs(tau) > dsettings.torque_limit)
            tau = jnp.clip(tau, -dsettings.torque_limit, dsettings.torque_limit)
            a_d_dot = jnp.where(clipped, 0.0, a_d_dot)
            d_kin = d_kin._replace(a_hat=jnp.where(clipped, d_kin.a_hat - static, d_kin.a_hat))
    d_dyn = CascadeODE(theta_d=u, a_hat_d=a_d_dot, z_f=f_dot, z_u=z_u_dot)
    return (d_kin, d_dyn), CascadeOutput(out, tau, sigma, theta_r_dot, theta_r_ddot)


def _torque_law(options: CascadeOptions):
    law = options.kinematic.law
    return law if law is not None and law.level == "torque" else None


def torque_law_rates(options: CascadeOptions, gains: Gains, dgains: DynamicGains, settings: ControllerSettings,
                     dsettings: DynamicSettings, state: CascadeState, meas: Measurement, t):
    """:func:`rates` of a torque-level law (control.law): its torque with :class:`~jaxhybrid.control.law.Known`'s
    ``gravity`` the nominal G(theta) (the Slotine–Li regressor at theta_r_dot = theta_r_ddot = 0
    times a_hat_d(0)), clipped to the torque limit where it is on; the cascade's own states hold
    (theta_d, a_hat_d; sigma = 0), and the loop reads the measured theta_dot as the joint rates u."""
    del dgains  # Unused: the Slotine–Li gains belong to the paper's cascade.
    law = _torque_law(options)
    kin, dyn = state.kin, state.dyn
    k, s = known_with_gravity(options, settings, dsettings, state, meas, t)
    zero = jnp.zeros_like(meas.theta)
    law_dot, tau = law.step(gains.law, kin.ode.law, meas, k)
    if options.torque_limit:
        tau = jnp.clip(tau, -dsettings.torque_limit, dsettings.torque_limit)
    d_kin, out = law_mod.outputs(kin, meas, k, s, meas.theta_dot, law_dot)
    d_dyn = jax.tree_util.tree_map(jnp.zeros_like, dyn)
    return (d_kin, d_dyn), CascadeOutput(out, tau, zero, zero, zero)


def known_with_gravity(options: CascadeOptions, settings: ControllerSettings, dsettings: DynamicSettings,
                       state: CascadeState, meas: Measurement, t):
    """(:class:`~jaxhybrid.control.law.Known` with its ``gravity``, the Signals): what a torque-level
    law reads, the nominal G(theta) = Y_d(theta, theta_dot, 0, 0) a_hat_d(0) (the Slotine–Li
    regressor at the controller's a_hat_k; eq. 37 with theta_r_dot = theta_r_ddot = 0)."""
    k, s = law_mod._known(options.kinematic, settings, state.kin, meas, t)
    zero = jnp.zeros_like(meas.theta)
    with jax.named_scope("nominal_gravity"):
        Y = dynamic.slotine_li_regressor(options.kinematic.robot, meas.theta, meas.theta_dot, zero, zero,
                                         state.kin.ode.a_hat, dsettings.gravity)
    return k._replace(gravity=mv(Y, state.dyn.a_hat_d)), s


def project(settings: ControllerSettings, state: CascadeState) -> CascadeState:
    return state._replace(kin=state.kin._replace(ode=controller.project(settings, state.kin.ode)))
