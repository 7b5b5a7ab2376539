"""Pure-JAX rigid-body dynamics of a serial chain of hinge joints, read from a ``mujoco.MjModel``.

:func:`chain_from_mujoco` copies the kinematic and inertial parameters of a compiled MuJoCo
model (the arm of :mod:`jaxhybrid.robot.mjcf`, or any serial chain of hinges) into a
:class:`ChainModel`, so the functions below simulate the same robot as MuJoCo C / MJX:

* :func:`forward_kinematics`  -- body frames, COMs, joint axes/anchors, tool-site pose
  (MuJoCo's ``xmat``/``xpos``/``xipos``/``xaxis``/``xanchor``/``site_xpos``/``site_xmat``);
* :func:`mass_matrix`         -- M(q) including armature (MuJoCo's ``qM``);
* :func:`bias_forces`         -- C(q, qd) qd + g(q) (MuJoCo's ``qfrc_bias``; *no* damping);
* :func:`passive_forces`      -- -damping * qd (MuJoCo's ``qfrc_passive`` for this model);
* :func:`inverse_dynamics`    -- MuJoCo's ``mj_inverse`` ``qfrc_inverse``;
* :func:`forward_dynamics`    -- qdd (MuJoCo's ``qacc`` without constraints);
* :func:`step`                -- one ``mj_step`` with ``mjINT_EULER`` or ``mjINT_RK4``.

All functions act on ONE state (``q``, ``qd``, ``tau`` of shape (n,)); ``jax.vmap`` them for a
batch. They run in the dtype of the state (float32 or float64).

Damping and the Euler integrator (as MuJoCo 4.0.1, checked against it in tests/test_chain.py):

* ``bias_forces`` is ``qfrc_bias`` (Coriolis/centrifugal + gravity). Joint damping is the
  separate passive force ``passive_forces = -dof_damping * qd`` (``qfrc_passive``), which
  ``forward_dynamics`` adds to the right-hand side: M qdd = tau + passive - bias + J_tool^T f.
* ``inverse_dynamics`` = M qdd + bias - passive (= ``qfrc_inverse`` of ``mj_inverse`` with the
  default ``mjENBL_INVDISCRETE`` off). With ``discrete_dt=h`` it inverts the Euler step instead
  (``mjENBL_INVDISCRETE`` with ``mjINT_EULER``): (M + h eulerdamp D) qdd + bias - passive.
* ``step(..., integrator="euler")`` is MuJoCo's semi-implicit Euler: unless the model has
  ``mjDSBL_EULERDAMP`` set (``ChainModel.eulerdamp`` = 0), the damping is integrated
  implicitly, qdd = (M + h D)^-1 (tau + passive - bias + J^T f); then qd' = qd + h qdd and
  q' = q + h qd'. (MuJoCo skips the implicit solve when all damping is zero, which gives the
  same numbers.) ``integrator="rk4"`` is MuJoCo's classical RK4 on (q, qd) with tau and the
  tool force held over the step and the damping explicit.

Not modelled (ValueError where it would change the smooth dynamics): joint springs and their
polynomials, damping polynomials, actuator armature/damping, gravity compensation, fluid
forces. Constraints (contacts, limits, equality, friction loss) are ignored, i.e. this is
MuJoCo with ``mjDSBL_CONSTRAINT``.

Implementation. Everything is written on Python lists of scalars (a 3-vector is a list of 3
0-d values, a 3x3 matrix a list of rows): under ``vmap`` each scalar becomes a contiguous
(batch,) array, so XLA's fused element-wise loops vectorise over the batch (no batched
``dot``, no strided [B,3,3] slices). M is the sum over bodies of the COM-Jacobian terms
m Jv^T Jv + Jw^T I Jw; the bias is a world-frame recursive Newton-Euler pass; the solve is
the unrolled Cholesky of :func:`jaxhybrid.robot.linalg.spd_solve` (differentiated implicitly).

Constants and speed. Model entries are folded in Python when they are compile-time constants:
``chain_from_mujoco`` returns numpy leaves, and when these are closed over (not passed as
traced ``jit``/``vmap`` arguments) every structural zero and unit of the model (the z joint
axes, the +-90 deg body rotations, the sparse offsets and COMs, the zero joint positions) is
dropped before XLA sees it (XLA cannot fold 0*x). Traced leaves run the same code in full
generality, ~5x slower and with long compiles (RK4 step: ~45 s). For per-draw parameters keep
the structure constant and trace only what varies, e.g. for a batch of link lengths::

    fixed = chain_from_mujoco(mujoco.MjModel.from_xml_string(arm_mjcf(links0)), np.float32)
    def step_draw(var, q, qd, tau):   # var: dict of body_pos, body_ipos, body_inertia, site_pos
        return step(fixed._replace(**var), q, qd, tau, 1e-3)
    jax.vmap(step_draw)(var_batch, q, qd, tau)

(measured about as fast as the fully constant model). ``jax.lax.optimization_barrier`` on the
trig or on per-body / whole-kinematics results changed nothing: XLA:CPU removes the barriers
before fusion (the compiled HLO was identical), so none is used.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..robot.folding import add as _add, cross as _cross, dot as _dot, mm as _mm, mul as _mul, mv as _mv
from ..robot.folding import neg as _neg, sub as _sub, vadd as _vadd, vscale as _vscale, vsub as _vsub
from ..robot.linalg import parts, spd_solve

__all__ = [
    "ChainModel", "ChainKinematics", "chain_from_mujoco", "forward_kinematics", "mass_matrix",
    "bias_forces", "passive_forces", "tool_jacobian", "tool_force", "inverse_dynamics",
    "forward_dynamics", "step", "Inertials", "robot_kinematics",
]

_SNAP = 1e-14  # rotation-matrix / unit-vector entries this close to 0 or +-1 are snapped


class ChainModel(NamedTuple):
    """Parameters of an n-body serial chain of hinges (n = 6 for the arm), MuJoCo conventions.

    Body i (0-based, tree order) has parent i-1 (the world for i = 0). Rotations are the
    matrices of MuJoCo's scalar-first quaternions (converted at build time).
    """

    body_pos: jax.Array      # (n, 3) body origin in the parent frame
    body_rot: jax.Array      # (n, 3, 3) body orientation in the parent frame (body_quat)
    jnt_axis: jax.Array      # (n, 3) unit hinge axis in the body frame
    jnt_pos: jax.Array       # (n, 3) hinge anchor in the body frame
    qpos0: jax.Array         # (n,) reference joint angles (the hinge rotates by q - qpos0)
    mass: jax.Array          # (n,) body masses
    body_ipos: jax.Array     # (n, 3) centre of mass in the body frame
    body_irot: jax.Array     # (n, 3, 3) principal inertia frame in the body frame (body_iquat)
    body_inertia: jax.Array  # (n, 3) principal inertias at the COM (diaginertia)
    dof_armature: jax.Array  # (n,) rotor inertia added to the diagonal of M
    dof_damping: jax.Array   # (n,) viscous joint damping (0 if mjDSBL_DAMPER)
    gravity: jax.Array       # (3,) world gravity (0 if mjDSBL_GRAVITY)
    site_pos: jax.Array      # (3,) tool site position in the last body's frame
    site_rot: jax.Array      # (3, 3) tool site orientation in the last body's frame (site_quat)
    eulerdamp: jax.Array     # () 1.0: Euler integrates damping implicitly; 0.0: mjDSBL_EULERDAMP
    timestep: jax.Array      # () m.opt.timestep (for reference; step() takes dt explicitly)


class ChainKinematics(NamedTuple):
    """World-frame kinematics of one configuration (MuJoCo's mjData names)."""

    xmat: jax.Array       # (n, 3, 3) body orientations
    xpos: jax.Array       # (n, 3) body origins
    xipos: jax.Array      # (n, 3) centres of mass
    xaxis: jax.Array      # (n, 3) joint axes
    xanchor: jax.Array    # (n, 3) joint anchors
    site_xpos: jax.Array  # (3,) tool site position
    site_xmat: jax.Array  # (3, 3) tool site orientation


# --------------------------------------------------------------------------------------------
# building the model (numpy)


def _quat2mat(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _snap(a) -> np.ndarray:
    """Round-off of unit-magnitude quantities (rotation entries, unit axes) to exact 0 / +-1,
    so the structure is visible to the constant folding (changes values by < 1e-14)."""
    a = np.array(a, float)
    a[np.abs(a) < _SNAP] = 0.0
    one = np.abs(np.abs(a) - 1.0) < _SNAP
    a[one] = np.sign(a[one])
    return a


def check_smooth_forces(m) -> None:
    """ValueError for a smooth force this module does not model: joint springs, gravity
    compensation, fluid forces, stiffness/damping polynomials, actuator armature/damping."""
    import mujoco

    dis = int(m.opt.disableflags)
    flag = lambda name: bool(dis & int(getattr(mujoco.mjtDisableBit, name)))
    unsupported = {
        "jnt_stiffness": 0.0 if flag("mjDSBL_SPRING") else np.abs(m.jnt_stiffness).max(),
        "body_gravcomp": np.abs(m.body_gravcomp).max(),
        "opt.density/viscosity": abs(m.opt.density) + abs(m.opt.viscosity),
    }
    for name in ("jnt_stiffnesspoly", "dof_dampingpoly", "actuator_armature", "actuator_damping",
                 "actuator_dampingpoly"):
        arr = getattr(m, name, None)
        if arr is not None and np.size(arr):
            unsupported[name] = np.abs(arr).max()
    bad = [k for k, v in unsupported.items() if v != 0.0]
    if bad:
        raise ValueError(f"unsupported non-zero model features: {bad}")


def chain_from_mujoco(m, dtype=np.float64, site: str = "tool") -> ChainModel:
    """Read a serial chain of hinge joints and its tool site from a compiled ``mujoco.MjModel``.

    The leaves are numpy arrays of ``dtype``; close over the model for the fastest code.
    Raises ValueError unless every moving body has exactly one hinge (one dof), body i's
    parent is body i-1, the site ``site`` is on the last body, and no unsupported smooth
    force (springs, polynomial damping, actuator armature/damping, gravcomp, fluid) is set.
    """
    import mujoco

    n = int(m.nbody) - 1
    if n < 1:
        raise ValueError("model has no moving bodies")
    if m.njnt != n or m.nv != n or m.nq != n:
        raise ValueError(f"expected {n} joints/dofs for {n} bodies, got njnt={m.njnt}, "
                         f"nv={m.nv}, nq={m.nq}")
    for b in range(1, n + 1):
        if m.body_parentid[b] != b - 1:
            raise ValueError(f"not a serial chain: body {b} has parent {m.body_parentid[b]}")
        if m.body_jntnum[b] != 1 or m.body_dofnum[b] != 1:
            raise ValueError(f"body {b} has {m.body_jntnum[b]} joints / {m.body_dofnum[b]} dofs")
        j = int(m.body_jntadr[b])
        if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"joint {j} is not a hinge")
        if j != b - 1 or m.jnt_dofadr[j] != b - 1 or m.jnt_qposadr[j] != b - 1:
            raise ValueError("joints/dofs are not in body order")

    check_smooth_forces(m)
    dis = int(m.opt.disableflags)
    flag = lambda name: bool(dis & int(getattr(mujoco.mjtDisableBit, name)))

    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)  # -1: no such site
    if sid < 0:
        raise ValueError(f"no site named {site!r}")
    if m.site_bodyid[sid] != n:
        raise ValueError(f"site {site!r} must be on the last body of the chain")

    sl = slice(1, n + 1)
    axis = np.asarray(m.jnt_axis, float)
    axis = _snap(axis / np.linalg.norm(axis, axis=1, keepdims=True))
    damping = np.zeros(n) if flag("mjDSBL_DAMPER") else np.asarray(m.dof_damping, float)
    gravity = np.zeros(3) if flag("mjDSBL_GRAVITY") else np.asarray(m.opt.gravity, float)
    arr = lambda x: np.asarray(x, dtype)
    return ChainModel(
        body_pos=arr(m.body_pos[sl]),
        body_rot=arr(np.stack([_snap(_quat2mat(qq)) for qq in m.body_quat[sl]])),
        jnt_axis=arr(axis),
        jnt_pos=arr(m.jnt_pos),
        qpos0=arr(m.qpos0),
        mass=arr(m.body_mass[sl]),
        body_ipos=arr(m.body_ipos[sl]),
        body_irot=arr(np.stack([_snap(_quat2mat(qq)) for qq in m.body_iquat[sl]])),
        body_inertia=arr(m.body_inertia[sl]),
        dof_armature=arr(m.dof_armature),
        dof_damping=arr(damping),
        gravity=arr(gravity),
        site_pos=arr(m.site_pos[sid]),
        site_rot=arr(_snap(_quat2mat(m.site_quat[sid]))),
        eulerdamp=arr(0.0 if flag("mjDSBL_EULERDAMP") else 1.0),
        timestep=arr(m.opt.timestep),
    )


