"""The adaptive dynamic controller of paper §5: regressors (37), (38), control law (42) and the
adaptation laws (43), (44), with the signs of SPEC §5.

Parameters. a_d stacks 11 numbers per moving body, base to tool (11 n; N_D = 66 for six joints)::

    (m, m c_x, m c_y, m c_z, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz, armature)

c is the centre of mass and I the inertia about the BODY ORIGIN, both in the body frame (the
MuJoCo body, where they are constant; its welded parts lumped: jaxhybrid.plants.arm.parameters_of).
The first ten are the standard inertial parameters, in which the rigid-body dynamics are
linear; the eleventh is the joint's rotor inertia, which adds to M's diagonal, so that Y_d a_d
is MuJoCo's inverse dynamics exactly and the true a_d is a point of the model class.

Regressor. Y_d(theta, theta_dot, theta_r_dot, theta_r_ddot) a_d = M theta_r_ddot +
C(theta, theta_dot) theta_r_dot + G(theta) with the Christoffel C (M_dot - 2C skew), built from a
parameter-linear recursive Newton-Euler pass. RNEA(v, A; a0) = M A + c(v) + G(a0) with c(v) =
C(theta, v) v quadratic in v and G linear in the base acceleration a0 = -gravity, so by
polarization of the symmetric Coriolis form B(x, y) = C(theta, x) y,

    Y_d a = 1/4 [RNEA(qd + qd_r, 2 qdd_r; -2 g) - RNEA(qd - qd_r, -2 qdd_r; +2 g)].

Each body's wrench about its origin is linear in its ten parameters through its motion
(a, omega_dot and the products omega omega^T), so the two forward passes are combined per body
into one 6x10 map Phi_b, which is projected once onto the joints through the body Jacobian:
Y_d[i, block b] = J_b[:, i]^T Phi_b for joints i <= b. The passes run on the folded chain of
:func:`jaxhybrid.robot.kinematics.chain` (the arm's static structure: the paper's alpha in
{0, +-pi/2}, its sparse link offsets), on Python lists of scalars where a structural zero is a
Python 0.0 that is dropped before XLA sees it (XLA cannot fold 0 * x). Under ``vmap`` each
scalar is one contiguous (batch,) array. The per-body results of the passes are materialised
(:func:`_materialise`) before the ~200 small projections, each of which XLA:CPU would
otherwise recompute them in.

The geometry uses the caller's kinematic parameters a_k (the controller's estimate): this
module only knows the controller's own model and never imports :mod:`jaxhybrid.plants`.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..robot.kinematics import N_JOINTS, geometric_jacobian
from ..robot.folding import add as _add, cross as _cross, dot as _dot, mul as _mul, neg as _neg, sub as _sub
from ..robot.folding import total, vadd as _vadd
from ..robot.linalg import mtv, mv, parts
from ..robot.mjcf import GRAVITY

__all__ = [
    "N_BODY", "N_D", "PARAMETER_NAMES", "body_parameters", "slotine_li_regressor", "static_regressor",
    "static_offset", "torque", "dynamic_rate", "static_rate",
]

N_BODY = 11  # parameters per body
N_D = N_BODY * N_JOINTS  # a_d of a six-joint arm (11 n in general)
PARAMETER_NAMES = ("m", "mc_x", "mc_y", "mc_z", "I_xx", "I_xy", "I_xz", "I_yy", "I_yz", "I_zz",
                   "armature")
GRAVITY_VECTOR = (0.0, 0.0, -GRAVITY)


# --------------------------------------------------------------------------------------------
# parameters (numpy: model building, not traced)


def body_parameters(mass, com, inertia_com) -> np.ndarray:
    """(10,) standard inertial parameters of one body from its mass, COM c (3,) and inertia
    about the COM (3, 3), both in the body frame: (m, m c, I_o) with the inertia moved to the
    body origin, I_o = I_com + m (|c|^2 1 - c c^T) (parallel axes)."""
    m = float(mass)
    c = np.asarray(com, float).reshape(3)
    I = np.asarray(inertia_com, float).reshape(3, 3)
    I_o = I + m * (c @ c * np.eye(3) - np.outer(c, c))
    return np.array([m, *(m * c), I_o[0, 0], I_o[0, 1], I_o[0, 2], I_o[1, 1], I_o[1, 2],
                     I_o[2, 2]])


# --------------------------------------------------------------------------------------------
# scalar algebra with structural zeros: a scalar is a Python float (static) or a 0-d array


def _quarter_diff(a, b):
    """(a - b) / 4, the polarization of the two passes."""
    return _mul(_sub(a, b), 0.25)


def _constant_vector(x):
    """A constant (3,) vector (numpy, tuple, list of numbers) as Python floats, else None."""
    if isinstance(x, (np.ndarray, tuple, list)) and not any(isinstance(v, jax.Array) for v in x):
        return [float(v) for v in np.asarray(x, float).reshape(3)]
    return None


def _materialise(tree):
    """Materialise the traced scalars of a nested list: one optimization_barrier on them
    stacked into ONE array, read back element by element. Without it XLA:CPU fuses the long
    chains behind these values into each of their many consumers and recomputes them there
    (measured: 16x the unique arithmetic); a barrier on a list of scalars, or a stack alone,
    does not stop that, a barrier on one stacked array does."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    traced = [i for i, v in enumerate(leaves) if not isinstance(v, float)]
    held = parts(jax.lax.optimization_barrier(jnp.stack([leaves[i] for i in traced])))
    for k, i in enumerate(traced):
        leaves[i] = held[k]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _to_array(rows, dtype):
    return jnp.stack([jnp.stack([jnp.asarray(v, dtype) for v in row]) for row in rows])


