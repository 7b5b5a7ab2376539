"""The arm's true rigid-body parameters per draw: any serial arm read from MJCF
(:mod:`jaxhybrid.robot.model`), its moving bodies with their welded parts lumped.

A Monte-Carlo draw changes the kinematic parameters a_k (the chain's offsets) and the link
masses. The structure of the model (joint axes, body rotations, which offsets are zero) does
not change with them: it is read once (Python floats, folded into the compiled program) and
only what varies is traced. A draw's masses scale each moving body's parts (mass and inertia,
the COM kept); its offsets place the welded parts, and move the COM and inertia of a body the
model declares a solid cylinder (``<numeric name="solid_cylinder/BODY" data="r"/>``,
:func:`jaxhybrid.robot.mjcf.solid_cylinder`: from the body's origin to the next link's, so its
inertia follows its length). The paper's arm (``robot/models/paper.xml``) is made of those.
"""
from __future__ import annotations

import copy
import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError
from ..robot import folding
from ..robot import model as robot_model
from ..robot.kinematics import Point, point
from ..robot.mjcf import CYLINDER_NUMERIC, _quat_z_to, solid_cylinder
from ..robot.model import Loaded, Robot


@dataclasses.dataclass(frozen=True)
class Part:
    """One body rigidly attached to a moving body b (b itself, a welded body after it on the
    chain, or a welded body off the chain), in b's frame: its origin ``const + sum_k a_k
    unit[k]`` (the welded chain offsets are kinematic parameters) turned by ``rotation``, and
    its inertial (mass, COM and inertia about the COM in its own frame), Python floats."""

    rotation: tuple   # 3x3 rows, part frame -> b frame
    const: tuple      # (3,)
    unit: tuple       # (n_k, 3) coefficients of a_k
    mass: float
    com: tuple        # (3,)
    inertia: tuple    # 3x3 rows, about the COM, part frame
    body: int         # its body id in the MjModel
    cylinder: tuple | None = None  # a solid cylinder (radius, tip const (3,), tip unit (n_k, 3)): its COM and
                                   # inertia follow the tip, the next link's origin in the part's frame

    @property
    def varies(self) -> bool:
        """Whether its placement or its inertial depends on a_k."""
        return bool(np.any(self.unit)) or self.cylinder is not None

    def tip(self, a_k) -> list:
        """The cylinder's tip at a_k in the part's frame (3 scalars, structural zeros folded)."""
        _, const, unit = self.cylinder
        return point(Point(list(const), [list(u) for u in unit]), a_k)


@dataclasses.dataclass(frozen=True)
class Dynamics:
    """The static rigid-body data of an arm read from MJCF (hashable: part of the compiled
    program). Per moving body its parts (lumped into one rigid body per joint), the joint's
    armature, damping and friction loss, and the nominal lumped mass that ``masses`` scale."""

    robot: Robot
    parts: tuple       # per moving body: tuple of Part
    mass0: tuple       # (n,) lumped nominal masses [kg]
    armature: tuple    # (n,)
    damping: tuple     # (n,) joint damping (0 where mjDSBL_DAMPER)
    gravity: tuple     # (3,)
    eulerdamp: float   # 1.0, or 0.0 with mjDSBL_EULERDAMP
    offsets: tuple = ()  # per kinematic parameter (body id, or -1 for the tool site; component 0-2)
    site: int = -1     # the tool site's id
    frictionloss: tuple = ()  # (n,) joint Coulomb friction [N m] (0 where mjDSBL_FRICTIONLOSS): the default
                              # of scenario.joint_friction (plants.friction)
    key: tuple = ()    # (model, tool, base, parameters) of robot.model.load, () for a model in memory


def _rot(q) -> np.ndarray:
    import mujoco
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, float))
    return R.reshape(3, 3)


def _tuple(a):
    a = np.asarray(a, float)
    return tuple(_tuple(x) for x in a) if a.ndim > 1 else tuple(float(x) for x in a)