# --------------------------------------------------------------------------------------------
# model leaves as scalars for the constant-folding algebra of jaxhybrid.robot.folding


def _const(x):
    """A model leaf as nested lists of scalars: Python floats for numpy (constant) leaves,
    0-d slices for traced ones."""
    if isinstance(x, np.ndarray) or np.isscalar(x):
        return np.asarray(x, float).tolist()
    if x.ndim == 0:
        return x
    return [_const(x[i]) for i in range(x.shape[0])]


def _to_array(x, dtype):
    """Nested lists of scalars -> a JAX array of dtype."""
    if isinstance(x, list):
        return jnp.stack([_to_array(e, dtype) for e in x])
    return jnp.asarray(x, dtype)


# --------------------------------------------------------------------------------------------
# kinematics


class _Kin(NamedTuple):  # scalar-list form of ChainKinematics plus world inertias
    R: list       # n x 3x3 body orientations
    p: list       # n x 3 body origins
    com: list     # n x 3
    z: list       # n x 3 joint axes
    o: list       # n x 3 joint anchors
    inertia: list  # n x (3x3 symmetric) inertia at the COM, world frame
    site_p: list
    site_R: list


def _dtype(*xs):
    return jnp.result_type(*[x for x in xs if x is not None])


def _kin(model: ChainModel, q) -> _Kin:
    n = q.shape[0]
    qpos0 = model.qpos0
    if isinstance(qpos0, np.ndarray) and not np.any(qpos0):
        th = q
    else:
        th = q - jnp.asarray(qpos0, q.dtype)
    cs, sn = jnp.cos(th), jnp.sin(th)
    bpos, brot = _const(model.body_pos), _const(model.body_rot)
    axes, jpos = _const(model.jnt_axis), _const(model.jnt_pos)
    ipos, irot, inert = _const(model.body_ipos), _const(model.body_irot), _const(model.body_inertia)

    Rp = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    pp = [0.0, 0.0, 0.0]
    out = {k: [] for k in _Kin._fields[:6]}
    for i in range(n):
        R_pre = _mm(Rp, brot[i])
        p_pre = _vadd(pp, _mv(Rp, bpos[i]))
        a = axes[i]
        z = _mv(R_pre, a)
        o = _vadd(p_pre, _mv(R_pre, jpos[i]))
        # hinge rotation about the body-frame axis a: c (1 - a a^T) + s [a]x + a a^T
        c, s = cs[i], sn[i]
        K = [[0.0, _neg(a[2]), a[1]], [a[2], 0.0, _neg(a[0])], [_neg(a[1]), a[0], 0.0]]
        Rot = [[_add(_add(_mul(c, _sub(1.0 if r == k else 0.0, _mul(a[r], a[k]))), _mul(s, K[r][k])),
                     _mul(a[r], a[k])) for k in range(3)] for r in range(3)]
        R = _mm(R_pre, Rot)
        p = _vsub(o, _mv(R, jpos[i]))
        com = _vadd(p, _mv(R, ipos[i]))
        Ri = _mm(R, irot[i])
        T = [[_mul(Ri[r][k], inert[i][k]) for k in range(3)] for r in range(3)]
        I = [[None] * 3 for _ in range(3)]
        for r in range(3):
            for cc in range(r, 3):
                I[r][cc] = I[cc][r] = _dot(T[r], Ri[cc])
        for k, v in zip(_Kin._fields[:6], (R, p, com, z, o, I)):
            out[k].append(v)
        Rp, pp = R, p
    site_p = _vadd(pp, _mv(Rp, _const(model.site_pos)))
    site_R = _mm(Rp, _const(model.site_rot))
    return _Kin(**out, site_p=site_p, site_R=site_R)


