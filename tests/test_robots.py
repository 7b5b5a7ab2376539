"""Any serial arm from MJCF (issue 14): the kinematics of the shipped robots and of a random
chain against MuJoCo C, the regressors against autodiff and finite differences, the redundant
arm's null-space term, the clear errors for models that are not serial hinge arms, and a
closed loop on the 7-joint Panda.

Tolerances. MuJoCo and jaxhybrid compose the same ~n rotations and offsets in a different
order: each pose entry carries a few ulp per joint, |p| <= ~1.5 m, so 1e-12 (the issue's float64
bound) holds with a margin of ~100 over n * 4 eps * 1.5 m ~ 1e-14.
"""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import SHORT, run_cached

from jaxhybrid.control import ik
from jaxhybrid.errors import ConfigError
from jaxhybrid.robot import kinematics as K
from jaxhybrid.robot import model

TOL = 1e-12
EPS = float(np.finfo(np.float64).eps)
FD_STEP = 1e-6
FD_TOL = 4 * EPS / FD_STEP  # central differences: round-off 4 eps |f| / h per unit of |f|


def random_chain_xml(seed: int) -> str:
    """A 7-hinge chain with random (non-axis-aligned) joint axes, random body rotations and
    offsets, a welded body in the middle, a joint anchor off the body origin, a rotated base and
    a rotated tool site: every branch of robot.kinematics.chain."""
    rng = np.random.default_rng(seed)
    f = lambda v: " ".join(repr(float(x)) for x in v)
    unit = lambda: (lambda v: v / np.linalg.norm(v))(rng.normal(size=3))
    quat = lambda: (lambda q: q / np.linalg.norm(q))(rng.normal(size=4))
    lines = ['<mujoco model="random">', '  <compiler angle="radian"/>', "  <worldbody>",
             f'    <body name="base" pos="{f(rng.normal(size=3) * 0.1)}" quat="{f(quat())}">']
    close = ["    </body>"]
    ind = "      "
    for i in range(8):
        pos = rng.uniform(-0.2, 0.2, 3)
        pos[rng.integers(3)] = 0.0  # a structural zero in every offset
        lines.append(f'{ind}<body name="b{i}" pos="{f(pos)}" quat="{f(quat())}">')
        lines.append(f'{ind}  <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>')
        if i != 4:  # b4 is welded to b3
            anchor = f' pos="{f(rng.normal(size=3) * 0.05)}"' if i == 2 else ""
            axis = f(unit()) if i % 2 else ["0 0 1", "0 1 0", "1 0 0", "0 -1 0"][i // 2]
            lines.append(f'{ind}  <joint name="j{i}" type="hinge" axis="{axis}"{anchor}/>')
        close.insert(0, f"{ind}</body>")
        ind += "  "
    lines.append(f'{ind}<site name="tip" pos="{f(rng.uniform(-0.1, 0.1, 3))}" quat="{f(quat())}"/>')
    lines += close + ["  </worldbody>", "</mujoco>"]
    return "\n".join(lines)


def _with_parameters(m, loaded: model.Loaded, a_k):
    """A copy of the MjModel with the kinematic parameters set to a_k (body_pos / site_pos)."""
    m = m.__copy__()
    tool = loaded.robot.tool.name
    for name, v in zip(loaded.robot.parameters, a_k):
        body, comp = name.rsplit(".", 1)
        c = "xyz".index(comp)
        if body == tool:
            m.site_pos[loaded.site_id][c] = v
        else:
            m.body_pos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)][c] = v
    return m


def _mujoco_pose_and_jacobian(m, loaded, theta):
    from jaxhybrid.app.posture import site_pose_and_jacobian  # MuJoCo C
    return site_pose_and_jacobian(m, mujoco.MjData(m), loaded, theta)


def _loaded(name):
    if name == "random":
        m = mujoco.MjModel.from_xml_string(random_chain_xml(3))
        return m, model.from_mjmodel(m, "tip")
    return model.compile_model(name), model.load(name)


@functools.lru_cache(maxsize=None)
def _jitted(robot):
    pose = jax.jit(functools.partial(K.tool_pose, robot))
    jac = jax.jit(lambda q, a: K.geometric_jacobian(robot, q, a)[0])
    return pose, jac


