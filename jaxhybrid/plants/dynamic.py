"""The dynamic plant of paper §5 (eq. 36): the arm's rigid-body dynamics under joint torques
and a contact force, with two backends behind one interface.

* ``chain``: the pure-JAX serial chain of :mod:`jaxhybrid.plants.chain` (CPU-fast);
* ``mjx``: MuJoCo XLA (:mod:`jaxhybrid.plants.mjx_plant`, its model :mod:`jaxhybrid.plants.mjx_model`) on
  the same MJCF.

Both step like ``mj_step`` (sampled data): the joint torque is held over one step. Two contact
models (``CONTACTS``):

* ``spring`` (both backends): the SPEC §3 spring + friction force at the state being stepped,
  held over the step and applied at the tool (``xfrc_applied`` for MJX, J_p^T f for the chain);
* ``native`` (mjx only, chosen by the model: :func:`jaxhybrid.plants.mjx_model.contact_mode`): MuJoCo's own soft
  contact between the ``tool_tip`` sphere and the surface capsule, placed per draw on the TRUE
  cylinder with the draw's k_s and mu (:func:`native_model`; friction is MuJoCo's Coulomb cone,
  sticking below it, where the spring model has a smoothed Coulomb law). Its force is a
  constraint force: it depends on the torque of the step, so the sensor reads it from the last
  forward pass, one step (dt) late -- the same lag as reading MuJoCo's own sensordata after
  mj_step.

The measurement is exact forward kinematics of the true model plus force-sensor noise.

Joint friction (``joint_friction=True`` on the plant, the draw's ``DynamicTruth.joint``): the
viscous damping and smoothed Coulomb law of :mod:`jaxhybrid.plants.friction`, stepped the same
way in both backends (linearised about the step's rate, the slope as the step's joint damping).
Without it the plants keep the model's own damping, as MuJoCo does (no Coulomb term).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..robot import kinematics, mjcf, model
from ..robot.linalg import dot
from ..robot.measurement import Measurement
from ..surface import inward_normal, penetration, radial
from . import arm, chain, friction
from .contact import ContactState, ContactTruth, SensorTruth, contact_force
from .friction import JointFriction

BACKENDS = ("chain", "mjx")
PLANT_INTEGRATORS = ("euler", "rk4")  # MuJoCo integrators of the step (plants.mjx_model.INTEGRATORS)
CONTACTS = ("spring", "native")
TOOL_RADIUS = 0.01  # [m] radius of the tool_tip sphere of the native contact (mjcf default)


class DynamicTruth(NamedTuple):
    a_k: jax.Array        # (n_k,) true kinematic parameters [m] (the paper's arm: link lengths)
    masses: jax.Array     # (n,) true link masses [kg] (inertias follow, see plants.arm)
    contact: ContactTruth
    noise_std: jax.Array  # () force-sensor noise std per axis [N]
    theta0: jax.Array     # (n,) initial joint angles [rad]
    sensor: SensorTruth | None = None  # the force sensor's bias and filter (the realistic loop)
    joint: JointFriction | None = None  # the joints' damping and Coulomb friction (plants.friction)


class DynamicPlantState(NamedTuple):
    q: jax.Array      # (n,) joint angles
    qd: jax.Array     # (n,) joint rates
    noise: jax.Array  # (3,) force-sensor noise held over the step
    mjx: Any = None   # mjx.Data for the mjx backend (q, qd above stay in sync with it)
    native: Any = None  # native contact: the draw's mjx.Model fields {name: value} (native_model)


def init(backend: str, truth: DynamicTruth, mx=None, dyn=None) -> DynamicPlantState:
    """Plant state at theta0, at rest. With a native-contact ``mx`` the draw's model is built
    here, once (it recomputes invweights, too costly per step), and carried in the state; a
    forward pass at zero torque gives the first force reading (nonzero if it starts in contact)."""
    z = jnp.zeros_like(truth.theta0)
    data = native = None
    if backend == "mjx":
        from . import mjx_model, mjx_plant
        data = mjx_plant.init(mx, truth.theta0, z)
        if mjx_model.contact_mode(mx) == "native":
            m = native_model(truth, mx, dyn)
            native = {k: getattr(m, k) for k in mjx_model.DRAW_FIELDS}
            data = mjx_plant.forward(m, data, z)
    return DynamicPlantState(truth.theta0, z, jnp.zeros(3, truth.theta0.dtype), data, native)


def observe(truth: DynamicTruth, state: DynamicPlantState, mx=None, dyn=None):
    """Measurements at the plant state, and the contact truth (for the force and the metrics).

    Native contact (needs ``mx``): f is MuJoCo's contact force of the last forward pass (one
    step late, see the module doc); ContactState keeps the geometry of the TRUE cylinder at the
    current state (n_in, depth) and f_n = f . n_in, so the metrics read it like the spring's.
    ``dyn``: the arm's rigid bodies (plants.arm.Dynamics)."""
    # One forward-mode pass: the frames and their rate along qd (p_dot = J_p qd, the true one).
    fr, fr_dot = jax.jvp(lambda q: kinematics.frames(dyn.robot, q, truth.a_k), (state.q,), (state.qd,))
    p = fr.origins[-1]
    if state.native is None:
        c = contact_force(truth.contact, p, fr_dot.origins[-1])
    else:
        from . import mjx_plant
        f = mjx_plant.native_contact_force(mx, state.mjx).astype(p.dtype)
        cyl = truth.contact.surface
        n = inward_normal(cyl, p)
        c = ContactState(f, dot(f, n), n, penetration(cyl, p))
    meas = Measurement(theta=state.q, theta_dot=state.qd, p=p, R_be=fr.R_be, f=c.f + state.noise)
    return meas, c


