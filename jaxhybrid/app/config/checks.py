"""Validation: a flat settings table against its schema (``check_names``, ``check_table``), and
``validate``, which checks every field of an experiment config and the cross-field rules (the
[robot] first, whose model sizes the robot-shaped settings; then the surface, the task, the
control period, the plant, the Slotine-Li step and the horizon's bounds), filling in the
model-dependent defaults."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...control import law as control_law
from ...errors import ConfigError
from ...loop.scenario import JOINT_FRICTION_NUMBERS, dynamics_of, gain_matrix, gain_vector, initial_estimate, robot_of
from ...plants.dynamic import TOOL_RADIUS
from ...robot import model as robot_model
from .schema import K_D_PAPER, SCHEMA, as_numbers, echo, suggest
from .stability import slotine_li_inertia, slotine_li_k_d_max

# Bounds on the work one run may ask for, checked before anything is built: 1e8 steps is ~2 min
# of one draw at ~1 M env-steps/s (a sweep multiplies it by its draws); 1e6 records of ~60
# numbers (loop.base.Record) are ~0.25 GB per run in float32, and reproduce keeps four runs.
MAX_STEPS = 10**8
MAX_RECORDS = 10**6


def load_robot(robot: dict) -> robot_model.Loaded:
    """The [robot] table's arm (MuJoCo C compiles the model; nothing is traced), by the loop's
    one rule (:func:`jaxhybrid.loop.scenario.robot_of`)."""
    return robot_of({"robot": robot})


def approach_direction(approach, loaded: robot_model.Loaded, theta0) -> list:
    """The unit approach direction: the given one normalised, or the tool's z axis at theta0 (MuJoCo
    C; the rotation does not depend on a_k, Remark 1), entries within 1e-9 of 0 or +-1 made exact
    (so the paper's is exactly +x and the task plane's zeros fold)."""
    if approach is None:
        import mujoco
        m = robot_model.compile_loaded(loaded)
        d = mujoco.MjData(m)
        d.qpos[list(loaded.qpos_index)] = theta0
        mujoco.mj_kinematics(m, d)
        approach = d.site_xmat[loaded.site_id].reshape(3, 3)[:, 2]
    a = np.asarray(approach, float)
    norm = float(np.linalg.norm(a))
    if norm < 1e-6:
        raise ConfigError(f"scenario.approach = {list(approach)!r}: must be a nonzero direction",
                          field="scenario.approach")
    a = a / norm
    a = np.where(np.abs(a) < 1e-9, 0.0, np.where(np.abs(np.abs(a) - 1.0) < 1e-9, np.sign(a), a))
    return [float(v) + 0.0 for v in a / np.linalg.norm(a)]


def robot_digest(cfg: dict) -> str:
    """A digest of what the run reads from the robot's model file (the chain's structure, the
    model's parameter values and keyframe, and for a dynamic plant the rigid bodies) and from a
    user's law file (controller.law = "FILE.py:FUNCTION", its text): part of a
    sweep's and a tuning run's fingerprint, so an edited model file is another run, not a resume."""
    import hashlib
    loaded = load_robot(cfg["robot"])
    home = None if loaded.theta0 is None else loaded.theta0.tolist()
    text = repr((loaded.robot, loaded.a_k.tolist(), home, loaded.limits))
    if cfg["plant"]["kind"] != "kinematic":
        text += repr(dynamics_of(cfg))
    spec = cfg["controller"].get("law", "paper")
    if control_law.is_file_spec(spec):  # a user's law: its file's text is part of the run too
        text += spec.rpartition(":")[0] + Path(spec.rpartition(":")[0]).expanduser().read_text()
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def robot_dims(loaded: robot_model.Loaded) -> dict:
    """The sizes the robot-shaped settings take: n joints, n_k kinematic parameters."""
    return {"n": loaded.robot.n, "n_k": loaded.robot.n_k}


def _resolve_robot(cfg: dict) -> tuple[dict, robot_model.Loaded, dict]:
    fields = SCHEMA["robot"]
    sized = ("theta0", "velocity_limit")  # their shapes follow the model's joints
    r = {k: f.check(f"robot.{k}", cfg["robot"][k]) for k, f in fields.items() if k not in sized}
    if r["tool_quat"] is not None and r["tool_offset"] is None:
        raise ConfigError(f"robot.tool_quat = {echo(r['tool_quat'])}: orients a tool placed on a body, which needs "
                          f"robot.tool_offset (the tool point in the body's frame, e.g. [0, 0, 0]); a site has its "
                          f"own orientation", field="robot.tool_quat")
    if r["tool_quat"] is not None and np.linalg.norm(r["tool_quat"]) < 1e-6:
        raise ConfigError(f"robot.tool_quat = {echo(r['tool_quat'])}: not a rotation (a zero quaternion); allowed: "
                          f"(w, x, y, z), normalised", field="robot.tool_quat")
    loaded = load_robot(r)
    dims = robot_dims(loaded)
    r["velocity_limit"] = fields["velocity_limit"].check("robot.velocity_limit", cfg["robot"]["velocity_limit"], dims)
    theta0 = fields["theta0"].check("robot.theta0", cfg["robot"]["theta0"], dims)
    if theta0 is None:
        if loaded.theta0 is None:
            raise ConfigError(f"robot.theta0: unset, and robot.model = {echo(r['model'])} has no "
                              f"<key name={r['keyframe']!r}>; "
                              f"allowed: robot.theta0 = a list of {dims['n']} joint angles [rad] (joints "
                              f"{', '.join(loaded.robot.joints)})", field="robot.theta0")
        theta0 = loaded.theta0.tolist()
    r["theta0"] = theta0
    return r, loaded, dims


def validate(cfg: dict) -> dict:
    """Check every field and the cross-field rules; returns a normalised copy. The [robot] goes
    first: its model fixes the sizes of the robot-shaped settings (n joints, n_k parameters) and
    the defaults of scenario.links and scenario.theta0. Then, in order: the robot-shaped
    defaults (:func:`_resolve_defaults`), the surface and the task, the gains and the contact
    thresholds (:func:`_check_gains_and_thresholds`), the time grid (:func:`_check_time_grid`),
    the metrics' windows (:func:`_resolve_windows`), and the posture and path check."""
    robot, loaded, dims = _resolve_robot(cfg)
    out = {"robot": robot}
    for sec, fields in SCHEMA.items():
        if sec != "robot":
            out[sec] = {k: f.check(f"{sec}.{k}", cfg[sec][k], dims) for k, f in fields.items()}
    _resolve_defaults(out, loaded, dims)
    _check_surface(out)
    _check_task(out)
    _check_gains_and_thresholds(out, dims)
    law = _check_law(out, cfg)
    _check_time_grid(out)
    _resolve_windows(out)
    if robot["check_path"]:
        from .. import posture
        posture.check(out, loaded)
    if law is not None and control_law.is_file_spec(out["controller"]["law"]):
        from .law_check import check_behaviour
        check_behaviour(out, law)
    return out