@pytest.mark.parametrize("name", ["paper", "ur5e", "panda", "random"])
def test_forward_kinematics_and_jacobian_match_mujoco(name, x64):
    """site_xpos, site_xmat and mj_jacSite at random postures and random parameter draws."""
    m, loaded = _loaded(name)
    robot = loaded.robot
    pose, jac = _jitted(robot)
    rng = np.random.default_rng(1)
    for _ in range(4):
        theta = rng.uniform(-np.pi, np.pi, robot.n)
        a_k = loaded.a_k * rng.uniform(0.8, 1.2, robot.n_k)
        p_mj, R_mj, J_mj = _mujoco_pose_and_jacobian(_with_parameters(m, loaded, a_k), loaded, theta)
        p, R = pose(jnp.asarray(theta), jnp.asarray(a_k))
        np.testing.assert_allclose(p, p_mj, atol=TOL, rtol=0)
        np.testing.assert_allclose(R, R_mj, atol=TOL, rtol=0)
        np.testing.assert_allclose(jac(jnp.asarray(theta), jnp.asarray(a_k)), J_mj, atol=TOL, rtol=0)


def test_the_paper_arm_read_from_its_mjcf_has_the_papers_parameters():
    loaded = model.load("paper")
    assert loaded.robot.parameters == ("link3.x", "link5.z", "tool.z")  # a_2 = l1, d_4 = l2, d_6 = l3
    np.testing.assert_array_equal(loaded.a_k, K.LINKS_PAPER)
    np.testing.assert_array_equal(loaded.theta0, K.THETA0_PAPER)  # the keyframe 'home'
    assert model.load("panda").robot.n == 7 and model.load("ur5e").robot.n_k == 6


@pytest.mark.parametrize("name", ["ur5e", "panda", "random"])
def test_regressors_against_autodiff_and_finite_differences(name, x64):
    """h = Y_h a_k + h_c, Y_h = dh/da_k (autodiff and central differences), and J_p(a) theta_dot -
    J_p(b) theta_dot = Y_p (a - b) (the adaptation's identity) with Y_p = d(J_p theta_dot)/da_k."""
    _, loaded = _loaded(name)
    robot = loaded.robot
    h = jax.jit(functools.partial(K.tool_position, robot))
    Yh = jax.jit(functools.partial(K.Y_h, robot))
    Yp = jax.jit(functools.partial(K.Y_p, robot))
    Jp_qd = jax.jit(lambda q, a, qd: K.geometric_jacobian(robot, q, a)[0][:3] @ qd)
    rng = np.random.default_rng(2)
    eye = np.eye(robot.n_k)
    for _ in range(3):
        q, qd = jnp.asarray(rng.uniform(-np.pi, np.pi, robot.n)), jnp.asarray(rng.normal(size=robot.n))
        a = jnp.asarray(loaded.a_k * rng.uniform(0.8, 1.2, robot.n_k))
        b = jnp.asarray(loaded.a_k * rng.uniform(0.8, 1.2, robot.n_k))
        reach = float(np.sum(np.abs(loaded.a_k))) + 1.0
        np.testing.assert_allclose(Yh(q), jax.jacfwd(lambda x: h(q, x))(a), atol=TOL)
        fd = np.stack([(h(q, a + FD_STEP * e) - h(q, a - FD_STEP * e)) / (2 * FD_STEP) for e in eye], axis=1)
        np.testing.assert_allclose(Yh(q), fd, atol=FD_TOL * reach)
        np.testing.assert_allclose(Jp_qd(q, a, qd) - Jp_qd(q, b, qd), Yp(q, qd) @ (a - b), atol=TOL)
        np.testing.assert_allclose(Yp(q, qd), jax.jacfwd(lambda x: Jp_qd(q, x, qd))(a), atol=TOL)
        fd_v = (h(q + FD_STEP * qd, a) - h(q - FD_STEP * qd, a)) / (2 * FD_STEP)  # J_p qd = dh/dt
        np.testing.assert_allclose(Jp_qd(q, a, qd), fd_v, atol=FD_TOL * reach * float(jnp.abs(qd).max()))


def test_named_parameters_leave_the_others_constant(x64):
    """[robot] parameters: a subset is adapted, the other offsets are constants (h affine in a_k)."""
    m = model.compile_model("ur5e")
    loaded = model.from_mjmodel(m, "tool", parameters=["forearm_link.x", "wrist_1_link.x"])
    assert loaded.robot.parameters == ("forearm_link.x", "wrist_1_link.x")
    full = model.load("ur5e")
    q = jnp.asarray(np.random.default_rng(4).uniform(-3, 3, 6))
    p_sub = K.tool_position(loaded.robot, q, jnp.asarray(loaded.a_k))
    p_all = K.tool_position(full.robot, q, jnp.asarray(full.a_k))
    np.testing.assert_allclose(p_sub, p_all, atol=TOL)