def spring_model(truth: DynamicTruth, mx, dyn):
    """The draw's MJX model for the spring contact: the shared model with this draw's kinematic
    parameters (body_pos / site_pos) and masses swapped in, every part of moving body b (the body
    and its welded parts) with its mass and inertia scaled by masses_b / mass0_b
    (plants.arm.lumped's rule; the COMs stay), and a solid-cylinder part's COM, principal
    inertias and axis at the drawn tip (plants.arm.cylinder_inertial's rule). A plain replace is
    exact here: the smooth path (no constraint rows) reads none of the constants mj_setConst
    derives (tests/test_mjx_plant.py), and it keeps the per-step cost at zero
    (plants.mjx_model.with_parameters would redo them every step)."""
    a = truth.a_k.astype(mx.body_pos.dtype)
    bodies = [(k, b, c) for k, (b, c) in enumerate(dyn.offsets) if b >= 0]
    sites = [(k, c) for k, (b, c) in enumerate(dyn.offsets) if b < 0]
    body_pos, site_pos = mx.body_pos, mx.site_pos
    if bodies:
        k, b, c = map(np.asarray, zip(*bodies))
        body_pos = body_pos.at[b, c].set(a[k])
    if sites:
        k, c = map(np.asarray, zip(*sites))
        site_pos = site_pos.at[dyn.site, c].set(a[k])
    ipos, iquat, inertia = _cylinders_at(mx, dyn, a)
    ids = np.asarray([p.body for ps in dyn.parts for p in ps])
    owner = np.asarray([j for j, ps in enumerate(dyn.parts) for _ in ps])
    scale = (truth.masses / jnp.asarray(dyn.mass0, truth.masses.dtype)).astype(mx.body_mass.dtype)[owner]
    return mx.replace(body_pos=body_pos, site_pos=site_pos, body_ipos=ipos, body_iquat=iquat,
                      body_mass=mx.body_mass.at[ids].multiply(scale),
                      body_inertia=inertia.at[ids].multiply(scale[:, None]))