def _check_law(out: dict, cfg: dict):
    """controller.law names a law (control.law.of: a user's file is loaded here, and its form
    checked); every [gains.<law>] table is a law's (a baseline's, or the user law's Law.name) with
    its gains (:func:`check_law_gains`); the law in use gets its table with the defaults filled in.
    Returns the law (None: the paper's)."""
    law = control_law.of(out["controller"]["law"])
    if law is not None and law.level == "torque" and out["plant"]["kind"] == "kinematic":
        raise ConfigError(f"controller.law = {out['controller']['law']!r}: a torque-level law, it needs a dynamic "
                          f"plant; allowed: plant.kind = 'chain' or 'mjx' (--plant), or a kinematic-level law",
                          field="controller.law")
    laws = {**control_law.BASELINES, **({} if law is None else {law.name: law})}
    for name, tab in cfg["gains"].items():
        if not isinstance(tab, dict):
            continue
        if name not in laws:
            raise ConfigError(f"unknown table [gains.{echo(name, name=True)}]" + suggest(name, laws, "[gains.{}]")
                              + f"; the tables of the laws' gains: {', '.join(f'[gains.{k}]' for k in laws)} (a "
                              f"law from a file: its Law.name)", field=f"gains.{name}")
        out["gains"][name] = check_law_gains(name, laws[name].gains, tab)
    if law is not None and law.name not in out["gains"]:
        out["gains"][law.name] = check_law_gains(law.name, law.gains, {})
    return law


