"""The checks before any compile (issue 31 item 5, app.posture) and what can adapt (item 6): each
refusal names its setting and says what to change; the desired path they follow is the
controller's own (control.task in numpy, against the jitted one)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhybrid.app import config, posture
from jaxhybrid.control import task
from jaxhybrid.errors import ConfigError
from jaxhybrid.loop import scenario
from jaxhybrid.robot import model


@pytest.mark.parametrize("task_table", [{"path": "lissajous"}, {"path": "circle", "start_s": 3.0},
                                        {"path": "raster", "start_s": 1.0},
                                        {"path": "waypoints", "points": [[0.03, 0.0], [0.03, 0.04]], "start": "step"}])
def test_the_checked_path_is_the_controllers_desired_path(x64, task_table):
    """desired_path (numpy, nothing compiled) equals control.task.reference under jit, float64,
    moved the nominal gap along the approach; task.scale scales it."""
    cfg = config.resolve({"robot": {"model": "ur5e"}, "task": {**task_table, "scale": 0.7},
                          "integrator": {"duration": 12.0}})
    p0 = np.array([0.3, -0.1, 0.4])
    times = np.linspace(0.0, 12.0, 49)
    spec, s = scenario.task_spec(cfg["task"]), cfg["scenario"]
    want = jax.jit(jax.vmap(lambda t: task.reference(spec, jnp.asarray(p0), t, scenario.task_radius(cfg),
                                                     s["task_omega"], tuple(s["approach"]))[0]))(jnp.asarray(times))
    got = posture.desired_path(cfg, p0, times)
    np.testing.assert_allclose(got, np.asarray(want) + s["nominal_gap"] * np.asarray(s["approach"]), rtol=0, atol=1e-12)
    assert np.ptp(got, axis=0).max() > 0.01  # the path moves


def test_an_approach_away_from_the_tool_axis_names_the_sites_axes():
    with pytest.raises(ConfigError, match=r"scenario.approach = \[0.0, 0.0, 1.0\]: 180 deg from the tool's z axis .*"
                                          r"site 'tool' has x = .*z = \[.*\] in the base frame") as e:
        config.resolve({"robot": {"model": "ur5e"}, "scenario": {"approach": [0.0, 0.0, 1.0]}})
    assert e.value.field == "scenario.approach"


def test_a_singular_initial_posture_is_refused_with_its_sigma():
    """The UR5e at all zeros (shoulder and wrist axes aligned: a singular J)."""
    with pytest.raises(ConfigError, match=r"robot.theta0: the initial posture .* is near a singularity: "
                                          r"sigma_min\(J\) = .* < metrics.sigma_margin = 0.01") as e:
        config.resolve({"robot": {"model": "ur5e", "theta0": [0.0] * 6}, "surface": {"kind": "plane"}})
    assert e.value.field == "robot.theta0"


def test_a_task_out_of_reach_is_refused_and_the_check_can_be_skipped():
    big = {"robot": {"model": "ur5e"}, "task": {"scale": 8.0}}  # a 0.8-m Lissajous
    with pytest.raises(ConfigError, match=r"the desired path leaves the arm's reach at t = .*\(task.scale") as e:
        config.resolve(big)
    assert e.value.field == "scenario.task_radius"
    config.resolve(big, {"robot": {"check_path": False}})


def test_an_offset_before_the_first_joint_belongs_to_the_base():
    """The Panda's link1 sits 0.333 m above its base on joint 1's axis: it moves the whole arm rigidly
    (its column of Y_p is zero), so it is a constant of the chain, not a parameter; naming it is
    refused with the reason; the tool position still includes it (MuJoCo C)."""
    import mujoco
    loaded = model.load("panda")
    assert "link1.z" not in loaded.robot.parameters and len(loaded.robot.parameters) == 6
    m = model.compile_model("panda")
    d = mujoco.MjData(m)
    q = np.array([0.1, -0.5, 0.2, -2.0, 0.3, 1.6, 0.4])
    d.qpos[list(loaded.qpos_index)] = q
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(kinematics_tool(loaded, q), d.site_xpos[loaded.site_id], rtol=0, atol=1e-5)
    with pytest.raises(ConfigError, match=r"robot.parameters: 'link1.z' lies before the first joint.*cannot adapt"):
        config.resolve({"robot": {"model": "panda", "parameters": ["link1.z", "link3.y"]}})


def kinematics_tool(loaded, q):
    from jaxhybrid.robot import kinematics
    return np.asarray(kinematics.tool_position(loaded.robot, jnp.asarray(q, jnp.float32),
                                               jnp.asarray(loaded.a_k, jnp.float32)))


def test_a_config_that_passed_is_not_checked_again_and_any_changed_digit_is(monkeypatch):
    """posture.check remembers the configs that passed (a resolve repeats it): the same resolved
    config and arm skip the Newton path, a config with one number changed in its last digits (or
    given as a numpy array) is checked."""
    import numpy as np
    cfg = config.resolve()
    loaded = config.load_robot(cfg["robot"])
    posture.check(cfg, loaded)  # passed (the default config is valid)
    calls = []
    monkeypatch.setattr(posture, "_check", lambda c, arm: calls.append(c))
    posture.check(cfg, loaded)
    assert calls == []
    other = {**cfg, "scenario": {**cfg["scenario"], "links": np.asarray(cfg["scenario"]["links"]) * (1 + 1e-13)}}
    posture.check(other, loaded)
    assert len(calls) == 1
    for section, name, value in (("integrator", "duration", 12.5), ("metrics", "sigma_margin", 0.02),
                                 ("task", "scale", 0.9), ("controller", "rest_posture", [0.1] * 6)):
        posture.check({**cfg, section: {**cfg[section], name: value}}, loaded)  # a setting the checks read
    assert len(calls) == 5


def test_the_ablations_of_one_case_are_checked_once(monkeypatch):
    """The checks read the case (posture.read), not the gains or the law: reproduce's four runs and
    compare's laws on one case pass the Newton path once."""
    from jaxhybrid.app import reproduce
    calls = []
    real = posture._check
    monkeypatch.setattr(posture, "_PASSED", set())
    monkeypatch.setattr(posture, "_check", lambda c, arm: (calls.append(c), real(c, arm)))
    cfgs = reproduce.run_configs(config.resolve({"integrator": {"duration": 7.0}}))
    assert list(cfgs) == ["paper", "classical", "no_kinematic_adaptation", "no_force_adaptation"]
    config.resolve({"integrator": {"duration": 7.0}, "controller": {"law": "admittance"}})
    assert len(calls) == 1
