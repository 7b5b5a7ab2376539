"""jaxhybrid.plants.mjx_plant (and its model, mjx_model) against MuJoCo C and the pure-JAX chain (float64).

Few compiled programs: the jitted functions below are module-level and always take a model
whose every leaf carries the batch axis (``_tile``), so the nominal model, the per-draw models
and the naively replaced ones share one compile per function.
"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from jaxhybrid.robot.kinematics import LINKS_PAPER, THETA0_PAPER
from jaxhybrid.robot.mjcf import arm_mjcf
from jaxhybrid.plants import chain
from jaxhybrid.plants import mjx_model, native_stiffness
from jaxhybrid.plants import mjx_plant as P

B = 8  # batch of every compiled call
H = 1e-3
RHO, R_TIP = 0.25, 0.01
EPS = float(np.finfo(np.float64).eps)
# float64, scaled by max(|ref|, 1): qacc = M^-1 (...) loses cond(M) <= 120 over ~40 roundings of the
# recursion (1e-12, as tests/test_chain.py); one Euler step q + h v, v + h qacc: 16 ulp + h TOL_QACC.
TOL_QACC = 1e-12
TOL_STEP = 16 * EPS + H * TOL_QACC


def _rel(ours, ref):
    ours, ref = np.asarray(ours), np.asarray(ref)
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    return float(np.max(np.abs(ours - ref) / np.maximum(np.abs(ref), 1.0)))


def _tile(mx, n=B):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), mx)


def _fwd(mx, q, v, tau, f):
    d = P.forward(mx, P.init(mx, q, v), tau, f)
    return d.qacc, mjx.inverse(mx, d).qfrc_inverse


def _step(mx, q, v, tau, f):
    d = P.step(mx, P.init(mx, q, v), tau, f)
    return d.qpos, d.qvel


def _native(mx, q, v, tau):
    d = P.forward(mx, P.init(mx, q, v), tau)
    return d.qacc, P.native_contact_force(mx, d), d._impl.contact.dist[0]


FWD = jax.jit(jax.vmap(_fwd))
STEP = jax.jit(jax.vmap(_step))
NATIVE = jax.jit(jax.vmap(_native))


def _states(seed, n=B):
    rng = np.random.default_rng(seed)
    return (rng.uniform(-np.pi, np.pi, (n, 6)), rng.normal(size=(n, 6)),
            rng.normal(size=(n, 6)), 10.0 * rng.normal(size=(n, 3)))


def _c_data(m, q, v, tau, f):
    """MjData at (q, v) with ctrl = tau and f as the tool body's xfrc, from q's kinematics."""
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, tau
    mujoco.mj_kinematics(m, d)
    b = m.nbody - 1
    d.xfrc_applied[b, :3] = f
    d.xfrc_applied[b, 3:] = np.cross(d.site_xpos[0] - d.xipos[b], f)
    return d


@pytest.fixture(scope="module")
def arm():
    jax.config.update("jax_enable_x64", True)
    base = mujoco.MjModel.from_xml_string(arm_mjcf(LINKS_PAPER))
    return base, mjx_model.configure(base, integrator="euler"), mjx_model.model(base, integrator="euler")


@pytest.fixture(scope="module")
def surface_arm():
    jax.config.update("jax_enable_x64", True)
    m0 = mujoco.MjModel.from_xml_string(arm_mjcf(LINKS_PAPER))
    d0 = mujoco.MjData(m0)
    d0.qpos[:] = THETA0_PAPER
    mujoco.mj_kinematics(m0, d0)
    p0 = d0.site_xpos[0].copy()
    center = p0 + np.array([0.02 + RHO, 0.0, 0.0])  # SPEC §3: 20 mm ahead of p(0)
    return mujoco.MjModel.from_xml_string(
        arm_mjcf(LINKS_PAPER, cylinder=(center, [0.0, 1.0, 0.0], RHO), tool_radius=R_TIP))


# --------------------------------------------------------------------------------------------
# building and validation (no compiles)


def test_spring_model_has_only_smooth_dynamics(arm):
    base, mc, mx = arm
    assert mc.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    d = jax.eval_shape(lambda: P.forward(mx, P.init(mx, THETA0_PAPER, np.zeros(6))))
    assert d._impl.efc_J.shape[0] == 0 and d._impl.ncon == 0
    assert base.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4  # the input is not modified
    assert mjx_model.configure(base).opt.integrator == mujoco.mjtIntegrator.mjINT_RK4


def test_validation_errors():
    base = mujoco.MjModel.from_xml_string(arm_mjcf(LINKS_PAPER))
    with pytest.raises(ValueError, match="contact"):
        mjx_model.configure(base, contact="penalty")
    with pytest.raises(ValueError, match="integrator"):
        mjx_model.configure(base, integrator="implicit")
    with pytest.raises(ValueError, match="site"):
        mjx_model.configure(base, site="flange")
    with pytest.raises(ValueError, match="geoms"):
        mjx_model.configure(base, contact="native")  # no surface geom
    bad = mujoco.MjModel.from_xml_string(arm_mjcf(LINKS_PAPER))
    bad.actuator_gear[2, 0] = 2.0
    with pytest.raises(ValueError, match="gear"):
        mjx_model.configure(bad)
    bad = mujoco.MjModel.from_xml_string(arm_mjcf(LINKS_PAPER))
    bad.actuator_ctrllimited[0] = 1
    with pytest.raises(ValueError, match="clipped"):
        mjx_model.configure(bad)
    bad = mujoco.MjModel.from_xml_string(arm_mjcf(LINKS_PAPER))
    bad.jnt_stiffness[1] = 1.0
    with pytest.raises(ValueError, match="unsupported"):
        mjx_model.configure(bad)


# --------------------------------------------------------------------------------------------
# smooth dynamics against MuJoCo C and the chain


def test_qacc_and_inverse_match_mujoco(arm):
    _, mc, mx = arm
    q, v, tau, f = _states(0)
    qacc, qinv = FWD(_tile(mx), q, v, tau, f)
    cm = chain.chain_from_mujoco(mc)
    for i in range(B):
        d = _c_data(mc, q[i], v[i], tau[i], f[i])
        mujoco.mj_forward(mc, d)
        assert _rel(qacc[i], d.qacc) < TOL_QACC
        # inverse dynamics of that qacc gives back the applied generalized force
        assert _rel(qinv[i], tau[i] + np.asarray(chain.tool_force(cm, q[i], f[i]))) < TOL_QACC
        mujoco.mj_inverse(mc, d)
        assert _rel(qinv[i], d.qfrc_inverse) < TOL_QACC


def test_euler_step_matches_mj_step_and_chain(arm):
    _, mc, mx = arm
    q, v, tau, f = _states(1)
    q1, v1 = STEP(_tile(mx), q, v, tau, f)
    cm = chain.chain_from_mujoco(mc)
    qc, vc = jax.vmap(lambda *a: chain.step(cm, *a[:3], H, f_ext_tool=a[3]))(q, v, tau, f)
    assert _rel(q1, qc) < TOL_STEP and _rel(v1, vc) < TOL_STEP
    for i in range(B):
        d = _c_data(mc, q[i], v[i], tau[i], f[i])
        mujoco.mj_step(mc, d)
        assert _rel(q1[i], d.qpos) < TOL_STEP and _rel(v1[i], d.qvel) < TOL_STEP


@pytest.mark.slow
def test_rk4_step_matches_chain_and_mj_step(arm):
    """RK4 re-evaluates the tool wrench per stage (force held at the moving site), like the
    chain; C's RK4 holds the first stage's COM wrench, an O(h^2) difference per step."""
    base = arm[0]
    mc = mjx_model.configure(base, integrator="rk4")
    mx = mjx_model.model(base, integrator="rk4")
    q, v, tau, f = _states(2)
    q1, v1 = STEP(_tile(mx), q, v, tau, f)
    cm = chain.chain_from_mujoco(mc)
    qc, vc = jax.vmap(lambda *a: chain.step(cm, *a[:3], H, f_ext_tool=a[3], integrator="rk4"))(
        q, v, tau, f)
    assert _rel(q1, qc) < 1e-12 and _rel(v1, vc) < 1e-12
    q0, v0 = STEP(_tile(mx), q, v, tau, np.zeros_like(f))
    for i in range(B):
        d = _c_data(mc, q[i], v[i], tau[i], np.zeros(3))
        mujoco.mj_step(mc, d)
        assert _rel(q0[i], d.qpos) < 1e-12 and _rel(v0[i], d.qvel) < 1e-12
        d = _c_data(mc, q[i], v[i], tau[i], f[i])
        mujoco.mj_step(mc, d)
        # per step: h * (h |qd| |f| |p_site - x_com| / M_wrist)
        #         ~ 1e-3 * (1e-3 * 2 * 20 * 0.05 / 0.01)
        assert _rel(v1[i], d.qvel) < 5e-4


# --------------------------------------------------------------------------------------------
# per-draw parameters


def _draws(n=B, seed=5):
    """n MuJoCo C models compiled with random link lengths (+-20 %), then masses, inertias and
    COMs changed in the MjModel and mj_setConst run: the reference for with_parameters."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        m = mujoco.MjModel.from_xml_string(arm_mjcf(LINKS_PAPER * rng.uniform(0.8, 1.2, 3)))
        m.body_mass[1:] *= rng.uniform(0.7, 1.3, 6)
        m.body_inertia[1:] *= rng.uniform(0.7, 1.3, (6, 3))
        m.body_ipos[1:] += rng.uniform(-0.01, 0.01, (6, 3))
        mujoco.mj_setConst(m, mujoco.MjData(m))
        out.append(mjx_model.configure(m, integrator="euler"))
    return out


