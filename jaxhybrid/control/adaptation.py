"""Adaptive kinematics, eq. (18): a_hat_k_dot = -Gamma_p Y_p(theta, theta_dot)^T e_h."""
from __future__ import annotations

import jax.numpy as jnp

from ..linalg import mtv, mv
from .hybrid import S_P


def decoupled_error(R_bs, e_p):
    """e_h = P_p e_p, Theorem 1's decoupled error (P_p = R_bs S_p R_bs^T)."""
    return mv(R_bs, S_P.astype(e_p.dtype) * mtv(R_bs, e_p))


def kinematic_rate(Gamma_p, Y_p, e_h):
    """Eq. (18) with e_h in place of e_p (V = |e_h|^2 + a_tilde^T Gamma_p^-1 a_tilde)."""
    return -mv(Gamma_p, mtv(Y_p, e_h))