# --------------------------------------------------------------------------------------------
# the dynamic regressor (37)


def _wrench_map(acc, wd, P):
    """Phi_b as (a, K, N): the wrench (f; n) about the body origin, in body coordinates, is

        f = m a + K (m c),   n = -[a]x (m c) + N (I_xx, I_xy, I_xz, I_yy, I_yz, I_zz),

    from f = m a + omega_dot x mc + omega x (omega x mc), n = I_o omega_dot + omega x (I_o omega)
    + mc x a. It is linear in (a, omega_dot, P = omega omega^T): K = [omega_dot]x + P - tr(P) 1
    and N = L(omega_dot) + [omega]x L(omega) with I_o v = L(v) (I_xx, ..., I_zz).
    """
    P00, P01, P02, P11, P12, P22 = P
    K = [[_neg(_add(P11, P22)), _sub(P01, wd[2]), _add(P02, wd[1])],
         [_add(P01, wd[2]), _neg(_add(P00, P22)), _sub(P12, wd[0])],
         [_sub(P02, wd[1]), _add(P12, wd[0]), _neg(_add(P00, P11))]]
    N = [[wd[0], _sub(wd[1], P02), _add(wd[2], P01), _neg(P12), _sub(P11, P22), P12],
         [P02, _add(wd[0], P12), _sub(P22, P00), wd[1], _sub(wd[2], P01), _neg(P02)],
         [_neg(P01), _sub(P00, P11), _sub(wd[0], P12), P01, _add(wd[1], P02), wd[2]]]
    return acc, K, N


def _project(lin, ang, Phi):
    """J_b[:, i]^T Phi_b: joint i's row of body b's ten inertial columns."""
    acc, K, N = Phi
    y_m = _dot(lin, acc)
    a_x_g = _cross(acc, ang)  # (-[a]x)^T ang
    y_mc = [_add(_dot(lin, [K[r][j] for r in range(3)]), a_x_g[j]) for j in range(3)]
    y_I = [_dot(ang, [N[r][k] for r in range(3)]) for k in range(6)]
    return [y_m, *y_mc, *y_I]