def forward_kinematics(model: ChainModel, q) -> ChainKinematics:
    """World-frame body frames, COMs, joint axes/anchors and the tool-site pose at q."""
    k = _kin(model, q)
    dt = q.dtype
    return ChainKinematics(*(_to_array(v, dt) for v in (k.R, k.p, k.com, k.z, k.o, k.site_p, k.site_R)))


class Inertials(NamedTuple):
    """The dynamic numbers of a chain whose kinematics come from :func:`robot_kinematics` (an arm
    read from MJCF, welded parts lumped: :mod:`jaxhybrid.plants.arm`); the fields
    :func:`step` reads besides the kinematics, as in :class:`ChainModel`."""

    mass: list          # (n,) lumped body masses
    com: list           # per body (3,) COM in the body frame
    inertia: list       # per body 3x3 inertia about the COM, body frame
    dof_armature: np.ndarray
    dof_damping: np.ndarray
    gravity: np.ndarray
    eulerdamp: np.ndarray


def robot_kinematics(robot, inert: Inertials, q, a_k) -> _Kin:
    """The world-frame kinematics of an arm (:class:`jaxhybrid.robot.model.Robot`) at q with
    offsets a_k, from the folded chain of :func:`jaxhybrid.robot.kinematics.chain` (tested against
    MuJoCo C): body frames, COMs and world inertias of the lumped bodies, joint axes and anchors."""
    from ..robot import kinematics as K
    ch = K.chain(robot, q)
    a = K._params(a_k, robot.n_k)
    out = {k: [] for k in _Kin._fields[:6]}
    for j in range(robot.n):
        R = [[ch.body_axes[j][c][r] for c in range(3)] for r in range(3)]
        p = K.point(ch.body_origins[j], a)
        com = _vadd(p, _mv(R, inert.com[j]))
        RI = _mm(R, inert.inertia[j])
        I = [[None] * 3 for _ in range(3)]
        for r in range(3):
            for c in range(r, 3):
                I[r][c] = I[c][r] = _dot(RI[r], R[c])
        for k, v in zip(_Kin._fields[:6], (R, p, com, ch.z[j], K.point(ch.anchors[j], a), I)):
            out[k].append(v)
    site_R = [[ch.tool_axes[c][r] for c in range(3)] for r in range(3)]
    return _Kin(**out, site_p=K.point(ch.tool_origin, a), site_R=site_R)


