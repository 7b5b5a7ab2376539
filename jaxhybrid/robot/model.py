"""Any serial arm of hinge joints, read from a compiled MuJoCo model (``mujoco.MjModel``).

:func:`from_mjmodel` walks the body tree from the tool site up to the base body and keeps what
the kinematic scheme needs as a static, hashable :class:`Robot` (Python floats, so that the
structural zeros and units of the model fold away before XLA sees them,
:mod:`jaxhybrid.robot.folding`):

* per body on the chain, its fixed placement in its parent: the rotation ``body_quat`` as a
  3x3 matrix and the translation ``body_pos``, each component either a kinematic parameter
  (an entry of a_k) or a constant; then its hinge (axis ``jnt_axis`` and anchor ``jnt_pos`` in
  the body frame), or none (a welded body);
* the tool site's placement in its body (``site_pos``, ``site_quat``).

Kinematic parameters (Property 2, eq. 3). a_k is the set of translational offsets along the
chain that are nonzero in the model (each nonzero component of a body's ``pos`` and of the tool
site's ``pos``), in chain order, or the list the user names (``parameters``); the others are
constants. The tool position is then h(theta, a_k) = Y_h(theta) a_k + h_c(theta), linear in
a_k (h_c = 0 when every offset is a parameter, as for the paper's arm, where this gives
a_k = (l1, l2, l3)), and J_p(theta, a_k) theta_dot = Y_p(theta, theta_dot) a_k + J_c theta_dot:
the adaptation (eqs. 11-18) needs only the difference J_p(a_hat) - J_p(a) = Y_p (a_hat - a).
Joint anchors (``jnt_pos``) are constants.

MuJoCo's compiler has already applied ``<default>`` classes, ``quat``/``euler``/``axisangle``
and ``<include>``, so every way of writing the model reads the same.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import warnings
from pathlib import Path

import numpy as np

from ..errors import ConfigError

MIN_JOINTS = 6
SNAP = 1e-12  # model entries this close to 0 or +-1 are taken as exactly 0 or +-1 (folding)
SHIPPED = ("paper", "ur5e", "panda")
MODELS = Path(__file__).parent / "models"
KEYFRAME_DEFAULT = "home"  # the posture keyframe read for theta0 ([robot] keyframe names another)


def snap(v: float) -> float:
    """0.0 or +-1.0 for an entry within SNAP of them (rounding of a quaternion's cos 90 deg),
    else the float itself."""
    v = float(v)
    for c in (0.0, 1.0, -1.0):
        if abs(v - c) <= SNAP:
            return c
    return v


def _mat(quat) -> tuple:
    import mujoco
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, float))
    return tuple(tuple(snap(x) for x in row) for row in m.reshape(3, 3))


def _identity(R) -> bool:
    return R == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclasses.dataclass(frozen=True)
class Link:
    """One body of the chain in its parent (the previous body, or the base)."""

    name: str
    rotation: tuple | None    # 3x3 fixed rotation (rows), None: identity
    offset_index: tuple       # per component: the index k of a_k, or -1 (a constant)
    offset_const: tuple       # per component: the constant (0.0 where structurally zero or a parameter)
    joint: str | None         # the hinge's name, None: a welded body
    axis: tuple | None        # unit hinge axis in the body frame
    anchor: tuple             # jnt_pos in the body frame (constant)


@dataclasses.dataclass(frozen=True)
class Robot:
    """The static structure of a serial hinge arm (changing it recompiles): the chain from the
    base body to the tool site, and the names of its joints and kinematic parameters."""

    name: str
    links: tuple              # of Link, base to tool
    tool: Link                # the tool site in the last body (joint None)
    parameters: tuple         # names of the entries of a_k, e.g. "forearm_link.z"

    @property
    def n(self) -> int:
        """Number of joints."""
        return sum(lk.joint is not None for lk in self.links)

    @property
    def n_k(self) -> int:
        """Number of kinematic parameters (entries of a_k)."""
        return len(self.parameters)

    @property
    def joints(self) -> tuple:
        return tuple(lk.joint for lk in self.links if lk.joint is not None)


@dataclasses.dataclass(frozen=True)
class ToolMount:
    """A tool placed on a body (a model without a tool site, a URDF link): a site named as the
    body is added to it at ``offset`` [m] with the orientation ``quat`` (w, x, y, z) in the
    body's frame, before the model is compiled (:func:`model_spec`)."""

    body: str
    offset: tuple = (0.0, 0.0, 0.0)
    quat: tuple = (1.0, 0.0, 0.0, 0.0)


def tool_name(tool) -> str:
    """The name of the tool site: the site itself, or a mount's body."""
    return tool.body if isinstance(tool, ToolMount) else tool


@dataclasses.dataclass(frozen=True)
class Loaded:
    """A robot read from a model: its structure, and the model's own numbers (not static)."""

    robot: Robot
    a_k: np.ndarray           # (n_k,) the model's values of the kinematic parameters [m]
    theta0: np.ndarray | None  # (n,) the keyframe 'home' at the chain's joints, if the model has it
    qpos_index: tuple         # qpos address of each chain joint in the MjModel
    body_ids: tuple           # MjModel body id of each moving body (one per joint), base to tool
    site_id: int
    source: str               # where it came from (a shipped name or a file path)
    base_name: str | None = None  # the base body (None: the world)
    limits: "Limits | None" = None  # the chain joints' rated limits (:func:`limits_of`)
    mount: ToolMount | None = None  # the tool site added to a body ([robot] tool_offset), None: the model's site
    labels: tuple = ()        # per kinematic parameter its figure label (TeX, robot.mjcf.LABEL_TEXT), or None


@dataclasses.dataclass(frozen=True)
class Limits:
    """The rated limits of the chain's joints that the model states (inf: none stated), in
    chain order, as MuJoCo C compiled them (radians, N m)."""

    joint_range: tuple        # ((lo, hi), ...) of each limited joint (jnt_range), (-inf, inf) otherwise
    torque: tuple             # rated |tau_i| [N m]: the tightest of the joint's actuatorfrcrange and, per
                              # actuator on it, forcerange x gear, or a motor's ctrlrange x gain x gear
    velocity: tuple           # rated |theta_dot_i| [rad/s]: <numeric name="velocity_limit/JOINT">


VELOCITY_NUMERIC = "velocity_limit/"  # MJCF has no speed limit: <custom><numeric name="velocity_limit/JOINT" data="v"/>


def limits_of(m, joint_ids) -> Limits:
    """The :class:`Limits` of the joints ``joint_ids`` (MjModel joint ids, chain order).

    Torque: an actuator's ``forcerange`` bounds its force, which the joint feels times ``gear``;
    a motor (fixed gain, no bias) with a ``ctrlrange`` is bounded by ctrlrange x gain x gear; the
    joint's actuators add up (one without a bound: none), and the joint's ``actuatorfrcrange``
    bounds the sum, as in MuJoCo C's qfrc_actuator. The symmetric bound min(|lo|, |hi|) is kept.
    Actuators on tendons or sites are not read (the cascade drives the joints with torque motors
    of its own)."""
    import mujoco
    JNT = mujoco.mjtObj.mjOBJ_JOINT
    index = {int(j): i for i, j in enumerate(joint_ids)}
    n = len(joint_ids)
    rng = [(-np.inf, np.inf)] * n
    tau = np.full(n, np.inf)
    vel = np.full(n, np.inf)
    sym = lambda lo, hi: min(abs(float(lo)), abs(float(hi)))
    for j, i in index.items():
        if m.jnt_limited[j]:
            rng[i] = (float(m.jnt_range[j, 0]), float(m.jnt_range[j, 1]))
        if m.jnt_actfrclimited[j]:
            tau[i] = min(tau[i], sym(*m.jnt_actfrcrange[j]))
        k = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, VELOCITY_NUMERIC + _name(m, JNT, j))
        if k >= 0 and m.numeric_size[k] >= 1:
            vel[i] = abs(float(m.numeric_data[m.numeric_adr[k]]))
    driven = np.zeros(n)  # the sum of each joint's actuator bounds (0: no actuator on it)
    for a in range(m.nu):
        j = int(m.actuator_trnid[a, 0])
        if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or j not in index:
            continue
        gear = abs(float(m.actuator_gear[a, 0]))
        if m.actuator_forcelimited[a]:
            bound = sym(*m.actuator_forcerange[a]) * gear
        elif (m.actuator_ctrllimited[a] and m.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
              and m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE):
            bound = sym(*m.actuator_ctrlrange[a]) * abs(float(m.actuator_gainprm[a, 0])) * gear
        else:
            bound = np.inf
        driven[index[j]] += bound
    tau = np.minimum(tau, np.where(driven > 0, driven, np.inf))
    return Limits(tuple(rng), tuple(float(x) for x in tau), tuple(float(x) for x in vel))


