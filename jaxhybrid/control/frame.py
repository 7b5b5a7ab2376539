"""Constraint-frame estimators R_hat_bs (SPEC §4.5).

(b) ``nominal``: from the nominal surface (cylinder, sphere or plane) at the measured tool position.
(a) ``force``: from the measured force with friction removed along the velocity,
    low-pass filtered (second order by default, bandwidth ~1/tau_n; or first order) and held
    while the tool is slow (speed gate), since the velocity direction is undefined at rest.
Both return (R_bs, omega_s) with omega_s the frame's body rate,
R_bs_dot = R_bs Q(omega_s), obtained by forward-mode autodiff of R_bs(.) along the
measured rate of its argument (analytic, no differencing). The frame is differentiated over
scalar components (the argument's three, the columns' nine), so neither pass stacks and
unstacks it between the steps (docs/performance.md).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ..robot import folding
from ..robot.linalg import dot, normalize, normalize_parts, parts
from ..surface import Surface, constraint_frame_parts, inward_normal_parts


def _frame_and_rate(cols_of, x, x_dot):
    """R = [c_0, c_1, c_2] = cols_of(x) and omega = vee(R^T R_dot), R_dot its derivative along
    x_dot: (R^T R_dot)_ij = c_i . c_j', so omega = 1/2 (c_2.c_1' - c_1.c_2', c_0.c_2' - c_2.c_0',
    c_1.c_0' - c_0.c_1')."""
    cols, d = jax.jvp(lambda *xs: cols_of(list(xs)), tuple(parts(x)), tuple(parts(x_dot)))
    S = lambda i, j: folding.dot(cols[i], d[j])
    omega = 0.5 * jnp.stack([S(2, 1) - S(1, 2), S(0, 2) - S(2, 0), S(1, 0) - S(0, 1)])
    return jnp.stack([jnp.stack(c) for c in cols], axis=1), omega


def nominal_frame(s: Surface, p, p_dot):
    """Estimator (b): the nominal surface frame at p, and its rate along p_dot."""
    hint = parts(s.hint)
    return _frame_and_rate(lambda q: constraint_frame_parts(inward_normal_parts(s, q), hint), p, p_dot)


NORMAL_FILTERS = ("second_order", "first_order")


def force_normal_rate(n_f, n_r, f, p_dot, tau_n, gate_speed, min_force, order: str = "second_order"):
    """Filter rates (n_f_dot, n_r_dot) of estimator (a): the raw normal n_raw ∝ (I - t t^T) f with
    friction removed along t = p_dot / |p_dot| (the lagged measured velocity, tangent to the TRUE
    surface while the tool slides on it), low-pass filtered.

    ``second_order`` (default): critically damped, n_f'' = (w (n_raw - n_f) - 2 tau n_r) / tau^2
    with n_r = n_f' a state and tau = tau_n / sqrt(2) (its -3 dB bandwidth, 0.91 / tau_n, is
    within 10 % of the first-order filter's 1 / tau_n). The frame's rate omega_s comes from the
    state n_r, a low-pass of n_raw, not from n_raw itself.
    ``first_order`` (SPEC §4.5 as stated): n_f' = w (n_raw - n_f) / tau_n; n_r stays 0. Its
    derivative, and so omega_s and the commanded angular velocity, carries every sample-to-sample
    jump of n_raw: under friction this closes a fast loop (velocity direction -> n_raw -> omega_s
    -> tool rotation -> velocity through the J_hat error) that whirls at ~70 Hz near the path's
    turning points (docs/design.md, "The force-based estimator under friction").

    w = 1 while |p_dot| > gate_speed and |f| > min_force, else 0: held (the velocity direction
    is undefined at rest); the second-order filter's rate then decays with tau / 2.
    """
    speed = jnp.sqrt(dot(p_dot, p_dot) + 1e-18)
    t = p_dot / speed
    n_raw = normalize(f - dot(f, t) * t)
    active = (speed > gate_speed) & (jnp.sqrt(dot(f, f)) > min_force)
    if order == "first_order":
        return jnp.where(active, (n_raw - n_f) / tau_n, 0.0), jnp.zeros_like(n_r)
    tau = tau_n * (1.0 / math.sqrt(2.0))
    w = jnp.where(active, 1.0, 0.0).astype(n_f.dtype)
    return n_r, (w * (n_raw - n_f) - 2.0 * tau * n_r) / (tau * tau)


def force_frame(n_f, n_f_dot, axis_hint):
    """Estimator (a): frame about the re-normalised filter state, and its rate."""
    hint = parts(axis_hint)
    return _frame_and_rate(lambda n: constraint_frame_parts(normalize_parts(n), hint), n_f, n_f_dot)