def _check_arm_alone(m, loaded: Loaded, where: str) -> None:
    """Every joint of ``m`` is one of the chain's: else a ConfigError naming the first other one
    (the dynamic plants simulate the arm alone)."""
    import mujoco
    chain_joints = set(int(m.body_jntadr[b]) for b in loaded.body_ids)
    for j in range(m.njnt):
        if j not in chain_joints:
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
            body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.jnt_bodyid[j])) or f"body{m.jnt_bodyid[j]}"
            raise ConfigError(f"{where}.model: <joint name={name!r}> in <body name={body!r}> is not on the chain to "
                              f"site {loaded.robot.tool.name!r}; the dynamic plants simulate the arm alone (remove "
                              f"the joint, or use plant.kind = 'kinematic')", field=f"{where}.model")


def dynamics_from_mjmodel(m, loaded: Loaded, where: str = "robot", strict: bool = True) -> Dynamics:
    """The :class:`Dynamics` of ``loaded``'s chain in the compiled model ``m``.

    A moving body's parts are itself, the welded bodies after it on the chain (their offsets
    may be kinematic parameters) and every body welded to those off the chain (no joint on the
    way). Bodies welded to the base carry no dynamics. A joint off the chain (a gripper's finger,
    a free object) is a ConfigError naming it (``strict``: the dynamic plants simulate the arm
    alone; else the subtree it moves is left out, for the default masses of a kinematic run).
    A body the model declares a solid cylinder (``solid_cylinder/BODY``, :func:`_cylinder_radii`)
    carries its tip, the next link's origin, so its COM and inertia follow a_k. One walk down the
    chain lumps each moving body's parts as it places them (the placement of a welded part is the
    running product of the walk): 84 lines."""
    import mujoco
    robot = loaded.robot
    BODY = mujoco.mjtObj.mjOBJ_BODY
    chain_ids = set(robot_model.body_path(m, int(m.site_bodyid[loaded.site_id])))
    if strict:
        _check_arm_alone(m, loaded, where)
    n_k = robot.n_k
    children = {}
    for c in range(1, m.nbody):
        children.setdefault(int(m.body_parentid[c]), []).append(c)
    by_name = {mujoco.mj_id2name(m, BODY, i): i for i in range(m.nbody)}

    def inertial(i):
        return float(m.body_mass[i]), np.asarray(m.body_ipos[i], float), \
            _rot(m.body_iquat[i]) @ np.diag(m.body_inertia[i]) @ _rot(m.body_iquat[i]).T

    def off_chain(i, R, p):  # body i (welded, off the chain) and its welded subtree, fixed in b
        R_i = R @ _rot(m.body_quat[i])
        p_i = p + R @ np.asarray(m.body_pos[i], float)
        if m.body_jntnum[i]:
            return []  # a joint off the chain (refused when strict): not part of body b
        out = [(R_i, p_i, np.zeros((n_k, 3)), i)]
        for c in children.get(i, []):
            out += off_chain(c, R_i, p_i)
        return out

    radii = _cylinder_radii(m, robot, where)
    parts, j = [[] for _ in range(robot.n)], -1
    R, const, unit = np.eye(3), np.zeros(3), np.zeros((n_k, 3))
    for at, link in enumerate(robot.links):
        i = by_name[link.name]
        if link.joint is not None:
            j += 1
            R, const, unit = np.eye(3), np.zeros(3), np.zeros((n_k, 3))
        elif j >= 0:  # welded after body j: its placement in j's frame, linear in a_k
            for c in range(3):
                k = link.offset_index[c]
                if k >= 0:
                    unit[k] += R[:, c]
                else:
                    const = const + link.offset_const[c] * R[:, c]
            R = R @ (np.eye(3) if link.rotation is None else np.asarray(link.rotation))
        if j < 0:
            continue
        mass, com, I = inertial(i)
        cylinder = None if link.name not in radii else \
            _cylinder(radii[link.name], (robot.links + (robot.tool,))[at + 1], n_k, where, link.name)
        parts[j].append(Part(_tuple(R), _tuple(const), _tuple(unit), mass, _tuple(com), _tuple(I), i, cylinder))
        for c in children.get(i, []):
            if c not in chain_ids:
                for R_c, p_c, u_c, ic in off_chain(c, R, const):
                    mass_c, com_c, I_c = inertial(ic)
                    parts[j].append(Part(_tuple(R_c), _tuple(p_c), _tuple(unit + u_c), mass_c, _tuple(com_c),
                                         _tuple(I_c), ic))
    if strict:
        from .chain import check_smooth_forces
        try:
            check_smooth_forces(m)
        except ValueError as e:
            raise ConfigError(f"{where}.model: {e} (the dynamic plants model rigid bodies, armature and joint "
                              f"damping)", field=f"{where}.model") from None
    dis = int(m.opt.disableflags)
    flag = lambda name: bool(dis & int(getattr(mujoco.mjtDisableBit, name)))
    dofs = [int(m.jnt_dofadr[m.body_jntadr[b]]) for b in loaded.body_ids]
    mass0 = tuple(float(sum(p.mass for p in ps)) for ps in parts)
    bad = [robot.links[0].name for ps, m0 in zip(parts, mass0) if m0 <= 0.0]
    if strict and any(m0 <= 0.0 for m0 in mass0):
        raise ConfigError(f"{where}.model: a moving body has no mass (near {bad[0]!r}); the dynamic plants need "
                          f"an <inertial> on every moving link", field=f"{where}.model")
    offsets = tuple((-1 if owner == robot.tool.name else by_name[owner], "xyz".index(comp))
                    for owner, comp in (p.rsplit(".", 1) for p in robot.parameters))
    return Dynamics(robot, tuple(tuple(ps) for ps in parts), mass0,
                    tuple(float(m.dof_armature[d]) for d in dofs),
                    tuple(0.0 if flag("mjDSBL_DAMPER") else float(m.dof_damping[d]) for d in dofs),
                    _tuple(np.zeros(3) if flag("mjDSBL_GRAVITY") else m.opt.gravity),
                    0.0 if flag("mjDSBL_EULERDAMP") else 1.0, offsets, int(loaded.site_id),
                    tuple(0.0 if flag("mjDSBL_FRICTIONLOSS") else float(m.dof_frictionloss[d]) for d in dofs))


