"""MJCF (MuJoCo XML) model of the 6-DoF DH arm, generated from the DH table (SPEC §2).

The kinematics are exactly those of :mod:`jaxhybrid.robot.kinematics` (standard DH, zero joint
offsets, A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)):

* The model's world frame is the base frame b = DH frame 0 (z up, gravity -9.81 along z).
* Body ``link{i}`` (i = 1..6) carries the hinge ``joint{i}`` about its local z axis through its
  origin, so after the joint rotation the body frame is DH frame i-1 composed with
  Rz(theta_i). ``link1`` sits at the world origin with identity orientation.
* Body ``link{i+1}`` is placed in ``link{i}`` at the fixed transform Tz(d_i) Tx(a_i) Rx(alpha_i),
  i.e. ``pos = (a_i, 0, d_i)`` and ``quat = (cos(alpha_i/2), sin(alpha_i/2), 0, 0)`` (MuJoCo
  quaternions are scalar-first). Hence the frame of ``link{i+1}`` at joint angle 0 is DH frame i.
* The site ``tool`` in ``link6`` is at Tz(d_6) Tx(a_6) Rx(alpha_6), so the site frame equals DH
  frame 6 = the tool frame e (site_xpos = p, site_xmat = R_be, tool z axis = z_6).

Mass properties. The paper publishes no dynamic parameters, so plausible ones for a small
arm (link lengths ~0.1-0.3 m) are chosen and written as explicit ``<inertial>`` elements
(``inertiafromgeom="false"``; geoms are visual only):

* masses ``LINK_MASSES`` = 3.0, 2.5, 2.0, 1.5, 1.0, 0.5 kg (link1..link6),
* radii ``LINK_RADII`` = 0.045, 0.040, 0.035, 0.030, 0.025, 0.020 m,
* each link is a solid homogeneous cylinder of that mass and radius. For a link whose fixed
  offset (a_i, 0, d_i) is non-zero (links 2, 4, 6) the cylinder runs from the body origin to the
  child origin: centre of mass at the midpoint, principal inertias
  I_axial = m r^2 / 2, I_perp = m (3 r^2 + L^2) / 12, principal axis along the link (``quat``).
  For a zero-length link (1, 3, 5: pure "wrist/shoulder" rotations) it is a hub cylinder of
  length 2 r along the joint axis centred on the joint: I_zz = m r^2 / 2,
  I_xx = I_yy = m (3 r^2 + (2 r)^2) / 12.
  The masses do not change with the link lengths; the inertias do, through L.
* Visual geoms: capsules along the non-zero links and short cylinders on the hubs, all with
  ``contype=0 conaffinity=0`` (no self-collision). A sphere ``tool_tip`` of radius
  ``tool_radius`` at the tool site is the only arm geom that collides (contype = conaffinity = 1).

Keyframe ``home``: the paper's initial posture theta0 (SPEC §3), the convention of MuJoCo
Menagerie models that :mod:`jaxhybrid.robot.model` reads.

Joints: unlimited hinges, damping 0, ``armature`` ``ARMATURE`` = 0.01 kg m^2 (a small reflected
rotor inertia that keeps the joint-space inertia well conditioned; note that it adds 0.01 to
the diagonal of M(theta) relative to a rigid-body model without rotors). Actuators: one
``<motor>`` per joint, gear 1, ``ctrllimited="false"`` (torque in N m). Options: timestep
0.001 s, integrator RK4.

If ``cylinder = (center, axis, radius)`` is given, a static world geom ``surface`` (MuJoCo
cylinder from center - 0.3 axis to center + 0.3 axis, i.e. half-length 0.3 m) is added for
viewing; it has contype = conaffinity = 1 so it could collide with the tool tip.

Only numpy is used here (the DH table is evaluated as ``DH_D @ links`` etc.).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..files import write_text
from .kinematics import DH_A, DH_ALPHA, DH_D, N_JOINTS, THETA0_PAPER

MODEL_NAME = "jaxhybrid_arm"
LINK_MASSES = np.array([3.0, 2.5, 2.0, 1.5, 1.0, 0.5])  # [kg]
LINK_RADII = np.array([0.045, 0.040, 0.035, 0.030, 0.025, 0.020])  # [m]
ARMATURE = 0.01  # [kg m^2]
TIMESTEP = 0.001  # [s]
GRAVITY = 9.81  # [m/s^2], along -z of the base frame
SURFACE_HALF_LENGTH = 0.3  # [m]
_LINK_EPS = 1e-9  # offsets shorter than this are treated as zero-length (hub) links


def _fmt(x) -> str:
    """Space-separated shortest round-trip repr of floats (exact double precision)."""
    return " ".join(repr(float(v)) for v in np.atleast_1d(np.asarray(x, float)))


def _quat_z_to(u) -> np.ndarray:
    """Scalar-first unit quaternion of the shortest rotation taking e_z to the unit vector u."""
    u = np.asarray(u, float)
    u = u / np.linalg.norm(u)
    c = float(u[2])  # cos of the angle between e_z and u
    if c < -1.0 + 1e-12:
        return np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x
    axis = np.cross([0.0, 0.0, 1.0], u)  # |axis| = sin(angle)
    q = np.array([1.0 + c, *axis])  # = 2 cos(h) (cos h, sin h n), h = angle/2
    return q / np.linalg.norm(q)


def dh_table_np(links):
    """(d_i, a_i, alpha_i) for the six joints at link lengths ``links`` = [l1, l2, l3] (numpy)."""
    links = np.asarray(links, float).reshape(3)
    return DH_D @ links, DH_A @ links, np.asarray(DH_ALPHA, float)


# <custom><numeric name="solid_cylinder/BODY" data="r"/>: a body whose inertia follows its length
# (solid_cylinder; read by plants.arm.dynamics_from_mjmodel)
CYLINDER_NUMERIC = "solid_cylinder/"
# <custom><text name="label/BODY.x" data="l_1"/>: the figures' name of a kinematic parameter (TeX)
LABEL_TEXT = "label/"


def solid_cylinder(tip, radius: float, mass):
    """A solid homogeneous cylinder of ``radius`` [m] and ``mass`` [kg] from its body's origin to
    the point ``tip`` (3 scalars in the body frame, the algebra of :mod:`jaxhybrid.robot.folding`:
    a structurally zero component is the Python float 0.0 and stays folded; the mass may be
    traced): (COM (3,), principal inertias (I_perp, I_perp, I_axial), inertia about the COM (3x3)
    in the body frame), with L = |tip|, u = tip / L,

        c = tip / 2,   I_perp = m (3 r^2 + L^2) / 12,   I_axial = m r^2 / 2,
        I = I_perp 1 + (I_axial - I_perp) u u^T.

    A tip along one axis e gives u u^T = e e^T exactly (its sign drops out), whatever the length.
    The paper's arm (SPEC §2) is made of these: its inertias follow the drawn link lengths."""
    from .folding import add, isconst, mul, total
    nz = [i for i in range(3) if not (isconst(tip[i]) and tip[i] == 0.0)]
    if not nz:
        raise ValueError("a solid cylinder needs a tip away from its body's origin")
    L2 = total(mul(tip[i], tip[i]) for i in nz)
    r2 = float(radius) ** 2
    i_perp = mul(mass, add(mul(L2, 1.0 / 12.0), r2 / 4.0))
    i_ax = mul(mass, r2 / 2.0)
    if len(nz) == 1:
        I = [[(i_ax if r == nz[0] else i_perp) if r == c else 0.0 for c in range(3)] for r in range(3)]
    else:
        w = (i_ax - i_perp) / L2
        I = [[add(i_perp if r == c else 0.0, mul(w, mul(tip[r], tip[c]))) for c in range(3)] for r in range(3)]
    return [mul(t, 0.5) for t in tip], (i_perp, i_perp, i_ax), I