FIELDS = ("body_mass", "body_inertia", "body_ipos", "body_pos", "site_pos")


def test_with_parameters_matches_compiled_models(arm):
    _, _, mx = arm
    refs = _draws()
    params = {k: np.stack([getattr(m, k) for m in refs]) for k in FIELDS}
    models, axes = mjx_model.batch_parameters(mx, **params)
    assert axes.body_mass == 0 and axes.geom_pos == 0 and axes.dof_damping is None
    full = jax.tree_util.tree_map(
        lambda a, x: x if a == 0 else jnp.broadcast_to(x, (B,) + x.shape), axes, models,
        is_leaf=lambda a: a is None)
    for k in ("body_subtreemass", "body_invweight0", "dof_invweight0"):  # invweight0: from M^-1
        assert _rel(getattr(full, k), np.stack([getattr(m, k) for m in refs])) < TOL_QACC, k
    g = refs[0].geom("tool_tip").id  # moves with the site (visual geoms do not matter)
    assert _rel(full.geom_pos[:, g], np.stack([m.geom_pos[g] for m in refs])) < 16 * EPS

    q, v, tau, f = _states(3)
    qacc, _ = FWD(full, q, v, tau, f)
    q1, v1 = STEP(full, q, v, tau, f)
    for i, mc in enumerate(refs):
        d = _c_data(mc, q[i], v[i], tau[i], f[i])
        mujoco.mj_forward(mc, d)
        assert _rel(qacc[i], d.qacc) < TOL_QACC
        mujoco.mj_step(mc, d)
        assert _rel(q1[i], d.qpos) < TOL_STEP and _rel(v1[i], d.qvel) < TOL_STEP

    # A naive replace leaves the mj_setConst fields stale, yet the xfrc (no-constraint) path
    # never reads them: same qacc. The native contact does read body_invweight0 (R, solref).
    naive = _tile(mx).replace(**{k: jnp.asarray(v) for k, v in params.items()})
    qacc_naive, _ = FWD(naive, q, v, tau, f)
    assert _rel(qacc_naive, qacc) < TOL_QACC
    stale = np.abs(np.asarray(naive.body_invweight0) - np.asarray(full.body_invweight0)).max()
    assert stale > 1e-3


