"""The dynamic cascade (paper §5) on any serial arm read from MJCF (issue 14): the general
Slotine–Li regressor and the chain plant of the UR5e, the Panda and a random 7-hinge chain
(non-axis-aligned joints, a joint anchor off the body origin, a welded massive body whose offset
is a kinematic parameter, random COMs and principal frames) against MuJoCo C at drawn kinematic
parameters and masses; the static term with constant offsets; the Slotine–Li Lyapunov identity
on the Panda's closed loop; the config's rules for dynamic plants on other robots (float64).

Tolerances: as tests/test_dynamic.py, float64 eps x cond(M) x the ~10 n roundings of an n-body
recursion, relative to each state's scale: 1e-12 (n <= 7, cond(M) <= ~1e3 here).
"""
import functools
import re
import zlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import assert_same_loop, run_cached
from test_dynamic import _close
from test_robots import random_chain_xml

from jaxhybrid.app import config
from jaxhybrid.control import dynamic as D
from jaxhybrid.errors import ConfigError
from jaxhybrid.plants import arm, chain, dynamic
from jaxhybrid.robot import model

TOL = 1e-12
EPS = float(np.finfo(np.float64).eps)
N_STATES = 4


@pytest.fixture(autouse=True)
def _float64(x64):
    yield


def _generic_random_chain(cylinders: bool = False):
    """The random chain of tests/test_robots.py with random masses, COMs, principal frames,
    inertias and armatures (through MjSpec: MuJoCo skips the inertial offset of bodies it
    compiled as body_sameframe, so compiled-model edits would not do). ``cylinders``: b1 (alone
    on its joint), b4 (welded to b3) and b7 (the tool site next) declared solid cylinders, their
    tips off every axis (robot.mjcf.solid_cylinder's general form)."""
    spec = mujoco.MjSpec.from_string(random_chain_xml(3))
    rng = np.random.default_rng(7)
    for i in range(8):
        body = spec.body(f"b{i}")
        body.mass = rng.uniform(0.3, 2.0)
        body.ipos = rng.uniform(-0.05, 0.05, 3)
        body.iquat = (lambda q: q / np.linalg.norm(q))(rng.normal(size=4))
        second = body.mass * rng.uniform(2e-4, 5e-3, 3)
        body.inertia = second.sum() - second
    for i in (0, 1, 2, 3, 5, 6, 7):
        spec.joint(f"j{i}").armature = rng.uniform(0.005, 0.02)
    if cylinders:
        for body, radius in (("b1", 0.03), ("b4", 0.02), ("b7", 0.015)):
            spec.add_numeric(name=f"solid_cylinder/{body}", data=[radius], size=1)
    return spec.compile()


@functools.lru_cache(maxsize=None)
def _arm(name):
    if name in ("random", "random_cylinders"):
        m = _generic_random_chain(cylinders=name == "random_cylinders")
        loaded = model.from_mjmodel(m, "tip")
    else:
        m, loaded = model.compile_model(name), model.load(name)
    return m, loaded, arm.dynamics_from_mjmodel(m, loaded)


def _dofs(m, loaded):
    return [int(m.jnt_dofadr[m.body_jntadr[b]]) for b in loaded.body_ids]


def state_seed(name: str) -> int:
    """The seed of ``name``'s random states: the same in every process (``hash(name)``, the
    seed once, is salted per process, so each run tested other states)."""
    return zlib.crc32(name.encode())


