"""SPEC §6 metrics, accumulated inside the scan (no full time series needed).

Status is a bit set per draw, never an exception: a draw that fails is frozen and
flagged while the rest of the batch runs on.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..robot.linalg import dot, min_singular_value, min_singular_value_smooth

NON_FINITE = 1
SINGULAR = 2
CONTACT_LOST = 4
SWEEPS = 6
NO_CONTACT = 8
SATURATED = 16  # an actuator limit (the cascade's torque_limit) active in the steady-state window
TOO_SHORT = 32  # the steady-state window (after contact + settle) is shorter than metrics.min_window
JOINT_LIMIT = 64  # a joint left the model's range (jnt_range) at some step
# Reported kind, in order of precedence.
STATUS_KINDS = ((NON_FINITE, "non_finite"), (SINGULAR, "singular"), (JOINT_LIMIT, "joint_limit"),
                (CONTACT_LOST, "contact_lost"), (NO_CONTACT, "no_contact"), (TOO_SHORT, "too_short"),
                (SATURATED, "saturated"))


class Accumulators(NamedTuple):
    """What the loop accumulates over the run, carried in the loop state (``final.acc``): the
    metrics' running peaks and sums, the status flags and the tuning cost's integrals. The
    steady-state window is t >= metrics.steady_start, from metrics.settle after first contact."""

    peak_xi: jax.Array     # steady-state peak of |xi|, the tangential error [m]
    sum_xi2: jax.Array     # steady-state sum of |xi|^2 over the steps [m^2] (rms: sqrt(sum / n_ss))
    peak_ferr: jax.Array   # steady-state peak of |f_n - f_d| [N]
    sum_ferr2: jax.Array   # steady-state sum of (f_n - f_d)^2 over the steps [N^2]
    peak_eqv: jax.Array    # steady-state peak of |e_qv|, the attitude error's vector part [-]
    sum_eqv2: jax.Array    # steady-state sum of |e_qv|^2 over the steps [-]
    n_ss: jax.Array        # steps in the steady-state window
    t_contact: jax.Array   # first contact time (NaN: none yet)
    lost_time: jax.Array   # time out of contact after first contact [s]
    min_sigma: jax.Array   # min sigma_min(J_hat) over the records
    flags: jax.Array       # int32 status bits
    peak_sigma: jax.Array  # steady-state peak of |sigma| (cascade, Theorem 2; NaN: kinematic plant)
    sum_sigma2: jax.Array
    peak_tau: jax.Array    # peak |tau_i| over the whole run [N m] (NaN: kinematic plant)
    saturated_s: jax.Array  # time with an actuator at its limit, whole run [s]
    cost: "CostIntegrals"   # the terms of the tuning objective (jaxhybrid.tune.objective)
    torque_saturated_s: jax.Array  # time with a torque at its rated limit [s] (cascade)
    rate_saturated_s: jax.Array    # time with a joint rate at its rated speed [s]
    # what the failure margins (failure_margins) read besides the above
    min_force_ratio: jax.Array     # min f_n / f_d while the controller is in contact (inf: never)
    peak_approach: jax.Array       # max f_n_meas / contact_threshold - 1 before the controller's contact
    peak_load: jax.Array           # max actuator load in the window (|tau_i| / limit_i, |qd_i| / rated_i)
    saturated_window_s: jax.Array  # time saturated in the window [s] (what flags saturated)
    min_range: jax.Array           # min range margin of the joints (loop.base.range_margin; inf: none)
    peak_separation: jax.Array     # max -d while the controller is in contact, d the true penetration [m]


class CostIntegrals(NamedTuple):
    """Time integrals over [cost_start, T] that the tuning objective weighs (jaxhybrid.tune.objective).
    Smooth in the gains wherever the run is: no max, no flag, no window that moves with the
    gains. The force error counts during the approach too (f_d until contact), so a tuning that
    delays contact pays for it; the separation only after the controller's contact switch
    (before it the gap is the approach itself)."""

    xi2: jax.Array          # int |xi|^2 dt [m^2 s]
    force_err2: jax.Array   # int (f_n - f_d)^2 dt [N^2 s]
    eqv2: jax.Array         # int |e_qv|^2 dt [s]
    effort2: jax.Array      # int |u|^2 dt, u the kinematic law's joint-velocity command [rad^2/s]
    separation2: jax.Array  # int_contact max(0, -d)^2 dt, d the true penetration [m^2 s]
    singular: jax.Array     # int max(0, 1 - sigma_min(J_hat)/sigma_margin)^2 dt, at the record rate [s]


def init_accumulators(dtype) -> Accumulators:
    z = jnp.zeros((), dtype)
    inf = jnp.full((), jnp.inf, dtype)
    return Accumulators(z, z, z, z, z, z, z, jnp.full((), jnp.nan, dtype), z,
                        inf, jnp.zeros((), jnp.int32), z, z, z, z,
                        CostIntegrals(z, z, z, z, z, z), z, z, inf, -inf, z, z, inf, z)


def all_finite(tree) -> jax.Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def failed(acc: Accumulators, bit: int) -> jax.Array:
    return (acc.flags & bit) != 0


def tangential_error(contact, out):
    """xi: the position error projected on the TRUE tangent plane (|xi| = |S_p R_bs^T e_p|)."""
    n = contact.n_in
    return out.e_p - dot(out.e_p, n) * n


def sigma_min(J, differentiable: bool = False):
    """sigma_min(J_hat); ``differentiable``: with its derivative (the tuner's singular-J_hat
    penalty; tracking the singular vector costs compile time, so only the tuner pays it). A
    redundant arm's 6 x n J_hat is read as its n x 6 transpose (same singular values; the
    columns' Jacobi gives the 6 of them, not the n - 6 zeros of the self-motion)."""
    J = J.T if J.shape[1] > J.shape[0] else J
    return min_singular_value_smooth(J, SWEEPS) if differentiable else min_singular_value(J, SWEEPS)


