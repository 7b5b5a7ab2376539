"""Real arms' limits (issue 31): the rated joint ranges, torques and speeds read from a model
written the way MuJoCo Menagerie writes arms (position actuators with a forcerange through a
default class, a motor with a gear, a joint's actuatorfrcrange, a gripper on a tendon, degrees),
against MuJoCo C: the compiled ranges, and the actuator torque MuJoCo C applies at saturation."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxhybrid.app import config
from jaxhybrid.loop import scenario
from jaxhybrid.robot import model

ARM = """
<mujoco model="menagerie_style">
  <compiler angle="degree" autolimits="true"/>
  <default>
    <joint axis="0 0 1" armature="0.1" damping="1"/>
    <geom type="capsule" size="0.03" contype="0" conaffinity="0"/>
    <default class="size3">
      <general gaintype="fixed" biastype="affine" ctrlrange="-360 360" gainprm="2000" biasprm="0 -2000 -400"
               forcerange="-150 150"/>
    </default>
  </default>
  <custom>
    <numeric name="velocity_limit/j1" data="3.1416"/>
    <numeric name="velocity_limit/j3" data="-2.5"/>
  </custom>
  <worldbody>
    <body name="base">
      <body name="l1" pos="0 0 0.1">
        <joint name="j1" range="-360 360"/>
        <geom fromto="0 0 0 0 0 0.1"/>
        <body name="l2" pos="0 0 0.1" quat="1 1 0 0">
          <joint name="j2" range="-180 180"/>
          <geom fromto="0 0 0 0.3 0 0"/>
          <body name="l3" pos="0.3 0 0">
            <joint name="j3" range="-150 150"/>
            <geom fromto="0 0 0 0.25 0 0"/>
            <body name="l4" pos="0.25 0 0">
              <joint name="j4"/>
              <geom fromto="0 0 0 0 0 0.08"/>
              <body name="l5" pos="0 0 0.08" quat="1 1 0 0">
                <joint name="j5" range="-120 120" actuatorfrcrange="-12 12"/>
                <geom fromto="0 0 0 0 0 0.08"/>
                <body name="l6" pos="0 0 0.08" quat="1 -1 0 0">
                  <joint name="j6"/>
                  <geom fromto="0 0 0 0 0 0.05"/>
                  <site name="tool" pos="0 0 0.06"/>
                  <body name="finger_left" pos="0 0.02 0.06">
                    <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.04"/>
                    <geom size="0.005" fromto="0 0 0 0 0 0.03"/>
                  </body>
                  <body name="finger_right" pos="0 -0.02 0.06">
                    <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.04"/>
                    <geom size="0.005" fromto="0 0 0 0 0 0.03"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <tendon>
    <fixed name="split"><joint joint="finger_left" coef="0.5"/><joint joint="finger_right" coef="0.5"/></fixed>
  </tendon>
  <actuator>
    <general class="size3" name="a1" joint="j1"/>
    <general class="size3" name="a2" joint="j2"/>
    <general class="size3" name="a3" joint="j3"/>
    <motor name="a4" joint="j4" gear="14" ctrlrange="-2 2"/>
    <position name="a5" joint="j5" kp="100" forcerange="-20 20" ctrlrange="-120 120"/>
    <motor name="a6a" joint="j6" gear="5" ctrlrange="-1 1"/>
    <motor name="a6b" joint="j6" gear="5" ctrlrange="-1 1"/>
    <general name="gripper" tendon="split" forcerange="-100 100" ctrlrange="0 255" gainprm="0.3 0 0"
             biasprm="0 -100 -10"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 -1.57 1.57 -1.57 -1.57 0 0 0" ctrl="0 -1.57 1.57 0 -1.57 0 0 0"/>
  </keyframe>
