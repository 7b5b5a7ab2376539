"""The MJX model of the arm: built from MuJoCo C and edited per draw (SPEC §5).

:mod:`jaxhybrid.plants.mjx_plant` steps one state of it; :mod:`jaxhybrid.plants.native_stiffness`
measures its native contact's stiffness in MuJoCo C.

* :func:`configure` -> the validated ``mujoco.MjModel`` (also the MuJoCo C reference);
  :func:`model` -> ``mjx.Model``; :func:`contact_mode` says which contact it was built with.
* ``contact="spring"`` (default): constraints are disabled (``mjDSBL_CONSTRAINT``), so only the
  smooth dynamics run; the SPEC §3 spring force enters as ``f_tool``.
* ``contact="native"``: MuJoCo's own soft contact between the geoms ``tool_tip`` and
  ``surface`` with a solref derived from a stiffness k_s [N/m] (see :func:`configure`);
  ``mjx_plant.native_contact_force`` reads it back, ``native_stiffness.measure_stiffness``
  measures it; :func:`with_surface` / :func:`with_contact` place the surface and set k_s, mu per draw.
* :func:`with_parameters` / :func:`batch_parameters`: per-draw masses, inertias, COMs, link
  lengths, with the derived constants that a plain ``mx.replace`` would leave stale;
  :func:`to_mujoco` carries one draw back to MuJoCo C.

Not supported (ValueError): sensors (not evaluated here), actuator activation, ctrl/force
clamping, anything ``jaxhybrid.plants.chain`` rejects (non-serial chains, springs, ...).
"""
from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from ..robot.model import body_path
from . import chain

__all__ = [
    "model", "configure", "contact_mode", "with_parameters", "batch_parameters", "with_contact", "with_surface",
    "contact_solref", "to_mujoco", "with_sphere", "with_plane", "chain_joints",
    "SITE", "TIP", "SURFACE", "INTEGRATORS", "IMPEDANCE", "IMPRATIO", "SURFACE_GEOMS",
    "PARAMETER_FIELDS", "DERIVED_FIELDS", "SURFACE_FIELDS", "DRAW_FIELDS",
]

SITE, TIP, SURFACE = "tool", "tool_tip", "surface"
INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "rk4": mujoco.mjtIntegrator.mjINT_RK4}
PARAMETER_FIELDS = ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos", "site_pos")
# fields :func:`with_parameters` recomputes (what mj_setConst would) or moves along
DERIVED_FIELDS = ("body_subtreemass", "body_invweight0", "dof_invweight0", "geom_pos",
                  "geom_solref", "pair_solref")
# fields :func:`with_surface` / :func:`with_contact` set
SURFACE_FIELDS = ("geom_pos", "geom_quat", "geom_size", "geom_rbound", "geom_aabb", "geom_friction",
                  "geom_solref", "pair_friction", "pair_solref")
# every field a draw may change: what a per-draw native model differs in from its base
DRAW_FIELDS = tuple(dict.fromkeys(PARAMETER_FIELDS + DERIVED_FIELDS + SURFACE_FIELDS))
SURFACE_GEOMS = (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_PLANE)
IMPEDANCE = 0.01  # default solimp d of the native contact (see configure)
IMPRATIO = 1e4    # default friction-to-normal impedance ratio with a contact pair (see configure)

_DSBL = mujoco.mjtDisableBit


# --------------------------------------------------------------------------------------------
# building the model (host side)


def chain_joints(m: mujoco.MjModel, site: str) -> list:
    """The joint ids from the world to the body of ``site``, base to tool (ValueError without
    the site): the joints of robot.model.body_path's bodies."""
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        raise ValueError(f"no site named {site!r}")
    return [int(m.body_jntadr[b]) + k for b in body_path(m, int(m.site_bodyid[sid]))
            for k in range(int(m.body_jntnum[b]))]


