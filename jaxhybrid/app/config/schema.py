"""The settings schema: one :class:`Field` per setting of each section (its default, allowed
shapes and range or choices, its help), the defaults (the paper case), ``describe`` (for
``jaxhybrid config``), and the value helpers every check and error message uses (``echo``,
``suggest``, ``is_number``, ``as_numbers``)."""
from __future__ import annotations

import copy
import math
import reprlib
import sys
from typing import Any

import numpy as np

from ...control.cascade import REFERENCE_ACCELS
from ...control.controller import ERROR_FEEDS, ESTIMATORS, FORCE_LAWS, HYBRID_LAWS, IK_MODES
from ...control.frame import NORMAL_FILTERS
from ...errors import ConfigError, did_you_mean
from ...loop.base import GUARDS
from ...loop.integrators import INTEGRATORS
from ...plants.dynamic import BACKENDS, PLANT_INTEGRATORS
from ...plants.dynamic import CONTACTS as PLANT_CONTACTS
from ...robot import model as robot_model
from ...control.task import FORCES, PATHS, START_MODES
from ...surface import KINDS

PLANTS = ("kinematic", *BACKENDS)
SURFACE_KINDS = KINDS

DTYPES = ("float32", "float64")


# The deepest list nesting a setting takes is 2 (a matrix, a list of [a, b] pairs); deeper is
# refused before numpy (whose arrays stop at 64 dimensions) or a recursive repr sees it.
MAX_NEST = 8

_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxlist, _SHORT.maxtuple, _SHORT.maxdict = 3, 10, 10, 4
_SHORT.maxstring, _SHORT.maxlong, _SHORT.maxother = 60, 40, 60
_LONG_TEXT = 60


def echo(value, name: bool = False) -> str:
    """A user's value as every error message shows it: its repr, abbreviated (the first entries
    of a long list and its length, the start of a long text and its length, lists cut three
    levels deep), so that a 1e6-entry array or a 50-MB text gives a short line. ``name``: a key
    (a setting's or a section's name), shown as is, not quoted."""
    if name:
        text = str(value)
        return text if len(text) <= _LONG_TEXT else f"{text[:40]}... ({len(text)} characters)"
    try:
        text = _SHORT.repr(value)
    except ValueError:  # an integer beyond Python's int-to-text limit
        return f"<an integer of more than {sys.get_int_max_str_digits()} digits>"
    if isinstance(value, str) and len(value) > _SHORT.maxstring:
        text += f" ({len(value)} characters)"
    elif isinstance(value, (list, tuple, dict)) and len(value) > _SHORT.maxlist:
        text += f" ({len(value)} entries)"
    return text


def suggest(word, choices, fmt: str = "{}") -> str:
    """:func:`did_you_mean` for a short text; '' for anything else (a list, a 50-MB text: no
    string matching over it)."""
    return did_you_mean(word, choices, fmt) if isinstance(word, str) and len(word) <= _LONG_TEXT else ""