def _name(m, kind, i: int) -> str:
    import mujoco
    return mujoco.mj_id2name(m, kind, i) or f"{'body' if kind == mujoco.mjtObj.mjOBJ_BODY else 'object'}{i}"


def body_path(m, body: int, ancestor: int = 0) -> list[int] | None:
    """The bodies from ``ancestor`` (excluded) down to ``body`` (included) in a compiled MjModel,
    ancestor first; None when ``ancestor`` is not an ancestor of ``body`` (the world, 0, is every
    body's)."""
    path, b = [], int(body)
    while b != ancestor:
        if b == 0:
            return None
        path.append(b)
        b = int(m.body_parentid[b])
    return path[::-1]


def _tool_site(m, tool: str, where: str) -> int:
    """The id of the tool site ``tool``; else a ConfigError listing the model's sites, with how to
    put the tool on a body instead."""
    import mujoco
    SITE, BODY = mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_BODY
    site_id = mujoco.mj_name2id(m, SITE, tool)
    if site_id >= 0:
        return site_id
    sites = [_name(m, SITE, i) for i in range(m.nsite)]
    from ..errors import did_you_mean
    hint = (f"; it has a <body name={tool!r}>: put the tool on it with {where}.tool_offset = [x, y, z], the "
            f"tool point in the body's frame [m] (and {where}.tool_quat, its orientation)"
            if mujoco.mj_name2id(m, BODY, tool) >= 0 else
            f"; or name a body (a URDF link) with {where}.tool and the tool point in its frame with "
            f"{where}.tool_offset = [x, y, z]")
    raise ConfigError(f"{where}.tool = {tool!r}: the model has no <site name={tool!r}>"
                      + did_you_mean(tool, sites, "{!r}")
                      + (f"; its sites: {', '.join(sites)}" if sites else "; it has no sites") + hint,
                      field=f"{where}.tool")