def _validate(m: mujoco.MjModel, site: str) -> None:
    """ValueError unless m's joints are hinges on the chain from the world to `site` (welded
    bodies allowed), driven by one plain gear-1 torque motor per joint in chain order, without
    sensors and without smooth forces the chain plant does not model."""
    chain.check_smooth_forces(m)
    joints = chain_joints(m, site)
    if len(joints) != m.njnt or m.nv != m.njnt or m.nq != m.njnt:
        raise ValueError(f"expected only the hinges of the chain to site {site!r} ({len(joints)}), got "
                         f"njnt={m.njnt}, nv={m.nv}, nq={m.nq}")
    if any(m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE for j in joints):
        raise ValueError("every joint must be a hinge")
    n = int(m.nv)
    if m.nu != n:
        raise ValueError(f"expected one motor per joint ({n}), got nu={m.nu}")
    if m.na:
        raise ValueError("actuators with activation states are not supported")
    if m.nsensor:
        raise ValueError("sensors are not evaluated by this plant; remove them")
    gear = np.zeros(6)
    gear[0] = 1.0
    for i in range(n):
        checks = {
            "transmission is not joint": m.actuator_trntype[i] != mujoco.mjtTrn.mjTRN_JOINT,
            f"does not drive joint {i} of the chain": m.actuator_trnid[i, 0] != joints[i],
            "gear is not 1": not np.array_equal(m.actuator_gear[i], gear),
            "gain is not fixed 1": (m.actuator_gaintype[i] != mujoco.mjtGain.mjGAIN_FIXED
                                    or m.actuator_gainprm[i, 0] != 1.0),
            "has a bias": m.actuator_biastype[i] != mujoco.mjtBias.mjBIAS_NONE,
            "has dynamics": m.actuator_dyntype[i] != mujoco.mjtDyn.mjDYN_NONE,
            "clamps ctrl or force (tau would be clipped)": bool(
                m.actuator_ctrllimited[i] or m.actuator_forcelimited[i]
                or m.jnt_actfrclimited[i]),
        }
        bad = [k for k, v in checks.items() if v]
        if bad:
            raise ValueError(f"actuator {i}: {', '.join(bad)}")


def contact_solref(k_s, c_s, invweight, impedance):
    """Direct-form solref (-stiffness, -damping) giving a normal force k_s * depth + c_s * speed.

    MuJoCo's contact row has, with solimp (d, d, ...) (constant impedance d), K = stiffness/d^2,
    B = damping/d, R = invweight (1 - d)/d (invweight = body_invweight0 of the two bodies) and
    force f = (aref - a1)/R with aref = -B v - K d r (r = dist < 0, v = normal speed). At rest in
    equilibrium (a1 = 0, v = 0): f = K d (-r)/R = stiffness (-r)/((1 - d) invweight); likewise
    the velocity term is damping v/((1 - d) invweight). Hence stiffness = k_s (1 - d) invweight.
    Works with numpy or traced values.
    """
    s = (1.0 - impedance) * invweight
    return -k_s * s, -c_s * s