def observe_sigma(config, acc: Accumulators, s, t) -> Accumulators:
    """Fold the sigma_min(J_hat) of the record at time t in: the minimum, the flag, and the
    penalty integral (each record stands for its record period)."""
    flags = jnp.where(s < config.sigma_singular, acc.flags | SINGULAR, acc.flags)
    gap = jnp.maximum(1.0 - s / config.sigma_margin, 0.0)
    period = jnp.where(t >= config.cost_start, config.dt * config.record_every, 0.0).astype(s.dtype)
    cost = acc.cost._replace(singular=acc.cost.singular + period * gap * gap)
    return acc._replace(min_sigma=jnp.minimum(acc.min_sigma, jnp.nan_to_num(s, nan=0.0)), flags=flags, cost=cost)


@jax.custom_jvp
def norm(v):
    """|v|, with a zero (not NaN) derivative at v = 0: the tuner differentiates xi^2, |e_qv|^2 and
    the cascade's |sigma| through it, and an exact zero (a symmetric approach on a sphere, the
    orientation held before contact, sigma = 0 while a law commands u = 0 from rest) gives 0 * inf
    in sqrt's derivative; one such step poisons the whole gradient, even of a quantity J does not
    read (its zero cotangent times inf is NaN). A custom JVP, so that the forward program
    is the plain sqrt(sum(v^2)) (a double-where form changed XLA's code for the whole step and
    the paper case's float64 numbers by an ulp)."""
    return jnp.sqrt(jnp.sum(v ** 2))


@norm.defjvp
def _norm_jvp(primals, tangents):
    (v,), (dv,) = primals, tangents
    n = norm(v)
    pos = n > 0
    return n, jnp.where(pos, jnp.sum(v * dv) / jnp.where(pos, n, 1.0), 0.0)