def _keyframe(m, keyframe: str, where: str) -> int:
    """The id of the posture keyframe (-1: the default one, absent); a named one that is missing
    is a ConfigError listing the model's keyframes."""
    import mujoco
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, keyframe)
    if key < 0 and keyframe != KEYFRAME_DEFAULT:
        keys = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_KEY, i) or f"(unnamed {i})" for i in range(m.nkey)]
        from ..errors import did_you_mean
        raise ConfigError(f"{where}.keyframe = {keyframe!r}: the model has no <key name={keyframe!r}>"
                          + did_you_mean(keyframe, keys, "{!r}")
                          + (f"; its keyframes: {', '.join(keys)}" if keys else "; it has no keyframes"),
                          field=f"{where}.keyframe")
    return key


def _chain_bodies(m, site_id: int, base: str | None, tool: str, where: str) -> list[int]:
    """The bodies from ``base`` (None: the world; excluded) to the tool site's body; a base that is
    missing or not an ancestor of the site is a ConfigError."""
    import mujoco
    base_id = 0
    if base:
        base_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, base)
        if base_id < 0:
            raise ConfigError(f"{where}.base = {base!r}: the model has no <body name={base!r}>",
                              field=f"{where}.base")
    chain = body_path(m, int(m.site_bodyid[site_id]), base_id)
    if chain is None:
        raise ConfigError(f"{where}.base = {base!r}: body {base!r} is not an ancestor of the tool site "
                          f"{tool!r}", field=f"{where}.base")
    return chain