def configure(mj_model: mujoco.MjModel, *, contact: str = "spring", integrator: str | None = None,
              k_s: float = 1e4, c_s: float = 0.0, mu: float = 0.0, slip_rate: float | None = None,
              impratio: float = IMPRATIO, impedance: float = IMPEDANCE, surface_as_capsule: bool = True,
              site: str = SITE, tip: str = TIP, surface: str = SURFACE,
              implicit_damping: bool = False) -> mujoco.MjModel:
    """Validated copy of ``mj_model`` set up for :func:`model` (also the MuJoCo C reference).

    ``implicit_damping``: keep the Euler step's implicit damping even when the model has no
    damping (a caller that sets dof_damping per step, plants.dynamic's joint friction); else a
    model without damping gets mjDSBL_EULERDAMP (the same numbers, one factorisation less).

    ``integrator``: "euler" | "rk4" | None (keep the model's, which must be one of those).
    ``contact="spring"``: mjDSBL_CONSTRAINT, nothing but the smooth dynamics.
    ``contact="native"``: only the pair (``tip``, ``surface``) collides; frictionless (condim 1)
    when mu == 0, else condim 3 with an elliptic cone (its normal row has the same R as the
    frictionless one, so the stiffness below holds for any mu); solimp (d, d, 0.001, 0.5, 2)
    with d = ``impedance`` makes the force linear in the depth; solref from
    :func:`contact_solref`. ``mj_model`` must carry current derived constants (compiled, or
    ``mj_setConst`` after edits).

    Friction needs an explicit contact pair (tip, surface) in ``mj_model`` (e.g. MjSpec.add_pair):
    only a pair has a ``solreffriction``. Without one the friction rows share the normal's
    solref, whose damping c_s is 0 for a pure spring: they then resist tangential acceleration
    only and let the tool slide on at its speed (measured in the closed loop: |f_t| ~ 1e-4 f_n
    at mu = 0.3). With a pair (then only the pair collides) the friction rows are made hard,
    opt.impratio = ``impratio`` (their R = the normal's R / impratio, far below the tool's
    inverse mass), with reference acceleration -slip_rate * v_t (direct-form solreffriction
    (0, -slip_rate d)): below the cone the contact sticks, removing the slip velocity at
    ``slip_rate`` [1/s] (default 1/(2 timestep): half per step, inside the explicit limit
    2/timestep whatever the pose), and it slides at mu f_n otherwise -- MuJoCo's Coulomb
    friction (measured in C: slip < 2e-5 m/s under 0.25 mu f_n pushes, |f_t| = mu f_n to 1e-4
    when sliding). A soft friction row (impratio 1) would be viscous instead, f_t ~ -c v_t, and the
    c needed to saturate at mm/s slip is unstable at dt = 1 ms; its sliding also shifts the
    normal force from k_s * depth by up to 20 % (hard rows: ~1 %).

    MJX's sphere-cylinder collision is an SDF gradient search (measured against C: a spurious
    axial normal component up to 2 %, depth errors up to 1e-5 m, and at some poses a normal
    along the cylinder axis), so by default the surface cylinder becomes a capsule of the same
    radius and half-length: the same surface away from its ends, with MJX's analytic
    sphere-capsule test.

    Small native ``impedance`` d keeps MuJoCo's soft contact close to a spring: with a single
    active contact its force is f = f_spring - a_n / (A + R), a_n the normal acceleration the
    spring alone would give and A the true inverse inertia; 1/(A + R) < d/((1 - d) invweight)
    acts as an added normal mass (0.03 kg for the arm at d = 0.01; exact in statics). Large d
    also takes the contact mode out of reach of the arm's damping (a1 -> aref as d -> 1):
    ``native_stiffness.measure_stiffness`` settles at d = 0.01 and 0.1, not within 5 s at d = 0.5.

    One linear pass of model edits, in the order MuJoCo reads them (integrator, validation,
    constraints, the pair's geoms, their solver parameters): 115 lines, kept whole so that the
    reference MuJoCo C model and the MJX one are visibly the same edits.
    """
    if contact not in ("spring", "native"):
        raise ValueError(f"contact must be 'spring' or 'native', got {contact!r}")
    m = copy.deepcopy(mj_model)
    if integrator is not None:
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {sorted(INTEGRATORS)}, got {integrator!r}")
        m.opt.integrator = INTEGRATORS[integrator]
    if m.opt.integrator not in INTEGRATORS.values():
        raise ValueError(f"unsupported integrator {mujoco.mjtIntegrator(m.opt.integrator).name};"
                         " pass integrator='euler' or 'rk4'")
    _validate(m, site)
    if m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER and not np.any(m.dof_damping) and not implicit_damping:
        m.opt.disableflags |= int(_DSBL.mjDSBL_EULERDAMP)  # same numbers, one factorisation less

    if contact == "spring":
        m.opt.disableflags |= int(_DSBL.mjDSBL_CONSTRAINT)
        return m

    g_tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, tip)
    g_srf = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, surface)
    if g_tip < 0 or g_srf < 0:
        raise ValueError(f"native contact needs geoms {tip!r} and {surface!r}")
    if m.geom_bodyid[g_tip] != m.site_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)]:
        raise ValueError(f"geom {tip!r} must be on the body of site {site!r}")
    if m.body_weldid[m.geom_bodyid[g_srf]] != 0:
        raise ValueError(f"geom {surface!r} must be static (welded to the world)")
    if m.geom_type[g_tip] != mujoco.mjtGeom.mjGEOM_SPHERE:
        raise ValueError(f"geom {tip!r} must be a sphere")
    if int(m.geom_type[g_srf]) not in {int(g) for g in SURFACE_GEOMS}:
        raise ValueError(f"geom {surface!r} must be a cylinder, a sphere or a plane")
    slip_rate = 0.5 / m.opt.timestep if slip_rate is None else slip_rate
    if not (0.0 < impedance < 1.0) or k_s <= 0 or c_s < 0 or mu < 0 or slip_rate < 0 or impratio < 1:
        raise ValueError("need 0 < impedance < 1, k_s > 0, c_s >= 0, mu >= 0, slip_rate >= 0, impratio >= 1")
    pair = _pair_id(m, g_tip, g_srf)
    if m.npair != (pair >= 0):
        raise ValueError(f"the only contact pair may be ({tip!r}, {surface!r}); got {m.npair} pairs")
    m.opt.disableflags &= ~int(_DSBL.mjDSBL_CONSTRAINT | _DSBL.mjDSBL_CONTACT)
    m.geom_contype[:] = 0
    m.geom_conaffinity[:] = 0
    if pair < 0:  # else the pair alone collides (a geom-filter contact would duplicate it)
        m.geom_contype[g_tip] = m.geom_conaffinity[g_srf] = 1
    if surface_as_capsule and m.geom_type[g_srf] == mujoco.mjtGeom.mjGEOM_CYLINDER:
        r, h = m.geom_size[g_srf, :2]
        m.geom_type[g_srf] = mujoco.mjtGeom.mjGEOM_CAPSULE
        m.geom_rbound[g_srf] = r + h
        m.geom_aabb[g_srf] = [0.0, 0.0, 0.0, r, r, r + h]
    condim = 1 if mu == 0 else 3
    if condim == 3:
        m.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    w = float(m.body_invweight0[m.geom_bodyid[[g_tip, g_srf]], 0].sum())
    for g in (g_tip, g_srf):  # identical parameters: nothing depends on MuJoCo's mixing rules
        m.geom_condim[g] = condim
        m.geom_friction[g] = [mu, 0.005, 0.0001]
        m.geom_solimp[g] = [impedance, impedance, 0.001, 0.5, 2.0]
        m.geom_solref[g] = contact_solref(k_s, c_s, w, impedance)
        m.geom_solmix[g] = 1.0
        m.geom_margin[g] = m.geom_gap[g] = 0.0
        m.geom_priority[g] = 0
    if pair >= 0:
        m.pair_dim[pair] = condim
        m.pair_friction[pair] = [mu, mu, 0.005, 0.0001, 0.0001]
        m.pair_solimp[pair] = m.geom_solimp[g_tip]
        m.pair_solref[pair] = m.geom_solref[g_tip]
        m.pair_solreffriction[pair] = [0.0, -slip_rate * impedance]
        m.pair_margin[pair] = m.pair_gap[pair] = 0.0
        m.opt.impratio = impratio
    return m