def check_law_gains(name: str, defaults: dict, table: dict) -> dict:
    """A [gains.<name>] table against its law's default gains: known names, each a positive finite
    number or list shaped as its default; returns every gain, the defaults filled in."""
    out = {}
    for k in table:
        if k not in defaults:
            raise ConfigError(f"unknown setting gains.{name}.{echo(k, name=True)}" + suggest(k, defaults, "{}")
                              + f"; gains of the law {name}: {', '.join(defaults)}", field=f"gains.{name}.{k}")
    for k, default in defaults.items():
        value = table.get(k, default)
        arr, why = as_numbers(value)
        shape = np.shape(default)
        where = f"gains.{name}.{k} = {echo(value)}: "
        if arr is None:
            raise ConfigError(where + why, field=f"gains.{name}.{k}")
        if arr.shape != shape or not np.all(np.isfinite(arr)) or not np.all(arr > 0):
            form = "a number" if shape == () else f"a list of {shape[0]} numbers" if len(shape) == 1 else f"{shape}"
            raise ConfigError(where + f"allowed: {form}, positive and finite (the law's default: {default!r})",
                              field=f"gains.{name}.{k}")
        out[k] = arr.tolist() if arr.ndim else float(arr)
    return out


def _resolve_defaults(out: dict, loaded, dims: dict) -> None:
    """The settings whose defaults come from the robot's model: the true links, theta0, the
    approach, the rest posture, the masses, the joint friction, the rated limits and K_d."""
    robot, s = out["robot"], out["scenario"]
    if s["links"] is None:
        s["links"] = loaded.a_k.tolist()
    if s["theta0"] is None:
        s["theta0"] = list(robot["theta0"])
    s["approach"] = approach_direction(s["approach"], loaded, robot["theta0"])
    if out["controller"]["rest_posture"] is None:
        out["controller"]["rest_posture"] = list(robot["theta0"])
    _check_robot_plant(out)
    if s["masses"] is None:
        s["masses"] = default_masses(out)
    _resolve_joint_friction(out, dims["n"])
    def rated(values):  # the model's limits as the fields write them: 0 for none, 0.0 when none is stated
        v = [float(x) if np.isfinite(x) else 0.0 for x in values]
        return v if any(v) else 0.0
    if out["controller"]["torque_limit"] is None:
        out["controller"]["torque_limit"] = rated(loaded.limits.torque)
    if robot["velocity_limit"] is None:
        robot["velocity_limit"] = rated(loaded.limits.velocity)
    if out["gains"]["K_d"] is None:
        out["gains"]["K_d"] = (K_D_PAPER + K_D_PAPER[-1:] * dims["n"])[:dims["n"]]


def _check_gains_and_thresholds(out: dict, dims: dict) -> None:
    """The matrix gains are PSD; the contact threshold sits below f_d and above the sensor's
    noise; k_hat_s(0) lies in its projection bounds."""
    g, c = out["gains"], out["controller"]
    for name in ("Gamma_p", "Gamma_s"):
        G = gain_matrix(g[name], dims["n_k"])
        if not np.allclose(G, G.T) or np.min(np.linalg.eigvalsh(0.5 * (G + G.T))) < 0:
            raise ConfigError(f"gains.{name} = {echo(g[name])}: must be symmetric positive semi-definite "
                              f"(a scalar or diagonal entries >= 0)", field=f"gains.{name}")
    if c["contact_threshold"] >= out["scenario"]["f_d"]:
        raise ConfigError(f"controller.contact_threshold = {c['contact_threshold']!r}: must be < scenario.f_d = "
                          f"{out['scenario']['f_d']!r} (the approach would stall before contact)",
                          field="controller.contact_threshold")
    if c["k_hat_min"] >= c["k_hat_max"]:
        raise ConfigError(f"controller.k_hat_min = {c['k_hat_min']!r}: must be < controller.k_hat_max = "
                          f"{c['k_hat_max']!r}", field="controller.k_hat_min")
    k0 = initial_estimate(out["scenario"]["stiffness_hat_scale"], out["scenario"]["stiffness"])
    if not c["k_hat_min"] <= k0 <= c["k_hat_max"]:
        raise ConfigError(f"scenario.stiffness_hat_scale = {out['scenario']['stiffness_hat_scale']!r}: "
                          f"k_hat_s(0) = {k0:g} N/m must lie in [controller.k_hat_min, controller.k_hat_max] = "
                          f"[{c['k_hat_min']:g}, {c['k_hat_max']:g}]", field="scenario.stiffness_hat_scale")
    noise = out["scenario"]["force_noise_std"]
    if c["contact_threshold"] < 3.0 * noise:
        raise ConfigError(f"controller.contact_threshold = {c['contact_threshold']!r}: must be >= 3 x "
                          f"scenario.force_noise_std = {3.0 * noise:g} N, or sensor noise alone ends the "
                          f"approach phase (a false contact)", field="controller.contact_threshold")