def _hinge_of(m, b: int, bname: str, tool: str, where: str) -> int | None:
    """The id of body b's joint (None: welded); two joints, or one that is not a hinge, is a
    ConfigError naming the MJCF element."""
    import mujoco
    nj = int(m.body_jntnum[b])
    if nj > 1:
        raise ConfigError(f"{where}.model: <body name={bname!r}> has {nj} joints; a serial arm has one hinge "
                          f"per body", field=f"{where}.model")
    if nj == 0:
        return None
    j = int(m.body_jntadr[b])
    if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
        kind = {0: "free", 1: "ball", 2: "slide"}.get(int(m.jnt_type[j]), "non-hinge")
        raise ConfigError(f"{where}.model: <joint name={_name(m, mujoco.mjtObj.mjOBJ_JOINT, j)!r}> in "
                          f"<body name={bname!r}> is a {kind} joint; the chain from the base to site {tool!r} "
                          f"must be hinges only", field=f"{where}.model")
    return j


def from_mjmodel(m, tool: str, base: str | None = None, parameters=None, name: str = "robot",
                 where: str = "robot", keyframe: str = KEYFRAME_DEFAULT) -> Loaded:
    """The serial hinge chain of ``m`` from body ``base`` (None: the world) to the site ``tool``.

    ``parameters``: names of the offsets to adapt ("BODY.x|y|z", the tool site as "SITE.x|y|z");
    None: every nonzero one. A missing site or body, a chain that is not hinges (a slide, ball
    or free joint, two joints in one body) or fewer than six joints is a ConfigError that names
    the MJCF element. One walk down the chain builds the links and the parameter list together
    (the nested ``offset`` rule numbers the parameters as it meets them): 78 lines."""
    import mujoco
    BODY = mujoco.mjtObj.mjOBJ_BODY
    site_id = _tool_site(m, tool, where)
    chain = _chain_bodies(m, site_id, base, tool, where)

    wanted = None if parameters is None else list(parameters)
    names, a_k, links, qpos, moving, joint_ids = [], [], [], [], [], []

    base_fixed = []  # the offsets before the first joint: the base's, not a_k's (their Y_p column is zero)

    def offset(label, pos, before_joint=False):
        idx, const = [], []
        for c, v in zip("xyz", pos):
            v = snap(v)
            key = f"{label}.{c}"
            if before_joint:
                base_fixed.append(key)
                idx.append(-1)
                const.append(v)
                continue
            adapt = (v != 0.0) if wanted is None else key in wanted
            if adapt:
                idx.append(len(names))
                const.append(0.0)
                names.append(key)
                a_k.append(float(pos["xyz".index(c)]))
            else:
                idx.append(-1)
                const.append(v)
        return tuple(idx), tuple(const)

    for b in chain:
        bname = _name(m, BODY, b)
        R = _mat(m.body_quat[b])
        idx, const = offset(bname, m.body_pos[b], before_joint=not joint_ids)
        j = _hinge_of(m, b, bname, tool, where)
        joint = axis = None
        anchor = (0.0, 0.0, 0.0)
        if j is not None:
            joint, axis = _name(m, mujoco.mjtObj.mjOBJ_JOINT, j), tuple(snap(v) for v in m.jnt_axis[j])
            anchor = tuple(snap(v) for v in m.jnt_pos[j])
            qpos.append(int(m.jnt_qposadr[j]))
            moving.append(b)
            joint_ids.append(j)
        links.append(Link(bname, None if _identity(R) else R, idx, const, joint, axis, anchor))
    R = _mat(m.site_quat[site_id])
    idx, const = offset(tool, m.site_pos[site_id])
    tool_link = Link(tool, None if _identity(R) else R, idx, const, None, None, (0.0, 0.0, 0.0))
    if wanted is not None:
        fixed = [p for p in wanted if p in base_fixed]
        if fixed:
            raise ConfigError(f"{where}.parameters: {fixed[0]!r} lies before the first joint: it moves the whole arm "
                              f"rigidly, its column of Y_p is zero, so it cannot adapt (it is part of the base, "
                              f"fixed at the model's value)", field=f"{where}.parameters")
        unknown = [p for p in wanted if p not in names]
        if unknown:
            raise ConfigError(f"{where}.parameters: {unknown[0]!r} is not an offset of the chain to site {tool!r} "
                              f"(names: BODY.x, BODY.y, BODY.z or {tool}.x|y|z)", field=f"{where}.parameters")
    n = len(qpos)
    if n < MIN_JOINTS:
        raise ConfigError(f"{where}.model: the chain from {base or 'the world'!r} to site {tool!r} has {n} hinge "
                          f"joint{'s' if n != 1 else ''}; the pose/force task needs at least {MIN_JOINTS}",
                          field=f"{where}.model")
    if not names:
        raise ConfigError(f"{where}.parameters: no kinematic parameter to adapt", field=f"{where}.parameters")
    key = _keyframe(m, keyframe, where)
    theta0 = None if key < 0 else np.asarray(m.key_qpos[key][qpos], float)
    robot = Robot(name, tuple(links), tool_link, tuple(names))
    return Loaded(robot, np.asarray(a_k, float), theta0, tuple(qpos), tuple(moving), site_id, name, base or None,
                  limits_of(m, joint_ids), labels=tuple(_label(m, p) for p in names))