def _cylinders_at(mx, dyn, a_k):
    """(body_ipos, body_iquat, body_inertia) of ``mx`` with each solid-cylinder part's COM and
    principal inertias (at the model's mass) at a_k (:func:`jaxhybrid.robot.mjcf.solid_cylinder`),
    and the axis of a tip off the coordinate axes; a tip along one axis has its static axis in
    the model already (:func:`_static_cylinder_axes`). One scatter per field (the step's hot path)."""
    from . import mjx_model
    parts = [p for ps in dyn.parts for p in ps if p.cylinder is not None]
    if not parts:
        return mx.body_ipos, mx.body_iquat, mx.body_inertia
    vec = lambda v: jnp.stack([jnp.asarray(x, mx.body_ipos.dtype) for x in v])
    ids, com, principal, turned, quats = [], [], [], [], []
    for p in parts:
        tip = p.tip(a_k)
        c, pr, _ = mjcf.solid_cylinder(tip, p.cylinder[0], p.mass)
        ids.append(p.body), com.append(vec(c)), principal.append(vec(pr))
        if _cylinder_axis(p) is None:
            turned.append(p.body)
            quats.append(mjx_model._quat_z_to(vec(tip) / jnp.linalg.norm(vec(tip))).astype(mx.body_iquat.dtype))
    ids = np.asarray(ids)
    iquat = mx.body_iquat if not turned else mx.body_iquat.at[np.asarray(turned)].set(jnp.stack(quats))
    return mx.body_ipos.at[ids].set(jnp.stack(com)), iquat, mx.body_inertia.at[ids].set(jnp.stack(principal))


def _cylinder_axis(p):
    """The one coordinate axis a solid-cylinder part's tip lies on (structurally: for every a_k),
    else None."""
    _, const, unit = p.cylinder
    along = [c for c in range(3) if const[c] != 0.0 or any(u[c] != 0.0 for u in unit)]
    return along[0] if len(along) == 1 else None


def _static_cylinder_axes(m, dyn) -> None:
    """Set, once in the MuJoCo C model the MJX model is built from, the principal axis (body_iquat,
    z along the tip) of each solid-cylinder part whose tip lies on one coordinate axis: it does
    not change with a_k (the sign drops out), so the step does not write it."""
    for p in (p for ps in dyn.parts for p in ps if p.cylinder is not None):
        axis = _cylinder_axis(p)
        if axis is not None:
            m.body_iquat[p.body] = mjcf._quat_z_to(np.eye(3)[axis])
            m.body_sameframe[p.body] = 0  # MuJoCo C then composes it (plants.mjx_model.to_mujoco)


def robot_mujoco(dyn, contact: str = "spring", surface: str = "cylinder"):
    """The MuJoCo C model of an arm read from MJCF for the MJX plant: its file through MjSpec
    (includes, defaults and meshes as MuJoCo reads them) with the actuators, sensors and
    keyframe controls replaced by one unclamped gear-1 motor per chain joint (tau in N m).
    Native contact: plus a ``tool_tip`` sphere (radius TOOL_RADIUS) centred on the tool site
    (replacing a geom of that name), the ``surface`` geom of that kind on the base body (every
    draw places it) and the contact pair (tip, surface), whose solreffriction gives MuJoCo's
    friction its slip damping (plants.mjx_model.configure)."""
    import mujoco
    from . import mjx_model
    loaded = model.load(*dyn.key)
    start = {"cylinder": ((0.0, 0.0, -10.0), (0.0, 1.0, 0.0), 0.25),
             "sphere": ((0.0, 0.0, -10.0), (1.0, 0.0, 0.0), 0.25),
             "plane": ((0.0, 0.0, -10.0), (0.0, 0.0, -1.0), 0.25)}[surface]
    spec = model.spec_with(loaded, loaded.a_k, (surface, *start) if contact == "native" else None)
    if contact == "native":
        site = spec.site(loaded.robot.tool.name)
        old = spec.geom(mjx_model.TIP)
        if old is not None:  # the model's own tip sphere (the shipped ones have it): ours replaces it
            spec.delete(old)
        site.parent.add_geom(name=mjx_model.TIP, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[TOOL_RADIUS, 0, 0],
                             pos=site.pos, contype=1, conaffinity=1)
        spec.add_pair(geomname1=mjx_model.TIP, geomname2=mjx_model.SURFACE)
    for el in list(spec.actuators) + list(spec.sensors):
        spec.delete(el)
    for key in spec.keys:
        key.ctrl = []
        key.act = []
    for j in loaded.robot.joints:
        spec.joint(j).actfrclimited = mujoco.mjtLimited.mjLIMITED_FALSE
        spec.joint(j).frictionloss = 0.0  # the plants' own law replaces MuJoCo's row (plants.friction)
        spec.add_actuator(name=f"jaxhybrid_{j}", target=j, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                          ctrllimited=mujoco.mjtLimited.mjLIMITED_FALSE,
                          forcelimited=mujoco.mjtLimited.mjLIMITED_FALSE)
    return spec.compile()


