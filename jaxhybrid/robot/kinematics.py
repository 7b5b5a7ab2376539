"""Forward and differential kinematics of any serial hinge arm (paper §2), on a static
:class:`~jaxhybrid.robot.model.Robot` read from MJCF.

The kinematic parameter vector a_k (the chain's translational offsets, :mod:`jaxhybrid.robot.model`)
enters linearly, h(theta, a_k) = Y_h(theta) a_k + h_c(theta) (Property 2, eq. 3; h_c = 0 when
every offset is adapted, as for the paper's arm with a_k = [l1, l2, l3]). The chain is built
once per theta as scalars with the model's structural zeros and units folded in Python
(:mod:`jaxhybrid.robot.folding`), each point as the coefficients of a_k: Y_h reads them off,
Y_p evaluates J_p(theta, e_k) theta_dot (exact, J_p is linear in a_k; tested against autodiff).

The paper's DH table (SPEC §2) stays here for the generator of its MJCF (:mod:`jaxhybrid.robot.mjcf`,
which wrote the shipped ``robot/models/paper.xml``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import folding
from .linalg import parts

PI = np.pi

# Standard DH, zero joint offsets (SPEC §2). Columns: coefficient of (l1, l2, l3).
DH_D = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 1]], float)
DH_A = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]], float)
DH_ALPHA = np.array([PI / 2, 0.0, -PI / 2, PI / 2, -PI / 2, 0.0])

LINKS_PAPER = np.array([0.2794, 0.2286, 0.0923])  # l1, l2, l3 [m]
THETA0_PAPER = np.array([0.0, PI / 3, -7 * PI / 6, PI, -PI / 3, PI / 2])
N_JOINTS = 6


class Frames(NamedTuple):
    """Joint anchors and the tool origin (n+1, 3), joint axes and the tool z axis (n+1, 3) in
    the base frame, and R_be. For the paper's arm these are the DH frames 0..6."""

    origins: jax.Array
    z_axes: jax.Array
    R_be: jax.Array     # (3, 3)


class Point(NamedTuple):
    """A point of the chain as coefficients of a_k: const + sum_k a_k unit[k] (lists of 3 scalars)."""

    const: list
    unit: list


class Chain(NamedTuple):
    """The chain at theta as scalars: per joint its world axis z_j and anchor o_j, per moving body
    its frame after the joint (rotation columns x, y, z and origin), and the tool frame.
    One chain serves every parameter vector (the truth, the estimate, the regressor's e_k).

    Scalars rather than stacked arrays because XLA:CPU fuses a stack of the chain into one
    loop per output element and recomputes the chain in each (measured: the scalar form of
    p, R_be, J_hat and Y_p is 9x faster at batch 256, float32).
    """

    z: list            # [joint][row]
    anchors: list      # [joint] Point
    body_axes: list    # [joint][column][row]
    body_origins: list  # [joint] Point
    tool_axes: list    # [column][row]
    tool_origin: Point


def _trig(theta, n):
    # cos/sin as ONE materialised array: XLA:CPU otherwise recomputes the trig in every fusion
    # that reads it (measured ~18x more sine/cosine ops than joints).
    flat = jax.lax.optimization_barrier(jnp.concatenate([jnp.cos(theta), jnp.sin(theta)]))
    flat = parts(flat)
    return flat[:n], flat[n:]


def _turn(axes, R):
    """The frame ``axes`` (columns) turned by the constant rotation R (rows): column c of
    axes R is sum_r R[r][c] axes[r]."""
    return [folding.vadd(folding.vadd(folding.vscale(R[0][c], axes[0]), folding.vscale(R[1][c], axes[1])),
                         folding.vscale(R[2][c], axes[2]))
            for c in range(3)]