def _assemble(plus, minus, jacobians, theta_r_ddot, n, dtype):
    """Y_d from the two Newton-Euler passes (polarization: per body the motion moments of
    1/4 [pass(+) - pass(-)]), each body's 6x10 wrench map projected through its Jacobian
    ``jacobians()[b][i]`` onto joints i <= b, and the armature columns theta_r_ddot[b]."""
    moments = []
    for (ap, wdp, wp), (am, wdm, wm) in zip(plus, minus):
        acc = [_quarter_diff(x, y) for x, y in zip(ap, am)]
        wd = [_quarter_diff(x, y) for x, y in zip(wdp, wdm)]
        P = [_quarter_diff(_mul(wp[i], wp[j]), _mul(wm[i], wm[j]))
             for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
        moments.append((acc, wd, P))
    moments, J = _materialise((moments, jacobians()))
    qdd_r = parts(theta_r_ddot)
    rows = [[] for _ in range(n)]
    for b, (acc, wd, P) in enumerate(moments):
        Phi = _wrench_map(acc, wd, P)
        for i in range(n):
            if i > b:
                rows[i] += [0.0] * N_BODY
            else:
                rows[i] += _project(*J[b][i], Phi) + [qdd_r[b] if i == b else 0.0]
    return _to_array(rows, dtype)


class _Joint(NamedTuple):
    """Moving body b in the previous moving body (the base for b = 0), static: the columns of the
    fixed rotation R_f of the links from there to b's hinge (None: the identity; welded bodies
    composed), the hinge's anchor in the previous body's coordinates (a
    :class:`~jaxhybrid.robot.kinematics.Point`: constants and a_k), and the hinge's unit axis z
    and anchor in body b's frame."""

    frame: list | None
    anchor_in_parent: object
    axis: tuple
    anchor: tuple


def _joints(robot) -> list:
    """Per moving body its :class:`_Joint`, folded from the model's links (the same walk as
    :func:`jaxhybrid.robot.kinematics.chain`, restarted in each moving body's own frame)."""
    from ..robot import kinematics as K
    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    out, axes, P = [], eye, K.Point([0.0] * 3, [[0.0] * 3 for _ in range(robot.n_k)])
    for link in robot.links:
        P = K._translate(P, axes, link)
        if link.rotation is not None:
            axes = K._turn(axes, link.rotation)
        if link.joint is None:
            continue
        A = K._shift(P, [total(_mul(link.anchor[r], axes[r][m]) for r in range(3)) for m in range(3)])
        out.append(_Joint(None if axes == eye else axes, A, tuple(link.axis), tuple(link.anchor)))
        axes, P = eye, K.Point([0.0] * 3, [[0.0] * 3 for _ in range(robot.n_k)])
    return out


def _unturn(axis, c, s, v):
    """H^T v for the hinge rotation H by the angle (cos c, sin s) about the unit ``axis``: the
    Rz/Rx/Ry patterns for a coordinate axis (the paper's DH chain), else Rodrigues'
    H^T v = c v + s (v x a) + (1 - c) (a . v) a."""
    for k in range(3):
        if abs(axis[k]) == 1.0:  # a unit axis: the others are zero
            s = s if axis[k] > 0 else _neg(s)
            i, j = (k + 1) % 3, (k + 2) % 3
            out = [0.0] * 3
            out[i] = _add(_mul(c, v[i]), _mul(s, v[j]))
            out[j] = _sub(_mul(c, v[j]), _mul(s, v[i]))
            out[k] = v[k]
            return out
    a = [float(x) for x in axis]
    along = _mul(_sub(1.0, c), _dot(a, v))
    return _vadd(_vadd([_mul(c, x) for x in v], [_mul(s, x) for x in _cross(v, a)]),
                 [_mul(along, x) for x in a])


class _Geometry:
    """The body-to-body transforms of the arm at theta for the controller's a_k, and gravity:
    body b's coordinates from the previous body's are H_b^T R_f^T v, and b's hinge sits at the
    anchor r_b in the previous body."""

    def __init__(self, robot, theta, a_k, gravity, dtype):
        from ..robot import kinematics as K
        n = robot.n
        # cos/sin as ONE materialised array (XLA:CPU otherwise recomputes the trig in every
        # fusion that uses it; measured 4x on the regressor at batch 1024). A traced gravity
        # joins that array: read from there it costs nothing, while an unbatched one broadcast
        # into every fusion under vmap cost 30 % (measured).
        g = _constant_vector(gravity)
        held = [jnp.cos(theta).astype(dtype), jnp.sin(theta).astype(dtype)]
        if g is None:
            held.append(jnp.asarray(gravity, dtype).reshape(3))
        flat = parts(jax.lax.optimization_barrier(jnp.concatenate(held)))
        self.c, self.s = flat[:n], flat[n:2 * n]
        self.gravity = g if g is not None else flat[2 * n:]
        self.joints = _joints(robot)
        a = K._params(a_k, robot.n_k)
        self.r = [K.point(jt.anchor_in_parent, a) for jt in self.joints]

    def to_body(self, b, v):
        """The previous body's coordinates (the base's for b = 0) -> body b's: H_b^T R_f^T v."""
        jt = self.joints[b]
        u = v if jt.frame is None else [_dot(col, v) for col in jt.frame]
        return _unturn(jt.axis, self.c[b], self.s[b], u)


def _shifted(acc, wd, w, r):
    """The acceleration at the point r of a body whose origin accelerates with acc."""
    return _vadd(acc, _vadd(_cross(wd, r), _cross(w, _cross(w, r))))


def _motion(geo: _Geometry, v, A, a0):
    """Forward Newton-Euler pass in body coordinates: per body (a, omega_dot, omega), a the
    acceleration of the body origin including the base acceleration a0 (world = the base: at
    rest). Each step moves to the hinge's anchor on the previous body, turns into the body and
    moves back by the anchor (a structural zero for an anchor at the origin)."""
    w, wd, acc = [0.0] * 3, [0.0] * 3, list(a0)
    out = []
    for b, jt in enumerate(geo.joints):
        u = geo.to_body(b, _shifted(acc, wd, w, geo.r[b]))
        w_in, wd_in = geo.to_body(b, w), geo.to_body(b, wd)
        zq = [_mul(v[b], z) for z in jt.axis]
        w = _vadd(w_in, zq)
        wd = _vadd(_vadd(wd_in, _cross(w_in, zq)), [_mul(A[b], z) for z in jt.axis])
        acc = _shifted(u, wd, w, [_neg(x) for x in jt.anchor])
        out.append((acc, wd, w))
    return out


def _body_jacobians(geo: _Geometry):
    """J_b[i] = (linear, angular) velocity of body b's origin per unit rate of joint i <= b, in
    body b coordinates: [R_b^T (z_i x (o_b - o_i)); R_b^T z_i], recursively from body b-1's
    (moved to b's anchor, turned, moved to b's origin)."""
    J = []
    for b, jt in enumerate(geo.joints):
        back = [_neg(x) for x in jt.anchor]
        rows = []
        for lin, ang in (J[-1] if J else []):
            lin, ang = geo.to_body(b, _vadd(lin, _cross(ang, geo.r[b]))), geo.to_body(b, ang)
            rows.append((_vadd(lin, _cross(ang, back)), ang))
        z = [float(x) for x in jt.axis]
        rows.append((_cross(z, back), z))
        J.append(rows)
    return J


def slotine_li_regressor(robot, theta, theta_dot, theta_r_dot, theta_r_ddot, a_k, gravity=GRAVITY_VECTOR):
    """Slotine-Li dynamic regressor Y_d (n, 11 n) of eq. (37)/(42) for the arm ``robot``
    (:class:`jaxhybrid.robot.model.Robot`):

        Y_d a_d = M(theta) theta_r_ddot + C(theta, theta_dot) theta_r_dot + G(theta),

    C the Christoffel matrix (M_dot - 2C skew, the property the passivity proof of (42)-(44)
    needs), per moving body its ten lumped inertial parameters about its origin in its frame and
    the joint's armature (jaxhybrid.plants.arm.parameters_of), for the kinematic parameters a_k
    (the controller's estimate) and world gravity ``gravity`` (3,) (a constant folds its zeros;
    an array is traced). The method of the module docstring, body to body in body coordinates
    (:class:`_Geometry`): joint axes anywhere, anchors off the body origin, welded bodies
    composed; for the paper's arm the steps are its DH table's Rz Rx with the twists folded."""
    dtype = jnp.result_type(theta, theta_dot, theta_r_dot, theta_r_ddot, a_k)
    geo = _Geometry(robot, theta, a_k, gravity, dtype)
    g = geo.gravity
    split = parts
    plus = _motion(geo, split(theta_dot + theta_r_dot), split(2.0 * theta_r_ddot),
                   [_mul(gi, -2.0) for gi in g])
    minus = _motion(geo, split(theta_dot - theta_r_dot), split(-2.0 * theta_r_ddot),
                    [_mul(gi, 2.0) for gi in g])
    return _assemble(plus, minus, lambda: _body_jacobians(geo), theta_r_ddot, robot.n, dtype)


# --------------------------------------------------------------------------------------------
# static regressor (38), control law (42), adaptation (43)-(44)


def static_regressor(theta, f, robot, a_k=None):
    """Y_s (n, n_k) with J_p(theta, a_k)^T f = Y_s(theta, f) a_k + J_c^T f (eq. 38, Property 4;
    J_c = 0 when every offset is a parameter, as for the paper's arm: :func:`static_offset`).

    f (3,) is the force the tool exerts on the environment (the plant has M qdd + ... =
    tau - J_p^T f), so Y_s a_hat_k in (42) compensates it. Forward-mode autodiff in a_k, like
    :func:`jaxhybrid.robot.kinematics.Y_p`: J_p is affine in a_k, so the point ``a_k`` (default ones)
    does not change the result, and the rotations' tangents are symbolic zeros.
    """
    a0 = jnp.ones(robot.n_k, theta.dtype) if a_k is None else a_k
    return jax.jacfwd(lambda a: mtv(geometric_jacobian(robot, theta, a)[0][:3], f))(a0)


def static_offset(robot, theta, f):
    """J_c(theta)^T f (n,), the part of J_p^T f no kinematic parameter carries (constant
    offsets and joint anchors), or None where the model has none (then it folds away)."""
    from ..robot import kinematics as K
    ch = K.chain(robot, theta)
    cols = K.jacobian_p_columns(ch, [0.0] * robot.n_k)
    if all(isinstance(v, float) and v == 0.0 for col in cols for v in col):
        return None
    return jnp.stack([jnp.asarray(total(_mul(col[m], f[m]) for m in range(3)), f.dtype) for col in cols])


def torque(Y_d, a_hat_d, K_d, sigma, Y_s, a_hat_k, offset=None):
    """Eq. (42) with u_2 = 0: tau = Y_d a_hat_d - K_d sigma + Y_s a_hat_k (+ J_c^T f, the
    ``offset`` of :func:`static_offset`; K_d (n,) diagonal)."""
    # A batched dot: 4x faster than an unrolled sum over the 66 strided columns (measured).
    tau = Y_d @ a_hat_d - K_d * sigma + mv(Y_s, a_hat_k)
    return tau if offset is None else tau + offset


def dynamic_rate(Gamma_d, Y_d, sigma):
    """Eq. (44): a_hat_d_dot = -Gamma_d Y_d^T sigma (Gamma_d (66,) diagonal)."""
    return -Gamma_d * mtv(Y_d, sigma)


def static_rate(Gamma_k, Y_s, sigma):
    """The term of eq. (43) that the cascade adds to (18): -Gamma_k Y_s^T sigma (Gamma_k (n_k, n_k))."""
    return -mv(Gamma_k, mtv(Y_s, sigma))