def _check_time_grid(out: dict) -> None:
    """The plant step, the control period and the horizon: dt within the horizon, the period's
    rules, the plant's, the filters' step rule, and whole numbers of steps and records within
    their caps."""
    c, i = out["controller"], out["integrator"]
    if i["dt"] > i["duration"]:
        raise ConfigError(f"integrator.dt = {i['dt']!r}: must be in (0, integrator.duration = {i['duration']!r}]",
                          field="integrator.dt")
    _check_period(out)
    _check_plant(out)
    tau, names = fastest_filter(out)
    if c["period"] > 0.5 * tau:  # the controller's filters step once per control period (explicit Euler)
        name = "controller.period" if c["period"] > i["dt"] else "integrator.dt"
        raise ConfigError(f"{name} = {c['period'] if c['period'] > i['dt'] else i['dt']!r}: must be <= half the "
                          f"fastest filter time constant min({names}) / 2 = {0.5 * tau:g} s "
                          f"(else the filters are inaccurate, and unstable for a step > ~2 tau)", field=name)
    steps = i["duration"] / i["dt"]  # a float first: a tiny dt gives inf steps, which int() refuses
    if not math.isfinite(steps) or round(steps) > MAX_STEPS:
        raise ConfigError(f"integrator.dt = {i['dt']!r}: {steps:.3g} steps over integrator.duration = "
                          f"{i['duration']!r} s; allowed: at most {MAX_STEPS:.0e} steps per run (dt >= "
                          f"{i['duration'] / MAX_STEPS:.3g} s for this duration)", field="integrator.dt")
    n_steps = int(round(steps))  # before the cut to whole record periods
    if abs(n_steps * i["dt"] - i["duration"]) > 1e-9 * i["duration"]:
        raise ConfigError(f"integrator.duration = {i['duration']!r}: must be a whole number of steps of "
                          f"integrator.dt = {i['dt']!r}", field="integrator.duration")
    if i["record_every"] > n_steps or n_steps % i["record_every"]:
        raise ConfigError(f"integrator.record_every = {i['record_every']!r}: must divide the number of steps "
                          f"{n_steps} (duration / dt)", field="integrator.record_every")
    if n_steps // i["record_every"] > MAX_RECORDS:
        raise ConfigError(f"integrator.record_every = {i['record_every']!r}: {n_steps // i['record_every']:.3g} "
                          f"records over the horizon; allowed: at most {MAX_RECORDS:.0e} (a record holds "
                          f"~60 numbers; raise record_every to >= "
                          f"{-(-n_steps // MAX_RECORDS)})", field="integrator.record_every")