def test_null_space_term_leaves_the_task_velocity_unchanged(x64):
    """7-joint Panda: u = J^+ v + (I - J^+ J) z. The tool's twist along u, by a jvp of the forward
    kinematics (p_dot, and omega from R_dot R^T), is v for every posture term z."""
    loaded = model.load("panda")
    robot = loaded.robot
    rng = np.random.default_rng(5)
    theta = jnp.asarray(loaded.theta0 + rng.normal(scale=0.2, size=7))
    a = jnp.asarray(loaded.a_k)
    J = K.geometric_jacobian(robot, theta, a)[0]
    v = jnp.asarray(rng.normal(size=6))
    for z in (jnp.zeros(7), jnp.asarray(rng.normal(size=7)), jnp.asarray(10 * rng.normal(size=7))):
        u = ik.redundant_joint_velocity(J, v, jnp.zeros(()), z)
        (p, R), (p_dot, R_dot) = jax.jvp(lambda q: K.tool_pose(robot, q, a), (theta,), (u,))
        W = R_dot @ R.T
        twist = jnp.concatenate([p_dot, jnp.array([W[2, 1], W[0, 2], W[1, 0]])])
        np.testing.assert_allclose(twist, v, atol=1e-11 * (1 + float(jnp.abs(z).max())))


def _xml_error(xml, tool="tip", **kw):
    m = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(ConfigError) as e:
        model.from_mjmodel(m, tool, **kw)
    return str(e.value)


def test_models_that_are_not_serial_hinge_arms_are_refused_by_element():
    chain = random_chain_xml(0)
    assert "robot.tool = 'tool': the model has no <site name='tool'>; its sites: tip" in _xml_error(chain, "tool")
    assert "<joint name='j5'>" in _xml_error(chain.replace('name="j5" type="hinge"', 'name="j5" type="slide"'))
    assert "<body name='b3'> has 2 joints" in _xml_error(
        chain.replace('<joint name="j3"', '<joint name="extra" type="hinge"/><joint name="j3"'))
    m = mujoco.MjModel.from_xml_string(chain)
    with pytest.raises(ConfigError, match="has 5 hinge joints; the pose/force task needs at least 6"):
        model.from_mjmodel(m, "tip", base="b1")
    with pytest.raises(ConfigError, match="robot.base = 'nobody': the model has no <body name='nobody'>"):
        model.from_mjmodel(m, "tip", base="nobody")
    with pytest.raises(ConfigError, match="robot.parameters: 'b0.q' is not an offset"):
        model.from_mjmodel(m, "tip", parameters=["b0.q"])
    with pytest.raises(ConfigError, match="not found .relative paths are read from the working folder"):
        model.load("no/such/arm.xml")


def test_config_sizes_follow_the_robot():
    from jaxhybrid.app import config
    cfg = config.resolve({"robot": {"model": "panda"}})  # link1.z = 0.333 lies before joint 1: the base's
    assert len(cfg["scenario"]["links"]) == 6 and len(cfg["scenario"]["theta0"]) == 7
    assert cfg["scenario"]["approach"] == [0.0, 0.0, -1.0]  # the tool's z axis at home
    with pytest.raises(ConfigError, match=r"scenario.theta0 = .*wrong shape \(6,\); allowed: 7-vector"):
        config.resolve({"robot": {"model": "panda"}, "scenario": {"theta0": [0.0] * 6}})
    with pytest.raises(ConfigError, match=r"gains.Gamma_p = .*allowed: scalar or 6-vector or 6x6 matrix"):
        config.resolve({"robot": {"model": "panda"}, "gains": {"Gamma_p": [1.0] * 7}})
    with pytest.raises(ConfigError, match=r"scenario.masses = .*allowed: 7-vector"):
        config.resolve({"robot": {"model": "panda"}, "scenario": {"masses": [1.0] * 6}})


def test_panda_closed_loop_with_exact_kinematics_decays_at_Kp(x64):
    """The 7-joint arm on the cylinder below its tool, with the null-space posture term: contact,
    and after it |xi| shrinks like exp(-K_p t) (xi_dot = -K_p xi, as for the paper's arm).

    float64: xi at contact is ~7e-6 m, a few tens of float32 ulps of the tool position, and in
    float32 it reaches the round-off floor (~1e-7 m) within 0.2 s. The rate measured over the
    first 0.1 s then moved with the round-off of the contact transient: 21.0 /s and 24.0 /s for
    two compilations of the same float32 loop (x64 on or off), against 20.9 /s in float64."""
    m, _, rec = run_cached(SHORT, {"robot": {"model": "panda"}, "scenario": {"links_hat_scale": 1.0},
                                   "gains": {"Gamma_p": 0.0}, "integrator": {"dtype": "float64"}})
    assert m["status"] == "ok"
    xi = np.linalg.norm(rec.xi, axis=1)
    t_c = rec.t[np.argmax(rec.in_contact)]
    i0, i1 = np.searchsorted(rec.t, t_c), np.searchsorted(rec.t, t_c + 0.10)
    assert xi[i0] > 5 * xi[i1]
    rate = -np.log(xi[i1] / xi[i0]) / (rec.t[i1] - rec.t[i0])
    assert 18.0 < rate < 22.0  # K_p = 20 /s


