"""Hybrid law: classical (19)–(20) and with the orientation-dependent terms (30)–(32).

Written in the base frame (SPEC §4.3) with R_bs = [t1, t2, n_in], S_f = diag(0,0,1).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..robot.linalg import cross, mtv, mv

S_P = np.array([1.0, 1.0, 0.0])  # numpy: no JAX backend at import time
S_F = np.array([0.0, 0.0, 1.0])


def hybrid_velocity(R_bs, omega_s, v_p, v_f, e_p, e_f, phi_hat, orientation_terms: bool):
    """v_h = P_p v_p + P_f (v_f n_in) + c_p + c_f.

    c_p = -R_bs S_p Q(omega_s) R_bs^T e_p cancels the frame's rotation in
    xi = S_p R_bs^T e_p, so xi_dot = -K_p xi with exact kinematics and geometry.
    c_f = -R_bs S_f Q(omega_s) R_bs^T (phi_hat e_f) is the same term for the
    force-error vector e_f = f_m n_in - f (reference minus actual, like e_p),
    scaled to a position by the compliance phi_hat. omega_s is the frame's body
    rate (R_bs_dot = R_bs Q(omega_s)).
    """
    Sp, Sf = S_P.astype(v_p.dtype), S_F.astype(v_p.dtype)
    v_h = mv(R_bs, Sp * mtv(R_bs, v_p)) + v_f * R_bs[:, 2]
    if orientation_terms:
        c_p = -mv(R_bs, Sp * cross(omega_s, mtv(R_bs, e_p)))
        c_f = -mv(R_bs, Sf * cross(omega_s, mtv(R_bs, phi_hat * e_f)))
        v_h = v_h + c_p + c_f
    return v_h