def _resolve_windows(out: dict) -> None:
    """The metrics' windows (unset: from the horizon) inside the horizon."""
    i, m = out["integrator"], out["metrics"]
    if m["steady_start"] is None:
        m["steady_start"] = 0.5 * i["duration"]
    if m["cost_start"] is None:
        m["cost_start"] = min(0.5, 0.5 * i["duration"])
    if m["cost_start"] >= i["duration"]:
        raise ConfigError(f"metrics.cost_start = {m['cost_start']!r}: must be in [0, integrator.duration = "
                          f"{i['duration']!r})", field="metrics.cost_start")
    if m["steady_start"] >= i["duration"]:
        raise ConfigError(f"metrics.steady_start = {m['steady_start']!r}: must be in [0, integrator.duration = "
                          f"{i['duration']!r})", field="metrics.steady_start")
    if m["settle"] is None:
        m["settle"] = min(1.0, 0.1 * i["duration"])
    if m["settle"] >= i["duration"]:
        raise ConfigError(f"metrics.settle = {m['settle']!r}: must be in [0, integrator.duration = "
                          f"{i['duration']!r})", field="metrics.settle")
    if m["min_window"] is None:
        m["min_window"] = 0.25 * (i["duration"] - m["steady_start"])
    if m["min_window"] > i["duration"] - m["steady_start"]:
        raise ConfigError(f"metrics.min_window = {m['min_window']!r}: must be in [0, integrator.duration - "
                          f"metrics.steady_start = {i['duration'] - m['steady_start']!r}]", field="metrics.min_window")


def fastest_filter(out: dict) -> tuple[float, str]:
    """(the controller's fastest filter time constant [s], the settings it comes from): the
    controller's step, its control period, must stay under half of it."""
    c = out["controller"]
    # The second-order normal filter's poles are at sqrt(2) / tau_n (control.frame).
    taus = {"controller.tau_v": c["tau_v"],
            "controller.tau_n": c["tau_n"] / (math.sqrt(2.0) if c["normal_filter"] == "second_order" else 1.0)}
    if out["plant"]["kind"] != "kinematic" and c["reference_accel"] == "filtered":  # tau_u filters u only here
        taus["controller.tau_u"] = c["tau_u"]
    return min(taus.values()), ", ".join(taus)


def _check_period(out: dict) -> None:
    """controller.period (unset: integrator.dt) is a whole multiple of integrator.dt, within the
    horizon; the joints' velocity lag is the kinematic plant's (a dynamic plant has its own)."""
    c, i = out["controller"], out["integrator"]
    if c["period"] is None:
        c["period"] = i["dt"]
    ratio = c["period"] / i["dt"]
    if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6 * ratio or c["period"] > i["duration"]:
        raise ConfigError(f"controller.period = {c['period']!r}: must be a whole multiple of integrator.dt = "
                          f"{i['dt']!r} s (the plant step) in [integrator.dt, integrator.duration = "
                          f"{i['duration']!r}]", field="controller.period")
    if out["plant"]["kind"] != "kinematic" and np.any(np.asarray(out["scenario"]["velocity_lag"]) > 0):
        raise ConfigError(f"scenario.velocity_lag = {echo(out['scenario']['velocity_lag'])}: the joints' velocity "
                          f"lag is the kinematic plant's (eq. 5 made first order); plant.kind = "
                          f"{out['plant']['kind']!r} has the arm's own dynamics; allowed: 0 with a dynamic "
                          f"plant", field="scenario.velocity_lag")


def _check_robot_plant(out: dict) -> None:
    """The dynamic cascade (§5) runs on any arm, chain or MJX plant: the model must then be the
    arm alone (no joint off the chain, no smooth force the chain does not model:
    plants.arm.dynamics_from_mjmodel names it)."""
    if out["plant"]["kind"] == "kinematic":
        return
    dynamics_of(out)  # the strict reading: a ConfigError naming a joint off the chain


JOINT_FRICTION = JOINT_FRICTION_NUMBERS  # the [scenario] joint friction (plants.friction): loop.scenario's names