def _pair_id(m, g_tip: int, g_srf: int) -> int:
    """Index of the explicit contact pair (tip, surface) in either order, -1 if none."""
    for i in range(int(m.npair)):
        if {int(m.pair_geom1[i]), int(m.pair_geom2[i])} == {g_tip, g_srf}:
            return i
    return -1


def model(mj_model: mujoco.MjModel, *, contact: str = "spring", **kwargs) -> mjx.Model:
    """``mjx.Model`` of :func:`configure` (same keywords); leaves in JAX's default float dtype.

    put_model commits the leaves to one device; they are returned uncommitted so that jitted
    code may combine the model with batches sharded over several devices.
    """
    mx = mjx.put_model(configure(mj_model, contact=contact, **kwargs), impl="jax")
    return jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), mx)


def contact_mode(mx: mjx.Model) -> str:
    """"spring" or "native": what :func:`model` built (static; constraints off = spring)."""
    return "spring" if int(mx.opt.disableflags) & int(mjx.DisableBit.CONSTRAINT) else "native"


# --------------------------------------------------------------------------------------------
# per-draw physical parameters


def _subtreemass(mx: mjx.Model) -> jax.Array:
    parent = np.asarray(mx.body_parentid)
    mass = [mx.body_mass[b] for b in range(mx.nbody)]
    for b in reversed(range(1, mx.nbody)):
        mass[parent[b]] = mass[parent[b]] + mass[b]
    return jnp.stack(mass)


def _invweight0(mx: mjx.Model):
    """body_invweight0 and dof_invweight0 as mj_setConst computes them (at qpos0): the mean
    translational / rotational diagonal of J M^-1 J^T at each body COM, and diag(M^-1)."""
    d = mjx.make_data(mx).replace(qpos=mx.qpos0)
    d = mjx.kinematics(mx, d)
    d = mjx.com_pos(mx, d)
    d = mjx.crb(mx, d)
    minv = jnp.linalg.inv(mjx.full_m(mx, d))

    def body(b):
        jacp, jacr = mjx.jac(mx, d, d.xipos[b], b)
        J = jnp.concatenate([jacp.T, jacr.T])
        A = J @ minv @ J.T
        return jnp.stack([jnp.trace(A[:3, :3]), jnp.trace(A[3:, 3:])]) / 3.0

    iw = jax.vmap(body)(jnp.arange(mx.nbody))
    static = np.asarray(mx.body_weldid) == 0
    iw = jnp.where(static[:, None], 0.0, iw)
    return iw, jnp.diagonal(minv)