def native_model(truth: DynamicTruth, mx, dyn):
    """The draw's MJX model for the native contact (``mx`` from plants.mjx_model.model(contact="native")).

    Masses and lengths by with_parameters (invweights recomputed: they set the contact's R);
    the surface on the TRUE surface as the tip's centre sees it, so MuJoCo's depth is the
    spring's: a cylinder as a capsule of radius rho - r_tip (depth rho - dist(p, axis)),
    centred on the axis point nearest p(0) with half-length twice the arm's reach (the sum of
    |a_k|), so no reachable tool position is near a cap; a sphere of radius rho - r_tip; a plane
    moved r_tip into the material (plants.mjx_model.with_sphere / with_plane). Then k_s (solref from
    the new invweights) and mu. ``dyn``: the arm's rigid bodies (plants.arm.Dynamics)."""
    from . import mjx_model
    swapped = spring_model(truth, mx, dyn)
    m = mjx_model.with_parameters(mx, **{k: getattr(swapped, k) for k in mjx_model.PARAMETER_FIELDS})
    c, srf = truth.contact, truth.contact.surface
    if srf.kind == "cylinder":
        p0 = kinematics.tool_position(dyn.robot, truth.theta0, truth.a_k)
        center = p0 - radial(srf, p0)
        reach = jnp.sum(jnp.abs(truth.a_k))
        m = mjx_model.with_surface(m, center, srf.axis, srf.radius, 2.0 * reach)
    elif srf.kind == "sphere":
        m = mjx_model.with_sphere(m, srf.center, srf.radius)
    else:
        m = mjx_model.with_plane(m, srf.center, srf.axis)
    return mjx_model.with_contact(m, c.k_s, 0.0, c.mu)



def chain_plant_model(truth: DynamicTruth, dyn, damping=None):
    """(model, kinematics) of the chain plant for a draw: the arm's lumped inertials at the true
    a_k and masses (plants.arm.inertials) with the kinematics of its folded chain at the true a_k.
    ``damping`` (n,): the joint damping of the step (None: the model's own)."""
    inert = arm.inertials(dyn, truth.a_k, truth.masses)
    dtype = truth.a_k.dtype
    I = chain.Inertials(truth.masses, [x[1] for x in inert], [x[2] for x in inert],
                        np.asarray(dyn.armature, dtype), np.asarray(dyn.damping, dtype) if damping is None else damping,
                        np.asarray(dyn.gravity, dtype), np.asarray(dyn.eulerdamp, dtype))
    return I, lambda q: chain.robot_kinematics(dyn.robot, I, q, truth.a_k)


def step(backend: str, integrator: str, dt: float, truth: DynamicTruth, state: DynamicPlantState,
         tau, f_on_surface, mx=None, dyn=None, joint_friction: bool = False) -> DynamicPlantState:
    """One mj_step with tau held. Spring contact: f_on_surface held too, the robot feels
    -f_on_surface. Native contact: f_on_surface is ignored (MuJoCo computes the contact).
    ``joint_friction``: the draw's joint friction (truth.joint), linearised about qd
    (plants.friction.linearised): its slope as the joints' damping, the rest held with tau."""
    damping = None
    if joint_friction:
        damping, tau_c = friction.linearised(truth.joint, state.qd)
        tau = tau + tau_c
    if backend == "chain":
        cm, kin = chain_plant_model(truth, dyn, damping)
        q, qd = chain.step(cm, state.q, state.qd, tau, dt, f_ext_tool=-f_on_surface, integrator=integrator,
                           kinematics=kin)
        return state._replace(q=q, qd=qd)
    from . import mjx_plant
    m = spring_model(truth, mx, dyn) if state.native is None else mx.replace(**state.native)
    if damping is not None:
        m = m.replace(dof_damping=damping.astype(m.dof_damping.dtype))
    data = mjx_plant.step(m, state.mjx, tau, None if state.native is not None else -f_on_surface,
                          site=dyn.robot.tool.name)
    data = mjx_plant.astype_floats(data, state.q.dtype)  # a float32 step stays float32 under x64
    return state._replace(q=data.qpos, qd=data.qvel, mjx=data)