def _resolve_joint_friction(out: dict, n: int) -> None:
    """scenario.joint_damping and joint_friction as n-lists: unset, the model's dof_damping and
    dof_frictionloss (the paper's arm: none) for a dynamic plant, 0 for the kinematic one, which
    has no joint dynamics (set there, they are refused)."""
    s, kind = out["scenario"], out["plant"]["kind"]
    if kind == "kinematic":
        for name in JOINT_FRICTION:
            if s[name] is not None and np.any(np.asarray(s[name]) > 0):
                raise ConfigError(f"scenario.{name} = {echo(s[name])}: joint friction acts in the dynamic plants "
                                  f"(the arm's torques); plant.kind = 'kinematic' commands the joint rates "
                                  f"(eq. 5); allowed: 0 or unset, or plant.kind = 'chain' or 'mjx'",
                                  field=f"scenario.{name}")
            s[name] = [0.0] * n
        return
    dyn = dynamics_of(out, strict=False)
    for name, model_value in zip(JOINT_FRICTION, (list(dyn.damping), list(dyn.frictionloss))):
        s[name] = model_value if s[name] is None else np.broadcast_to(np.asarray(s[name], float), (n,)).tolist()


def default_masses(out: dict) -> list:
    """scenario.masses when unset: the model's lumped moving bodies (the paper's link masses)."""
    return list(dynamics_of(out, strict=False).mass0)


def _check_task(out: dict) -> None:
    """The path's and the force profile's own rules: waypoints need points, steps need steps with
    increasing times, and every desired force stays above the contact threshold (else the
    approach stalls before contact, as for scenario.f_d)."""
    t, thr = out["task"], out["controller"]["contact_threshold"]
    if t["path"] == "waypoints" and t["points"] is None:
        # field: the setting that asks for them (so the error names the file that set it)
        raise ConfigError("task.points: task.path = 'waypoints' needs the points, e.g. points = [[0.05, 0.0], "
                          "[0.05, 0.05]]", field="task.path")
    if t["path"] == "waypoints":
        P = np.vstack([[0.0, 0.0], np.asarray(t["points"])])
        if np.any(np.linalg.norm(np.diff(P, axis=0), axis=1) < 1e-6):
            raise ConfigError(f"task.points = {echo(t['points'])}: two consecutive points (p(0) = [0, 0] first) "
                              f"coincide", field="task.points")
    if t["force"] == "steps":
        if t["steps"] is None:
            raise ConfigError("task.steps: task.force = 'steps' needs the steps, e.g. steps = [[10.0, 15.0]]",
                              field="task.force")
        times = [s[0] for s in t["steps"]]
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ConfigError(f"task.steps = {echo(t['steps'])}: the times must increase", field="task.steps")
        low = min(s[1] for s in t["steps"])
        if low <= thr:
            raise ConfigError(f"task.steps = {echo(t['steps'])}: every force must exceed controller.contact_threshold "
                              f"= {thr!r} N", field="task.steps")
    if t["force"] == "ramp" and t["force_initial"] <= thr:
        raise ConfigError(f"task.force_initial = {t['force_initial']!r}: must exceed controller.contact_threshold "
                          f"= {thr!r} N (the approach would stall before contact)", field="task.force_initial")


def _check_surface(out: dict) -> None:
    """The placement must be well defined: a cylinder's axis (true and nominal tilt) not along the
    approach (the direction to the axis would be undefined)."""
    s, kind = out["scenario"], out["surface"]["kind"]
    if kind == "cylinder":
        a = np.asarray(s["approach"])
        for name in ("axis_tilt_deg", "nominal_axis_tilt_deg"):
            tx, tz = np.deg2rad(s[name])
            axis = np.array([-np.sin(tz) * np.cos(tx), np.cos(tz) * np.cos(tx), np.sin(tx)])
            if np.linalg.norm(np.cross(a, axis)) < 0.1:
                raise ConfigError(f"scenario.{name} = {s[name]!r}: the cylinder's axis lies within 6 deg of "
                                  f"scenario.approach = {s['approach']!r}, so the surface cannot be placed ahead of "
                                  f"the tool; allowed: an axis across the approach (or surface.kind = 'plane' or "
                                  f"'sphere')", field=f"scenario.{name}")


