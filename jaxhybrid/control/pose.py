"""Pose control: position law (9) and quaternion orientation law (10)."""
from __future__ import annotations


from ..robot.linalg import mtm, mtv, quat_from_rot


def position_law(K_p, p_d, p_d_dot, p):
    """Eq. (9): v_p = p_d_dot + K_p e_p with e_p = p_d - p (K_p diagonal, base frame)."""
    e_p = p_d - p
    return p_d_dot + K_p * e_p, e_p


def orientation_error(R_be, R_d):
    """e_q = q^{-1} (x) q_d, the quaternion of R_q = R_be^T R_d (tool frame), e_qs >= 0."""
    return quat_from_rot(mtm(R_be, R_d))


def orientation_law(K_o, R_be, R_d, omega_d):
    """Eq. (10): v_o = omega_d^e + K_o e_qv in the tool frame.

    omega_d is the desired angular velocity in the base frame; with the tool's body
    rate equal to v_o the error obeys d/dt e_qv = -1/2 e_qs K_o e_qv.
    """
    e_q = orientation_error(R_be, R_d)
    return mtv(R_be, omega_d) + K_o * e_q[1:], e_q
