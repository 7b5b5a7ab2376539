"""Adaptive kinematics, eq. (18): a_hat_k_dot = -Gamma_p Y_p(theta, theta_dot)^T e_h.

The whole law is :func:`kinematic_adaptation`; the regressor Y_p (eqs. 14-17: J_p(theta, a_k)
theta_dot = Y_p(theta, theta_dot) a_k) is the robot's (:func:`jaxhybrid.robot.kinematics.velocity_regressor`).
"""
from __future__ import annotations

import jax.numpy as jnp

from ..robot.linalg import mtv, mv
from .hybrid import S_P


def decoupled_error(R_bs, e_p):
    """e_h = P_p e_p, Theorem 1's decoupled error (P_p = R_bs S_p R_bs^T)."""
    return mv(R_bs, S_P.astype(e_p.dtype) * mtv(R_bs, e_p))


def kinematic_rate(Gamma_p, Y_p, e_h):
    """Eq. (18) with e_h in place of e_p (V = |e_h|^2 + a_tilde^T Gamma_p^-1 a_tilde)."""
    return -mv(Gamma_p, mtv(Y_p, e_h))


def kinematic_adaptation(e_h_feed: str, Gamma_p, Y_p, R_bs, e_p, phi_hat, eps_f, in_contact):
    """Eq. (18), as the closed loop runs it: a_hat_k_dot = -Gamma_p Y_p^T e_h after contact (held
    at zero before, SPEC §4), with e_h = P_p e_p (``"decoupled"``, Theorem 1) or, ``"coupled"``,
    e_h = P_p e_p - phi_hat eps_f n_in."""
    e_h = decoupled_error(R_bs, e_p)
    if e_h_feed == "coupled":
        e_h = e_h - phi_hat * eps_f * R_bs[:, 2]
    return jnp.where(in_contact, kinematic_rate(Gamma_p, Y_p, e_h), 0.0)