def _cylinder_radii(m, robot: Robot, where: str) -> dict:
    """{body: radius} of the model's ``solid_cylinder/BODY`` numerics; one that names no body of
    the chain after its first joint, or whose radius is not a positive number, is a ConfigError."""
    import mujoco
    moving = [lk.name for lk in robot.links[next(i for i, lk in enumerate(robot.links) if lk.joint):]]
    radii = {}
    for k in range(m.nnumeric):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_NUMERIC, k) or ""
        if not name.startswith(CYLINDER_NUMERIC):
            continue
        body, data = name[len(CYLINDER_NUMERIC):], m.numeric_data[m.numeric_adr[k]:][:m.numeric_size[k]]
        if body not in moving:
            raise ConfigError(f"{where}.model: <numeric name={name!r}> names no body of the chain that moves (its "
                              f"bodies: {', '.join(moving)})", field=f"{where}.model")
        if len(data) != 1 or not np.isfinite(data[0]) or data[0] <= 0:
            raise ConfigError(f"{where}.model: <numeric name={name!r}> data = {data.tolist()}: the cylinder's radius; "
                              f"allowed: one number > 0 [m]", field=f"{where}.model")
        radii[body] = float(data[0])
    return radii


def _cylinder(radius: float, nxt, n_k: int, where: str, body: str) -> tuple:
    """Part.cylinder of a body whose next link on the chain is ``nxt``: its origin in the body's
    frame, linear in a_k (a ConfigError where it is structurally the body's own origin)."""
    unit = np.zeros((n_k, 3))
    for c, k in enumerate(nxt.offset_index):
        if k >= 0:
            unit[k, c] = 1.0
    const = np.asarray(nxt.offset_const, float)
    if not np.any(unit) and not np.any(const):
        raise ConfigError(f"{where}.model: <numeric name={CYLINDER_NUMERIC + body!r}>: the next link "
                          f"{nxt.name!r} sits at the body's origin, so the cylinder has no length",
                          field=f"{where}.model")
    return radius, _tuple(const), _tuple(unit)