# --------------------------------------------------------------------------------------------
# dynamics


def _mass(model: ChainModel, kin: _Kin):
    """M (nested lists, symmetric) = sum_k m_k Jv_k^T Jv_k + Jw_k^T I_k Jw_k + diag(armature).

    Jv_k[:, j] = z_j x (com_k - o_j), Jw_k[:, j] = z_j for j <= k (zero beyond). The angular
    part is summed as z_i^T (sum_{k >= max(i,j)} I_k) z_j (suffix sums of the world inertias).
    """
    n = len(kin.z)
    mass, arm = _const(model.mass), _const(model.dof_armature)
    M = [[0.0] * n for _ in range(n)]
    for k in range(n):
        Jv = [_cross(kin.z[j], _vsub(kin.com[k], kin.o[j])) for j in range(k + 1)]
        mJv = [_vscale(mass[k], v) for v in Jv]
        for j in range(k + 1):
            for i in range(j + 1):
                M[i][j] = _add(M[i][j], _dot(Jv[i], mJv[j]))
    S = None
    for j in reversed(range(n)):
        S = kin.inertia[j] if S is None else [[_add(S[r][c], kin.inertia[j][r][c]) for c in range(3)]
                                              for r in range(3)]
        u = _mv(S, kin.z[j])
        for i in range(j + 1):
            M[i][j] = _add(M[i][j], _dot(kin.z[i], u))
    for i in range(n):
        M[i][i] = _add(M[i][i], arm[i])
        for j in range(i):
            M[i][j] = M[j][i]
    return M