# --------------------------------------------------------------------------------------------
# native contact


def test_native_stiffness_measured_in_mujoco(surface_arm):
    """Quasi-static pressing in MuJoCo C gives the requested k_s (static relation exact)."""
    for k_s in (5e3, 1e4, 2e4):
        for mu in (0.0, 0.5):
            m = mjx_model.configure(surface_arm, contact="native", k_s=k_s, mu=mu)
            r = native_stiffness.measure_stiffness(m, THETA0_PAPER)
            assert abs(r.k_s / k_s - 1.0) < 1e-6, (k_s, mu, r)
            assert np.all(np.abs(r.force / r.depth / k_s - 1.0) < 1e-6)
            assert np.allclose(r.force, r.applied, rtol=1e-5)  # settled: contact = push


def test_surface_capsule_equals_cylinder_in_c(surface_arm):
    cap = mjx_model.configure(surface_arm, contact="native")
    cyl = mjx_model.configure(surface_arm, contact="native", surface_as_capsule=False)
    rng = np.random.default_rng(4)
    hits = 0
    for _ in range(200):
        q = THETA0_PAPER + rng.normal(scale=0.1, size=6)
        d1, d2 = mujoco.MjData(cap), mujoco.MjData(cyl)
        d1.qpos[:] = d2.qpos[:] = q
        mujoco.mj_forward(cap, d1)
        mujoco.mj_forward(cyl, d2)
        assert d1.ncon == d2.ncon
        if d1.ncon:
            hits += 1
            assert abs(d1.contact.dist[0] - d2.contact.dist[0]) < 1e-12
            # the same contact up to round-off: qacc to TOL_QACC (relative, absolute near 0)
            assert np.allclose(d1.qacc, d2.qacc, rtol=TOL_QACC, atol=TOL_QACC)
    assert hits > 20


