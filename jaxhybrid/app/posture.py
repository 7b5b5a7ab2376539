"""Checks of the posture and the task before anything compiles (issue 31 item 5), with MuJoCo C on
the model as the config gives it (the true links and posture), each with a message that says
what to change:

* the approach: the controller presses along the tool's z axis, so at theta0 it must point
  toward the surface as placed (along ``scenario.approach``), within :data:`APPROACH_DEG`;
* the initial posture: the smallest singular value of the tool Jacobian J(theta0) (6 x n, MuJoCo
  C's ``mj_jacSite``) at least ``metrics.sigma_margin``;
* the desired path: followed by damped least squares from theta0 (the tool's attitude held,
  the path on the nominal surface's tangent plane at first contact), every sample must be reachable (the residual under
  :data:`REACH_TOL`) and keep sigma_min(J) at least ``metrics.sigma_margin``.
"""
from __future__ import annotations

import json
import math

import numpy as np

from ..errors import ConfigError

APPROACH_DEG = 60.0   # the largest angle between the tool's z axis and the approach at theta0
REACH_TOL = 1e-3      # [m] the largest position residual of a reachable path sample
SAMPLES = 120         # path samples over the horizon
DLS_DAMPING = 1e-3    # of the path-following inverse kinematics
NEWTON_STEPS = 50
MAX_STEP = 0.2        # [rad] the largest joint change of one Newton step


def site_pose_and_jacobian(m, d, loaded, theta):
    """(p, R, J (6, n) over the chain's joints) of the tool site at theta (MuJoCo C's mj_kinematics
    and mj_jacSite: the reference the tests compare jaxhybrid's kinematics with, too)."""
    import mujoco
    d.qpos[list(loaded.qpos_index)] = theta
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, loaded.site_id)
    dofs = [int(m.jnt_dofadr[m.body_jntadr[b]]) for b in loaded.body_ids]
    J = np.vstack([jp[:, dofs], jr[:, dofs]])
    return d.site_xpos[loaded.site_id].copy(), d.site_xmat[loaded.site_id].reshape(3, 3).copy(), J


def _cross(a, b) -> np.ndarray:
    """a x b of two 3-vectors (numpy's cross handles any axes and costs ~20x this in the Newton loop)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _sigma_min(J) -> float:
    return float(np.linalg.svd(J, compute_uv=False)[-1])


def _axes(R) -> str:
    f = lambda v: "[" + ", ".join(f"{x:.3g}" for x in v) + "]"
    return f"x = {f(R[:, 0])}, y = {f(R[:, 1])}, z = {f(R[:, 2])}"


def model_at(cfg: dict, loaded):
    """The compiled model with the config's true kinematic parameters (scenario.links)."""
    from ..robot.model import compile_loaded, spec_with
    if np.array_equal(cfg["scenario"]["links"], loaded.a_k):
        return compile_loaded(loaded)
    return spec_with(loaded, cfg["scenario"]["links"]).compile()


_PASSED: set = set()  # the configs (and models) that passed, by key: a resolve repeats the check


def read(cfg: dict) -> dict:
    """The settings the checks read (the key's config part): the scenario, the arm, the task, the
    horizon, sigma_margin and the rest posture; not the gains or the law, so the ablations of one
    case (reproduce's runs, compare's laws) are checked once."""
    return {"scenario": cfg["scenario"], "robot": cfg["robot"], "task": cfg["task"],
            "duration": cfg["integrator"]["duration"], "sigma_margin": cfg["metrics"]["sigma_margin"],
            "rest_posture": cfg["controller"]["rest_posture"]}


def _key(cfg: dict, loaded) -> str:
    """What the checks read (:func:`read`) and the arm as loaded (its chain, parameters, home
    posture and limits; the model's file is read into ``loaded``)."""
    home = None if loaded.theta0 is None else loaded.theta0.tolist()
    whole = lambda x: np.asarray(x).tolist() if isinstance(x, (np.ndarray, np.generic)) else repr(x)  # every digit
    return json.dumps(read(cfg), sort_keys=True, default=whole) + repr((loaded.robot, loaded.a_k.tolist(), home,
                                                                      loaded.limits, loaded.site_id,
                                                                      loaded.qpos_index, loaded.body_ids,
                                                                      loaded.mount, loaded.source))


def check(cfg: dict, loaded) -> None:
    """The three checks of this module on a resolved config (a ConfigError naming the setting). A
    config that passed once in this process is not checked again (the same key: :func:`_key`)."""
    key = _key(cfg, loaded)
    if key in _PASSED:
        return
    _check(cfg, loaded)
    _PASSED.add(key)