def is_number(x) -> bool:
    """A number: int or float (or a numpy one, from the Python API), not a boolean (Python's
    bool is an int)."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _numeric_leaf(x) -> bool:
    """A number, or a numpy array of numbers (the Python API may pass one whole)."""
    return is_number(x) or (isinstance(x, np.ndarray) and x.dtype.kind in "iuf")


def as_numbers(value) -> tuple[np.ndarray | None, str | None]:
    """``value`` (a TOML number, or lists of them nested as an array) as a float array:
    ``(array, None)``, or ``(None, why)`` naming the first entry that is not a number (text,
    a boolean, a table), a list that mixes numbers and lists, nesting deeper than
    :data:`MAX_NEST`, ragged rows or an integer beyond the float range. Walks the lists level by
    level (no recursion), before numpy sees them (which reads "0.3" and true as numbers)."""
    level, depth, none = [value], 0, object()
    while True:
        bad = next((x for x in level if not (_numeric_leaf(x) or isinstance(x, (list, tuple)))), none)
        if bad is not none:
            return None, ("not a number or list of numbers" if depth == 0 else
                          f"entry {echo(bad)} is not a number")
        lists = sum(isinstance(x, (list, tuple)) for x in level)
        if not lists:
            break
        if lists != len(level):
            return None, "a list that mixes numbers and lists"
        depth += 1
        if depth > MAX_NEST:
            return None, f"lists nested more than {MAX_NEST} deep"
        level = [y for x in level for y in x]
    try:
        return np.asarray(value, dtype=float), None
    except OverflowError:
        return None, "a number beyond the float range (+-1.8e308)"
    except ValueError:
        return None, "ragged lists (rows of different lengths)"


class Field:
    """One setting: default, allowed shapes and range (or choices)."""

    def __init__(self, default, doc, lo=None, hi=None, lo_open=False, hi_open=False,
                 choices=None, shapes=((),), kind="float"):
        self.default, self.doc = default, doc
        self.lo, self.hi, self.lo_open, self.hi_open = lo, hi, lo_open, hi_open
        self.choices, self.shapes, self.kind = choices, shapes, kind

    def resolved_shapes(self, dims: dict | None):
        """The allowed shapes with the robot's sizes ("n" joints, "n_k" kinematic parameters)
        filled in from ``dims`` (the [robot] in use)."""
        dims = dims or {}
        return tuple(tuple(dims.get(d, d) if isinstance(d, str) else d for d in s) for s in self.shapes)

    def range_text(self, dims: dict | None = None):
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind == "str":
            return "a name or a path (text)"
        if self.kind == "strlist":
            return "a list of names"
        if self.kind == "pairs":
            lo = "-inf" if self.lo is None else repr(self.lo)
            hi = "inf" if self.hi is None else repr(self.hi)
            return f"a list of [a, b] pairs with entries in [{lo}, {hi}]"
        shapes_in = self.resolved_shapes(dims)
        lo = "-inf" if self.lo is None else repr(self.lo)
        hi = "inf" if self.hi is None else repr(self.hi)
        br = ("(" if self.lo_open or self.lo is None else "[") + lo + ", " + hi + \
             (")" if self.hi_open or self.hi is None else "]")
        shapes = " or ".join("scalar" if s == () else (f"{s[0]}-vector" if len(s) == 1 else
                             "x".join(map(str, s)) + " matrix") for s in shapes_in)
        text = f"{shapes} with entries in {br}"
        return text

    def outside(self, arr, axis=None):
        """True where ``arr`` (numbers) lies outside [lo, hi] (open ends honoured); ``axis``: any
        entry along it (a draw's vector setting)."""
        arr = np.asarray(arr, float)
        bad = np.zeros(arr.shape, bool)
        if self.lo is not None:
            bad |= arr <= self.lo if self.lo_open else arr < self.lo
        if self.hi is not None:
            bad |= arr >= self.hi if self.hi_open else arr > self.hi
        return np.any(bad, axis=axis)

    def check(self, name, value, dims: dict | None = None):
        def fail(why):
            raise ConfigError(f"{name} = {echo(value)}: {why}; allowed: {self.range_text(dims)}", field=name)
        if value is None and self.default is None:
            return None
        if self.choices is not None:
            if value not in self.choices:
                fail("unknown option" + suggest(value, self.choices, "{!r}"))
            return value
        if self.kind == "str":
            if not isinstance(value, str) or not value.strip():
                fail("not a non-empty text")
            return value
        if self.kind == "strlist":
            if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
                fail("not a non-empty list of names")
            if len(set(value)) != len(value):
                fail("a name is repeated")
            return list(value)
        if self.kind == "pairs":
            arr, why = as_numbers(value)
            if why:
                fail(why)
            if arr.ndim != 2 or not len(arr) or arr.shape[1] != 2:
                fail(f"not a non-empty list of [a, b] number pairs (shape {arr.shape}, not k x 2)")
            if not np.all(np.isfinite(arr)) or self.outside(arr):
                fail("out of range")
            return arr.tolist()
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise ConfigError(f"{name} = {echo(value)}: must be true or false", field=name)
            return value
        if isinstance(value, bool) or isinstance(value, str):
            fail("not a number")
        arr, why = as_numbers(value)
        if why:
            fail(why)
        if arr.shape not in self.resolved_shapes(dims):
            fail(f"wrong shape {arr.shape}")
        if self.kind == "int":
            if not np.all(arr == np.round(arr)):
                fail("not an integer")
        if not np.all(np.isfinite(arr)):
            fail("not finite")
        if self.outside(arr):
            fail("out of range")
        if self.kind == "int":
            return int(arr)
        return arr.tolist() if arr.ndim else float(arr)


VEC3 = ((3,),)
SCALAR_OR_VEC3 = ((), (3,))

N_VEC = (("n",),)
K_D_PAPER = [20.0, 20.0, 10.0, 2.0, 2.0, 1.0]  # the paper case's Slotine-Li damping [N m s/rad]
N_K_VEC = (("n_k",),)

SCHEMA: dict[str, dict[str, Field]] = {
    "robot": {
        "model": Field("paper", "the arm: a shipped robot ('paper', 'ur5e', 'panda') or an MJCF file (a path, "
                       "relative to the working folder; docs/robots.md)", kind="str"),
        "tool": Field(robot_model.TOOL_DEFAULT, "the tool-tip <site> of the model, or with tool_offset a <body> (a "
                      "URDF link) that carries the tool", kind="str"),
        "tool_offset": Field(None, "the tool point in the frame of the body robot.tool [m] (a model without a tool "
                             "site, or a URDF: e.g. tool = 'hand', tool_offset = [0, 0, 0.1034] for the Panda's "
                             "fingertips); unset: robot.tool is a site", -10.0, 10.0, shapes=VEC3),
        "tool_quat": Field(None, "the tool frame's orientation in that body, a quaternion (w, x, y, z), normalised "
                           "(its z axis is the approach axis; unset: the body's own axes; needs tool_offset)",
                           -1.0, 1.0, shapes=((4,),)),
        "base": Field(None, "the <body> whose frame is the base frame b (unset: the world)", kind="str"),
        "parameters": Field(None, "the translational offsets to adapt, as BODY.x|y|z or TOOLSITE.x|y|z (unset: "
                            "every nonzero one along the chain)", kind="strlist"),
        "keyframe": Field(robot_model.KEYFRAME_DEFAULT, "the model's <key> whose qpos is the initial posture "
                          "(when robot.theta0 is unset)", kind="str"),
        "theta0": Field(None, "the initial posture [rad] (unset: the model's keyframe robot.keyframe, 'home')",
                        -10.0, 10.0, shapes=N_VEC),
        "check_path": Field(True, "before compiling, check that the tool's z axis points toward the surface, "
                            "that the initial posture and the desired path stay away from singularities "
                            "(sigma_min(J) >= metrics.sigma_margin) and that the path is in reach (MuJoCo C; false: "
                            "skip, docs/robots.md)", kind="bool"),
        "velocity_limit": Field(None, "rated joint speeds |theta_dot_i| [rad/s], one or one per joint (0: none; "
                                "unset: the model's <numeric name='velocity_limit/JOINT'>, else none): the "
                                "kinematic plant clips its joint rates to them, the cascade counts the time "
                                "above them (rate_saturated_s)", 0.0, 1e3, shapes=((), ("n",))),
    },
    "surface": {
        "kind": Field("cylinder", "the contact surface, true and nominal: the paper's cylinder (axis along "
                      "scenario.axis_tilt_deg), a sphere of scenario.radius, or a plane whose inward normal is "
                      "scenario.approach tilted by scenario.axis_tilt_deg; each placed scenario.gap ahead of p(0) "
                      "along scenario.approach (docs/robots.md)", choices=SURFACE_KINDS),
    },
    "task": {
        "path": Field("lissajous", "the tool path in the plane orthogonal to scenario.approach through p(0): "
                      "the paper's Lissajous or a circle (scenario.task_radius, scenario.task_omega), a raster "
                      "(length, spacing, lines, speed) or a C1 curve through waypoints (points, speed)",
                      choices=PATHS),
        "start_s": Field(0.0, "when the circle, raster or waypoint path starts [s]", 0.0, 3600.0),
        "start": Field("smooth", "how the desired pose enters the path: 'smooth' blends it from the tool's "
                       "initial pose over blend_time (a C2 quintic, no step reaches the controller), 'step' "
                       "starts on the path at t = 0 (the paper's: the Lissajous starts task_radius from p(0))",
                       choices=START_MODES),
        "scale": Field(1.0, "multiplies the task's lengths (scenario.task_radius, the raster's length, spacing and "
                       "speed, the waypoints and their speed; the timing is kept): the default task is the paper's, "
                       "sized for its 0.6-m arm, so scale = (your arm's reach) / 0.6 m sizes it to yours "
                       "(docs/robots.md, Tasks)", 0.0, 100.0, lo_open=True),
        "blend_time": Field(2.0, "smooth start: the blend's duration [s] (its own speed peaks at 15/8 x "
                            "|path(0) - p(0)| / blend_time)", 0.0, 3600.0, lo_open=True),
        "length": Field(0.2, "raster: length of each line along t1 [m]", 0.0, 10.0, lo_open=True),
        "spacing": Field(0.02, "raster: distance between the lines along t2 [m]", 0.0, 10.0, lo_open=True),
        "lines": Field(5, "raster: number of lines", 1, 1000, kind="int"),
        "speed": Field(0.02, "raster and waypoints: mean speed along each segment [m/s]", 0.0, 10.0, lo_open=True),
        "points": Field(None, "waypoints: [u, v] points in (t1, t2) from p(0) [m], visited in order after p(0)",
                        -10.0, 10.0, kind="pairs"),
        "force": Field("constant", "desired normal force: constant scenario.f_d, a C1 ramp from force_initial "
                       "to scenario.f_d, or steps", choices=FORCES),
        "force_initial": Field(2.0, "ramp: f_d before ramp_start [N] (> controller.contact_threshold)", 0.0, 1e4),
        "ramp_start": Field(0.0, "ramp: start [s]", 0.0, 3600.0),
        "ramp_time": Field(5.0, "ramp: duration [s]", 0.0, 3600.0, lo_open=True),
        "steps": Field(None, "steps: [t, f] pairs: f_d = f from t on (scenario.f_d before the first) [s, N]",
                       0.0, 1e4, kind="pairs"),
    },
    "scenario": {
        "links": Field(None, "true kinematic parameters a_k [m], the chain's translational offsets in chain order, "
                       "named by `jaxhybrid config --config FILE` (unset: the model's own; "
                       "the paper: l1, l2, l3)", -2.0, 2.0,
                       shapes=N_K_VEC),
        "theta0": Field(None, "initial joint angles of the truth [rad] (unset: robot.theta0)", -10.0, 10.0,
                        shapes=N_VEC),
        "approach": Field(None, "direction from p(0) to the surface, in the base frame (normalised; unset: the "
                          "tool's z axis at robot.theta0, for the paper +x); the surface sits gap ahead of p(0) "
                          "along it and the task runs in the plane orthogonal to it", -1.0, 1.0, shapes=VEC3),
        "stiffness": Field(1e4, "true contact stiffness k_s [N/m]", 0.0, 1e8, lo_open=True),
        "radius": Field(0.25, "true radius of the cylinder or sphere [m]", 0.0, 10.0, lo_open=True),
        "gap": Field(0.020, "distance from p(0) to the true surface along +x [m]", -0.5, 0.5),
        "axis_offset": Field([0.0, 0.0, 0.0], "shift of the true axis [m]", -1.0, 1.0, shapes=VEC3),
        "axis_tilt_deg": Field([0.0, 0.0], "true axis tilt about base x then z [deg]", -60.0, 60.0, shapes=((2,),)),
        "friction": Field(0.0, "Coulomb friction coefficient mu", 0.0, 5.0),
        "friction_v_eps": Field(1e-3, "friction smoothing speed [m/s]", 0.0, 1.0, lo_open=True),
        "force_noise_std": Field(0.0, "force-sensor noise, std per axis [N]", 0.0, 100.0),
        "force_bias": Field([0.0, 0.0, 0.0], "force-sensor bias, a constant offset in the sensor's (the tool's) "
                            "frame [N] (nonzero: the realistic loop, docs/robots.md)", -1e3, 1e3, shapes=VEC3),
        "force_filter_tau": Field(0.0, "time constant of the force sensor's first-order low-pass filter [s] "
                                  "(0: none; > 0: the realistic loop)", 0.0, 1.0),
        "velocity_lag": Field(0.0, "kinematic plant: time constant of each joint's first-order tracking of its "
                              "commanded rate, tau theta_ddot = u - theta_dot [s], one or one per joint (0: "
                              "theta_dot = u, eq. 5; > 0: the realistic loop)", 0.0, 10.0, shapes=((), ("n",))),
        "joint_damping": Field(None, "dynamic plants: viscous joint damping b, tau_f = -b theta_dot - ..., one or one "
                               "per joint [N m s/rad] (unset: the model's dof_damping; kinematic plant: 0)", 0.0, 1e4,
                               shapes=((), ("n",))),
        "joint_friction": Field(None, "dynamic plants: Coulomb joint friction F_c, tau_f = ... - F_c theta_dot / "
                                "sqrt(theta_dot^2 + joint_friction_speed^2), one or one per joint [N m] (unset: the "
                                "model's dof_frictionloss; kinematic plant: 0)", 0.0, 1e4, shapes=((), ("n",))),
        "joint_friction_speed": Field(0.01, "dynamic plants: the Coulomb joint friction's smoothing speed v_s "
                                      "[rad/s] (a joint loaded at r F_c creeps at v_s r / sqrt(1 - r^2))", 0.0, 10.0,
                                      lo_open=True),
        "noise_seed": Field(0, "seed of the sensor noise", 0, 2**31 - 1, kind="int"),
        "links_hat_scale": Field(0.8, "a_hat_k(0) = scale * links, one or one per entry of links", 0.0, 10.0,
                                 lo_open=True, shapes=((), ("n_k",))),
        "stiffness_hat_scale": Field(0.5, "k_hat_s(0) = scale * stiffness", 0.0, 100.0, lo_open=True),
        "nominal_radius": Field(0.25, "controller's nominal radius of the cylinder or sphere [m]", 0.0, 10.0,
                                lo_open=True),
        "nominal_gap": Field(0.020, "controller's nominal gap [m]", -0.5, 0.5),
        "nominal_axis_tilt_deg": Field([0.0, 0.0], "controller's nominal axis tilt [deg]", -60.0, 60.0, shapes=((2,),)),
        "task_radius": Field(0.1, "Lissajous amplitude r [m]", 0.0, 1.0),
        "task_omega": Field(math.pi / 5, "Lissajous rate w [rad/s]", 0.0, 100.0),
        "f_d": Field(10.0, "desired normal force [N]", 0.0, 1e4, lo_open=True),
        "masses": Field(None, "true link masses [kg] (dynamic plants). The paper's arm: solid cylinders whose "
                        "inertias follow the lengths; an arm from MJCF: each moving body with its welded parts, "
                        "their masses and inertias scaled by masses / the model's (unset: the model's masses)",
                        0.0, 1e3, lo_open=True, shapes=N_VEC),
        "masses_hat_scale": Field(0.8, "the cascade's a_hat_d(0): the arm's parameters at masses_hat_scale * "
                                  "masses (one or one per link) and the link lengths a_hat_k(0)", 0.0, 10.0,
                                  lo_open=True, shapes=((), ("n",))),
    },
    "plant": {
        "kind": Field("kinematic", "the plant: the kinematic scheme (eq. 5) or the dynamic cascade (§5) on "
                      "the pure-JAX chain or on MuJoCo MJX", choices=PLANTS),
        "integrator": Field("euler", "the dynamic plants' time stepping: sampled data, one mj_step per "
                            "integrator.dt with this MuJoCo integrator", choices=PLANT_INTEGRATORS),
        "contact": Field("spring", "the dynamic plants' contact: the SPEC §3 spring + smoothed friction applied "
                         "as a force at the tool, or (kind = 'mjx' only) MuJoCo's own soft contact (tip "
                         "sphere on the true cylinder, k_s = scenario.stiffness; MuJoCo's Coulomb friction, "
                         "condim-3 elliptic cone with mu = scenario.friction, sticking below it, so "
                         "scenario.friction_v_eps is unused; the force sensor reads it one step late)",
                         choices=PLANT_CONTACTS),
    },
    "gains": {
        "K_p": Field(20.0, "position gain [1/s]", 0.0, 1e4, lo_open=True, shapes=SCALAR_OR_VEC3),
        "K_o": Field(10.0, "orientation gain [1/s]", 0.0, 1e4, lo_open=True, shapes=SCALAR_OR_VEC3),
        "K_f": Field(0.04, "fixed force law gain, eq. (22) [m/(s N)]", 0.0, 100.0, lo_open=True),
        "Gamma_p": Field(20.0, "kinematic adaptation gain (0 disables): a scalar, the diagonal, or an n_k x n_k "
                         "matrix, symmetric PSD", None, 1e6, shapes=((), ("n_k",), ("n_k", "n_k"))),
        "gamma_f": Field(2e-3, "compliance adaptation gain [m/N^3] (0 disables)", 0.0, 1e3),
        "Lambda": Field(2.0, "force reference model rate [1/s]", 0.0, 1e4, lo_open=True),
        "K_d": Field(None, "Slotine-Li damping gain K_d, eq. (42) [N m s/rad] (unset: the paper case's "
                     f"{K_D_PAPER}, the last repeated for joints beyond the sixth)",
                     0.0, 1e6, lo_open=True, shapes=((), ("n",))),
        "Lambda_d": Field(20.0, "Slotine-Li reference rate Lambda, eq. (41) [1/s]", 0.0, 1e4, lo_open=True,
                          shapes=((), ("n",))),
        "Gamma_s": Field(0.0, "gain of the static term -Gamma_s Y_s^T sigma of eq. (43) (0 disables): a scalar, "
                         "the diagonal or an n_k x n_k matrix, symmetric PSD", None, 1e6,
                         shapes=((), ("n_k",), ("n_k", "n_k"))),
        "Gamma_d": Field(20.0, "dynamic adaptation gain, eq. (44), relative: Gamma_d,i = Gamma_d * s_i^2 with "
                         "s_i the nominal size of parameter i (0 disables)", 0.0, 1e6),
    },
    "controller": {
        "law": Field("paper", "the control law: 'paper' (the adaptive law of §4, hybrid_law and force_law below), "
                     "'classical' (the same with hybrid_law = 'classical'), the baselines 'admittance' and "
                     "'pi_force' (docs/laws.md), or FILE.py:FUNCTION, a function returning a jaxhybrid.Law; a "
                     "law's gains are the table [gains.<its name>] (unset: its defaults)", kind="str"),
        "hybrid_law": Field("orientation", "eqs. (30)-(32) or classical (19)-(20)", choices=HYBRID_LAWS),
        "force_law": Field("mrac", "MRAC (23)-(28) or fixed (22)", choices=FORCE_LAWS),
        "e_h": Field("decoupled", "error fed to the kinematic adaptation", choices=ERROR_FEEDS),
        "estimator": Field("nominal", "constraint-frame estimator: nominal geometry (b) or force (a)",
                           choices=ESTIMATORS),
        "normal_filter": Field("second_order", "estimator (a)'s low-pass filter of the raw normal: critically "
                               "damped second order with poles at sqrt(2)/tau_n (bandwidth ~1/tau_n; the frame "
                               "rate comes from its smooth rate state), or SPEC §4.5's first order (its "
                               "derivative whirls under friction, docs/design.md)", choices=NORMAL_FILTERS),
        "ik": Field("inverse", "inverse kinematics: exact inverse or damped least squares", choices=IK_MODES),
        "null_gain": Field(1.0, "redundant arms (n > 6): gain k_0 of the null-space posture term "
                           "(I - J_hat^+ J_hat) k_0 (rest_posture - theta) [1/s]", 0.0, 1e3),
        "rest_posture": Field(None, "redundant arms: the posture the null-space term pulls to [rad] (unset: "
                              "robot.theta0)", -10.0, 10.0, shapes=N_VEC),
        "dls_damping": Field(0.01, "DLS damping (used with ik = 'dls')", 0.0, 10.0, lo_open=True),
        "k_hat_min": Field(2.5e3, "projection lower bound of k_hat_s [N/m]", 0.0, 1e9, lo_open=True),
        "k_hat_max": Field(4e4, "projection upper bound of k_hat_s [N/m]", 0.0, 1e9, lo_open=True),
        "contact_threshold": Field(0.05, "f_n that ends the approach phase [N]", 0.0, 1e3, lo_open=True),
        "tau_v": Field(0.005, "velocity filter time constant [s]", 0.0, 1.0, lo_open=True),
        "tau_n": Field(0.05, "normal filter time constant, estimator (a) [s]", 0.0, 10.0, lo_open=True),
        "gate_speed": Field(0.02, "speed gate of estimator (a): its filter holds while |p_dot| is below it [m/s] "
                            "(20 mm/s: with friction 0.3 the 10 mm/s of SPEC §4.5 lets the paper case ring at the "
                            "turning points, docs/design.md)", 0.0, 10.0),
        "sigma_mod": Field(0.0, "sigma-modification rate [1/s] (0: off)", 0.0, 1e4),
        "dead_zone": Field(0.0, "dead zone on eps_f [N] (0: off)", 0.0, 1e3),
        "reference_accel": Field("jvp", "cascade: theta_r_ddot by jax.jvp of the kinematic law, or a "
                                 "filtered derivative of u", choices=REFERENCE_ACCELS),
        "tau_u": Field(0.005, "cascade: time constant of the filtered u derivative [s]", 0.0, 1.0, lo_open=True),
        "period": Field(None, "the control period [s]: the controller samples its measurements and sets its "
                        "command every period, held in between (a whole multiple of integrator.dt; unset: "
                        "integrator.dt; longer: the realistic loop, docs/robots.md)", 0.0, 60.0, lo_open=True),
        "delay": Field(0, "actuation delay [control periods]: the command computed at one sample is applied "
                       "this many periods later (> 0: the realistic loop)", 0, 10**4, kind="int"),
        "torque_limit": Field(None, "cascade: |tau_i| bound [N m], one or one per joint (0: no limit; unset: "
                              "the model's rated torques, from the actuators' forcerange x gear, a motor's "
                              "ctrlrange x gear, or the joint's actuatorfrcrange; none stated: no limit)",
                              0.0, 1e6, shapes=((), ("n",))),
    },
    "integrator": {
        "method": Field("rk4", "fixed-step integrator of the kinematic scheme (the dynamic plants step "
                        "like mj_step, see plant.integrator)", choices=INTEGRATORS),
        "dt": Field(1e-3, "time step [s]", 0.0, None, lo_open=True),
        "duration": Field(30.0, "horizon T [s]", 0.0, 3600.0, lo_open=True),
        "record_every": Field(10, "record one sample every this many steps", 1, 10**6, kind="int"),
        "dtype": Field("float32", "floating-point precision", choices=DTYPES),
        "guard": Field("period", "the non-finite guard: 'period' checks the state once per record period and "
                       "holds a failing draw at that period's start, 'step' checks every step and holds it at "
                       "its last finite step (the tuner's gradients always do; same results for every draw "
                       "that stays finite)", choices=GUARDS),
    },
    "metrics": {
        "steady_start": Field(None, "the steady-state window starts here at the earliest [s] (unset: half the "
                              "duration, 15 s for the paper)", 0.0, None),
        "settle": Field(None, "the steady-state window starts this long after the first contact at the "
                        "earliest, so it never holds the approach or the impact [s] (unset: 1 s, or a tenth of "
                        "the duration if shorter)", 0.0, None),
        "min_window": Field(None, "a steady-state window shorter than this flags the draw too_short [s] "
                            "(unset: a quarter of duration - steady_start)", 0.0, None),
        "sigma_singular": Field(1e-3, "sigma_min(J_hat) that flags singular", 0.0, 10.0),
        "sigma_margin": Field(1e-2, "sigma_min(J_hat) below which the tuning objective's singular-J_hat "
                              "penalty (1 - sigma/sigma_margin)^2 acts", 0.0, 10.0, lo_open=True),
        "cost_start": Field(None, "start of the tuning objective's integrals [s] (unset: 0.5 s, or half the "
                            "horizon if shorter; skips the transient of the task's start offset "
                            "|p_d(0) - p(0)| = task_radius)", 0.0, None),
        "contact_loss_s": Field(0.02, "time out of contact that flags contact_lost [s]", 0.0, None, lo_open=True),
    },
}


def defaults() -> dict[str, dict[str, Any]]:
    return {sec: {k: copy.deepcopy(f.default) for k, f in fields.items()} for sec, fields in SCHEMA.items()}


def describe(schema: dict | None = None) -> str:
    """Every setting of ``schema`` (section -> fields; default: the experiment's) with its default
    and allowed range (for ``jaxhybrid config`` and the docs)."""
    lines = []
    for sec, fields in (SCHEMA if schema is None else schema).items():
        lines.append(f"[{sec}]")
        for k, f in fields.items():
            lines.append(f"  {k} = {f.default!r}  # {f.doc}; {f.range_text()}")
    return "\n".join(lines)