@functools.lru_cache(maxsize=None)
def _states(name):
    """Random states at drawn a_k (+-10 %) and masses (x 0.7-1.5) with MuJoCo C's references."""
    m0, loaded, dyn = _arm(name)
    n = loaded.robot.n
    rng = np.random.default_rng(state_seed(name))
    rows = {k: [] for k in ("q", "qd", "qdd", "a_k", "masses", "a_d", "inverse", "bias", "M", "qacc", "tau",
                            "f", "jacp", "q1", "qd1")}
    for _ in range(N_STATES):
        a_k = loaded.a_k * rng.uniform(0.9, 1.1, loaded.a_k.shape)
        masses = np.asarray(dyn.mass0) * rng.uniform(0.7, 1.5, n)
        m = arm.mujoco_model_at(dyn, loaded, m0, a_k, masses)
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        d = mujoco.MjData(m)
        dofs = _dofs(m, loaded)
        q, qd, qdd = rng.uniform(-np.pi, np.pi, n), rng.normal(size=n) * 2.0, rng.normal(size=n) * 5.0
        tau, f = rng.normal(size=n) * 5.0, rng.normal(size=3) * 10.0
        d.qpos[list(loaded.qpos_index)], d.qvel[dofs] = q, qd
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, None, loaded.site_id)
        rows["bias"].append(d.qfrc_bias[dofs].copy())
        rows["M"].append(M[np.ix_(dofs, dofs)])
        rows["jacp"].append(jacp[:, dofs])
        # forward dynamics under tau and a world force f at the tool site (mj_applyFT at site_xpos)
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[dofs] = tau
        mujoco.mj_applyFT(m, d, f, np.zeros(3), d.site_xpos[loaded.site_id], int(m.site_bodyid[loaded.site_id]),
                          d.qfrc_applied)
        mujoco.mj_forward(m, d)
        rows["qacc"].append(d.qacc[dofs].copy())
        mujoco.mj_step(m, d)  # one semi-implicit Euler step with the same inputs
        rows["q1"].append(d.qpos[list(loaded.qpos_index)].copy())
        rows["qd1"].append(d.qvel[dofs].copy())
        d.qpos[list(loaded.qpos_index)], d.qvel[dofs], d.qacc[dofs] = q, qd, qdd
        d.qfrc_applied[:] = 0.0
        mujoco.mj_inverse(m, d)
        rows["inverse"].append(d.qfrc_inverse[dofs].copy())
        for k, v in (("q", q), ("qd", qd), ("qdd", qdd), ("a_k", a_k), ("masses", masses),
                     ("a_d", arm.parameters_of(dyn, a_k, masses)), ("tau", tau), ("f", f)):
            rows[k].append(v)
    return {k: np.stack(v) for k, v in rows.items()}, float(m0.opt.timestep)


ARMS = ["ur5e", "panda", "random", "random_cylinders"]
# random_cylinders (the rule on a welded body and off-axis tips) in the slow run; its default-run
# sibling is tests/test_arm.py (the paper arm's cylinders against the MJCF arm_mjcf writes)
ARM_CASES = ARMS[:3] + [pytest.param("random_cylinders", marks=pytest.mark.slow)]


@pytest.mark.parametrize("name", ARM_CASES)
def test_regressor_of_any_arm_reproduces_mujoco_inverse_dynamics(name):
    """Y_d(q, qd, qd, qdd) a_d = qfrc_inverse and Y_d(q, qd, qd, 0) a_d = qfrc_bias, a_d the
    lumped parameters at the drawn a_k and masses; the Coriolis form C(q, x) y is symmetric
    (the Christoffel C of the passivity proof) and joint i feels no body before it."""
    m, loaded, dyn = _arm(name)
    s, _ = _states(name)
    g = tuple(float(v) for v in m.opt.gravity)
    Y_fn = jax.jit(jax.vmap(lambda q, v, vr, A, a: D.slotine_li_regressor(loaded.robot, q, v, vr, A, a, g)))
    q, qd, qdd, a_k = (jnp.asarray(s[k]) for k in ("q", "qd", "qdd", "a_k"))
    Y = np.asarray(Y_fn(q, qd, qd, qdd, a_k))
    n = loaded.robot.n
    assert Y.shape == (N_STATES, n, D.N_BODY * n)
    _close(np.einsum("bij,bj->bi", Y, s["a_d"]), s["inverse"], "qfrc_inverse")
    Y0 = np.asarray(Y_fn(q, qd, qd, jnp.zeros_like(qdd), a_k))
    _close(np.einsum("bij,bj->bi", Y0, s["a_d"]), s["bias"], "qfrc_bias")
    for i in range(n):
        assert not np.any(Y[:, i, :D.N_BODY * i])
    x, y = (jnp.asarray(np.random.default_rng(k).normal(size=(N_STATES, n))) for k in (1, 2))
    B = lambda u, v: np.einsum("bij,bj->bi", Y_fn(q, u, v, jnp.zeros_like(qdd), a_k), s["a_d"])
    _close(B(x, y) - B(y, x), np.zeros((N_STATES, n)), "C(q, x) y - C(q, y) x")