def _label(m, parameter: str) -> str | None:
    """The model's figure label of a kinematic parameter, ``<text name="label/BODY.x" data="..."/>``."""
    import mujoco
    from .mjcf import LABEL_TEXT
    k = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXT, LABEL_TEXT + parameter)
    if k < 0:
        return None
    return bytes(m.text_data[m.text_adr[k]:m.text_adr[k] + m.text_size[k]]).split(b"\0")[0].decode() or None


def compile_model(model: str, where: str = "robot", mount: ToolMount | None = None):
    """The mujoco.MjModel of a shipped name, an MJCF file or a URDF file (:func:`model_spec`), with
    the tool site of ``mount`` added; an unreadable or invalid file is a ConfigError naming it and
    MuJoCo's message. MuJoCo's warning of a NaN in the XML (on stderr and in ./MUJOCO_LOG.TXT) is
    held back: :func:`check_numbers` names the element instead; other warnings become Python
    warnings (RuntimeWarning, shown on stderr)."""
    import mujoco
    with mujoco_warnings():
        if model in SHIPPED and mount is None:
            return mujoco.MjModel.from_xml_path(str(MODELS / f"{model}.xml"))
        path = None if model in SHIPPED else _existing(model, where)
        try:
            if path is not None and not is_urdf(path) and mount is None:
                return mujoco.MjModel.from_xml_path(str(path))
            return model_spec(model, where, mount).compile()
        except ValueError as e:
            msg = " ".join(str(e).split())
            raise ConfigError(f"{where}.model = {_short(model)}: MuJoCo cannot compile it: {msg}",
                              field=f"{where}.model") from None


def _existing(model: str, where: str) -> Path:
    """The path of a model file, or a ConfigError: not found, and from which folder."""
    path = Path(model)
    if not _is_file(path):
        import os
        seen = "not found" if not _exists(path) else "not a regular file"
        folder = "" if path.is_absolute() else f" (relative paths are read from the working folder {os.getcwd()})"
        raise ConfigError(f"{where}.model = {_short(model)}: {seen}{folder}; allowed: a shipped robot "
                          f"({', '.join(map(repr, SHIPPED))}), an MJCF or a URDF file", field=f"{where}.model")
    return path


def is_urdf(path) -> bool:
    """A URDF file: its suffix, or a <robot> root element."""
    path = Path(path)
    if path.suffix.lower() == ".urdf":
        return True
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    import re
    m = re.search(rb"<\s*([A-Za-z_][\w:.-]*)", re.sub(rb"<\?.*?\?>|<!--.*?-->", b"", head, flags=re.S))
    return bool(m) and m.group(1) == b"robot"