def _rnea(model: ChainModel, kin: _Kin, qd, qdd=None):
    """Recursive Newton-Euler in world coordinates about each body's COM: the joint forces of
    the rigid bodies (no armature, no damping) at (q, qd, qdd), gravity included. qdd=None
    gives MuJoCo's qfrc_bias."""
    n = len(kin.z)
    mass = _const(model.mass)
    a_o = [_neg(g) for g in _const(model.gravity)]  # base "acceleration": -gravity
    w = [0.0, 0.0, 0.0]
    wd = [0.0, 0.0, 0.0]
    fs, ns, rs = [], [], []
    for k in range(n):
        z, o = kin.z[k], kin.o[k]
        if k > 0:  # the anchor o_k is fixed on body k-1
            d = _vsub(o, kin.o[k - 1])
            a_o = _vadd(a_o, _vadd(_cross(wd, d), _cross(w, _cross(w, d))))
        zq = _vscale(qd[k], z)
        wd = _vadd(wd, _cross(w, zq))
        if qdd is not None:
            wd = _vadd(wd, _vscale(qdd[k], z))
        w = _vadd(w, zq)
        r = _vsub(kin.com[k], o)
        a_c = _vadd(a_o, _vadd(_cross(wd, r), _cross(w, _cross(w, r))))
        I = kin.inertia[k]
        fs.append(_vscale(mass[k], a_c))
        ns.append(_vadd(_mv(I, wd), _cross(w, _mv(I, w))))
        rs.append(r)
    tau = [None] * n
    F = N = None
    for k in reversed(range(n)):
        nk = _vadd(ns[k], _cross(rs[k], fs[k]))
        if F is None:
            F, N = fs[k], nk
        else:  # shift the subtree moment from o_{k+1} to o_k
            N = _vadd(_vadd(N, _cross(_vsub(kin.o[k + 1], kin.o[k]), F)), nk)
            F = _vadd(F, fs[k])
        tau[k] = _dot(kin.z[k], N)
    return tau