@pytest.mark.parametrize("name", ARM_CASES)
def test_chain_plant_of_any_arm_matches_mujoco(name):
    """The chain plant on the lumped arm (plants.dynamic.chain_plant_model): M = mj_fullM, the
    bias = qfrc_bias, qdd = MuJoCo's qacc under tau and a tool force (mj_applyFT at the site),
    and one step = mj_step (semi-implicit Euler), all at the drawn a_k and masses."""
    m, loaded, dyn = _arm(name)
    s, h = _states(name)

    def one(q, qd, tau, f, a_k, masses):
        truth = dynamic.DynamicTruth(a_k, masses, None, None, q)
        I, kin = dynamic.chain_plant_model(truth, dyn)
        return (chain.mass_matrix(I, q, kin), chain.bias_forces(I, q, qd, kin),
                chain.forward_dynamics(I, q, qd, tau, f, kin), chain.step(I, q, qd, tau, h, f, kinematics=kin))

    M, bias, qacc, (q1, qd1) = jax.jit(jax.vmap(one))(*(jnp.asarray(s[k]) for k in ("q", "qd", "tau", "f", "a_k",
                                                                                     "masses")))
    _close(M, s["M"], "M")
    _close(bias, s["bias"], "qfrc_bias")
    _close(qacc, s["qacc"], "qacc", 1e-11)  # one solve more: cond(M) ~ 1e3 on the Panda
    _close(q1, s["q1"], "qpos after mj_step", 1e-11)
    _close(qd1, s["qd1"], "qvel after mj_step", 1e-11)


def test_the_random_states_are_the_same_in_every_process():
    """state_seed, run in two fresh interpreters with other hash salts (PYTHONHASHSEED), gives
    this process's seeds: the states tested above are the same in every run. (With the former
    seed, hash(name) % 2**32, the two processes disagree.)"""
    import inspect
    import os
    import subprocess
    import sys
    import textwrap
    code = "import zlib\n" + textwrap.dedent(inspect.getsource(state_seed)) + \
        f"print([state_seed(n) for n in {ARMS!r}])"
    out = [subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONHASHSEED": salt},
                          capture_output=True, text=True, check=True).stdout.strip() for salt in ("1", "2")]
    assert out[0] == out[1] == str([state_seed(n) for n in ARMS])
    assert len({state_seed(n) for n in ARMS}) == len(ARMS)  # each arm its own states


def test_static_term_with_constant_offsets_is_mujocos_site_jacobian():
    """J_p^T f = Y_s a_k + J_c^T f with only some offsets adapted (the rest constant)."""
    loaded = model.load("panda", parameters=("link3.y", "link5.y", "tool.z"))
    full = model.load("panda")
    rng = np.random.default_rng(4)
    m = model.compile_model("panda")
    for _ in range(3):
        q, f = rng.uniform(-2, 2, 7), rng.normal(size=3) * 10.0
        d = mujoco.MjData(m)
        d.qpos[list(full.qpos_index)] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, None, full.site_id)
        Ys = D.static_regressor(jnp.asarray(q), jnp.asarray(f), robot=loaded.robot)
        off = D.static_offset(loaded.robot, jnp.asarray(q), jnp.asarray(f))
        assert Ys.shape == (7, 3) and off is not None
        _close(Ys @ loaded.a_k + off, jacp.T @ f, "Y_s a_k + J_c^T f")
    assert D.static_offset(full.robot, jnp.asarray(q), jnp.asarray(f)) is None  # every offset adapted


# --------------------------------------------------------------------------------------------
# Slotine–Li on the Panda's chain plant, exact parameters, no contact

H = 1e-3
LAMBDA, K_D = 5.0, 2.0