def with_parameters(mx: mjx.Model, body_mass=None, body_inertia=None, body_ipos=None, body_iquat=None,
                    body_pos=None, site_pos=None, *, tip: str = TIP,
                    surface: str = SURFACE) -> mjx.Model:
    """mx with new physical parameters (MuJoCo layouts: (nbody,), (nbody, 3), (nsite, 3)) and the
    constants mj_setConst derives from them recomputed. Jit/vmap-able.

    Recomputed: body_subtreemass, body_invweight0 and dof_invweight0 (at qpos0). The smooth
    (spring, no-constraint) path reads none of them (MJX sums subtree masses from body_mass
    each step; the invweights only scale the constraint regularisation R, see contact_solref),
    so a plain replace gives the same step there; the native contact reads body_invweight0.
    Geoms centred on a moved site move with it (the ``tool_tip`` sphere sits on the tool site).
    A native contact keeps its stiffness: the direct-form solref of ``tip``/``surface`` (and of
    their contact pair) is rescaled by the new/old invweight of the pair, as configure() would
    derive it for a model compiled with these parameters (the pair's solreffriction is a rate,
    independent of the invweight).
    """
    given = dict(body_mass=body_mass, body_inertia=body_inertia, body_ipos=body_ipos, body_iquat=body_iquat,
                 body_pos=body_pos, site_pos=site_pos)
    new = {}
    for k, v in given.items():
        if v is None:
            continue
        old = getattr(mx, k)
        v = jnp.asarray(v, old.dtype)
        if v.shape != old.shape:
            raise ValueError(f"{k}: expected shape {old.shape}, got {v.shape}")
        new[k] = v
    if site_pos is not None:
        gpos = mx.geom_pos
        for s in range(mx.nsite):
            on = np.asarray(mx.geom_bodyid) == int(mx.site_bodyid[s])
            centred = jnp.all(mx.geom_pos == mx.site_pos[s], axis=-1) & on
            gpos = jnp.where(centred[:, None], new["site_pos"][s], gpos)
        new["geom_pos"] = gpos
    out = mx.replace(**new)
    iw, dof_iw = _invweight0(out)
    iw = iw.astype(mx.body_invweight0.dtype)  # MJX's passes may promote a float32 model under x64
    out = out.replace(body_subtreemass=_subtreemass(out).astype(mx.body_subtreemass.dtype),
                      body_invweight0=iw, dof_invweight0=dof_iw.astype(mx.dof_invweight0.dtype))

    g_tip = mjx.name2id(mx, mujoco.mjtObj.mjOBJ_GEOM, tip)
    g_srf = mjx.name2id(mx, mujoco.mjtObj.mjOBJ_GEOM, surface)
    if g_tip >= 0 and g_srf >= 0:
        bodies = np.asarray(mx.geom_bodyid)[[g_tip, g_srf]]
        w_old = mx.body_invweight0[bodies, 0].sum()
        w_new = iw[bodies, 0].sum()
        rows = jnp.array([g_tip, g_srf])
        scale = lambda ref: jnp.where(ref < 0, ref * (w_new / w_old), ref)
        out = out.replace(geom_solref=out.geom_solref.at[rows].set(scale(out.geom_solref[rows])),
                          pair_solref=scale(out.pair_solref))
    return out


def _pair_geoms(mx: mjx.Model, tip: str, surface: str):
    g_tip = mjx.name2id(mx, mujoco.mjtObj.mjOBJ_GEOM, tip)
    g_srf = mjx.name2id(mx, mujoco.mjtObj.mjOBJ_GEOM, surface)
    if g_tip < 0 or g_srf < 0:
        raise ValueError(f"native contact needs geoms {tip!r} and {surface!r}")
    return g_tip, g_srf