def _native_states(m, n=B, seed=6):
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    qs = []
    while len(qs) < n:
        q = THETA0_PAPER + rng.normal(scale=0.1, size=6)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        if d.ncon == 1 and -0.004 < d.contact.dist[0] < 0:
            qs.append(q)
    return np.array(qs), 0.1 * rng.normal(size=(n, 6)), rng.normal(size=(n, 6))


def test_native_contact_mjx_matches_c(surface_arm):
    """MJX native forward vs MuJoCo C: contact force (sign, frame), qacc, and a per-draw
    stiffness (with_contact) seen through the static relation f = k_s * depth at a1 = 0."""
    k_s = 1e4
    mc = mjx_model.configure(surface_arm, contact="native", k_s=k_s, integrator="euler")
    mx = mjx_model.model(surface_arm, contact="native", k_s=k_s, integrator="euler")
    q, v, tau = _native_states(mc)
    qacc, f, dist = NATIVE(_tile(mx), q, v, tau)
    for i in range(B):
        d = mujoco.MjData(mc)
        d.qpos[:], d.qvel[:], d.ctrl[:] = q[i], v[i], tau[i]
        mujoco.mj_forward(mc, d)
        f6 = np.zeros(6)
        mujoco.mj_contactForce(mc, d, 0, f6)
        f_c = d.contact.frame[0].reshape(3, 3)[:1].T @ f6[:1]
        # the robot feels -f at the contact point
        jacp = np.zeros((3, 6))
        mujoco.mj_jac(mc, d, jacp, None, d.contact.pos[0], mc.nbody - 1)
        # the same product in C: round-off of |J| |f| <= 1 m x 40 N
        assert np.allclose(d.qfrc_constraint, jacp.T @ -f_c, rtol=0, atol=64 * EPS * max(1.0, np.abs(f_c).max()))
        # the regularised axis tilts the closest point by theta ~ 1e-6 / |axis|^2 = 3e-6 rad: the
        # depth moves by (rho + r_tip) theta^2 ~ 2e-12 m
        assert abs(float(dist[i]) - d.contact.dist[0]) < 1e-11
        # MJX's sphere-capsule regularises |axis|^2 by 1e-6: normal tilted by ~3e-6 rad, a
        # tangential force ~3e-6 f_n, hence qacc differences ~1e-5 (light wrist inertias)
        assert np.max(np.abs(np.asarray(f[i]) - f_c)) < 1e-5 * max(1.0, np.abs(f_c).max())
        assert abs(float(f[i] @ f_c) / (f_c @ f_c) - 1.0) < 1e-6  # normal force
        assert _rel(qacc[i], d.qacc) < 1e-4