def update(config, settings, acc: Accumulators, t, ctrl_state, switched, contact, out, ok,
           sigma_norm, tau_abs_max=None, saturated=None, rate_saturated=None, range_margin=None,
           load=None) -> Accumulators:
    """Fold the signals at the start of one step into the accumulators.

    The steady-state window is t >= max(steady_start, t_contact + settle) (:func:`in_window`).
    ``saturated``: a torque at its limit; ``rate_saturated``: a joint rate at its rated speed
    (either one in the window flags saturated); ``load``: the actuators' load (max |tau_i| /
    limit_i, |qd_i| / rated_i); ``range_margin``: the joints' (loop.base.range_margin; negative
    flags joint_limit); None: not compiled in.
    ``ctrl_state``: the controller's state after this step's contact switch (``switched``).
    ``sigma_norm`` = |sigma| of the cascade, NaN for the kinematic plant (which has none: its
    NaN peak is reported as null, "not applicable")."""
    t_contact = jnp.where(switched, t, acc.t_contact)
    ss = in_window(config, t, t_contact)
    xi = norm(tangential_error(contact, out))
    ferr = jnp.abs(contact.f_n - out.f_d)
    eqv = norm(out.e_q[1:])
    w = jnp.where(ss, 1.0, 0.0).astype(xi.dtype)
    lost = ctrl_state.in_contact & (contact.f_n <= 0.0)
    lost_time = acc.lost_time + jnp.where(lost, config.dt, 0.0)
    flags = acc.flags
    flags = jnp.where(ok, flags, flags | NON_FINITE)
    flags = jnp.where(lost_time > config.contact_loss_s, flags | CONTACT_LOST, flags)
    no = jnp.zeros((), bool)
    tau_sat = no if saturated is None else saturated & ok
    rate_sat = no if rate_saturated is None else rate_saturated & ok
    sat = tau_sat | rate_sat
    flags = jnp.where(sat & ss, flags | SATURATED, flags)
    if range_margin is not None:
        flags = jnp.where((range_margin < 0) & ok, flags | JOINT_LIMIT, flags)
    before = ~ctrl_state.in_contact | switched  # before the controller's contact (this step's switch included)
    approach = out.f_n / settings.contact_threshold - 1.0
    c = acc.cost
    dt = jnp.where(t >= config.cost_start, config.dt, 0.0).astype(xi.dtype)
    sep = jnp.maximum(-contact.depth, 0.0)
    cost = CostIntegrals(
        xi2=c.xi2 + dt * xi * xi,
        force_err2=c.force_err2 + dt * ferr * ferr,
        eqv2=c.eqv2 + dt * eqv * eqv,
        effort2=c.effort2 + dt * jnp.sum(out.u * out.u),
        separation2=c.separation2 + jnp.where(ctrl_state.in_contact, dt * sep * sep, 0.0),
        singular=c.singular)
    return Accumulators(
        peak_xi=jnp.where(ss, jnp.maximum(acc.peak_xi, xi), acc.peak_xi),
        sum_xi2=acc.sum_xi2 + w * xi * xi,
        peak_ferr=jnp.where(ss, jnp.maximum(acc.peak_ferr, ferr), acc.peak_ferr),
        sum_ferr2=acc.sum_ferr2 + w * ferr * ferr,
        peak_eqv=jnp.where(ss, jnp.maximum(acc.peak_eqv, eqv), acc.peak_eqv),
        sum_eqv2=acc.sum_eqv2 + w * eqv * eqv,
        n_ss=acc.n_ss + w,
        t_contact=t_contact,
        lost_time=lost_time,
        min_sigma=acc.min_sigma,
        flags=flags,
        # A failed step's sigma and tau are not folded in: the draw keeps its pre-failure peaks.
        peak_sigma=jnp.where(ss & ok, jnp.maximum(acc.peak_sigma, sigma_norm), acc.peak_sigma),
        sum_sigma2=acc.sum_sigma2 + jnp.where(ok, w * sigma_norm * sigma_norm, 0.0),
        peak_tau=(jnp.full((), jnp.nan, xi.dtype) if tau_abs_max is None
                  else jnp.where(ok, jnp.maximum(acc.peak_tau, tau_abs_max), acc.peak_tau)),
        saturated_s=acc.saturated_s + jnp.where(sat, config.dt, 0.0),
        cost=cost,
        torque_saturated_s=acc.torque_saturated_s + jnp.where(tau_sat, config.dt, 0.0),
        rate_saturated_s=acc.rate_saturated_s + jnp.where(rate_sat, config.dt, 0.0),
        min_force_ratio=jnp.where(ctrl_state.in_contact & ok, jnp.minimum(acc.min_force_ratio, contact.f_n / out.f_d),
                                  acc.min_force_ratio),
        peak_approach=jnp.where(before & ok, jnp.maximum(acc.peak_approach, approach), acc.peak_approach),
        peak_load=(acc.peak_load if load is None
                   else jnp.where(ss & ok, jnp.maximum(acc.peak_load, load), acc.peak_load)),
        saturated_window_s=acc.saturated_window_s + jnp.where(sat & ss, config.dt, 0.0),
        min_range=(acc.min_range if range_margin is None
                   else jnp.where(ok, jnp.minimum(acc.min_range, range_margin), acc.min_range)),
        peak_separation=jnp.where(ctrl_state.in_contact & ok, jnp.maximum(acc.peak_separation, sep),
                                  acc.peak_separation),
    )