def _tool_force(kin: _Kin, f):
    """J_tool^T f: generalized force of a world-frame force f at the tool site."""
    return [_dot(z, _cross(_vsub(kin.site_p, o), f)) for z, o in zip(kin.z, kin.o)]


def _vec(x):
    return parts(x)


def mass_matrix(model: ChainModel, q, kinematics=None):
    """Joint-space inertia M(q) (n, n), armature on the diagonal (MuJoCo's full qM)."""
    return _to_array(_mass(model, _kin(model, q) if kinematics is None else kinematics(q)), q.dtype)


def bias_forces(model: ChainModel, q, qd, kinematics=None):
    """C(q, qd) qd + g(q) (n,), MuJoCo's qfrc_bias (damping NOT included)."""
    kin = _kin(model, q) if kinematics is None else kinematics(q)
    return _to_array(_rnea(model, kin, _vec(qd)), _dtype(q, qd))


def passive_forces(model: ChainModel, qd):
    """-dof_damping * qd (n,), MuJoCo's qfrc_passive for this model."""
    return -jnp.asarray(model.dof_damping, qd.dtype) * qd


def tool_jacobian(model: ChainModel, q):
    """Tool-site Jacobians (jacp, jacr), each (3, n), as mujoco.mj_jacSite."""
    k = _kin(model, q)
    jacp = [_cross(z, _vsub(k.site_p, o)) for z, o in zip(k.z, k.o)]
    dt = q.dtype
    return (_to_array([list(r) for r in zip(*jacp)], dt), _to_array([list(r) for r in zip(*k.z)], dt))


def tool_force(model: ChainModel, q, f):
    """J_tool^T f (n,) for a world-frame force f (3,) applied at the tool site."""
    return _to_array(_tool_force(_kin(model, q), _vec(f)), _dtype(q, f))


def inverse_dynamics(model: ChainModel, q, qd, qdd, discrete_dt=None):
    """tau = M qdd + bias + damping * qd: MuJoCo's mj_inverse qfrc_inverse (no constraints).

    ``discrete_dt=h``: qdd is the acceleration of an Euler step of size h (mjENBL_INVDISCRETE
    with mjINT_EULER): tau = (M + h eulerdamp D) qdd + bias + D qd.
    """
    if isinstance(discrete_dt, (int, float, np.number)):
        discrete_dt = float(discrete_dt)
    kin = _kin(model, q)
    qd_l, qdd_l = _vec(qd), _vec(qdd)
    tau = _rnea(model, kin, qd_l, qdd_l)
    arm, damp = _const(model.dof_armature), _const(model.dof_damping)
    out = []
    for i in range(len(tau)):
        t = _add(_add(tau[i], _mul(arm[i], qdd_l[i])), _mul(damp[i], qd_l[i]))
        if discrete_dt is not None:
            t = _add(t, _mul(_mul(_mul(discrete_dt, _const(model.eulerdamp)), damp[i]), qdd_l[i]))
        out.append(t)
    return _to_array(out, _dtype(q, qd, qdd))