def dynamics(loaded_key, strict: bool = True) -> Dynamics:
    """The :class:`Dynamics` of a loaded robot (cached like :func:`jaxhybrid.robot.model.load`,
    on the file's size and modification time); ``loaded_key`` = (model, tool, base, parameters)
    as ``load`` takes them."""
    return _dynamics(tuple(loaded_key), robot_model.file_stamp(loaded_key[0]), strict)


def paper() -> Dynamics:
    """The :class:`Dynamics` of the shipped paper arm (``robot/models/paper.xml``, SPEC §2)."""
    return dynamics(("paper", robot_model.TOOL_DEFAULT, None, None))


@functools.lru_cache(maxsize=16)
def _dynamics(loaded_key, stamp, strict: bool) -> Dynamics:
    del stamp  # Unused: part of the cache key only.
    loaded = robot_model.load(*loaded_key)
    dyn = dynamics_from_mjmodel(robot_model.compile_loaded(loaded), loaded, strict=strict)
    return dataclasses.replace(dyn, key=loaded_key)


def mujoco_model_at(dyn: Dynamics, loaded: Loaded, m, a_k, masses):
    """A copy of the compiled model ``m`` with the kinematic parameters at ``a_k`` (body_pos,
    site_pos) and each moving body's parts' masses and inertias scaled by masses / mass0: the
    arm the chain plant simulates, for MuJoCo C (validation, references)."""
    import mujoco
    m = copy.copy(m)  # a deep copy of an MjModel
    tool = loaded.robot.tool.name
    for name, v in zip(loaded.robot.parameters, np.asarray(a_k, float)):
        owner, comp = name.rsplit(".", 1)
        c = "xyz".index(comp)
        if owner == tool:
            m.site_pos[loaded.site_id, c] = v
        else:
            m.body_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, owner), c] = v
    for b, ps in enumerate(dyn.parts):
        s = float(masses[b]) / dyn.mass0[b]
        for p in ps:
            if p.cylinder is not None:
                m.body_ipos[p.body], m.body_iquat[p.body], m.body_inertia[p.body] = cylinder_inertial(p, a_k)
            m.body_mass[p.body] *= s
            m.body_inertia[p.body] *= s
    return m


def cylinder_inertial(p: Part, a_k):
    """(ipos, iquat, diaginertia) of a solid-cylinder part at a_k (numpy), at the model's mass: its
    MJCF ``<inertial>`` (principal axis z along the tip)."""
    tip = p.tip([float(v) for v in np.asarray(a_k, float)])
    com, principal, _ = solid_cylinder(tip, p.cylinder[0], p.mass)
    return np.asarray(com, float), _quat_z_to(np.asarray(tip, float)), np.asarray(principal, float)


def _part_terms(p: Part, a_k, xp, dtype):
    """(m, m r, I about b's origin) of one part, r its COM in b's frame at a_k."""
    R = np.asarray(p.rotation)
    if p.cylinder is not None:  # its COM and inertia at a_k
        com, _, I_p = solid_cylinder(p.tip(a_k.tolist() if xp is np else a_k), p.cylinder[0], p.mass)
        Rx = xp.asarray(R, dtype)
        r0 = xp.asarray(p.const, dtype) + Rx @ xp.stack([xp.asarray(v, dtype) for v in com])
        I = Rx @ _stack(I_p, xp, dtype) @ Rx.T
    else:
        r0 = np.asarray(p.const) + R @ np.asarray(p.com)
        I = R @ np.asarray(p.inertia) @ R.T
    if not p.varies:  # a constant placement: numpy, folded
        return p.mass, p.mass * r0, I + p.mass * (r0 @ r0 * np.eye(3) - np.outer(r0, r0))
    r = xp.asarray(r0, dtype) + xp.asarray(np.asarray(p.unit).T, dtype) @ a_k
    return p.mass, p.mass * r, xp.asarray(I, dtype) + p.mass * (xp.dot(r, r) * xp.eye(3, dtype=dtype)
                                                                 - xp.outer(r, r))


def _at_origin(p: Part) -> bool:
    """The part is its moving body itself: no rotation, no offset."""
    return np.array_equal(p.rotation, np.eye(3)) and not np.any(p.const) and not np.any(p.unit)