def model_spec(model: str, where: str = "robot", mount: ToolMount | None = None):
    """The mujoco.MjSpec of a shipped name, an MJCF file or a URDF file, with the tool site of
    ``mount`` added to its body.

    A URDF (ROS) is read by MuJoCo's own URDF parser after :func:`urdf_for_mujoco`: every link
    stays a body (fixed joints included, so a tool link such as ``tool0`` can carry the tool),
    ``<limit effort>`` is each joint's rated torque (MuJoCo reads it as actuatorfrcrange) and
    ``<limit velocity>`` its rated speed (added as ``velocity_limit/JOINT``), and the meshes a
    ``package://`` path names (which need ROS to resolve) are left out."""
    import mujoco
    path = model_path(model)
    if is_urdf(path):
        text, speeds = urdf_for_mujoco(path.read_text(errors="replace"))
        spec = mujoco.MjSpec.from_string(text)
        spec.meshdir = str(path.resolve().parent)
        for joint, v in speeds.items():
            spec.add_numeric(name=VELOCITY_NUMERIC + joint, data=[v], size=1)
    else:
        spec = mujoco.MjSpec.from_file(str(path))
    if mount is not None:
        body = spec.body(mount.body)
        if body is None:
            bodies = [b.name for b in spec.bodies if b.name]
            from ..errors import did_you_mean
            raise ConfigError(f"{where}.tool = {mount.body!r}: with {where}.tool_offset the tool is placed on a body, "
                              f"and the model has no <body name={mount.body!r}>"
                              + did_you_mean(mount.body, bodies, "{!r}")
                              + f"; its bodies: {', '.join(bodies)}", field=f"{where}.tool")
        if spec.site(mount.body) is not None:
            raise ConfigError(f"{where}.tool = {mount.body!r}: the model already has a <site name={mount.body!r}>; "
                              f"name it without {where}.tool_offset (the site places the tool), or another body",
                              field=f"{where}.tool_offset")
        body.add_site(name=mount.body, pos=list(mount.offset), quat=list(mount.quat))
    return spec


def urdf_for_mujoco(text: str) -> tuple[str, dict]:
    """(the URDF text MuJoCo compiles, {joint: rated speed [rad/s]}): a ``<mujoco><compiler
    fusestatic="false"/></mujoco>`` extension (every link a body), the visuals dropped (MuJoCo
    discards them anyway) and the collision meshes of ``package://`` paths; the speeds read from
    each joint's ``<limit velocity>``."""
    import xml.etree.ElementTree as ET
    root = ET.fromstring(text)
    speeds = {}
    for j in root.findall("joint"):
        lim = j.find("limit")
        if lim is not None and lim.get("velocity") not in (None, "") and float(lim.get("velocity")) > 0:
            speeds[j.get("name")] = float(lim.get("velocity"))
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                mesh = el.find("geometry/mesh")
                if tag == "visual" or (mesh is not None and mesh.get("filename", "").startswith("package://")):
                    link.remove(el)
    ext = root.find("mujoco")
    if ext is None:
        ext = ET.SubElement(root, "mujoco")
    comp = ext.find("compiler")
    if comp is None:
        comp = ET.SubElement(ext, "compiler")
    comp.set("fusestatic", "false")
    return ET.tostring(root, encoding="unicode"), speeds


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except OSError:
        return False


def _is_file(path: Path) -> bool:
    """A regular file at ``path``; False for any path the OS refuses (too long, a loop, ...)."""
    try:
        return path.is_file()
    except OSError:
        return False


def _short(text: str, limit: int = 400) -> str:
    """repr of a user's text, cut to ``limit`` characters (an error line never echoes megabytes)."""
    r = repr(text)
    return r if len(r) <= limit else f"{r[:limit]}... ({len(text)} characters)"


@contextlib.contextmanager
def mujoco_warnings():
    """MuJoCo's warnings while parsing or compiling, caught instead of printed and logged to
    ./MUJOCO_LOG.TXT; on leaving, all but the NaN warning (a model with a NaN is refused by
    :func:`check_numbers`, naming the element) are issued as Python warnings."""
    import mujoco
    caught: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(caught.append)
    try:
        yield caught
    finally:
        mujoco.set_mju_user_warning(previous)
        for w in caught:  # the library never prints: Python's warnings show them (or a caller filters them)
            if "'NaN'" not in w:
                warnings.warn(f"MuJoCo: {w}", RuntimeWarning, stacklevel=3)


