"""Inverse kinematics with the estimated Jacobian, eq. (29)."""
from __future__ import annotations

import jax.numpy as jnp

from ..robot.linalg import cholesky_solve, mtm, mtv


def joint_velocity(J_hat, v_k, damping):
    """u = J_hat^{-1} v_k (damping = 0) or damped least squares
    u = J_hat^T (J_hat J_hat^T + damping^2 I)^{-1} v_k = (J_hat^T J_hat + damping^2 I)^{-1} J_hat^T v_k.

    Both go through one unrolled Cholesky of the 6x6 normal matrix.
    """
    A = mtm(J_hat, J_hat) + (damping * damping) * jnp.eye(J_hat.shape[1], dtype=J_hat.dtype)
    u, _ = cholesky_solve(A, mtv(J_hat, v_k))
    return u