@pytest.mark.slow  # a 7-joint RK4 program: ~1 min; the cheap sibling is test_dynamic's paper-arm identity
def test_slotine_li_on_the_panda_dissipates_at_sigma_K_sigma():
    """With the exact a_d, V = sigma^T M sigma / 2 has dV/dt = -sigma^T K_d sigma along the
    closed loop's vector field (the jvp identity: it needs Y_d a_d = M qdd_r + C qd_r + G with the
    Christoffel C, M_dot - 2C skew, of the plant that is simulated), at every step of a 0.2-s
    RK4 rollout tracking a joint sinusoid."""
    m, loaded, dyn = _arm("panda")
    robot, n = loaded.robot, loaded.robot.n
    a_k, masses = jnp.asarray(loaded.a_k), jnp.asarray(dyn.mass0)
    a_d = jnp.asarray(arm.parameters_of(dyn, loaded.a_k, np.asarray(dyn.mass0)))
    truth = dynamic.DynamicTruth(a_k, masses, None, None, jnp.asarray(loaded.theta0))
    I, kin = dynamic.chain_plant_model(truth, dyn)
    th0 = jnp.asarray(loaded.theta0)
    g = tuple(float(v) for v in m.opt.gravity)

    def reference(t, q, qd):
        q_d, qd_d, qdd_d = th0 + 0.3 * jnp.sin(2 * t + jnp.arange(n)), 0.6 * jnp.cos(2 * t + jnp.arange(n)), \
            -1.2 * jnp.sin(2 * t + jnp.arange(n))
        qr_dot = qd_d - LAMBDA * (q - q_d)
        return qr_dot, qdd_d - LAMBDA * (qd - qd_d), qd - qr_dot

    def field(t, x):
        q, qd = x
        qr_dot, qr_ddot, sigma = reference(t, q, qd)
        Y = D.slotine_li_regressor(robot, q, qd, qr_dot, qr_ddot, a_k, g)
        tau = Y @ a_d - K_D * sigma
        return (qd, chain.forward_dynamics(I, q, qd, tau, kinematics=kin)), sigma @ (K_D * sigma)

    def V(t, x):
        sigma = reference(t, *x)[2]
        return 0.5 * sigma @ chain.mass_matrix(I, x[0], kin) @ sigma

    @jax.jit
    def run(x0):
        def step(x, t):
            k1, power = field(t, x)
            _, dV = jax.jvp(V, (t, x), (jnp.ones_like(t), k1))
            ax = lambda k, c: jax.tree_util.tree_map(lambda a, b: a + c * H * b, x, k)
            k2 = field(t + H / 2, ax(k1, 0.5))[0]
            k3 = field(t + H / 2, ax(k2, 0.5))[0]
            k4 = field(t + H, ax(k3, 1.0))[0]
            x = jax.tree_util.tree_map(lambda a, b1, b2, b3, b4: a + H / 6 * (b1 + 2 * b2 + 2 * b3 + b4),
                                       x, k1, k2, k3, k4)
            return x, (dV, power, V(t, x))
        return jax.lax.scan(step, x0, H * jnp.arange(200.0))[1]

    x0 = (th0 + jnp.linspace(-0.1, 0.1, n), jnp.zeros(n))
    dV, power, Vs = map(np.asarray, run(x0))
    assert power.min() > 0
    assert np.abs(dV + power).max() <= 64 * EPS * max(power.max(), 1.0) * n, np.abs(dV + power).max()
    # decreasing: a step removes h P >= h (2 K_d / lambda_max(M)) V ~ 1e-3 V, far more than RK4's
    # local error (h lam)^5 / 120 V ~ 1e-7 V (lam = K_d / armature = 200 /s)
    assert np.diff(Vs).max() < 0.0, np.diff(Vs).max()


# --------------------------------------------------------------------------------------------
# config


def test_dynamic_plants_on_other_robots_follow_their_sizes():
    cfg = config.resolve(None, {"robot": {"model": "panda"}, "plant": {"kind": "chain"},
                                "surface": {"kind": "plane"}})
    assert len(cfg["gains"]["K_d"]) == 7 and cfg["gains"]["K_d"][:6] == config.K_D_PAPER
    _, loaded, dyn = _arm("panda")
    assert cfg["scenario"]["masses"] == list(dyn.mass0)
    with pytest.raises(ConfigError, match="gains.K_d") as e:
        config.resolve(None, {"robot": {"model": "panda"}, "plant": {"kind": "chain"},
                              "surface": {"kind": "plane"}, "gains": {"K_d": [1.0] * 6}})
    assert e.value.field == "gains.K_d"
    native = config.resolve(None, {"robot": {"model": "ur5e"}, "surface": {"kind": "sphere"},
                                   "plant": {"kind": "mjx", "contact": "native"}})
    assert native["plant"]["contact"] == "native" and len(native["gains"]["K_d"]) == 6