def _stack(rows, xp, dtype):
    return xp.stack([xp.stack([xp.asarray(v, dtype) for v in row]) for row in rows])


def _body(parts, a_k, xp, dtype):
    """(m, m c (3,), I_o (3, 3)) of one moving body's parts lumped, about its origin in its
    frame, at the model's masses: numpy when no part's placement depends on a_k."""
    terms = [_part_terms(p, a_k, xp, dtype) for p in parts]
    return tuple(functools.reduce(lambda x, y: x + y, [t[i] for t in terms]) for i in range(3))


def lumped(dyn: Dynamics, a_k, masses):
    """(n, 10): per moving body (m, m c, I_o), the ten standard inertial parameters of its parts
    lumped, about the body origin in the body frame (I_o as xx, xy, xz, yy, yz, zz), with the
    parts placed at a_k and every part's mass and inertia scaled by masses_b / mass0_b (link b's
    density scaled, its COM unchanged). numpy in, numpy out; else jax in ``masses``' dtype."""
    xp = np if isinstance(a_k, np.ndarray) and isinstance(masses, np.ndarray) else jnp
    dtype = np.float64 if xp is np else jnp.result_type(masses)
    out = []
    for b, ps in enumerate(dyn.parts):
        m, mc, I_o = _body(ps, a_k, xp, dtype)
        s = masses[b] / dyn.mass0[b]
        upper = [I_o[0, 0], I_o[0, 1], I_o[0, 2], I_o[1, 1], I_o[1, 2], I_o[2, 2]]
        out.append(xp.concatenate([xp.reshape(s * m, (1,)), s * xp.asarray(mc, dtype),
                                   s * xp.stack([xp.asarray(v, dtype) for v in upper])]))
    return xp.stack(out)


def parameters_of(dyn: Dynamics, a_k, masses):
    """(11 n,) a_d of :mod:`jaxhybrid.control.dynamic` for an arm read from MJCF: per moving body
    the ten lumped inertial parameters (:func:`lumped`) and the joint's armature."""
    xp = np if isinstance(a_k, np.ndarray) and isinstance(masses, np.ndarray) else jnp
    P = lumped(dyn, a_k, masses)
    arm_ = xp.asarray(np.asarray(dyn.armature, float)[:, None], P.dtype)
    return xp.concatenate([P, arm_], axis=1).reshape(-1)


def inertials(dyn: Dynamics, a_k, masses):
    """Per moving body (mass, COM (3,), inertia about the COM (3x3)) in the body frame, for the
    chain plant: Python floats where the lumped body does not depend on a_k (the COM then is
    constant and the inertia scales with masses_b), and a body that is one solid cylinder as
    the folded lists of :func:`jaxhybrid.robot.mjcf.solid_cylinder` at the draw's mass and tip,
    so the plant's algebra folds their structural zeros."""
    out = []
    for b, ps in enumerate(dyn.parts):
        s = masses[b] / dyn.mass0[b]
        if len(ps) == 1 and ps[0].cylinder is not None and _at_origin(ps[0]):
            # the body alone, a solid cylinder: folded lists at the draw's mass
            com, _, I_c = solid_cylinder(ps[0].tip(a_k), ps[0].cylinder[0], masses[b])
            out.append((masses[b], com, I_c))
            continue
        if not any(p.varies for p in ps):  # numpy: Python floats, folded
            m, mc, I_o = _body(ps, None, np, np.float64)
            c = mc / m
            I_c = I_o - m * (c @ c * np.eye(3) - np.outer(c, c))
            out.append((masses[b], [float(v) for v in c], [[folding.mul(s, float(v)) for v in row] for row in I_c]))
            continue
        dtype = jnp.result_type(masses)
        m, mc, I_o = _body(ps, a_k, jnp, dtype)
        c = jnp.asarray(mc, dtype) / m  # a numpy part's float64 must not promote a float32 run
        I_o = jnp.asarray(I_o, dtype)
        I_c = s * (I_o - m * (jnp.dot(c, c) * jnp.eye(3, dtype=c.dtype) - jnp.outer(c, c)))
        out.append((masses[b], [c[i] for i in range(3)], [[I_c[r, q] for q in range(3)] for r in range(3)]))
    return out