# MjModel's element arrays, by prefix: the MJCF element and the model's count of them.
ELEMENTS = {"body": ("body", "nbody"), "jnt": ("joint", "njnt"), "dof": ("joint", "nv"), "geom": ("geom", "ngeom"),
            "site": ("site", "nsite"), "cam": ("camera", "ncam"), "light": ("light", "nlight"),
            "mesh": ("mesh", "nmesh"), "mat": ("material", "nmat"), "pair": ("pair", "npair"),
            "eq": ("equality", "neq"), "tendon": ("tendon", "ntendon"), "actuator": ("actuator", "nu"),
            "sensor": ("sensor", "nsensor"), "key": ("key", "nkey"), "hfield": ("hfield", "nhfield"),
            "flex": ("flex", "nflex"), "skin": ("skin", "nskin")}
# Arrays checked first: what the MJCF writes (the others are derived from them, e.g. body_subtreemass,
# and would name another element than the one at fault). The geoms come before the bodies' inertials,
# which MuJoCo infers from the geoms of a body without <inertial> (an inf geom size, an inf body mass).
WRITTEN = ("geom_pos", "geom_quat", "geom_size", "body_pos", "body_quat", "body_ipos", "body_iquat", "body_mass",
           "body_inertia", "jnt_pos", "jnt_axis", "jnt_range", "jnt_stiffness", "dof_armature", "dof_damping",
           "dof_frictionloss", "site_pos", "site_quat", "site_size", "key_qpos")
ATTRIBUTES = {"ipos": "<inertial> pos", "iquat": "<inertial> quat", "inertia": "<inertial> diaginertia",
              "mass": "mass", "quat": "orientation (quat)"}
USER_DATA = ("numeric_data", "tuple_objprm", "text_data")  # and every *_user: never read by a simulator


def check_numbers(m, model: str, where: str = "robot") -> None:
    """Every number of the compiled model is finite: a NaN or inf (``pos="nan"``, ``mass="inf"``)
    makes every draw non-finite, so it is a ConfigError naming the element and its attribute."""
    arrays = [f for f in dir(m) if "_" in f and not f.startswith("_") and f.split("_")[0] in ELEMENTS
              and not f.endswith("_user") and f not in USER_DATA]
    for f in (*WRITTEN, *sorted(set(arrays) - set(WRITTEN))):
        v = getattr(m, f, None)
        if not isinstance(v, np.ndarray) or v.dtype.kind != "f" or v.size == 0 or np.all(np.isfinite(v)):
            continue
        prefix, attr = f.split("_", 1)
        tag, count = ELEMENTS[prefix]
        rows = v.reshape(len(v), -1) if v.ndim else v.reshape(1, 1)
        i = int(np.flatnonzero(~np.all(np.isfinite(rows), axis=1))[0])
        what = f"the model's {f}[{i}]" if len(v) != getattr(m, count, -1) else _element(m, prefix, i)
        label = ATTRIBUTES.get(attr, attr) if prefix == "body" else attr
        values = [float(x) for x in rows[i]]
        raise ConfigError(f"{where}.model = {model!r}: {what} {label} = {values[0] if len(values) == 1 else values} "
                          f"is not finite; allowed: finite numbers (every number of the model)", field=f"{where}.model")


def _element(m, prefix: str, i: int) -> str:
    """'<body name='forearm_link'>', or for an unnamed element its index and body."""
    import mujoco
    if prefix == "dof":
        prefix, i = "jnt", int(m.dof_jntid[i])
    tag = ELEMENTS[prefix][0]
    kind = getattr(mujoco.mjtObj, f"mjOBJ_{tag.upper()}", None)
    name = mujoco.mj_id2name(m, kind, i) if kind is not None else None
    if name:
        return f"<{tag} name={name!r}>"
    body = getattr(m, f"{prefix}_bodyid", None)
    inside = f" in <body name={_name(m, mujoco.mjtObj.mjOBJ_BODY, int(body[i]))!r}>" if body is not None else ""
    return f"<{tag}> number {i}{inside}"