def _accel(model: ChainModel, q, qd, tau, f_ext, implicit_h=None, kinematics=None):
    """Solve (M + implicit_h D) qdd = tau - bias - D qd + J_tool^T f_ext."""
    dt = _dtype(q, qd, tau, f_ext)
    kin = _kin(model, q) if kinematics is None else kinematics(q)
    qd_l, tau_l = _vec(qd), _vec(tau)
    M = _mass(model, kin)
    bias = _rnea(model, kin, qd_l)
    damp = _const(model.dof_damping)
    rhs = [_sub(_sub(t, b), _mul(d, v)) for t, b, d, v in zip(tau_l, bias, damp, qd_l)]
    if f_ext is not None:
        rhs = _vadd(rhs, _tool_force(kin, _vec(f_ext)))
    n = len(rhs)
    if implicit_h is not None:
        M = [row[:] for row in M]
        for i in range(n):
            M[i][i] = _add(M[i][i], _mul(implicit_h, damp[i]))
    # One 2-D array [M | rhs]: XLA keeps a stacked 2-D array as a materialised buffer, so the
    # Cholesky steps read it instead of each recomputing kinematics, M and the RNEA (measured:
    # -20 % arithmetic after fusion, 1.2-1.5x env-steps/s at batch 1024).
    aug = _to_array([row + [r] for row, r in zip(M, rhs)], dt)
    qdd = spd_solve(aug[:, :n], aug[:, n])  # its derivative implicit: docs/performance.md
    return qdd


def forward_dynamics(model: ChainModel, q, qd, tau, f_ext_tool=None, kinematics=None):
    """qdd from M qdd = tau - bias - damping qd + J_tool^T f_ext_tool (MuJoCo's qacc with no
    constraints; f_ext_tool is a world-frame force (3,) at the tool site). ``kinematics``: q ->
    the chain's kinematics (default: the model's own, :func:`forward_kinematics`), e.g.
    :func:`robot_kinematics` with an :class:`Inertials` model."""
    return _accel(model, q, qd, tau, None if f_ext_tool is None else jnp.asarray(f_ext_tool),
                  kinematics=kinematics)


def step(model: ChainModel, q, qd, tau, dt, f_ext_tool=None, integrator: str = "euler", kinematics=None):
    """One mj_step: returns (q', qd').

    ``"euler"`` (mjINT_EULER): qdd = (M + dt eulerdamp D)^-1 (tau - bias - D qd + J^T f),
    qd' = qd + dt qdd, q' = q + dt qd'. ``"rk4"`` (mjINT_RK4): classical RK4 on (q, qd) with
    tau and f_ext_tool held constant and explicit damping. ``kinematics``: as for
    :func:`forward_dynamics`.
    """
    if f_ext_tool is not None:
        f_ext_tool = jnp.asarray(f_ext_tool)
    if integrator == "euler":
        h = float(dt) if isinstance(dt, (int, float, np.number)) else dt
        h_imp = _mul(h, _const(model.eulerdamp))
        qdd = _accel(model, q, qd, tau, f_ext_tool, implicit_h=h_imp, kinematics=kinematics)
        qd1 = qd + dt * qdd
        return q + dt * qd1, qd1
    if integrator == "rk4":
        f = lambda qq, vv: _accel(model, qq, vv, tau, f_ext_tool, kinematics=kinematics)
        a1 = f(q, qd)
        q2, v2 = q + 0.5 * dt * qd, qd + 0.5 * dt * a1
        a2 = f(q2, v2)
        q3, v3 = q + 0.5 * dt * v2, qd + 0.5 * dt * a2
        a3 = f(q3, v3)
        q4, v4 = q + dt * v3, qd + dt * a3
        a4 = f(q4, v4)
        h6 = dt / 6.0
        return (q + h6 * (qd + 2.0 * v2 + 2.0 * v3 + v4),
                qd + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4))
    raise ValueError(f"unknown integrator {integrator!r} (expected 'euler' or 'rk4')")