def test_a_joint_off_the_chain_is_refused_for_dynamic_plants_only(tmp_path):
    """A gripper finger (a slide joint in a child of the tool body) is not part of the arm the
    dynamic plants simulate: the error names it; the kinematic scheme ignores it."""
    xml = model.model_path("ur5e").read_text().replace(
        '<site name="tool"', '<body name="finger" pos="0 0.02 0"><joint name="finger_joint" type="slide"/>'
        '<inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/></body><site name="tool"', 1)
    # the home keyframe gets the finger's coordinate (last in qpos): a short one is refused
    xml = re.sub(r'(<key name="home" qpos="[^"]*)"', r'\1 0"', xml, count=1)
    path = tmp_path / "ur5e_finger.xml"
    path.write_text(xml)
    (tmp_path / "ur5e_finger.xml").write_text(xml)
    base = {"robot": {"model": str(path)}, "surface": {"kind": "sphere"}}
    config.resolve(None, base)  # kinematic: fine
    with pytest.raises(ConfigError, match="finger_joint") as e:
        config.resolve(None, {**base, "plant": {"kind": "chain"}})
    assert e.value.field == "robot.model"


@pytest.mark.slow  # 70-110 s on 2 cores each: kept out of CI's 20-min run (the paper arm's case of it runs
@pytest.mark.parametrize("friction", [False, True])  # there, and tests/test_joint_friction.py's steps)
def test_chain_and_mjx_cascades_agree_on_the_ur5e(friction):
    """The UR5e's own MJCF in MJX (its motors replaced by one gear-1 motor per joint,
    plants.dynamic.robot_mujoco) and the lumped chain plant run the same sampled cascade to
    round-off over 0.3 s, with the adaptation running and drawn masses (as
    tests/test_cascade.py for the paper's arm: one step of either agrees with MuJoCo C to
    1e-12 relative, and the contracting loop does not grow it); and with joint friction
    (plants.friction: both step it the same way)."""
    joints = {"joint_damping": [2.0, 2.0, 1.0, 0.5, 0.5, 0.5], "joint_friction": [3.0, 3.0, 2.0, 1.0, 1.0, 1.0]}
    short = {"robot": {"model": "ur5e"}, "surface": {"kind": "sphere"},
             "scenario": {"radius": 0.15, "nominal_radius": 0.15, "masses": [3.0, 9.0, 2.5, 1.5, 1.2, 0.4],
                          **(joints if friction else {})},
             "integrator": {"duration": 0.3, "dtype": "float64"}, "metrics": {"steady_start": 0.1}}
    m_c, _, rc = run_cached(short, {"plant": {"kind": "chain"}})
    m_x, _, rx = run_cached(short, {"plant": {"kind": "mjx"}})
    assert m_c["status"] == m_x["status"] == "no_contact"
    assert_same_loop(rx, rc, 1e-11)
    assert np.abs(rc.tau).max() > 1.0  # the torques did act


def test_an_edited_inertia_is_another_cascade_run(tmp_path):
    """A dynamic plant reads the rigid bodies from the file: editing an inertia (masses given, so
    the resolved config is unchanged) makes another sweep, never a resume of the old folder."""
    import os
    from jaxhybrid.app import sweep
    f = tmp_path / "arm.xml"
    f.write_text((model.MODELS / "ur5e.xml").read_text())
    cfg = {"robot": {"model": str(f)}, "surface": {"kind": "sphere"}, "plant": {"kind": "chain"},
           "scenario": {"masses": [3.0, 8.0, 2.8, 1.4, 1.3, 0.4]}, "sweep": {"draws": 4}}
    before = sweep.fingerprint(sweep.resolve(cfg))
    f.write_text(f.read_text().replace('diaginertia="0.0151074 0.133886 0.133886"', 'diaginertia="0.0151 0.13 0.13"'))
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
    assert sweep.resolve(cfg).cfg == sweep.resolve(cfg).cfg
    assert sweep.fingerprint(sweep.resolve(cfg)) != before