def _check_plant(out: dict) -> None:
    """What MuJoCo's native contact needs: the MJX plant (the chain and the kinematic plant have
    no collision engine), and a cylinder wider than the tip sphere (the surface capsule has
    radius scenario.radius - tip radius, so that MuJoCo's depth is the spring model's)."""
    p, s, c = out["plant"], out["scenario"], out["controller"]
    if p["kind"] != "kinematic":
        if c["estimator"] == "force" and c["normal_filter"] == "first_order":
            raise ConfigError(f"controller.normal_filter = 'first_order' with controller.estimator = 'force' and "
                              f"plant.kind = {p['kind']!r}: not supported (in the cascade the first-order "
                              f"filter's derivative chatters through omega_s and the paper case diverges); "
                              f"allowed: normal_filter = 'second_order' with a dynamic plant",
                              field="controller.normal_filter")
        _check_slotine_li_step(out)
    if p["contact"] != "native":
        return
    if p["kind"] != "mjx":
        raise ConfigError(f"plant.contact = 'native' needs plant.kind = 'mjx' (MuJoCo's own contact), got "
                          f"plant.kind = {p['kind']!r}; allowed: plant.contact = 'spring' with any plant.kind, "
                          f"'native' with plant.kind = 'mjx'", field="plant.contact")
    if out["surface"]["kind"] != "plane" and s["radius"] <= TOOL_RADIUS:
        raise ConfigError(f"scenario.radius = {s['radius']!r}: with plant.contact = 'native' it must exceed the "
                          f"tool tip sphere's radius {TOOL_RADIUS} m (MuJoCo's surface, a capsule or a sphere, "
                          f"has radius "
                          f"scenario.radius - {TOOL_RADIUS})", field="scenario.radius")


def _check_slotine_li_step(out: dict) -> None:
    """The controller acts once per dt (sampled data): per joint, the Slotine–Li loop
    M sigma_dot = -K_d sigma with theta_tilde_dot = sigma - Lambda_d theta_tilde is stepped
    stably only while dt (K_d,i / M_ii + Lambda_d,i) stays well under 2. Require <= 1, with M
    the controller's own inertia M_hat(theta0) (its initial beliefs, MuJoCo C: no compile)."""
    g, dt = out["gains"], out["controller"]["period"]
    step = "controller.period" if dt > out["integrator"]["dt"] else "integrator.dt"
    M_ii = slotine_li_inertia(out)
    K = gain_vector(g["K_d"], len(M_ii))
    L = gain_vector(g["Lambda_d"], len(M_ii))
    rate = dt * (K / M_ii + L)
    bad = np.flatnonzero(rate > 1.0)
    if bad.size:
        j = int(bad[0])
        k_max = slotine_li_k_d_max(dt, L, M_ii)
        raise ConfigError(
            f"gains.K_d = {echo(g['K_d'])}, gains.Lambda_d = {echo(g['Lambda_d'])}: joint {j + 1} has {step} "
            f"(K_d/M_hat + Lambda_d) = {rate[j]:.2f} > 1 with dt = {dt:g} s and the controller's inertia "
            f"M_hat_{j + 1}{j + 1}(theta0) = {M_ii[j]:.4g} kg m^2 (a 1-ms sampled Slotine-Li loop diverges near 2); "
            f"allowed: K_d_i <= (1/dt - Lambda_d_i) M_hat_ii = {np.array2string(k_max, precision=3)} N m s/rad "
            f"for this dt and Lambda_d, or a smaller {step}", field="gains.K_d")


def check_names(where: str, name: str, tab: dict, schema: dict) -> None:
    """Every key of the table [name] is a setting of ``schema``: else an error with a did-you-mean."""
    for k in tab:
        if k not in schema:
            raise ConfigError(f"{where}unknown setting {name}.{echo(k, name=True)}" + suggest(k, schema, name + ".{}")
                              + f"; settings of [{name}]: {', '.join(schema)}", field=f"{name}.{k}")


def check_table(where: str, name: str, tab: dict, schema: dict) -> dict:
    """A flat settings table ([sweep], [tune], ...) against its schema: unknown keys are errors
    with a did-you-mean; returns every setting, defaults filled in, each checked."""
    check_names(where, name, tab, schema)
    out = {}
    for k, f in schema.items():
        try:
            out[k] = f.check(f"{name}.{k}", tab.get(k, f.default))
        except ConfigError as e:
            if not where or k not in tab:
                raise
            raise ConfigError(where + str(e), field=e.field) from None
    return out