def check_home(m, model: str, where: str = "robot", keyframe: str = "home", mount: ToolMount | None = None) -> None:
    """The posture keyframe (``home``, or ``[robot] keyframe``) gives one qpos value per entry of
    qpos: MuJoCo fills a short ``qpos`` with the model's qpos0 (zeros) and keeps quiet, which
    would give a theta0 of zeros (read from the keyframe as written, :class:`mujoco.MjSpec`)."""
    import mujoco
    if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, keyframe) < 0:
        return
    with mujoco_warnings():
        spec = model_spec(model, where, mount)
    n = len(spec.key(keyframe).qpos)
    if n != m.nq:
        raise ConfigError(f"{where}.model = {model!r}: <key name={keyframe!r}> has {n} qpos values, the model has "
                          f"{m.nq} (nq); allowed: qpos with one value per joint coordinate (MuJoCo would fill the "
                          f"missing ones with zeros)", field=f"{where}.model")


TOOL_DEFAULT = "tool"


def load(model: str = "paper", tool: str = TOOL_DEFAULT, base: str | None = None, parameters: tuple | None = None,
         where: str = "robot", keyframe: str = KEYFRAME_DEFAULT) -> Loaded:
    """A shipped robot ('paper', 'ur5e', 'panda') or an MJCF file, as a :class:`Loaded` (cached per
    process while the file's size and modification time stay the same)."""
    return _load(model, file_stamp(model), tool, base, None if parameters is None else tuple(parameters), where,
                 keyframe)


def file_stamp(model: str):
    """(mtime, size) of a model file, None for a shipped name (the caches' key on the file)."""
    path = None if model in SHIPPED else Path(model)
    return (path.stat().st_mtime_ns, path.stat().st_size) if path is not None and _is_file(path) else None


@functools.lru_cache(maxsize=32)
def _load(model, stamp, tool, base, parameters, where, keyframe=KEYFRAME_DEFAULT) -> Loaded:
    del stamp  # Unused: part of the cache key only.
    mount = tool if isinstance(tool, ToolMount) else None
    m = compile_model(model, where, mount)
    check_numbers(m, model, where)
    check_home(m, model, where, keyframe, mount)
    name = model if model in SHIPPED else Path(model).stem
    loaded = from_mjmodel(m, tool_name(tool), base, parameters, name, where, keyframe)
    return dataclasses.replace(loaded, source=model, mount=mount)


def compile_loaded(loaded: Loaded):
    """The mujoco.MjModel a Loaded robot was read from (its file, with its tool mount)."""
    return compile_model(loaded.source, mount=loaded.mount)


def paper() -> Robot:
    """The paper's arm (SPEC §2) as a Robot: a_k = (l1, l2, l3) (:func:`load` caches it)."""
    return load("paper").robot


def model_path(model: str) -> Path:
    """The model file of a shipped name or a path."""
    return MODELS / f"{model}.xml" if model in SHIPPED else Path(model)


def mjcf_with(loaded: Loaded, a_k, surface=None) -> str:
    """The robot's MJCF (read with mujoco.MjSpec, so includes and defaults resolve) with the
    kinematic parameters set to ``a_k`` and, given ``surface`` = (kind, center, axis, radius) in
    the base frame, the static contact surface ``surface`` on the base body
    (:func:`jaxhybrid.robot.mjcf.add_surface`; for viewing and MuJoCo's own contact). Meshes
    stay referenced by their files."""
    return spec_with(loaded, a_k, surface).to_xml()


def spec_with(loaded: Loaded, a_k, surface=None):
    """The mujoco.MjSpec of :func:`mjcf_with`."""
    from .mjcf import add_surface
    spec = model_spec(loaded.source, mount=loaded.mount)
    tool = loaded.robot.tool.name
    for name, v in zip(loaded.robot.parameters, np.asarray(a_k, float)):
        owner, comp = name.rsplit(".", 1)
        el = spec.site(tool) if owner == tool else spec.body(owner)
        pos = np.array(el.pos, float)
        pos["xyz".index(comp)] = v
        el.pos = pos
    if surface is not None:
        add_surface(spec.worldbody if not loaded.base_name else spec.body(loaded.base_name), *surface)
    return spec