@functools.lru_cache(maxsize=8)
def mjx_base(dtype_name: str, integrator: str, dt: float, contact: str = "spring", dyn=None,
             surface: str = "cylinder", joint_friction: bool = False):
    """The shared MJX model (the model of ``dyn`` with its own numbers; each draw swaps in its
    own, :func:`spring_model`); native contact with a ``surface`` geom.
    ``joint_friction``: each step sets the joints' damping (:func:`step`), so the Euler step keeps
    its implicit damping even where the model has none (as the chain's)."""
    import mujoco
    from . import mjx_model, mjx_plant
    m = robot_mujoco(dyn, contact, surface)
    _static_cylinder_axes(m, dyn)
    m.opt.timestep = dt
    dtype = np.dtype(dtype_name)
    extra = dict(mu=mujoco.mjMINMU) if contact == "native" else {}
    with jax.ensure_compile_time_eval():  # first called while tracing: build concrete constants
        return mjx_plant.astype_floats(mjx_model.model(m, contact=contact, integrator=integrator,
                                                       implicit_damping=joint_friction, **extra,
                                                       site=dyn.robot.tool.name), dtype)


def _default_arm(plant) -> None:
    """A plant built without ``dynamics`` simulates the shipped paper arm (plants.arm.paper)."""
    if plant.dynamics is None:
        object.__setattr__(plant, "dynamics", arm.paper())


@dataclasses.dataclass(frozen=True)
class ChainPlant:
    """The pure-JAX serial chain (:mod:`jaxhybrid.plants.chain`), a :class:`~jaxhybrid.plants.base.Plant`;
    the spring contact acts at the tool as J_p^T (-f)."""

    integrator: str = "euler"  # MuJoCo's "euler" (semi-implicit) or "rk4"
    dynamics: Any = None       # plants.arm.Dynamics of the arm; None: the shipped paper arm's (arm.paper)
    joint_friction: bool = False  # the draw's joint friction (DynamicTruth.joint); False: the model's damping

    def __post_init__(self):
        _default_arm(self)

    def init(self, truth: DynamicTruth) -> DynamicPlantState:
        return init("chain", truth)

    def observe(self, truth: DynamicTruth, state: DynamicPlantState):
        return observe(truth, state, dyn=self.dynamics)

    def step(self, truth: DynamicTruth, state: DynamicPlantState, command, contact: ContactState, dt: float):
        """``command``: the joint torques tau, held over the step (one mj_step)."""
        return step("chain", self.integrator, dt, truth, state, command, contact.f, dyn=self.dynamics,
                    joint_friction=self.joint_friction)


@dataclasses.dataclass(frozen=True)
class MjxPlant:
    """MuJoCo XLA on the same MJCF, a :class:`~jaxhybrid.plants.base.Plant`: the spring contact
    as the tool body's ``xfrc_applied``, or MuJoCo's ``native`` contact. The shared model
    (:func:`mjx_base`) is built for the state's dtype, with ``dt`` as its timestep."""

    integrator: str = "euler"
    dt: float = 1e-3
    contact: str = "spring"
    dynamics: Any = None  # plants.arm.Dynamics of the arm; None: the shipped paper arm's (arm.paper)
    surface: str = "cylinder"  # the native contact's surface geom (surface.KINDS)
    joint_friction: bool = False  # the draw's joint friction (DynamicTruth.joint); False: the model's damping

    def __post_init__(self):
        _default_arm(self)

    def model(self, dtype):
        return mjx_base(np.dtype(dtype).name, self.integrator, float(self.dt), self.contact, self.dynamics,
                        self.surface if self.contact == "native" else "cylinder", self.joint_friction)

    def init(self, truth: DynamicTruth) -> DynamicPlantState:
        return init("mjx", truth, self.model(truth.theta0.dtype), self.dynamics)

    def observe(self, truth: DynamicTruth, state: DynamicPlantState):
        return observe(truth, state, self.model(state.q.dtype), dyn=self.dynamics)

    def step(self, truth: DynamicTruth, state: DynamicPlantState, command, contact: ContactState, dt: float):
        """``command``: the joint torques tau, held over the step (one mj_step)."""
        if dt != self.dt:
            raise ValueError(f"MjxPlant.step: dt = {dt} differs from the model's timestep {self.dt}")
        return step("mjx", self.integrator, dt, truth, state, command, contact.f, self.model(state.q.dtype),
                    dyn=self.dynamics, joint_friction=self.joint_friction)