def _hinge(axes, axis, c, s):
    """The frame ``axes`` turned by the hinge rotation about the unit ``axis`` (body frame) by the
    angle with cosine c and sine s: Rz/Rx/Ry patterns for the coordinate axes (no 1 - c), else
    Rodrigues' R = c I + s [a]x + (1 - c) a a^T."""
    x, y, z = axes
    if axis in ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)):
        s = s if axis[2] > 0 else -s
        return [folding.vadd(folding.vscale(c, x), folding.vscale(s, y)),
                folding.vsub(folding.vscale(c, y), folding.vscale(s, x)), z]
    if axis in ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0)):
        s = s if axis[0] > 0 else -s
        return [x, folding.vadd(folding.vscale(c, y), folding.vscale(s, z)),
                folding.vsub(folding.vscale(c, z), folding.vscale(s, y))]
    if axis in ((0.0, 1.0, 0.0), (0.0, -1.0, 0.0)):
        s = s if axis[1] > 0 else -s
        return [folding.vsub(folding.vscale(c, x), folding.vscale(s, z)), y,
                folding.vadd(folding.vscale(c, z), folding.vscale(s, x))]
    a = axis
    one_c = 1.0 - c
    K = [[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]
    R = [[folding.add(folding.add(c if r == q else 0.0, folding.mul(s, K[r][q])), folding.mul(one_c, a[r] * a[q]))
          for q in range(3)]
         for r in range(3)]
    return [folding.vadd(folding.vadd(folding.vscale(R[0][q], x), folding.vscale(R[1][q], y)),
                         folding.vscale(R[2][q], z))
            for q in range(3)]


def _translate(P: Point, axes, link) -> Point:
    """P + axes (offset of ``link``): parameter components go to their unit coefficient, constants
    to the constant part."""
    const, unit = list(P.const), [list(u) for u in P.unit]
    for comp in (2, 0, 1):  # z, then x, then y: the DH table's Tz(d) Tx(a) order
        k, v = link.offset_index[comp], link.offset_const[comp]
        if k >= 0:
            unit[k] = folding.vadd(unit[k], axes[comp])
        elif v != 0.0:
            const = folding.vadd(const, folding.vscale(v, axes[comp]))
    return Point(const, unit)


def _shift(P: Point, v) -> Point:
    """P + v for a constant-part vector v (3 scalars)."""
    return Point(folding.vadd(P.const, v), P.unit)


def chain(robot, theta) -> Chain:
    """The whole chain at joint angles theta, structural zeros and units folded in Python."""
    n, n_k = robot.n, robot.n_k
    c, s = _trig(theta, n)
    axes = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    O = Point([0.0, 0.0, 0.0], [[0.0, 0.0, 0.0] for _ in range(n_k)])
    z, anchors, body_axes, body_origins = [], [], [], []
    j = 0
    for link in robot.links:
        O = _translate(O, axes, link)
        if link.rotation is not None:
            axes = _turn(axes, link.rotation)
        if link.joint is None:
            continue
        ca = [folding.total(folding.mul(link.anchor[r], axes[r][m]) for r in range(3)) for m in range(3)]
        A = _shift(O, ca)
        z.append([folding.total(folding.mul(link.axis[r], axes[r][m]) for r in range(3)) for m in range(3)])
        anchors.append(A)
        axes = _hinge(axes, link.axis, c[j], s[j])
        if any(v != 0.0 for v in link.anchor):  # the body origin turns about the anchor
            Rc = [folding.total(folding.mul(link.anchor[r], axes[r][m]) for r in range(3)) for m in range(3)]
            O = _shift(A, [folding.neg(v) for v in Rc])
        body_axes.append(axes)
        body_origins.append(O)
        j += 1
    O = _translate(O, axes, robot.tool)
    if robot.tool.rotation is not None:
        axes = _turn(axes, robot.tool.rotation)
    return Chain(z, anchors, body_axes, body_origins, axes, O)


def _params(a_k, n_k):
    """a_k as a list of scalars (a constant basis vector stays Python floats and folds)."""
    if isinstance(a_k, (list, tuple)):
        return [float(v) if not isinstance(v, jax.Array) else v for v in a_k]
    return parts(a_k)[:n_k]


def point(P: Point, a_k, constant: bool = True):
    """const + sum_k a_k unit[k], a list of 3 scalars (``constant`` False: the linear part only)."""
    a = _params(a_k, len(P.unit))
    lin = [folding.total(folding.mul(a[k], P.unit[k][m]) for k in range(len(P.unit))) for m in range(3)]
    return folding.vadd(P.const, lin) if constant else lin


def _array(v, dtype):
    if isinstance(v, (list, tuple)):
        return jnp.stack([_array(w, dtype) for w in v])
    return jnp.asarray(v, dtype)


def rotation(ch: Chain, dtype):
    """R_be (columns: the tool frame's axes in b)."""
    return _array([[col[m] for col in ch.tool_axes] for m in range(3)], dtype)


def jacobian_p_columns(ch: Chain, a_k, constant: bool = True):
    """Columns z_j x (p - o_j) of J_p(theta, a_k) (eq. 2), each a list of 3 scalars."""
    p = point(ch.tool_origin, a_k, constant)
    return [folding.cross(ch.z[j], folding.vsub(p, point(ch.anchors[j], a_k, constant))) for j in range(len(ch.z))]


def jacobian(ch: Chain, a_k, dtype):
    """J(theta, a_k) = [J_p; J_o] (6, n) from a chain."""
    Jp = jacobian_p_columns(ch, a_k)
    n = len(ch.z)
    rows = [[Jp[j][m] for j in range(n)] for m in range(3)]
    rows += [[ch.z[j][m] for j in range(n)] for m in range(3)]
    return _array(rows, dtype)


def velocity_regressor(ch: Chain, theta_dot, dtype):
    """Y_p(theta, theta_dot) (3, n_k) from a chain: column k = J_p(theta, e_k) theta_dot without the
    constant offsets, exact because J_p is affine in a_k (Property 2, eq. 14)."""
    n, n_k = len(ch.z), len(ch.tool_origin.unit)
    qd = parts(theta_dot)
    cols = []
    for k in range(n_k):
        e_k = [1.0 if m == k else 0.0 for m in range(n_k)]
        Jp = jacobian_p_columns(ch, e_k, constant=False)
        cols.append([folding.total(folding.mul(Jp[j][m], qd[j]) for j in range(n)) for m in range(3)])
    return _array([[cols[k][m] for k in range(n_k)] for m in range(3)], dtype)


def frames_of(ch: Chain, a_k, dtype) -> Frames:
    """The stacked joint anchors / axes and tool frame of a chain for parameters a_k."""
    origins = _array([point(A, a_k) for A in ch.anchors] + [point(ch.tool_origin, a_k)], dtype)
    z_axes = _array(list(ch.z) + [ch.tool_axes[2]], dtype)
    return Frames(origins, z_axes, rotation(ch, dtype))


def frames(robot, theta, a_k) -> Frames:
    return frames_of(chain(robot, theta), a_k, theta.dtype)


def link_frames(robot, theta, a_k):
    """World rotations R (n, 3, 3) and origins o (n, 3) of the moving bodies: the frames in which
    the dynamic parameters are constant (SPEC §5), MuJoCo's ``xmat``/``xpos``."""
    ch = chain(robot, theta)
    dt = theta.dtype
    Rs = _array([[[col[m] for col in ax] for m in range(3)] for ax in ch.body_axes], dt)
    return Rs, _array([point(O, a_k) for O in ch.body_origins], dt)


def tool_pose(robot, theta, a_k):
    """(p, R_be): h(theta, a_k) (eq. 1) and the tool rotation, from one chain."""
    ch = chain(robot, theta)
    return _array(point(ch.tool_origin, a_k), theta.dtype), rotation(ch, theta.dtype)


def tool_position(robot, theta, a_k):
    """h(theta, a_k): tool position p in the base frame (eq. 1)."""
    return tool_pose(robot, theta, a_k)[0]


def tool_rotation(robot, theta):
    """R_be(theta); it does not depend on a_k (Remark 1)."""
    return rotation(chain(robot, theta), theta.dtype)


def geometric_jacobian(robot, theta, a_k):
    """J(theta, a_k) = [J_p; J_o] mapping theta_dot to [p_dot; omega] in the base frame (eq. 2)."""
    ch = chain(robot, theta)
    return jacobian(ch, a_k, theta.dtype), frames_of(ch, a_k, theta.dtype)


def Y_h(robot, theta):
    """Forward-kinematics regressor (3, n_k): h(theta, a_k) = Y_h(theta) a_k + h_c(theta) (eq. 3),
    the tool origin's coefficients of a_k."""
    P = chain(robot, theta).tool_origin
    return _array([[P.unit[k][m] for k in range(len(P.unit))] for m in range(3)], theta.dtype)


def Y_p(robot, theta, theta_dot):
    """Velocity regressor, J_p(theta, a_k) theta_dot = Y_p(theta, theta_dot) a_k + J_c theta_dot (eq. 14)."""
    return velocity_regressor(chain(robot, theta), theta_dot, theta.dtype)