def in_window(config, t, t_contact):
    """Whether time t is in the steady-state window: after ``metrics.steady_start`` and at least
    ``metrics.settle`` after the controller's first contact (never before contact: a NaN
    t_contact, none yet, compares false)."""
    return (t >= config.steady_start) & (t >= t_contact + config.settle)


def settle_time(t, x, tol=0.02):
    """Time after which x(t) stays within tol (relative) of its final value; x: (T,) or (T, n)."""
    x = x.reshape(x.shape[0], -1)
    outside = jnp.abs(x - x[-1]) > tol * jnp.abs(x[-1])
    idx = jnp.arange(x.shape[0])
    last = jnp.max(jnp.where(outside, idx[:, None], -1), axis=0)  # last index outside, per column
    return t[jnp.clip(last + 1, 0, x.shape[0] - 1)]


class Summary(NamedTuple):
    peak_xi_m: jax.Array
    rms_xi_m: jax.Array
    peak_force_err_N: jax.Array
    rms_force_err_N: jax.Array
    peak_eqv: jax.Array
    rms_eqv: jax.Array
    t_contact_s: jax.Array
    settle_time_s: jax.Array            # max over the estimates
    settle_time_per_param_s: jax.Array  # (n_k + 1,) each kinematic parameter's, then k_s's
    a_hat_final: jax.Array
    k_hat_s_final: jax.Array
    a_true: jax.Array
    k_s_true: jax.Array
    a_hat_rel_err: jax.Array            # (n_k,) (a_hat - a) / a at the end
    k_hat_s_rel_err: jax.Array
    min_sigma_jhat: jax.Array
    lost_contact_s: jax.Array
    peak_separation_m: jax.Array        # the deepest separation while in contact [m] (0: none)
    peak_sigma: jax.Array               # steady-state peak |sigma| [rad/s] (cascade only)
    rms_sigma: jax.Array
    peak_tau_Nm: jax.Array              # peak |tau_i| over the run (cascade only)
    saturated_s: jax.Array              # time at an actuator limit (torque or rate) over the run [s]
    torque_saturated_s: jax.Array       # time with a torque at its rated limit [s] (cascade)
    rate_saturated_s: jax.Array         # time with a joint rate at its rated speed [s]
    steady_window_s: jax.Array          # length of the steady-state window [s] (in_window)
    # The tuning objective's integrals (CostIntegrals, flattened: jaxhybrid.tune.objective).
    cost_xi2: jax.Array
    cost_force_err2: jax.Array
    cost_eqv2: jax.Array
    cost_effort2: jax.Array
    cost_separation2: jax.Array
    cost_singular: jax.Array
    # The failure margins (failure_margins): negative exactly when the draw failed that way.
    margin_any: jax.Array
    margin_non_finite: jax.Array
    margin_singular: jax.Array
    margin_joint_limit: jax.Array
    margin_contact_lost: jax.Array
    margin_no_contact: jax.Array
    margin_too_short: jax.Array
    margin_saturated: jax.Array
    flags: jax.Array