def test_export_mjcf_and_config_of_another_robot(tmp_path, capsys):
    """export-mjcf writes the UR5e with the true parameters and the surface (MuJoCo C reads it
    back: the site at theta0 is the kinematics' p(0)); config names the parameters."""
    from jaxhybrid.app import cli
    links = (model.load("ur5e").a_k * 1.1).tolist()
    cfg = tmp_path / "ur.toml"
    cfg.write_text(f'[robot]\nmodel = "ur5e"\n[scenario]\nlinks = {links}\n')
    assert cli.main(["export-mjcf", str(tmp_path / "ur.xml"), "--config", str(cfg)]) == 0
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "ur.xml"))
    loaded = model.load("ur5e")
    d = mujoco.MjData(m)
    d.qpos[list(loaded.qpos_index)] = loaded.theta0
    mujoco.mj_kinematics(m, d)
    p = K.tool_position(loaded.robot, jnp.asarray(loaded.theta0, jnp.float32), jnp.asarray(links, jnp.float32))
    np.testing.assert_allclose(d.site_xpos[loaded.site_id], p, atol=4 * float(np.finfo(np.float32).eps))
    assert m.geom("surface").size[0] == pytest.approx(0.25)
    capsys.readouterr()
    assert cli.main(["config", "--config", str(cfg)]) == 0
    assert "a_k (scenario.links, in order): upper_arm_link.z, forearm_link.x" in capsys.readouterr().out


def test_an_edited_model_file_is_another_run(tmp_path):
    """The sweep's fingerprint holds a digest of what the run reads from the model file: editing
    the file (a link offset) makes a different run, never a resume of the old folder."""
    import os
    from jaxhybrid.app import sweep
    f = tmp_path / "arm.xml"
    f.write_text((model.MODELS / "ur5e.xml").read_text())
    cfg = {"robot": {"model": str(f)}, "sweep": {"draws": 4}}
    before = sweep.fingerprint(sweep.resolve(cfg))
    assert sweep.fingerprint(sweep.resolve(cfg)) == before
    f.write_text(f.read_text().replace('pos="0.0 0.0 0.1333"', 'pos="0.0 0.0 0.14"'))
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
    assert sweep.fingerprint(sweep.resolve(cfg)) != before


def test_a_model_file_from_disk_resolves_and_builds(tmp_path, capsys):
    """A user's MJCF on disk (the random 7-hinge chain, no keyframe): robot.theta0 is then
    required, by name; given, the config resolves with the file's sizes and the loop's pytrees
    build (nothing compiled)."""
    from jaxhybrid.app import cli, config
    from jaxhybrid.loop import scenario
    f = tmp_path / "my_arm.xml"
    f.write_text(random_chain_xml(3))
    with pytest.raises(ConfigError, match="robot.theta0: unset, and robot.model = .* has no <key name='home'>"):
        config.resolve({"robot": {"model": str(f), "tool": "tip"}})
    theta0 = [0.3, -0.4, 0.5, 0.2, -0.3, 0.6, 0.1]
    with pytest.raises(ConfigError, match="scenario.task_radius: the desired path leaves the arm's reach"):
        config.resolve({"robot": {"model": str(f), "tool": "tip", "theta0": theta0},  # the paper's 0.1-m task
                        "scenario": {"approach": [1.0, 0.0, 0.0]}})
    cfg = config.resolve({"robot": {"model": str(f), "tool": "tip", "theta0": theta0},
                          "scenario": {"approach": [1.0, 0.0, 0.0]}, "task": {"scale": 0.3}})
    lc, params, draw = scenario.build(cfg)
    assert lc.robot.n == 7 and draw.truth.a_k.shape == (lc.robot.n_k,)
    assert params.gains.Gamma_p.shape == (lc.robot.n_k, lc.robot.n_k)
    toml = tmp_path / "my.toml"
    toml.write_text(f'[robot]\nmodel = "{f}"\ntool = "tip"\ntheta0 = {theta0}\n[scenario]\napproach = [1.0, 0.0, 0.0]\n'
                    f'[task]\nscale = 0.3\n')
    assert cli.main(["config", "--config", str(toml)]) == 0
    assert "# robot my_arm: 7 joints (j0, j1, j2, j3, j5, j6, j7)" in capsys.readouterr().out