def with_contact(mx: mjx.Model, k_s, c_s=0.0, mu=None, *, tip: str = TIP,
                 surface: str = SURFACE) -> mjx.Model:
    """mx (native contact, :func:`configure`) with contact stiffness k_s [N/m] and damping c_s
    [N s/m] from the model's current invweight and impedance, and (if given) the sliding
    friction mu. Jit/vmap-able (per-draw values); sets the geoms' and, if any, the pair's.

    mu needs a model built frictional (condim 3: configure with mu > 0); it is floored at
    mujoco.mjMINMU as MuJoCo C does (MJX does not, and its elliptic rows divide by mu^2), so
    mu = 0 gives MuJoCo's own "frictionless" 1e-5."""
    g_tip, g_srf = _pair_geoms(mx, tip, surface)
    pair = _pair_id(mx, g_tip, g_srf)
    bodies = np.asarray(mx.geom_bodyid)[[g_tip, g_srf]]
    w = mx.body_invweight0[bodies, 0].sum()
    d = mx.geom_solimp[g_tip, 1]
    f = lambda x: jnp.asarray(x, w.dtype)
    ref = jnp.stack(contact_solref(f(k_s), f(c_s), w, d))
    rows = jnp.array([g_tip, g_srf])
    out = mx.replace(geom_solref=mx.geom_solref.at[rows].set(ref))
    if pair >= 0:
        out = out.replace(pair_solref=out.pair_solref.at[pair].set(ref))
    if mu is None:
        return out
    if int(mx.geom_condim[g_tip]) != 3 or mx.opt.cone != mjx.ConeType.ELLIPTIC:
        raise ValueError("mu needs a frictional native model (condim 3, elliptic cone): "
                         "build it with configure(..., mu > 0)")
    mu = jnp.maximum(jnp.asarray(mu, out.geom_friction.dtype), mujoco.mjMINMU)
    out = out.replace(geom_friction=out.geom_friction.at[rows, 0].set(mu))
    if pair >= 0:
        out = out.replace(pair_friction=out.pair_friction.at[pair, :2].set(mu))
    return out


def with_surface(mx: mjx.Model, center, axis, radius, half_length, *, tip: str = TIP,
                 surface: str = SURFACE) -> mjx.Model:
    """mx (native contact, surface made a capsule by :func:`configure`) with the surface on the
    cylinder (center (3,), unit axis (3,), radius) AS SEEN BY THE TIP'S CENTRE: the capsule
    radius is radius - r_tip, so the native penetration -dist (measured from the tip sphere's
    surface) equals radius - dist(tip centre, axis), the spring model's depth of the tool site
    (the ``tool_tip`` sphere is centred on it). The capsule spans center +- half_length along
    the axis; it equals the cylinder wherever the closest axis point lies inside that span.
    Jit/vmap-able (per-draw geometry)."""
    g_tip, g_srf = _pair_geoms(mx, tip, surface)
    if int(mx.geom_type[g_srf]) != int(mujoco.mjtGeom.mjGEOM_CAPSULE):
        raise ValueError(f"geom {surface!r} must be a capsule (configure(surface_as_capsule=True))")
    dt = mx.geom_size.dtype
    center, axis = jnp.asarray(center, dt), jnp.asarray(axis, dt)
    r = jnp.asarray(radius, dt) - mx.geom_size[g_tip, 0]
    h = jnp.asarray(half_length, dt)
    z = jnp.zeros((), dt)
    return mx.replace(
        geom_pos=mx.geom_pos.at[g_srf].set(center),
        geom_quat=mx.geom_quat.at[g_srf].set(_quat_z_to(axis * jnp.where(axis[2] < 0, -1.0, 1.0))
                                              .astype(mx.geom_quat.dtype)),
        geom_size=mx.geom_size.at[g_srf].set(jnp.stack([r, h, z])),
        geom_rbound=mx.geom_rbound.at[g_srf].set(r + h),
        geom_aabb=mx.geom_aabb.at[g_srf].set(jnp.stack([z, z, z, r, r, r + h])))


def with_sphere(mx: mjx.Model, center, radius, *, tip: str = TIP, surface: str = SURFACE) -> mjx.Model:
    """mx (native contact, a sphere ``surface`` geom) with the sphere at ``center`` of ``radius``
    as seen by the tip's centre (geom radius radius - r_tip, as :func:`with_surface`), so the
    native depth is the spring model's radius - |p - center|. Jit/vmap-able."""
    g_tip, g_srf = _pair_geoms(mx, tip, surface)
    if int(mx.geom_type[g_srf]) != int(mujoco.mjtGeom.mjGEOM_SPHERE):
        raise ValueError(f"geom {surface!r} must be a sphere")
    dt = mx.geom_size.dtype
    r = jnp.asarray(radius, dt) - mx.geom_size[g_tip, 0]
    z = jnp.zeros((), dt)
    return mx.replace(geom_pos=mx.geom_pos.at[g_srf].set(jnp.asarray(center, dt)),
                      geom_size=mx.geom_size.at[g_srf].set(jnp.stack([r, z, z])),
                      geom_rbound=mx.geom_rbound.at[g_srf].set(r),
                      geom_aabb=mx.geom_aabb.at[g_srf].set(jnp.stack([z, z, z, r, r, r])))


