"""Inverse kinematics with the estimated Jacobian, eq. (29), for 6 joints and for redundant
arms (n > 6: the minimum-norm solution plus a null-space posture term)."""
from __future__ import annotations

import jax.numpy as jnp

from ..robot.linalg import mm, mtm, mtv, mv, spd_solve


def joint_velocity(J_hat, v_k, damping):
    """u = J_hat^{-1} v_k (damping = 0) or damped least squares
    u = J_hat^T (J_hat J_hat^T + damping^2 I)^{-1} v_k = (J_hat^T J_hat + damping^2 I)^{-1} J_hat^T v_k.

    Both go through one unrolled Cholesky of the 6x6 normal matrix.
    """
    d2 = damping * damping
    A = mtm(J_hat, J_hat) + d2 * jnp.eye(J_hat.shape[1], dtype=J_hat.dtype)
    return spd_solve(A, mtv(J_hat, v_k), lambda x: mtv(J_hat, mv(J_hat, x)) + d2 * x)


def redundant_joint_velocity(J_hat, v_k, damping, z):
    """u = J_hat^+ v_k + (I - J_hat^+ J_hat) z for a 6 x n J_hat with n > 6 (eq. 29 extended):
    J_hat^+ = J_hat^T (J_hat J_hat^T + damping^2 I)^{-1} (the right pseudo-inverse, damped for
    ik = "dls"), z the posture term k_0 (theta_rest - theta). With damping 0, J_hat (I - J_hat^+
    J_hat) = 0: the posture term moves only the self-motion and J_hat u = v_k as for n = 6
    (tests/test_robots.py, by a jvp); the passivity argument of Theorem 1 reads theta_dot only
    through J_p(a_k) theta_dot - J_p(a_hat_k) theta_dot = -Y_p a_tilde_k, which holds for any u."""
    d2 = damping * damping
    A = mm(J_hat, J_hat.T) + d2 * jnp.eye(J_hat.shape[0], dtype=J_hat.dtype)
    w = spd_solve(A, v_k - mv(J_hat, z), lambda x: mv(J_hat, mtv(J_hat, x)) + d2 * x)
    return mtv(J_hat, w) + z