SEPARATION_SCALE = 1e-3  # [m] the contact_lost margin's separation h enters as h / (h + this)
MARGIN_KINDS = ("any",) + tuple(name for _, name in STATUS_KINDS)  # [rare] margin's choices


def failure_margins(config, acc: Accumulators, flags, window) -> dict:
    """{kind: g}: per failure kind a continuous margin, negative exactly when the draw carries
    that kind's flag, and ``any``, their minimum (negative exactly when the status is not ok).
    A draw that went non-finite has every margin -inf (its numbers stopped at the failure).

    - singular: (min sigma_min(J_hat) - sigma_singular) / sigma_singular;
    - joint_limit: the joints' smallest range margin (loop.base.range_margin; inf without ranges);
    - contact_lost: b = (contact_loss_s - time out of contact) / contact_loss_s, which steps by
      delta = dt / contact_loss_s, refined inside a step: + min(f_n / f_d, 1)^+ (the smallest normal
      force after first contact, relative) while nothing was lost; + delta (1 - s) / 2 once
      something was (b >= 0); b - delta s / 2 once too much was (b < 0); s = h / (h + SEPARATION_SCALE)
      in [0, 1), h the deepest separation while in contact. So draws that lose the same whole steps
      are ranked by how far the tool left the surface (subset simulation's levels read the ranking,
      which does not depend on SEPARATION_SCALE), no band reaches the next and the sign is b's;
    - no_contact: (T - t_contact) / T after the controller's contact, else the peak measured
      normal force of the approach relative to the contact threshold, minus 1 (< 0);
    - too_short: (window - required) / min_window, required the flag's min_window - dt / 2;
    - saturated: 1 - the peak actuator load in the window - the time saturated there / the window.

    Each is differentiable where the rollout is, except across the discrete switch (no_contact)
    and the counted times."""
    dtype = acc.min_sigma.dtype
    inf, tiny = jnp.asarray(jnp.inf, dtype), jnp.finfo(dtype).tiny
    dt = config.dt
    bad = (flags & NON_FINITE) != 0
    switched = ~jnp.isnan(acc.t_contact)
    g = {
        "non_finite": jnp.where(bad, -inf, inf),
        "singular": (acc.min_sigma - config.sigma_singular) / config.sigma_singular,
        "joint_limit": acc.min_range,
        "contact_lost": _contact_lost_margin(config, acc),
        "no_contact": jnp.where(switched, (config.horizon - jnp.nan_to_num(acc.t_contact)) / config.horizon,
                                jnp.minimum(acc.peak_approach, -tiny)),
        "too_short": (window - required_window(config)) / max(config.min_window, dt),
        "saturated": 1.0 - acc.peak_load - acc.saturated_window_s / jnp.maximum(window, dt),
    }
    g = {k: jnp.where(bad, -inf, v.astype(dtype)) for k, v in g.items()}
    return {"any": jnp.min(jnp.stack(list(g.values()))), **g}


def _contact_lost_margin(config, acc: Accumulators):
    """The contact_lost margin of :func:`failure_margins`: the counted time out of contact, refined
    inside one step by the smallest force (nothing lost) or the deepest separation (something lost)."""
    allowed = max(config.contact_loss_s, config.dt)
    delta = config.dt / allowed
    b = (config.contact_loss_s - acc.lost_time) / allowed
    h = acc.peak_separation
    s = h / (h + SEPARATION_SCALE)
    kept = jnp.where(acc.lost_time > 0, 0.5 * delta * (1.0 - s), jnp.clip(acc.min_force_ratio, 0.0, 1.0))
    return jnp.where(b >= 0, b + kept, b - 0.5 * delta * s)