def link_inertial(i: int, d: float, a: float, mass: float | None = None) -> dict:
    """Mass properties of link i (0-based) in its body frame: pos, quat, mass, diaginertia
    (``mass`` defaults to ``LINK_MASSES[i]``): a :func:`solid_cylinder` along the link's offset,
    or for a zero-length link a hub of length 2 r on the joint axis."""
    m, r = float(LINK_MASSES[i] if mass is None else mass), float(LINK_RADII[i])
    offset = np.array([a, 0.0, d])
    if float(np.linalg.norm(offset)) > _LINK_EPS:
        pos, principal, _ = solid_cylinder([float(v) for v in offset], r, m)
        return dict(pos=np.asarray(pos), quat=_quat_z_to(offset), mass=m, diaginertia=np.asarray(principal))
    i_perp = m * (3.0 * r**2 + (2.0 * r)**2) / 12.0
    return dict(pos=np.zeros(3), quat=np.array([1.0, 0.0, 0.0, 0.0]), mass=m,
                diaginertia=np.array([i_perp, i_perp, m * r**2 / 2.0]))


def _rx_quat(alpha: float) -> np.ndarray:
    return np.array([np.cos(alpha / 2.0), np.sin(alpha / 2.0), 0.0, 0.0])


def arm_mjcf(links, cylinder=None, tool_radius: float = 0.01, masses=None) -> str:
    """MJCF string of the arm with link lengths ``links`` = [l1, l2, l3] [m].

    ``cylinder``: optional (center (3,), axis (3,), radius) of a static world cylinder
    ``surface`` (viewing / contact with the ``tool_tip`` sphere). ``masses``: the six link
    masses [kg] (default ``LINK_MASSES``); the inertias follow from them.

    A template written top to bottom, one line of MJCF per element (92 lines): splitting it would
    scatter one file's text over several functions.
    """
    d, a, alpha = dh_table_np(links)
    masses = LINK_MASSES if masses is None else np.asarray(masses, float).reshape(N_JOINTS)
    lines = [
        f'<mujoco model="{MODEL_NAME}">',
        '  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>',
        f'  <option timestep="{_fmt(TIMESTEP)}" integrator="RK4" gravity="0 0 {_fmt(-GRAVITY)}"/>',
        "  <default>",
        f'    <joint type="hinge" axis="0 0 1" pos="0 0 0" limited="false" damping="0"'
        f' armature="{_fmt(ARMATURE)}"/>',
        '    <geom contype="0" conaffinity="0" rgba="0.6 0.6 0.7 1"/>',
        '    <motor ctrllimited="false" gear="1"/>',
        "  </default>",
        "  <worldbody>",
        '    <light name="light" pos="0 0 2" dir="0 0 -1" directional="true"/>',
        '    <geom name="floor" type="plane" size="1 1 0.01" pos="0 0 -0.3"'
        ' rgba="0.85 0.85 0.85 1"/>',
        '    <geom name="base_geom" type="cylinder" size="0.06 0.02" pos="0 0 -0.02"'
        ' rgba="0.3 0.3 0.3 1"/>',
    ]
    if cylinder is not None:
        center, axis, radius = cylinder
        center = np.asarray(center, float).reshape(3)
        axis = np.asarray(axis, float).reshape(3)
        axis = axis / np.linalg.norm(axis)
        p0 = center - SURFACE_HALF_LENGTH * axis
        p1 = center + SURFACE_HALF_LENGTH * axis
        lines.append(
            f'    <geom name="surface" type="cylinder" fromto="{_fmt(np.r_[p0, p1])}"'
            f' size="{_fmt(float(radius))}" contype="1" conaffinity="1"'
            ' rgba="0.2 0.6 0.9 0.4"/>'
        )

    indent = "    "
    closes = []
    for i in range(N_JOINTS):
        if i == 0:
            lines.append(f'{indent}<body name="link1" pos="0 0 0" quat="1 0 0 0">')
        else:  # link{i+1} at Tz(d_i) Tx(a_i) Rx(alpha_i) relative to link{i} (0-based i-1)
            j = i - 1
            lines.append(
                f'{indent}<body name="link{i + 1}" pos="{_fmt([a[j], 0.0, d[j]])}"'
                f' quat="{_fmt(_rx_quat(alpha[j]))}">'
            )
        ind = indent + "  "
        inert = link_inertial(i, d[i], a[i], masses[i])
        lines.append(
            f'{ind}<inertial pos="{_fmt(inert["pos"])}" quat="{_fmt(inert["quat"])}"'
            f' mass="{_fmt(inert["mass"])}" diaginertia="{_fmt(inert["diaginertia"])}"/>'
        )
        lines.append(f'{ind}<joint name="joint{i + 1}"/>')
        r = float(LINK_RADII[i])
        # hub around the joint axis (visual), and a capsule along the link offset if non-zero
        lines.append(
            f'{ind}<geom name="hub{i + 1}" type="cylinder" size="{_fmt([r, r])}"'
            ' rgba="0.9 0.5 0.1 1"/>'
        )
        offset = np.array([a[i], 0.0, d[i]])
        if np.linalg.norm(offset) > _LINK_EPS:
            lines.append(
                f'{ind}<geom name="link{i + 1}_geom" type="capsule"'
                f' fromto="{_fmt(np.r_[np.zeros(3), offset])}" size="{_fmt(0.8 * r)}"/>'
            )
        if i == N_JOINTS - 1:
            lines.append(
                f'{ind}<site name="tool" pos="{_fmt(offset)}"'
                f' quat="{_fmt(_rx_quat(alpha[i]))}" size="0.005"/>'
            )
            lines.append(
                f'{ind}<geom name="tool_tip" type="sphere" pos="{_fmt(offset)}"'
                f' size="{_fmt(float(tool_radius))}" contype="1" conaffinity="1"'
                ' rgba="0.9 0.1 0.1 1"/>'
            )
        closes.append(f"{indent}</body>")
        indent = ind
    lines.extend(reversed(closes))
    lines.append("  </worldbody>")
    lines.append("  <actuator>")
    for i in range(N_JOINTS):
        lines.append(f'    <motor name="motor{i + 1}" joint="joint{i + 1}"/>')
    lines.append("  </actuator>")
    lines.append("  <custom>")  # the links whose inertias follow their lengths (solid_cylinder)
    for i in range(N_JOINTS):
        if np.linalg.norm([a[i], d[i]]) > _LINK_EPS:
            lines.append(f'    <numeric name="{CYLINDER_NUMERIC}link{i + 1}" data="{_fmt(float(LINK_RADII[i]))}"/>')
    for i in range(N_JOINTS):  # the figures' names of a_k: l_1, l_2, l_3 (SPEC §2)
        for table, comp in ((DH_A, "x"), (DH_D, "z")):
            for j in np.flatnonzero(table[i]):
                owner = f"link{i + 2}" if i < N_JOINTS - 1 else "tool"
                lines.append(f'    <text name="{LABEL_TEXT}{owner}.{comp}" data="l_{j + 1}"/>')
    lines.append("  </custom>")
    lines.append("  <keyframe>")
    lines.append(f'    <key name="home" qpos="{_fmt(THETA0_PAPER)}"/>')
    lines.append("  </keyframe>")
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"