def with_plane(mx: mjx.Model, point, inward_normal, *, tip: str = TIP, surface: str = SURFACE) -> mjx.Model:
    """mx (native contact, a plane ``surface`` geom) with the plane through ``point`` whose
    material lies along ``inward_normal``, as seen by the tip's centre: moved r_tip into the
    material, geom z = -inward_normal, so the native depth is the spring model's
    (p - point) . inward_normal. Jit/vmap-able."""
    g_tip, g_srf = _pair_geoms(mx, tip, surface)
    if int(mx.geom_type[g_srf]) != int(mujoco.mjtGeom.mjGEOM_PLANE):
        raise ValueError(f"geom {surface!r} must be a plane")
    dt = mx.geom_size.dtype
    n = jnp.asarray(inward_normal, dt)
    pos = jnp.asarray(point, dt) + mx.geom_size[g_tip, 0] * n
    return mx.replace(geom_pos=mx.geom_pos.at[g_srf].set(pos),
                      geom_quat=mx.geom_quat.at[g_srf].set(_quat_z_to(-n).astype(mx.geom_quat.dtype)))


def _quat_z_to(u):
    """Unit quaternion (scalar first) of a rotation taking e_z to u (a plane's normal, which has a
    sign): the half-angle formula, and a half turn about x at u = -e_z, its singularity. A
    capsule's axis has no sign: pass it flipped to u_z >= 0, away from the singularity."""
    q = jnp.concatenate([1.0 + u[2:3], jnp.stack([-u[1], u[0], jnp.zeros_like(u[0])])])
    flip = jnp.asarray([0.0, 1.0, 0.0, 0.0], u.dtype)
    norm = jnp.sqrt(jnp.sum(q * q))
    return jnp.where(norm < 1e-9, flip, q / jnp.where(norm < 1e-9, 1.0, norm))


def to_mujoco(mj_model: mujoco.MjModel, mx: mjx.Model) -> mujoco.MjModel:
    """Copy of ``mj_model`` (e.g. the :func:`configure` output mx was built from) carrying one
    (unbatched) mx's per-draw fields: parameters, derived constants and surface, so that
    MuJoCo C (``native_stiffness.measure_stiffness``) can check the model MJX actually steps."""
    m = copy.deepcopy(mj_model)
    for k in DRAW_FIELDS:
        getattr(m, k)[...] = np.asarray(getattr(mx, k), float).reshape(getattr(m, k).shape)
    # MuJoCo C skips geom_quat (and geom_pos) where the compiler found a geom in its body's frame
    # (geom_sameframe), and body_ipos / body_iquat likewise (body_sameframe): a surface that starts
    # unturned, or an inertial a draw turns, would keep that frame. MJX reads neither flag, and
    # composing with an identity frame is exact, so every frame is composed here.
    m.geom_sameframe[:] = 0
    m.body_sameframe[:] = 0
    return m


def batch_parameters(mx: mjx.Model, **params):
    """vmap :func:`with_parameters` over the leading (draw) axis of each given array.

    Returns (models, in_axes): only the changed fields carry the batch axis, so
    ``jax.vmap(step, in_axes=(in_axes, 0, 0, 0))(models, data, tau, f)`` batches just those.
    """
    unknown = set(params) - set(PARAMETER_FIELDS)
    if unknown:
        raise ValueError(f"unknown parameters {sorted(unknown)}; expected {PARAMETER_FIELDS}")
    changed = [k for k in PARAMETER_FIELDS if params.get(k) is not None]
    changed += [k for k in DERIVED_FIELDS if k != "geom_pos" or params.get("site_pos") is not None]
    axes = jax.tree_util.tree_map(lambda _: None, mx).replace(**{k: 0 for k in changed})
    build = jax.jit(jax.vmap(lambda p: with_parameters(mx, **p), out_axes=axes))
    models = build({k: v for k, v in params.items() if v is not None})
    return models, axes
