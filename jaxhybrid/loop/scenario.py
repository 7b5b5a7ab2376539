"""From a validated config to the loop's pytrees: ``LoopConfig``, ``Params`` and ``Draw``.

:func:`make_draw` is written in jax.numpy so that a batch of scenario numbers can be
``vmap``-ed into a batch of draws (Monte-Carlo).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..control.cascade import DynamicGains, DynamicSettings
from ..control import law as control_law
from ..control.controller import ControllerOptions, ControllerSettings, Gains, InitialEstimates
from ..plants import arm
from ..plants.contact import ContactTruth, SensorTruth
from ..plants.dynamic import DynamicTruth
from ..plants.friction import JointFriction
from ..plants.kinematic import KinematicTruth
from ..robot import kinematics, mjcf, model
from ..control.task import TaskSpec, hermite_knots, raster_points, tangent_basis
from ..surface import surface_ahead_of
from .base import Draw, LoopConfig, Params
from .sampling import Timing, steps_per_period, whole_delay


def set_precision(dtype: str):
    """float32 (default, fast) or float64: the one switch (``[integrator] dtype``).

    float64 turns on ``jax_enable_x64`` for the process and leaves it on: every array
    the library builds carries an explicit dtype, so float32 runs stay float32 with
    x64 enabled. Their round-off need not equal a fresh process's (a program traced with
    x64 on is another program): a caller who wants that back turns x64 off itself
    (``jax.config.update("jax_enable_x64", False)`` or ``jax.enable_x64(False)``; jit's
    caches are keyed on the flag, as tests/conftest.py does between tests).
    """
    if dtype == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    return jnp.float64 if dtype == "float64" else jnp.float32


class ScenarioNumbers(NamedTuple):
    """The drawable numbers of [scenario] (what a Monte-Carlo draw changes)."""

    links: jax.Array
    theta0: jax.Array
    stiffness: jax.Array
    radius: jax.Array
    gap: jax.Array
    axis_offset: jax.Array
    axis_tilt_deg: jax.Array
    friction: jax.Array
    friction_v_eps: jax.Array
    force_noise_std: jax.Array
    links_hat_scale: jax.Array
    stiffness_hat_scale: jax.Array
    masses: jax.Array
    masses_hat_scale: jax.Array
    velocity_lag: jax.Array       # the realistic loop's numbers (loop.realistic)
    force_bias: jax.Array
    force_filter_tau: jax.Array
    period: jax.Array             # [controller] period and delay
    delay: jax.Array
    joint_damping: jax.Array      # (n,) the dynamic plants' joint friction (plants.friction)
    joint_friction: jax.Array     # (n,)
    joint_friction_speed: jax.Array


# The ScenarioNumbers read from [controller] (the rest are [scenario] settings).
CONTROLLER_NUMBERS = ("period", "delay")


def number_section(name: str) -> str:
    """The config section of a drawable number: [controller] for the control period and delay."""
    return "controller" if name in CONTROLLER_NUMBERS else "scenario"


def drawable_settings(cfg: dict) -> dict:
    """The nominal values of every drawable number by name ([scenario], and the [controller]'s
    period and delay): what an uncertainty model draws around."""
    return {**cfg["scenario"], **{k: cfg["controller"][k] for k in CONTROLLER_NUMBERS}}


def scenario_numbers(cfg: dict, dtype) -> ScenarioNumbers:
    return ScenarioNumbers(*[jnp.asarray(cfg[number_section(k)][k], dtype) for k in ScenarioNumbers._fields])


def initial_estimate(scale, drawn, nominal=None):
    """The controller's initial estimate of a parameter: ``scale`` times the nominal value (its
    prior, when the truth is drawn and unknown: estimates = "nominal"), or, with no nominal,
    times the truth itself (the paper case's own relation, estimates = "truth"). Plain
    arithmetic: numpy (validation) or jax (the draw)."""
    return scale * (drawn if nominal is None else nominal)


def make_draw(n: ScenarioNumbers, noise_seed, plant: str = "kinematic",
              nominal: ScenarioNumbers | None = None, key=None, *, robot,
              approach=(1.0, 0.0, 0.0), surface: str = "cylinder", dynamics=None) -> Draw:
    """The truth the plant simulates and the controller's initial estimates, for one draw.

    The estimates are the hat scales times the truth, or, given ``nominal``, times the nominal
    robot's links, stiffness and masses (a Monte-Carlo draw of the truth that the controller
    does not know: jaxhybrid.sweep.uncertainty). For a dynamic plant the controller's a_hat_d(0) is
    the arm's parameter vector at its own initial beliefs: link lengths a_hat_k(0) and masses
    masses_hat_scale * masses. ``key`` (uint32[2]) replaces PRNGKey(noise_seed). ``robot``: the
    arm's structure (robot.model.Robot); ``approach``: the static direction from p(0) to the surface;
    ``dynamics``: the arm's rigid bodies (plants.arm.Dynamics; a dynamic plant's draw needs them)."""
    p0 = kinematics.tool_position(robot, n.theta0, n.links)
    cyl = surface_ahead_of(surface, p0, n.radius, n.gap, n.axis_offset, n.axis_tilt_deg, approach,
                           tangent_basis(approach)[0])
    contact = ContactTruth(cyl, n.stiffness, n.friction, n.friction_v_eps)
    nom = (lambda name: None) if nominal is None else (lambda name: getattr(nominal, name))
    a_hat = initial_estimate(n.links_hat_scale, n.links, nom("links"))
    sensor = SensorTruth(n.force_bias, n.force_filter_tau)
    if plant == "kinematic":
        truth = KinematicTruth(a_k=n.links, contact=contact, noise_std=n.force_noise_std, theta0=n.theta0,
                               lag=n.velocity_lag, sensor=sensor)
        a_hat_d = None
    else:
        truth = DynamicTruth(a_k=n.links, masses=n.masses, contact=contact, noise_std=n.force_noise_std,
                             theta0=n.theta0, sensor=sensor,
                             joint=JointFriction(n.joint_damping, n.joint_friction, n.joint_friction_speed))
        a_hat_d = arm.parameters_of(dynamics, a_hat, initial_estimate(n.masses_hat_scale, n.masses, nom("masses")))
    est0 = InitialEstimates(a_hat=a_hat, k_hat_s=initial_estimate(n.stiffness_hat_scale, n.stiffness,
                                                                  nom("stiffness")), a_hat_d=a_hat_d)
    return Draw(truth, est0, jax.random.PRNGKey(noise_seed) if key is None else key, Timing(n.period, n.delay))


def gain_matrix(v, n: int = 3) -> np.ndarray:
    """The n x n form of a matrix gain (Gamma_p: n = n_k, Gamma_s: 3): a scalar is g I, an
    n-vector the diagonal, an n x n itself (the config's one shape rule for matrix gains)."""
    a = np.asarray(v, float)
    if a.ndim == 0:
        return a * np.eye(n)
    if a.ndim == 1:
        return np.diag(a)
    return a


def gain_vector(v, n: int) -> np.ndarray:
    """The n-vector form of a diagonal gain (K_p, K_o: 3; K_d, Lambda_d, torque_limit: 6): a
    scalar is broadcast (the config's one shape rule for diagonal gains)."""
    return np.broadcast_to(np.asarray(v, float), (n,))


def _gain_vec(v, dtype, n: int = 3):
    return jnp.asarray(gain_vector(v, n), dtype)


def _gain_mat(v, dtype, n: int = 3):
    return jnp.asarray(gain_matrix(v, n), dtype)


def dynamics_of(cfg: dict, strict: bool = True):
    """The rigid bodies of the config's arm for the dynamic plants: its plants.arm.Dynamics
    (welded parts lumped; read once per process). ``strict``: a joint off the chain is a
    ConfigError (the dynamic plants), else its subtree is left out."""
    r = cfg["robot"]
    params = r.get("parameters")
    return arm.dynamics((r["model"], tool_of(r), r.get("base"), None if params is None else tuple(params)), strict)


def tool_of(robot: dict):
    """The [robot] table's tool: its site's name, or with ``tool_offset`` a model.ToolMount on the
    body ``tool`` (``tool_quat`` normalised; unset: the body's axes)."""
    if robot.get("tool_offset") is None:
        return robot["tool"]
    q = np.asarray(robot.get("tool_quat") or (1.0, 0.0, 0.0, 0.0), float)
    return model.ToolMount(robot["tool"], tuple(float(x) for x in robot["tool_offset"]),
                           tuple(float(x) for x in q / np.linalg.norm(q)))


def robot_of(cfg: dict) -> model.Loaded:
    """The resolved config's arm ([robot]; the model is compiled once per process)."""
    r = cfg["robot"]
    params = r.get("parameters")
    return model.load(r["model"], tool_of(r), r.get("base"), None if params is None else tuple(params),
                      keyframe=r.get("keyframe", model.KEYFRAME_DEFAULT))


def hybrid_law(cfg: dict) -> str:
    """The hybrid law a config runs: ``controller.hybrid_law``, "classical" under ``law = "classical"``."""
    c = cfg["controller"]
    return "classical" if c["law"] == "classical" else c["hybrid_law"]


def make_params(cfg: dict, dtype) -> Params:
    g, c, s = cfg["gains"], cfg["controller"], cfg["scenario"]
    f = lambda v: jnp.asarray(v, dtype)
    robot = robot_of(cfg).robot
    law = control_law.of(c["law"])
    gains = Gains(K_p=_gain_vec(g["K_p"], dtype), K_o=_gain_vec(g["K_o"], dtype), K_f=f(g["K_f"]),
                  Gamma_p=_gain_mat(g["Gamma_p"], dtype, robot.n_k), gamma_f=f(g["gamma_f"]),
                  Lambda=f(g["Lambda"]),
                  law=() if law is None else {k: f(v) for k, v in g[law.name].items()})  # [gains.<law>], validated
    redundant = robot.n > 6  # the null-space term's settings (None, not in the pytree, for n = 6)
    settings = ControllerSettings(
        f_d=f(s["f_d"]), phi_min=f(1.0 / c["k_hat_max"]), phi_max=f(1.0 / c["k_hat_min"]),
        contact_threshold=f(c["contact_threshold"]), tau_v=f(c["tau_v"]), tau_n=f(c["tau_n"]),
        gate_speed=f(c["gate_speed"]), sigma_mod=f(c["sigma_mod"]), dead_zone=f(c["dead_zone"]),
        dls_damping=f(c["dls_damping"]), nominal_radius=f(s["nominal_radius"]),
        nominal_gap=f(s["nominal_gap"]), nominal_axis_tilt_deg=jnp.asarray(s["nominal_axis_tilt_deg"], dtype),
        task_radius=f(task_radius(cfg)),
        task_omega=f(s["task_omega"]),
        orientation_terms=f(0.0 if hybrid_law(cfg) == "classical" else 1.0),
        null_gain=f(c["null_gain"]) if redundant else None,
        theta_rest=jnp.asarray(c["rest_posture"], dtype) if redundant else None)
    if cfg["plant"]["kind"] == "kinematic":
        return Params(gains, settings)
    six = lambda v: _gain_vec(v, dtype, robot.n)
    size = parameter_sizes(*nominal_beliefs(cfg), dynamics=dynamics_of(cfg))
    dgains = DynamicGains(K_d=six(g["K_d"]), Lambda_d=six(g["Lambda_d"]),
                          Gamma_d=jnp.asarray(g["Gamma_d"] * size**2, dtype),
                          Gamma_s=_gain_mat(g["Gamma_s"], dtype, robot.n_k))
    limit = gain_vector(c["torque_limit"], robot.n)
    dsettings = DynamicSettings(gravity=jnp.asarray([0.0, 0.0, -mjcf.GRAVITY], dtype),
                                torque_limit=six(np.where(limit > 0, limit, np.inf)),
                                tau_u=f(c["tau_u"]))
    return Params(gains, settings, dgains, dsettings)


def nominal_beliefs(cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    """(a_hat_k(0), masses_hat(0)) of the [scenario] case: the controller's initial link
    lengths and masses, by :func:`initial_estimate` (Gamma_d's sizes, the Slotine–Li bound)."""
    s = cfg["scenario"]
    return (initial_estimate(s["links_hat_scale"], np.asarray(s["links"], float)),
            initial_estimate(s["masses_hat_scale"], np.asarray(s["masses"], float)))


# Smallest size of each kind of parameter in a_d (m, m c, I_o, armature) for the Gamma_d scaling.
_SIZE_FLOOR = np.array([0.1, 0.01, 0.01, 0.01, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3])


def parameter_sizes(links, masses, dynamics) -> np.ndarray:
    """s_i of Gamma_d = Gamma_d s_i^2: the nominal magnitude of each dynamic parameter, floored
    per kind, so the relative adaptation rate is the same for kilograms and kg m^2."""
    a = np.abs(arm.parameters_of(dynamics, np.asarray(links, float), np.asarray(masses, float)))
    return np.maximum(a, np.tile(_SIZE_FLOOR, len(a) // len(_SIZE_FLOOR)))


def make_config(cfg: dict) -> LoopConfig:
    c, i, m, s = cfg["controller"], cfg["integrator"], cfg["metrics"], cfg["scenario"]
    opts = ControllerOptions(force_law=c["force_law"], e_h=c["e_h"], law=control_law.of(c["law"]),
                             estimator=c["estimator"], normal_filter=c["normal_filter"], ik=c["ik"],
                             robot=robot_of(cfg).robot, approach=tuple(s["approach"]),
                             surface=cfg["surface"]["kind"], task=task_spec(cfg["task"]))
    return LoopConfig(controller=opts, integrator=i["method"], dt=i["dt"], duration=i["duration"],
                      record_every=i["record_every"], guard=i["guard"], steady_start=m["steady_start"],
                      settle=m["settle"], min_window=m["min_window"],
                      sensor_noise=s["force_noise_std"] > 0, sigma_singular=m["sigma_singular"],
                      sigma_margin=m["sigma_margin"], cost_start=m["cost_start"],
                      contact_loss_s=m["contact_loss_s"], plant=cfg["plant"]["kind"],
                      plant_integrator=cfg["plant"]["integrator"], plant_contact=cfg["plant"]["contact"],
                      reference_accel=c["reference_accel"],
                      torque_limit=bool(np.any(np.asarray(c["torque_limit"]) > 0)),
                      rate_limit=rated_speeds(cfg), joint_range=joint_ranges(cfg),
                      dynamics=dynamics_of(cfg) if cfg["plant"]["kind"] != "kinematic" else None,
                      realistic=realistic(cfg), max_delay=int(whole_delay(c.get("delay", 0), MAX_DELAY)),
                      joint_friction=joint_friction(cfg))


# The numbers of the realistic loop (loop.realistic): any of them away from its ideal value puts a
# run on it, and so does drawing one (jaxhybrid.sweep.block.plan).
REALISTIC_NUMBERS = ("velocity_lag", "force_bias", "force_filter_tau", "period", "delay")
MAX_DELAY = 10**4  # [control periods] (the config's range of controller.delay)


def realistic(cfg: dict) -> bool:
    """Whether a resolved config runs the realistic loop: a control period longer than the plant
    step, an actuation delay, a joint velocity lag, or a force sensor with a bias or a filter."""
    c, s = cfg["controller"], cfg["scenario"]
    nonzero = lambda name, default=0.0: bool(np.any(np.asarray(s.get(name, default)) != 0))
    return bool(steps_per_period(c.get("period") or cfg["integrator"]["dt"], cfg["integrator"]["dt"]) > 1
                or c.get("delay", 0) > 0 or nonzero("velocity_lag") or nonzero("force_bias")
                or nonzero("force_filter_tau"))


# The dynamic plants' joint friction (plants.friction): nonzero, or drawn, it is stepped per draw.
JOINT_FRICTION_NUMBERS = ("joint_damping", "joint_friction")


def joint_friction(cfg: dict) -> bool:
    """Whether a resolved config's dynamic plant steps the draw's joint friction (plants.friction):
    a joint damping or Coulomb friction above 0, or a model with damping of its own (which a
    scenario.joint_damping of 0 then switches off). False: the model's damping, fixed."""
    if cfg["plant"]["kind"] == "kinematic":
        return False
    s, dyn = cfg["scenario"], dynamics_of(cfg)
    own = any(dyn.damping)
    return bool(own or any(np.any(np.asarray(s.get(k, 0.0)) > 0) for k in JOINT_FRICTION_NUMBERS))


def rated_speeds(cfg: dict) -> tuple | None:
    """The static rated joint speeds of ``[robot] velocity_limit`` (0: none, inf in the program;
    None: no joint has one, nothing compiled in)."""
    v = gain_vector(cfg["robot"].get("velocity_limit", 0.0), robot_of(cfg).robot.n)
    return tuple(float(x) if x > 0 else float("inf") for x in v) if np.any(v > 0) else None


def joint_ranges(cfg: dict) -> tuple | None:
    """The static joint ranges of the model (None: no joint is limited, nothing compiled in)."""
    rng = robot_of(cfg).limits.joint_range
    return tuple(rng) if any(np.isfinite(r).any() for r in rng) else None


def task_radius(cfg: dict) -> float:
    """The Lissajous' and the circle's r: scenario.task_radius times task.scale."""
    return cfg["scenario"]["task_radius"] * cfg["task"].get("scale", 1.0)


def task_spec(t: dict) -> TaskSpec:
    """The static task of a resolved [task] table (the Hermite knots of a raster or waypoint path,
    their lengths and speed times ``task.scale``)."""
    kw = dict(path=t["path"], start=float(t["start_s"]), force=t["force"], force_initial=float(t["force_initial"]),
              ramp_start=float(t["ramp_start"]), ramp_time=float(t["ramp_time"]),
              steps=tuple(tuple(s) for s in (t["steps"] or ())),
              blend=float(t["blend_time"]) if t["start"] == "smooth" else 0.0)
    if t["path"] in ("raster", "waypoints"):
        k = t.get("scale", 1.0)
        pts = raster_points(k * t["length"], k * t["spacing"], t["lines"]) if t["path"] == "raster" else \
            [(0.0, 0.0)] + [(k * p[0], k * p[1]) for p in t["points"]]
        kw["knots"], kw["points"], kw["velocities"] = hermite_knots(pts, k * t["speed"], t["path"] == "raster")
    return TaskSpec(**kw)


def build(cfg: dict):
    """(LoopConfig, Params, Draw) for a resolved config (see :func:`jaxhybrid.app.config.resolve`)."""
    dtype = set_precision(cfg["integrator"]["dtype"])
    lc = make_config(cfg)
    return lc, make_params(cfg, dtype), make_draw(scenario_numbers(cfg, dtype), cfg["scenario"]["noise_seed"],
                                                  cfg["plant"]["kind"], robot=lc.robot,
                                                  approach=lc.controller.approach,
                                                  surface=lc.controller.surface, dynamics=lc.dynamics)
