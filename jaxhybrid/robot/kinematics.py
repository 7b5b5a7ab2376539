"""Parameterised forward and differential kinematics of the DH arm (paper §2, SPEC §2).

The kinematic parameter vector a_k = [l1, l2, l3] enters the DH table linearly
(a_2 = l1, d_4 = l2, d_6 = l3), so h(theta, a_k) = Y_h(theta) a_k (Property 2, eq. 3).
The regressors are generated from the parameterised chain, not typed by hand: Y_h by autodiff
of :func:`tool_position` in a_k, Y_p by evaluating J_p(theta, a_k) theta_dot at a_k = e_k (exact,
it is linear; tested against autodiff).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import folding as F

PI = np.pi

# Standard DH, zero joint offsets (SPEC §2). Columns: coefficient of (l1, l2, l3).
DH_D = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 1]], float)
DH_A = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]], float)
DH_ALPHA = np.array([PI / 2, 0.0, -PI / 2, PI / 2, -PI / 2, 0.0])

LINKS_PAPER = np.array([0.2794, 0.2286, 0.0923])  # l1, l2, l3 [m]
THETA0_PAPER = np.array([0.0, PI / 3, -7 * PI / 6, PI, -PI / 3, PI / 2])
N_JOINTS = 6
N_K = 3


class Frames(NamedTuple):
    """Origins o_i and z axes z_i of DH frames 0..6 in the base frame, and R_be."""

    origins: jax.Array  # (7, 3)
    z_axes: jax.Array   # (7, 3)
    R_be: jax.Array     # (3, 3)


def _linear(coef, a_k):
    """coef . a_k with static coefficients (None when structurally zero)."""
    terms = [a_k[k] if c == 1.0 else c * a_k[k] for k, c in enumerate(coef) if c != 0.0]
    return None if not terms else sum(terms[1:], terms[0])


def _static_unit(v):
    v = float(np.round(v, 12))
    return 0.0 if v == 0.0 else v


# (cos alpha_i, sin alpha_i) as static Python floats, exact zeros and units.
ALPHA_CS = tuple((_static_unit(np.cos(a)), _static_unit(np.sin(a))) for a in DH_ALPHA)


def dh_row(i: int, a_k):
    """(d_i, a_i, cos alpha_i, sin alpha_i) of joint i (0-based) with the table's structure kept:
    d_i, a_i are None where structurally zero, cos/sin alpha are static Python floats."""
    return (_linear(DH_D[i], a_k), _linear(DH_A[i], a_k), *ALPHA_CS[i])


class Chain(NamedTuple):
    """The DH chain at theta as scalars (:mod:`jaxhybrid.robot.folding`): per frame 0..6 its axes
    (x, y, z), each a list of 3 scalars, and its origin as the coefficients of a_k
    (``unit_origins[i][k]`` = o_i for a_k = e_k). Frames are linear in a_k (Property 2), so one
    chain serves every link-length vector (the truth, the estimate, the regressor's e_k).

    Scalars rather than stacked arrays because XLA:CPU fuses a stack of the chain into one
    loop per output element and recomputes the chain in each (measured: the scalar form of
    p, R_be, J_hat and Y_p is 9x faster at batch 256, float32).
    """

    axes: list           # [frame][column][row]
    unit_origins: list   # [frame][k][row]
    joint_axes: list     # [joint][column][row]: DH frame i-1 turned by Rz(theta_i) (link body i)


def _trig(theta):
    # cos/sin as ONE materialised array: XLA:CPU otherwise recomputes the trig in every fusion
    # that reads it (measured ~18x more sine/cosine ops than joints).
    flat = jax.lax.optimization_barrier(jnp.concatenate([jnp.cos(theta), jnp.sin(theta)]))
    return [flat[i] for i in range(N_JOINTS)], [flat[N_JOINTS + i] for i in range(N_JOINTS)]


def chain(theta) -> Chain:
    """All DH frames at joint angles theta, A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i),
    with the table's structural zeros and unit factors folded in Python."""
    c, s = _trig(theta)
    x, y, z = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
    O = [[0.0, 0.0, 0.0] for _ in range(N_K)]
    axes, origins, joints = [(x, y, z)], [O], []
    for i in range(N_JOINTS):
        xr = F.vadd(F.vscale(c[i], x), F.vscale(s[i], y))
        y0 = F.vsub(F.vscale(c[i], y), F.vscale(s[i], x))
        joints.append((xr, y0, z))
        O = [F.vadd(F.vadd(O[k], F.vscale(float(DH_D[i, k]), z)), F.vscale(float(DH_A[i, k]), xr))
             for k in range(N_K)]
        ca, sa = ALPHA_CS[i]
        x, y, z = xr, F.vadd(F.vscale(ca, y0), F.vscale(sa, z)), F.vsub(F.vscale(ca, z), F.vscale(sa, y0))
        axes.append((x, y, z))
        origins.append(O)
    return Chain(axes, origins, joints)


def _links(a_k):
    """a_k as a list of scalars (a constant basis vector stays Python floats and folds)."""
    if isinstance(a_k, (list, tuple)):
        return [float(v) if not isinstance(v, jax.Array) else v for v in a_k]
    return [a_k[k] for k in range(N_K)]