@pytest.mark.slow
def test_native_contact_on_the_ur5e_sphere_agrees_with_the_spring():
    """MuJoCo's own contact on the UR5e's own MJCF against a sphere: the cascade presses with
    f_d like the spring model on the same draw, 2 mm gap (contact at ~0.58 s), 3 s. The two
    differ by MuJoCo's added normal mass (~d/((1-d) invweight), tests/test_mjx_plant.py), the
    one-step sensor lag and the 1e-5 friction floor: the same contact time to a few steps and
    the same normal force to 3 % of f_d once it has settled."""
    # The paper's step start: with the smooth one the tool, held at p(0) while the 20 % light model
    # lets the arm sag, touches the sphere 2 mm below at 0.045 s and bounces off (contact_lost;
    # measured), which is not what this compares.
    early = {"robot": {"model": "ur5e"}, "surface": {"kind": "sphere"}, "task": {"start": "step"},
             "integrator": {"duration": 3.0, "dtype": "float64"}, "metrics": {"steady_start": 2.0},
             "scenario": {"radius": 0.15, "nominal_radius": 0.15, "gap": 0.002, "nominal_gap": 0.002,
                          "task_radius": 0.02}}
    m_n, _, rn = run_cached(early, {"plant": {"kind": "mjx", "contact": "native"}})
    m_s, _, rs = run_cached(early, {"plant": {"kind": "mjx"}})
    assert m_n["status"] == m_s["status"] == "ok"
    assert m_n["t_contact_s"] == pytest.approx(m_s["t_contact_s"], abs=5e-3)
    assert np.abs(rn.f_n - rs.f_n)[rn.t > 2.0].max() < 0.3
    assert abs(rn.f_n[-1] - 10.0) < 0.5


def test_export_mjcf_writes_the_surface_kind_in_use(tmp_path, capsys):
    """export-mjcf adds the true surface as the geom of its kind (a sphere for the UR5e example,
    a plane for the Panda's table), MuJoCo compiles the file, and the geom is where the draw
    put the surface."""
    from jaxhybrid.app import cli
    from jaxhybrid.loop import scenario
    root = model.MODELS.parents[2] / "experiments"
    for name, kind, geom in (("ur5e_sphere", "sphere", mujoco.mjtGeom.mjGEOM_SPHERE),
                             ("panda_table", "plane", mujoco.mjtGeom.mjGEOM_PLANE)):
        out = tmp_path / f"{name}.xml"
        assert cli.main(["export-mjcf", str(out), "--config", str(root / f"{name}.toml")]) == 0
        m = mujoco.MjModel.from_xml_path(str(out))
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "surface")
        assert g >= 0 and m.geom_type[g] == geom
        _, _, draw = scenario.build(config.resolve(str(root / f"{name}.toml")))
        # the draw is float32 (the config's default): 4 ulp of a 1-m position
        np.testing.assert_allclose(m.geom_pos[g], np.asarray(draw.truth.contact.surface.center), atol=4 * 2**-23)
    capsys.readouterr()


def test_a_smooth_force_the_chain_does_not_model_is_refused(tmp_path):
    """A joint spring would make the chain plant and MJX differ from the model: the error names
    the MuJoCo field, for the dynamic plants only."""
    xml = model.model_path("ur5e").read_text().replace('<joint name="elbow"', '<joint name="elbow" stiffness="5"', 1)
    assert 'stiffness="5"' in xml
    path = tmp_path / "ur5e_spring.xml"
    path.write_text(xml)
    base = {"robot": {"model": str(path)}, "surface": {"kind": "sphere"}}
    config.resolve(None, base)
    with pytest.raises(ConfigError, match="jnt_stiffness") as e:
        config.resolve(None, {**base, "plant": {"kind": "chain"}})
    assert e.value.field == "robot.model"