def test_native_parameters_keep_stiffness(surface_arm):
    """with_parameters on a native model gives the invweight and solref of the model compiled
    with those parameters and configured with the same k_s; with_contact sets a per-draw k_s."""
    mx = mjx_model.model(surface_arm, contact="native", k_s=1e4, integrator="euler")
    g = surface_arm.geom("tool_tip").id
    rng = np.random.default_rng(8)
    refs = []
    for _ in range(B):
        m = mjx_model.configure(surface_arm, integrator="euler")
        m.body_mass[1:] *= rng.uniform(0.7, 1.3, 6)
        m.body_inertia[1:] *= rng.uniform(0.7, 1.3, (6, 3))
        mujoco.mj_setConst(m, mujoco.MjData(m))
        refs.append(m)
    k = rng.uniform(5e3, 2e4, B)
    params = {key: np.stack([getattr(m, key) for m in refs])
              for key in ("body_mass", "body_inertia")}

    @jax.jit
    @jax.vmap
    def build(p, kk):
        kept = mjx_model.with_parameters(mx, **p)
        return kept.geom_solref, mjx_model.with_contact(kept, kk).geom_solref, kept.body_invweight0

    kept, set_k, invweight = build(params, k)
    for i, m in enumerate(refs):
        assert _rel(invweight[i], m.body_invweight0) < TOL_QACC
        for ref, k_s in ((kept[i, g], 1e4), (set_k[i, g], k[i])):
            want = mjx_model.configure(m, contact="native", k_s=k_s).geom_solref[g]
            assert _rel(np.asarray(ref) / want[0], want / want[0]) < TOL_QACC


# A two-hinge arm (not the DH arm: joint axes z then y, off-axis COMs, the tool site off the
# last body's axis), small enough that MJX's RK4 step compiles in a few seconds.
TWO_JOINT_ARM = """<mujoco model="two_joint">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>
  <default><joint type="hinge" limited="false" damping="0" armature="0.01"/>
    <geom contype="0" conaffinity="0"/><motor ctrllimited="false" gear="1"/></default>
  <worldbody>
    <body name="b1" pos="0 0 0.1">
      <joint name="j1" axis="0 0 1"/>
      <inertial pos="0.1 0 0" mass="1.5" diaginertia="0.002 0.01 0.01"/>
      <body name="b2" pos="0.2 0 0">
        <joint name="j2" axis="0 1 0"/>
        <inertial pos="0.08 0.01 0" mass="0.8" diaginertia="0.001 0.004 0.004"/>
        <site name="tool" pos="0.17 0 0.02"/>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="j1"/><motor joint="j2"/></actuator>
</mujoco>"""


def test_rk4_step_of_a_two_joint_arm_matches_mj_step_and_chain(x64):
    """The cheap sibling of test_rk4_step_matches_chain_and_mj_step (-m slow, the paper arm): the
    MJX RK4 step (plants.mjx_plant.step, the later stages in a scan) on a two-hinge arm against
    MuJoCo C's mj_step with RK4 (no tool force: C holds the first stage's COM wrench, we the
    force at the moving site) and against the chain's RK4 with the tool force, both to 1e-12
    (float64 RK4 of a 2-body recursion: a few ulp of four stages, as the slow test's bound)."""
    base = mujoco.MjModel.from_xml_string(TWO_JOINT_ARM)
    mc, mx = mjx_model.configure(base, integrator="rk4"), mjx_model.model(base, integrator="rk4")
    assert mc.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    rng = np.random.default_rng(21)
    q, v, tau = rng.uniform(-np.pi, np.pi, (B, 2)), 2.0 * rng.normal(size=(B, 2)), 5.0 * rng.normal(size=(B, 2))
    f = 10.0 * rng.normal(size=(B, 3))
    q0, v0 = STEP(_tile(mx), q, v, tau, np.zeros_like(f))
    for i in range(B):
        d = _c_data(mc, q[i], v[i], tau[i], np.zeros(3))
        mujoco.mj_step(mc, d)
        assert _rel(q0[i], d.qpos) < 1e-12 and _rel(v0[i], d.qvel) < 1e-12
    q1, v1 = STEP(_tile(mx), q, v, tau, f)
    cm = chain.chain_from_mujoco(mc)
    qc, vc = jax.vmap(lambda *a: chain.step(cm, *a[:3], H, f_ext_tool=a[3], integrator="rk4"))(q, v, tau, f)
    assert _rel(q1, qc) < 1e-12 and _rel(v1, vc) < 1e-12
    assert _rel(v1, v0) > 1e-4  # the tool force acts (10 N on a ~1 kg arm over 1 ms)
