"""Constraint-frame estimators R_hat_bs (SPEC §4.5).

(b) ``nominal``: from the nominal cylinder at the measured tool position.
(a) ``force``: from the measured force with friction removed along the velocity,
    low-pass filtered (first order, tau_n) and held while the tool is slow
    (speed gate), since the velocity direction is undefined at rest.
Both return (R_bs, omega_s) with omega_s the frame's body rate,
R_bs_dot = R_bs Q(omega_s), obtained by forward-mode autodiff of R_bs(.) along the
measured rate of its argument (analytic, no differencing).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ..robot.linalg import dot, mtm, normalize, vee
from ..surface import Cylinder, constraint_frame, inward_normal


def _frame_and_rate(R_of, x, x_dot):
    R, R_dot = jax.jvp(R_of, (x,), (x_dot,))
    return R, vee(mtm(R, R_dot))


def nominal_frame(cyl: Cylinder, p, p_dot):
    """Estimator (b): the nominal surface frame at p, and its rate along p_dot."""
    return _frame_and_rate(lambda q: constraint_frame(inward_normal(cyl, q), cyl.axis), p, p_dot)


def force_normal_rate(n_f, f, p_dot, tau_n, gate_speed, min_force):
    """Filter rate of estimator (a): n_f_dot = (n_raw - n_f)/tau_n, n_raw ∝ (I - t t^T) f.

    Held (zero rate) while |p_dot| < gate_speed or |f| < min_force.
    """
    speed = jnp.sqrt(dot(p_dot, p_dot) + 1e-18)
    t = p_dot / speed
    n_raw = normalize(f - dot(f, t) * t)
    active = (speed > gate_speed) & (jnp.sqrt(dot(f, f)) > min_force)
    return jnp.where(active, (n_raw - n_f) / tau_n, 0.0)


def force_frame(n_f, n_f_dot, axis_hint):
    """Estimator (a): frame about the re-normalised filter state, and its rate."""
    return _frame_and_rate(lambda n: constraint_frame(normalize(n), axis_hint), n_f, n_f_dot)