def required_window(config) -> float:
    """The steady-state window below which a draw is too_short: min_window less half a step
    (n_ss counts steps, min_window is a time)."""
    return config.min_window - 0.5 * config.dt


def cost_integrals(s: Summary) -> CostIntegrals:
    """The objective's integrals out of a Summary (or a table with the same cost_* names)."""
    return CostIntegrals(*(s[f"cost_{k}"] if isinstance(s, dict) else getattr(s, f"cost_{k}")
                           for k in CostIntegrals._fields))


def summarize(config, acc: Accumulators, final_ode, rec_t, rec_a_hat, rec_k_hat, a_true, k_s_true) -> Summary:
    """Per-draw SPEC §6 metrics from the accumulators, the recorded estimates and the truth
    (the truth is only used here, to score the estimates). A window shorter than
    ``metrics.min_window`` flags ``too_short``."""
    # An empty steady-state window reports NaN, never a perfect 0.
    n = jnp.where(acc.n_ss > 0, acc.n_ss, jnp.nan)
    ss = lambda x: jnp.where(acc.n_ss > 0, x, jnp.nan)
    params = jnp.concatenate([rec_a_hat, rec_k_hat[:, None]], axis=1)
    settle = settle_time(rec_t, params)
    flags = jnp.where(jnp.isnan(acc.t_contact), acc.flags | NO_CONTACT, acc.flags)
    window = acc.n_ss * config.dt
    flags = jnp.where(window < required_window(config), flags | TOO_SHORT, flags)
    k_hat = 1.0 / final_ode.phi_hat
    return Summary(
        peak_xi_m=ss(acc.peak_xi), rms_xi_m=jnp.sqrt(acc.sum_xi2 / n),
        peak_force_err_N=ss(acc.peak_ferr), rms_force_err_N=jnp.sqrt(acc.sum_ferr2 / n),
        peak_eqv=ss(acc.peak_eqv), rms_eqv=jnp.sqrt(acc.sum_eqv2 / n),
        t_contact_s=acc.t_contact, settle_time_s=jnp.max(settle), settle_time_per_param_s=settle,
        a_hat_final=final_ode.a_hat, k_hat_s_final=k_hat, a_true=a_true, k_s_true=k_s_true,
        a_hat_rel_err=(final_ode.a_hat - a_true) / a_true, k_hat_s_rel_err=(k_hat - k_s_true) / k_s_true,
        min_sigma_jhat=acc.min_sigma, lost_contact_s=acc.lost_time, peak_separation_m=acc.peak_separation,
        peak_sigma=ss(acc.peak_sigma), rms_sigma=jnp.sqrt(acc.sum_sigma2 / n), peak_tau_Nm=acc.peak_tau,
        saturated_s=acc.saturated_s, torque_saturated_s=acc.torque_saturated_s,
        rate_saturated_s=acc.rate_saturated_s, steady_window_s=window, flags=flags,
        **{f"margin_{k}": v for k, v in failure_margins(config, acc, flags, window).items()},
        **{f"cost_{k}": v for k, v in acc.cost._asdict().items()})


def status_name(flags: int) -> str:
    flags = int(flags)
    for bit, name in STATUS_KINDS:
        if flags & bit:
            return name
    return "ok"


def summary_to_dict(s: Summary) -> dict:
    """One draw's Summary as plain JSON-ready Python values (metrics.json schema)."""
    d = {}
    for k, v in s._asdict().items():
        if k == "flags":
            continue
        v = np.asarray(v)
        clean = lambda x: None if not np.isfinite(x) else float(x)  # JSON has no NaN
        d[k] = [clean(x) for x in v.ravel()] if v.ndim else clean(v)
    d["status"] = status_name(np.asarray(s.flags))
    return d