</mujoco>
"""


def test_limits_from_a_menagerie_style_model_are_what_mujoco_c_applies(tmp_path):
    path = tmp_path / "arm.xml"
    path.write_text(ARM)
    loaded = model.load(str(path))
    lim = loaded.limits
    m = mujoco.MjModel.from_xml_path(str(path))
    chain = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"j{i}") for i in range(1, 7)]
    # ranges: MuJoCo's compiled jnt_range (degrees in the file), unlimited joints open
    for i, j in enumerate(chain):
        want = tuple(m.jnt_range[j]) if m.jnt_limited[j] else (-np.inf, np.inf)
        assert lim.joint_range[i] == want, (i, lim.joint_range[i], want)
    np.testing.assert_allclose(lim.joint_range[2], np.deg2rad([-150, 150]), rtol=1e-12)
    assert lim.joint_range[3] == (-np.inf, np.inf)
    # torques: MuJoCo C's actuator torque on each chain joint with every actuator driven to the
    # end of its control range from qpos = 0 (position servos then sit at their forcerange)
    d = mujoco.MjData(m)
    for sign in (1.0, -1.0):
        d.qpos[:] = 0.0
        d.ctrl[:] = np.where(sign > 0, m.actuator_ctrlrange[:, 1], m.actuator_ctrlrange[:, 0])
        mujoco.mj_forward(m, d)
        applied = np.array([d.qfrc_actuator[m.jnt_dofadr[j]] for j in chain])
        np.testing.assert_allclose(sign * applied, lim.torque, rtol=1e-12)
    np.testing.assert_allclose(lim.torque, [150, 150, 150, 28, 12, 10], rtol=1e-12)
    # speeds: the velocity_limit numerics (their magnitude), none stated elsewhere
    assert lim.velocity == (3.1416, np.inf, 2.5, np.inf, np.inf, np.inf)


def test_a_joint_without_a_bounded_actuator_has_no_torque_limit(tmp_path):
    """A joint driven by one bounded and one unbounded actuator has no rated torque (MuJoCo C
    applies whatever the unbounded one asks); a joint with no actuator has none either."""
    text = ARM.replace('<motor name="a6b" joint="j6" gear="5" ctrlrange="-1 1"/>',
                       '<motor name="a6b" joint="j6" gear="5" ctrllimited="false"/>')
    text = text.replace('<motor name="a4" joint="j4" gear="14" ctrlrange="-2 2"/>',
                        '<motor name="a4" joint="finger_left" gear="14" ctrlrange="-2 2"/>')
    path = tmp_path / "arm2.xml"
    path.write_text(text)
    lim = model.load(str(path)).limits
    assert lim.torque[5] == np.inf and lim.torque[3] == np.inf and lim.torque[4] == 12.0


def test_the_kinematic_plant_holds_its_rated_speeds_and_a_joint_out_of_range_is_flagged(tmp_path):
    """The kinematic scheme on the model above with rated speeds of 0.5 rad/s (the paper's step
    start, 100 mm from the tool, asks for more) and joint j1's range cut to +-1 deg (the task turns it further):
    every RK4 step moves each joint by at most 0.5 rad/s x dt (each stage's rate is clipped, and
    the step is their weighted mean), the time at the rated speed is counted, and the draw is
    flagged joint_limit (ahead of the other kinds) once j1 leaves its range."""
    from jaxhybrid.app import config
    from jaxhybrid.loop import metrics, rollout, scenario
    path = tmp_path / "arm.xml"
    path.write_text(ARM.replace('<joint name="j1" range="-360 360"/>', '<joint name="j1" range="-1 1"/>'))
    cfg = config.resolve({"robot": {"model": str(path), "velocity_limit": 0.5}, "surface": {"kind": "plane"},
                          "integrator": {"duration": 0.5, "record_every": 1}, "task": {"start": "step"}})
    assert cfg["robot"]["velocity_limit"] == 0.5 and cfg["controller"]["torque_limit"] == [150, 150, 150, 28, 12, 10]
    lc, params, draw = scenario.build(cfg)
    assert lc.rate_limit == (0.5,) * 6 and lc.joint_range[0] == pytest.approx((-np.pi / 180, np.pi / 180))
    summ, rec = rollout.simulate(lc, params, draw)
    theta = np.asarray(rec.theta)
    assert np.abs(np.asarray(rec.u)).max() > 2.0  # the law asks for more than the rated speed
    # float32 angles near 1.57 rad: each difference carries <= 2 ulp of the larger angle
    slack = 2 * np.spacing(np.float32(np.abs(theta).max())) / lc.dt
    assert np.abs(np.diff(theta, axis=0)).max() <= 0.5 + slack
    s = metrics.summary_to_dict(summ)
    assert 0.0 < s["rate_saturated_s"] <= 0.5 and s["rate_saturated_s"] == s["saturated_s"]
    assert s["torque_saturated_s"] == 0.0  # no torque in the kinematic scheme
    assert np.abs(theta[:, 0]).max() > np.pi / 180 and int(summ.flags) & metrics.JOINT_LIMIT
    assert s["status"] == "joint_limit"


def test_a_named_keyframe_is_the_posture_and_a_wrong_name_lists_the_keyframes(tmp_path):
    """[robot] keyframe names the posture keyframe (Menagerie files often have several); a name
    the file lacks is refused, naming its keyframes, before anything compiles."""
    from jaxhybrid.app import config
    from jaxhybrid.errors import ConfigError
    text = ARM.replace('</keyframe>', '<key name="ready" qpos="0.1 -1.2 1.3 -1.5 -1.5 0.2 0 0"/></keyframe>')
    path = tmp_path / "arm.xml"
    path.write_text(text)
    cfg = config.resolve({"robot": {"model": str(path), "keyframe": "ready"}})
    np.testing.assert_array_equal(cfg["robot"]["theta0"], [0.1, -1.2, 1.3, -1.5, -1.5, 0.2])
    assert config.resolve({"robot": {"model": str(path)}})["robot"]["theta0"][0] == 0.0  # 'home'
    with np.testing.assert_raises_regex(ConfigError, "robot.keyframe = 'raedy': the model has no "
                                        "<key name='raedy'>.*'ready'.*its keyframes: home, ready"):
        config.resolve({"robot": {"model": str(path), "keyframe": "raedy"}})


def test_one_saturated_joint_clips_to_its_limit_holds_the_adaptation_and_leaves_the_rest_passive():
    """The cascade's torque law (42) with one joint's limit at half its torque, at a state of the
    paper case 0.2 s into its step start, before contact (sigma and the adaptation rates nonzero): the closed
    form of the clip (that joint at +-limit, the others the unclipped law's torques), the
    anti-windup (both adaptations that act through tau held: a_hat_d_dot = 0 and (43)'s static
    term removed from a_hat_k_dot, the rest of the controller's rates unchanged), and the
    passivity identity of the unsaturated part, tau_i + K_d,i sigma_i = (Y_d a_hat_d + Y_s
    a_hat_k + J_c^T f)_i, so sum_i sigma_i (tau_i - (Y_d a_hat_d + ...)_i) = -sum K_d,i sigma_i^2."""
    import dataclasses

    from jaxhybrid.control import cascade, dynamic
    from jaxhybrid.loop import cascade as cascade_loop

    cfg = config.resolve({"plant": {"kind": "chain"}, "task": {"start": "step"}, "integrator": {"duration": 1.0}})
    lc, params, draw = scenario.build(cfg)
    state = cascade_loop.init(lc, params, draw)
    state = jax.jit(lambda s: jax.lax.fori_loop(0, 200, lambda i, s: cascade_loop.step(lc, params, draw, s), s))(state)
    meas, _ = cascade_loop.plant(lc).observe(draw.truth, state.plant)
    t = state.k * lc.dt
    free = dataclasses.replace(cascade_loop.options(lc), torque_limit=False)
    clip = dataclasses.replace(free, torque_limit=True)
    rates = lambda opts, ds: cascade.rates(opts, params.gains, params.dgains, params.settings, ds, state.ctrl, meas, t)
    (k0, d0), o0 = rates(free, params.dsettings)
    tau0 = np.asarray(o0.tau)
    j = int(np.argmax(np.abs(tau0)))
    assert abs(tau0[j]) > 1.0 and np.abs(np.asarray(o0.sigma)).max() > 1e-3
    limit = np.full(6, np.inf)
    limit[j] = 0.5 * abs(tau0[j])
    (k1, d1), o1 = rates(clip, params.dsettings._replace(torque_limit=jnp.asarray(limit, tau0.dtype)))
    want = tau0.copy()
    want[j] = np.sign(tau0[j]) * limit[j]
    np.testing.assert_array_equal(o1.tau, want)
    np.testing.assert_array_equal(d1.a_hat_d, np.zeros_like(d0.a_hat_d))
    Y_s = dynamic.static_regressor(meas.theta, meas.f, robot=lc.robot)
    static = np.asarray(jnp.where(state.ctrl.kin.in_contact,
                                  dynamic.static_rate(params.dgains.Gamma_s, Y_s, o0.sigma), 0.0))
    np.testing.assert_allclose(k1.a_hat, np.asarray(k0.a_hat) - static, rtol=0, atol=1e-6 * np.abs(k0.a_hat).max())
    for name in ("phi_hat", "f_m", "z_v"):
        np.testing.assert_array_equal(getattr(k1, name), getattr(k0, name))
    # the unsaturated joints: (42) exactly, hence the passivity identity
    Y_d = dynamic.slotine_li_regressor(lc.robot, meas.theta, meas.theta_dot, o1.theta_r_dot, o1.theta_r_ddot,
                                       state.ctrl.kin.ode.a_hat, params.dsettings.gravity)
    off = dynamic.static_offset(lc.robot, meas.theta, meas.f)
    model_tau = np.asarray(Y_d @ state.ctrl.dyn.a_hat_d + Y_s @ state.ctrl.kin.ode.a_hat
                           + (0.0 if off is None else off))
    sigma, K_d = np.asarray(o1.sigma), np.asarray(params.dgains.K_d)
    rest = np.arange(6) != j
    scale = np.abs(model_tau).max()
    np.testing.assert_allclose(want[rest] + K_d[rest] * sigma[rest], model_tau[rest], rtol=0, atol=1e-5 * scale)
    power = np.sum(sigma[rest] * (want[rest] - model_tau[rest]))
    np.testing.assert_allclose(power, -np.sum(K_d[rest] * sigma[rest] ** 2), rtol=1e-4)