def origin(ch: Chain, i: int, a_k):
    """o_i = sum_k a_k o_i(e_k), a list of 3 scalars."""
    a = _links(a_k)
    return [F.total(F.mul(a[k], ch.unit_origins[i][k][m]) for k in range(N_K)) for m in range(3)]


def _array(v, dtype):
    if isinstance(v, (list, tuple)):
        return jnp.stack([_array(w, dtype) for w in v])
    return jnp.asarray(v, dtype)


def rotation(ch: Chain, dtype):
    """R_be (columns: the tool frame's axes in b)."""
    return _array([[col[m] for col in ch.axes[-1]] for m in range(3)], dtype)


def jacobian_p_columns(ch: Chain, a_k):
    """Columns z_j x (o_6 - o_j) of J_p(theta, a_k) (eq. 2), each a list of 3 scalars."""
    p = origin(ch, N_JOINTS, a_k)
    return [F.cross(ch.axes[j][2], F.vsub(p, origin(ch, j, a_k))) for j in range(N_JOINTS)]


def jacobian(ch: Chain, a_k, dtype):
    """J(theta, a_k) = [J_p; J_o] (6, 6) from a chain."""
    Jp = jacobian_p_columns(ch, a_k)
    rows = [[Jp[j][m] for j in range(N_JOINTS)] for m in range(3)]
    rows += [[ch.axes[j][2][m] for j in range(N_JOINTS)] for m in range(3)]
    return _array(rows, dtype)


def velocity_regressor(ch: Chain, theta_dot, dtype):
    """Y_p(theta, theta_dot) (3, 3) from a chain: column k = J_p(theta, e_k) theta_dot, exact
    because J_p is linear in a_k (Property 2, eq. 14)."""
    qd = [theta_dot[j] for j in range(N_JOINTS)]
    cols = []
    for k in range(N_K):
        e_k = [1.0 if m == k else 0.0 for m in range(N_K)]
        Jp = jacobian_p_columns(ch, e_k)
        cols.append([F.total(F.mul(Jp[j][m], qd[j]) for j in range(N_JOINTS)) for m in range(3)])
    return _array([[cols[k][m] for k in range(N_K)] for m in range(3)], dtype)


def frames_of(ch: Chain, a_k, dtype) -> Frames:
    """The stacked DH frames of a chain for link lengths a_k."""
    origins = _array([origin(ch, i, a_k) for i in range(N_JOINTS + 1)], dtype)
    z_axes = _array([ax[2] for ax in ch.axes], dtype)
    return Frames(origins, z_axes, rotation(ch, dtype))


def frames(theta, a_k) -> Frames:
    """All DH frames at joint angles theta for link lengths a_k."""
    return frames_of(chain(theta), a_k, theta.dtype)


def link_frames(theta, a_k):
    """World rotations R (6, 3, 3) and origins o (6, 3) of the MuJoCo bodies link1..link6.

    Body link{i} (1-based) is DH frame i-1 turned by its joint, Rz(theta_i), about the joint
    axis through DH origin i-1 (:mod:`jaxhybrid.robot.mjcf`): these are the frames in which the
    dynamic parameters are constant (SPEC §5) and MuJoCo's ``xmat``/``xpos``.
    """
    ch = chain(theta)
    dt = theta.dtype
    Rs = _array([[[col[m] for col in ch.joint_axes[i]] for m in range(3)] for i in range(N_JOINTS)], dt)
    return Rs, _array([origin(ch, i, a_k) for i in range(N_JOINTS)], dt)


def tool_pose(theta, a_k):
    """(p, R_be): h(theta, a_k) (eq. 1) and the tool rotation, from one chain."""
    ch = chain(theta)
    return _array(origin(ch, N_JOINTS, a_k), theta.dtype), rotation(ch, theta.dtype)


def tool_position(theta, a_k):
    """h(theta, a_k): tool position p in the base frame (eq. 1)."""
    return tool_pose(theta, a_k)[0]


def tool_rotation(theta):
    """R_be(theta); it does not depend on a_k (Remark 1)."""
    return rotation(chain(theta), theta.dtype)


def geometric_jacobian(theta, a_k):
    """J(theta, a_k) = [J_p; J_o] mapping theta_dot to [p_dot; omega] in the base frame (eq. 2)."""
    ch = chain(theta)
    return jacobian(ch, a_k, theta.dtype), frames_of(ch, a_k, theta.dtype)


def Y_h(theta):
    """Forward-kinematics regressor, h(theta, a_k) = Y_h(theta) a_k (eq. 3), by autodiff in a_k."""
    ones = jnp.ones(N_K, theta.dtype)
    return jax.jacfwd(tool_position, argnums=1)(theta, ones)


def Y_p(theta, theta_dot):
    """Velocity regressor, J_p(theta, a_k) theta_dot = Y_p(theta, theta_dot) a_k (eq. 14)."""
    return velocity_regressor(chain(theta), theta_dot, theta.dtype)