def add_surface(body, kind: str, center, axis, radius, half_length: float = SURFACE_HALF_LENGTH,
                name: str = "surface"):
    """Add the static contact surface to an MjSpec ``body`` (the world or the base): a cylinder
    about ``axis`` through ``center`` (spanning +- half_length), a sphere of ``radius`` about
    ``center``, or a plane through ``center`` with inward normal ``axis`` (its geom z axis, the
    side MuJoCo collides from, is -axis; drawn as a square of half-size half_length). The kinds
    and numbers of :class:`jaxhybrid.surface.Surface`."""
    import mujoco
    center, axis = np.asarray(center, float).reshape(3), np.asarray(axis, float).reshape(3)
    axis = axis / np.linalg.norm(axis)
    common = dict(name=name, contype=1, conaffinity=1, rgba=[0.2, 0.6, 0.9, 0.4])
    if kind == "cylinder":
        return body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[float(radius), 0.0, 0.0],
                             fromto=np.r_[center - half_length * axis, center + half_length * axis], **common)
    if kind == "sphere":
        return body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[float(radius), 0.0, 0.0], pos=center,
                             **common)
    if kind == "plane":
        return body.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[half_length, half_length, 0.01], pos=center,
                             quat=_quat_z_to(-axis), **common)
    raise ValueError(f"unknown surface kind {kind!r}")


def arm_mjcf_with(links, surface=None, tool_radius: float = 0.01, masses=None) -> str:
    """:func:`arm_mjcf` with ``surface`` = (kind, center, axis, radius) added by
    :func:`add_surface` (a cylinder is written by arm_mjcf itself, as before)."""
    if surface is None or surface[0] == "cylinder":
        return arm_mjcf(links, cylinder=None if surface is None else surface[1:], tool_radius=tool_radius,
                        masses=masses)
    import mujoco
    spec = mujoco.MjSpec.from_string(arm_mjcf(links, tool_radius=tool_radius, masses=masses))
    add_surface(spec.worldbody, *surface)
    return spec.to_xml()


def write_mjcf(path, links, cylinder=None, masses=None, surface=None) -> Path:
    """Write :func:`arm_mjcf` (or :func:`arm_mjcf_with` for ``surface`` = (kind, center, axis,
    radius)) to ``path`` (parent folders created) and return the Path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = arm_mjcf(links, cylinder=cylinder, masses=masses) if surface is None else \
        arm_mjcf_with(links, surface, masses=masses)
    write_text(path, text)  # atomic (jaxhybrid.files)
    return path
