"""Hybrid law: classical (19)–(20) and with the orientation-dependent terms (30)–(32).

Written in the base frame (SPEC §4.3) with R_bs = [t1, t2, n_in], S_f = diag(0,0,1).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..robot.linalg import entries, parts

S_P = np.array([1.0, 1.0, 0.0])  # numpy: no JAX backend at import time
S_F = np.array([0.0, 0.0, 1.0])


def hybrid_velocity(R_bs, omega_s, v_p, v_f, e_p, e_f, phi_hat, orientation_terms):
    """v_h = P_p v_p + P_f (v_f n_in) + g (c_p + c_f): eq. (30)-(32) with g = ``orientation_terms``
    = 1, the classical hybrid law (19)-(20) with g = 0. g is a traced number (a controller
    setting), not a Python switch, so both laws are one compiled program; x - 1 * y and
    x - 0 * y are x - y and x exactly in floating point (y finite), so either law's arithmetic
    is the one it had as a switch.

    c_p = -R_bs S_p Q(omega_s) R_bs^T e_p cancels the frame's rotation in
    xi = S_p R_bs^T e_p, so xi_dot = -K_p xi with exact kinematics and geometry.
    c_f = -R_bs S_f Q(omega_s) R_bs^T (phi_hat e_f) is the same term for the
    force-error vector e_f = f_m n_in - f (reference minus actual, like e_p),
    scaled to a position by the compliance phi_hat. omega_s is the frame's body
    rate (R_bs_dot = R_bs Q(omega_s)).

    The sum is written over the scalar entries (R_bs's, one unstack each for the vectors) and
    stacked once: v_h = sum_j R_bs[:, j] w_j with w = (a_0 - x_0, a_1 - x_1, v_f - y), where
    a = R_bs^T v_p, x = omega_s x (R_bs^T e_p), y = (omega_s x (R_bs^T phi_hat e_f))_3. The
    matrix-vector helpers unstacked their inputs and stacked their outputs at every product, and
    their transposes were ~60 stack kernels per step in the tuner's backward pass
    (docs/performance.md)."""
    R = entries(R_bs)
    Rt = lambda v: [R[0][j] * v[0] + R[1][j] * v[1] + R[2][j] * v[2] for j in range(3)]  # R_bs^T v
    a = Rt(parts(v_p))
    g = orientation_terms
    om = parts(omega_s)
    b = Rt(parts(e_p))
    d = Rt(parts(phi_hat * e_f))
    w = [a[0] - g * (om[1] * b[2] - om[2] * b[1]),  # S_p (omega_s x b): its first two entries
         a[1] - g * (om[2] * b[0] - om[0] * b[2]),
         v_f - g * (om[0] * d[1] - om[1] * d[0])]   # S_f (omega_s x d): its third
    return jnp.stack([R[i][0] * w[0] + R[i][1] * w[1] + R[i][2] * w[2] for i in range(3)])