def _check(cfg: dict, loaded) -> None:
    import mujoco
    s, m_cfg = cfg["scenario"], cfg["metrics"]
    m = model_at(cfg, loaded)
    d = mujoco.MjData(m)
    theta0 = np.asarray(s["theta0"], float)
    p0, R0, J0 = site_pose_and_jacobian(m, d, loaded, theta0)
    tool = loaded.robot.tool.name
    a = np.asarray(s["approach"], float)
    angle = math.degrees(math.acos(float(np.clip(R0[:, 2] @ a, -1.0, 1.0))))
    if angle > APPROACH_DEG:
        raise ConfigError(
            f"scenario.approach = {s['approach']}: {angle:.0f} deg from the tool's z axis at the initial posture "
            f"(the tool site {tool!r} has {_axes(R0)} in the base frame); the controller presses along the "
            f"tool's z axis, so it must point toward the surface; allowed: an approach within {APPROACH_DEG:.0f} deg "
            f"of z (unset: z itself), or a posture (robot.theta0, robot.keyframe) or a tool orientation "
            f"(robot.tool_quat, or the site's quat) whose z axis points toward the surface", field="scenario.approach")
    bound = m_cfg["sigma_margin"]
    sig0 = _sigma_min(J0)
    if sig0 < bound:
        where = "robot.theta0" if cfg["robot"].get("theta0") is not None else "robot.keyframe"
        raise ConfigError(
            f"{where}: the initial posture {np.round(theta0, 4).tolist()} is near a singularity: sigma_min(J) = "
            f"{sig0:.3g} < metrics.sigma_margin = {bound:g} (J the 6 x {len(theta0)} tool Jacobian, MuJoCo C); "
            f"allowed: a posture away from it (robot.theta0, or another robot.keyframe), e.g. with the elbow and "
            f"the wrist bent", field=where)
    _check_path(cfg, loaded, m, d, theta0, p0, R0, bound)


def desired_path(cfg: dict, p0, times) -> np.ndarray:
    """The task's desired positions p_d(t) at ``times`` (control.task with the smooth start, in
    numpy: nothing is compiled), moved gap along the approach: onto the nominal surface's tangent
    plane at the first contact (for a sphere or a cylinder the surface curves away from it by a
    few millimetres over the default task)."""
    from ..control import task
    from ..loop.scenario import task_radius, task_spec
    s = cfg["scenario"]
    spec, a = task_spec(cfg["task"]), np.asarray(s["approach"], float)
    r, w = task_radius(cfg), s["task_omega"]
    return np.stack([task.reference(spec, np.asarray(p0, float), np.asarray(t, float), r, w, tuple(s["approach"]))[0]
                     for t in times]) + s["nominal_gap"] * a


def contact_attitude(R0, a) -> np.ndarray:
    """The tool's attitude in contact: R0 turned by the smallest rotation that takes its z axis onto
    the approach (the controller puts the tool's z on the surface normal, the approach on a plane)."""
    z = R0[:, 2]
    v, c = np.cross(z, a), float(z @ a)
    if np.linalg.norm(v) < 1e-12:
        return R0.copy()
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return (np.eye(3) + K + K @ K / (1.0 + c)) @ R0


def _check_path(cfg, loaded, m, d, theta0, p0, R0, bound) -> None:
    R0 = contact_attitude(R0, np.asarray(cfg["scenario"]["approach"], float))
    T = cfg["integrator"]["duration"]
    times = np.linspace(0.0, T, SAMPLES + 1)
    targets = desired_path(cfg, p0, times)
    theta = theta0.copy()
    rest = np.asarray(cfg["controller"]["rest_posture"], float)
    for t, target in zip(times, targets):
        for _ in range(NEWTON_STEPS):
            p, R, J = site_pose_and_jacobian(m, d, loaded, theta)
            err = np.concatenate([target - p, 0.5 * (_cross(R[:, 0], R0[:, 0]) + _cross(R[:, 1], R0[:, 1])
                                                     + _cross(R[:, 2], R0[:, 2]))])
            if np.linalg.norm(err[:3]) < 1e-6 and np.linalg.norm(err[3:]) < 1e-6:
                break
            J_pinv = J.T @ np.linalg.inv(J @ J.T + DLS_DAMPING ** 2 * np.eye(6))
            # a redundant arm's self-motion pulled to its rest posture, as the controller's null-space term does
            step = J_pinv @ err + (np.eye(len(theta)) - J_pinv @ J) @ (0.5 * (rest - theta))
            theta = theta + step * min(1.0, MAX_STEP / max(np.abs(step).max(), 1e-300))
        p, R, J = site_pose_and_jacobian(m, d, loaded, theta)
        miss = float(np.linalg.norm(target - p))
        if miss > REACH_TOL:
            raise ConfigError(
                f"scenario.task_radius: the desired path leaves the arm's reach at t = {t:.2f} s: the tool gets "
                f"within {miss * 1e3:.1f} mm of the path's point {np.round(target, 4).tolist()} on the surface "
                f"(its attitude the contact's); allowed: a smaller task (task.scale, scenario.task_radius, "
                f"the raster's or the "
                f"waypoints' size) or a surface and posture nearer the arm", field="scenario.task_radius")
        sig = _sigma_min(J)
        if sig < bound:
            raise ConfigError(
                f"scenario.task_radius: the desired path passes near a singularity at t = {t:.2f} s: sigma_min(J) = "
                f"{sig:.3g} < metrics.sigma_margin = {bound:g} at the posture {np.round(theta, 3).tolist()} that "
                f"follows it (the tool at {np.round(target, 4).tolist()}); allowed: a smaller task (task.scale, "
                f"scenario.task_radius) or another initial posture (robot.theta0, robot.keyframe)",
                field="scenario.task_radius")
