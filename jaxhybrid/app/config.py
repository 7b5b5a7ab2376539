"""Experiment configuration: defaults (the paper case), TOML overrides, validation.

Every field is checked before anything is compiled; a bad value raises
:class:`ConfigError` naming the field, the value and what is allowed.
"""
from __future__ import annotations

import copy
import errno
import math
import os
import reprlib
import stat
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from ..control.cascade import REFERENCE_ACCELS
from ..control.controller import ERROR_FEEDS, ESTIMATORS, FORCE_LAWS, HYBRID_LAWS, IK_MODES
from ..control.frame import NORMAL_FILTERS
from ..errors import ConfigError, did_you_mean
from ..loop.integrators import INTEGRATORS
from ..loop.scenario import dynamics_of, gain_matrix, gain_vector, initial_estimate, nominal_beliefs, robot_of
from ..plants.arm import mujoco_model_at
from ..plants.dynamic import BACKENDS, PLANT_INTEGRATORS, TOOL_RADIUS
from ..plants.dynamic import CONTACTS as PLANT_CONTACTS
from ..robot import model as robot_model
from ..control.task import FORCES, PATHS, START_MODES
from ..surface import KINDS
from ..robot.mjcf import LINK_MASSES

PLANTS = ("kinematic", *BACKENDS)
SURFACE_KINDS = KINDS

DTYPES = ("float32", "float64")

INF = math.inf

# Bounds on the work one run may ask for, checked before anything is built: 1e8 steps is ~2 min
# of one draw at ~1 M env-steps/s (a sweep multiplies it by its draws); 1e6 records of ~60
# numbers (loop.base.Record) are ~0.25 GB per run in float32, and reproduce keeps four runs.
MAX_STEPS = 10**8
MAX_RECORDS = 10**6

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
        if value is None and self.default is None:
            return None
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
GAIN_MATRIX = ((), (3,), (3, 3))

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
                       "named by `jaxhybrid config --config FILE` (unset: the model's own; the paper: l1, l2, l3)", -2.0, 2.0,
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
        "links_hat_scale": Field(0.8, "a_hat_k(0) = scale * links", 0.0, 10.0, lo_open=True),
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
                                  "masses and the link lengths a_hat_k(0)", 0.0, 10.0, lo_open=True),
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
        "hybrid_law": Field("orientation", "eqs. (30)-(32) or classical (19)-(20)", choices=HYBRID_LAWS),
        "force_law": Field("mrac", "MRAC (23)-(28) or fixed (22)", choices=FORCE_LAWS),
        "e_h": Field("decoupled", "error fed to the kinematic adaptation", choices=ERROR_FEEDS),
        "estimator": Field("nominal", "constraint-frame estimator: nominal geometry (b) or force (a)", choices=ESTIMATORS),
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
        "gate_speed": Field(0.02, "speed gate of estimator (a): its filter holds while |p_dot| is below it [m/s] (20 mm/s: with friction 0.3 the 10 mm/s of SPEC §4.5 lets the paper case ring at the turning points, docs/design.md)", 0.0, 10.0),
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


def merge(base: dict, overrides: dict, where: str = "", other_sections: tuple = ()) -> dict:
    """Overlay ``overrides`` on ``base``; unknown sections or keys are errors. ``other_sections``:
    the tables the calling command reads itself (e.g. [sweep], [uncertainty], [tune]), named in
    the hint and the list of sections."""
    out = copy.deepcopy(base)
    known = (*SCHEMA, *other_sections)
    for sec, body in overrides.items():
        if sec not in SCHEMA:
            elsewhere = {"sweep": "jaxhybrid sweep and tune", "uncertainty": "jaxhybrid sweep and tune",
                         "tune": "jaxhybrid tune"}.get(sec) if not other_sections else None
            raise ConfigError(f"{where}unknown section [{echo(sec, name=True)}]" + suggest(sec, known, "[{}]")
                              + (f" (a table of {elsewhere}, not of this command)" if elsewhere else "")
                              + f"; sections: {', '.join(known)}", field=sec)
        if not isinstance(body, dict):
            raise ConfigError(f"{where}[{sec}] must be a table of settings, got {sec} = {echo(body)}", field=sec)
        check_names(where, sec, body, SCHEMA[sec])
        out[sec].update(body)
    return out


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
        raise ConfigError(f"scenario.approach = {list(approach)!r}: must be a nonzero direction", field="scenario.approach")
    a = a / norm
    a = np.where(np.abs(a) < 1e-9, 0.0, np.where(np.abs(np.abs(a) - 1.0) < 1e-9, np.sign(a), a))
    return [float(v) + 0.0 for v in a / np.linalg.norm(a)]


def robot_digest(cfg: dict) -> str:
    """A digest of what the run reads from the robot's model file (the chain's structure, the
    model's parameter values and keyframe, and for a dynamic plant the rigid bodies): part of a
    sweep's and a tuning run's fingerprint, so an edited model file is another run, not a resume."""
    import hashlib
    loaded = load_robot(cfg["robot"])
    home = None if loaded.theta0 is None else loaded.theta0.tolist()
    text = repr((loaded.robot, loaded.a_k.tolist(), home, loaded.limits))
    if cfg["plant"]["kind"] != "kinematic" and cfg["robot"]["model"] != "paper":
        text += repr(dynamics_of(cfg))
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
    the defaults of scenario.links and scenario.theta0."""
    robot, loaded, dims = _resolve_robot(cfg)
    out = {"robot": robot}
    for sec, fields in SCHEMA.items():
        if sec != "robot":
            out[sec] = {k: f.check(f"{sec}.{k}", cfg[sec][k], dims) for k, f in fields.items()}
    s = out["scenario"]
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
    _check_surface(out)
    _check_task(out)
    g, c, i, m = out["gains"], out["controller"], out["integrator"], out["metrics"]
    for name in ("Gamma_p", "Gamma_s"):
        G = gain_matrix(g[name], dims["n_k"])
        if not np.allclose(G, G.T) or np.min(np.linalg.eigvalsh(0.5 * (G + G.T))) < 0:
            raise ConfigError(f"gains.{name} = {echo(g[name])}: must be symmetric positive semi-definite "
                              f"(a scalar or diagonal entries >= 0)", field=f"gains.{name}")
    if c["contact_threshold"] >= out["scenario"]["f_d"]:
        raise ConfigError(f"controller.contact_threshold = {c['contact_threshold']!r}: must be < scenario.f_d = "
                          f"{out['scenario']['f_d']!r} (the approach would stall before contact)", field="controller.contact_threshold")
    if c["k_hat_min"] >= c["k_hat_max"]:
        raise ConfigError(f"controller.k_hat_min = {c['k_hat_min']!r}: must be < controller.k_hat_max = {c['k_hat_max']!r}", field="controller.k_hat_min")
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
    if robot["check_path"]:
        from . import posture
        posture.check(out, loaded)
    return out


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
    kind = out["plant"]["kind"]
    if kind == "kinematic" or out["robot"]["model"] == "paper":
        return
    dynamics_of(out)  # the strict reading: a ConfigError naming a joint off the chain


JOINT_FRICTION = ("joint_damping", "joint_friction")  # the [scenario] joint friction (plants.friction)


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
    own = (([0.0] * n, [0.0] * n) if out["robot"]["model"] == "paper" else
           (lambda d: (list(d.damping), list(d.frictionloss)))(dynamics_of(out, strict=False)))
    for name, model_value in zip(JOINT_FRICTION, own):
        s[name] = model_value if s[name] is None else np.broadcast_to(np.asarray(s[name], float), (n,)).tolist()


def default_masses(out: dict) -> list:
    """scenario.masses when unset: the paper's link masses, or the model's lumped moving bodies."""
    if out["robot"]["model"] == "paper":
        return LINK_MASSES.tolist()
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
                          f"tool tip sphere's radius {TOOL_RADIUS} m (MuJoCo's surface, a capsule or a sphere, has radius "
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


def slotine_li_k_d_max(dt: float, Lambda_d, M_ii) -> np.ndarray:
    """The largest K_d per joint with dt (K_d / M_ii + Lambda_d) <= 1: the sampled Slotine–Li
    step bound (validation, and the box of a tuned K_d)."""
    return np.maximum((1.0 / dt - np.asarray(Lambda_d, float)) * M_ii, 0.0)


def slotine_li_inertia(cfg: dict) -> np.ndarray:
    """diag M_hat(theta0): the controller's own joint inertias at its initial beliefs (MuJoCo C)."""
    import mujoco
    from ..robot.mjcf import arm_mjcf
    s = cfg["scenario"]
    links_hat, masses_hat = nominal_beliefs(cfg)
    dofs = None
    if cfg["robot"]["model"] == "paper":
        m = mujoco.MjModel.from_xml_string(arm_mjcf(links_hat, masses=masses_hat))
        qpos = list(range(m.nq))
    else:
        loaded = robot_of(cfg)
        m = mujoco_model_at(dynamics_of(cfg), loaded, robot_model.compile_loaded(loaded),
                            links_hat, masses_hat)
        qpos = list(loaded.qpos_index)
        dofs = [int(m.jnt_dofadr[m.body_jntadr[b]]) for b in loaded.body_ids]
    d = mujoco.MjData(m)
    d.qpos[qpos] = s["theta0"]
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    if hasattr(d, "qM"):  # MuJoCo 3.x: (m, dst, qM); 4.x: (m, d, dst)
        mujoco.mj_fullM(m, M, d.qM)
    else:
        mujoco.mj_fullM(m, d, M)
    return np.diag(M) if dofs is None else np.diag(M)[dofs]


class TomlDocument(dict):
    """A parsed TOML file that remembers its ``path``, so that an error in a value it set names
    the file (:func:`resolve`), however the document was split up on the way."""

    path: str = ""


def load_toml(path: str | Path, field: str = "--config", what: str = "config file") -> TomlDocument:
    """A TOML file as a dict; a missing, unreadable, non-UTF-8 or malformed file, a directory and
    anything else that is not a regular file (a device such as /dev/null, a FIFO, a socket) or a
    symlink loop is a ConfigError naming it and ``field`` (never a traceback). The path is
    classified by ``os.stat`` before it is opened, and opened without blocking, so a FIFO never
    blocks the command and /dev/zero is never read.

    A UTF-8 byte-order mark at the start (what Notepad and other Windows editors write) is
    skipped: TOML forbids it, but it carries no content, and a file that looks right in the
    editor should read right."""
    path = Path(path)
    label = f"{what} {str(path)!r}"

    def fail(why):
        raise ConfigError(f"{label} {why}", field=field)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        fail("not found" + (" (a symlink to a missing file)" if path.is_symlink() else ""))
    except OSError as e:
        if e.errno == errno.ELOOP:
            fail("is a symlink loop (it never reaches a file); give a TOML file")
        fail(f"cannot be read: {e.strerror or e}")
    if stat.S_ISDIR(st.st_mode):
        fail("is a directory; give a TOML file")
    if not stat.S_ISREG(st.st_mode):
        fail(f"is not a regular file ({_file_kind(st.st_mode)}); give a TOML file")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        with open(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):  # replaced since the stat
                fail(f"is not a regular file ({_file_kind(os.fstat(fh.fileno()).st_mode)}); give a TOML file")
            bom = fh.read(len(UTF8_BOM)) == UTF8_BOM
            if not bom:
                fh.seek(0)
            doc = TomlDocument(tomllib.load(fh))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {echo(str(e))}", field=field) from None
    except RecursionError:  # tomllib recurses once per level of nested arrays or inline tables
        raise ConfigError(f"{path}: arrays or tables nested too deeply to read (hundreds of levels); no "
                          f"setting nests deeper than {MAX_NEST}", field=field) from None
    except UnicodeDecodeError as e:
        at = e.start + (len(UTF8_BOM) if bom else 0)
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {at}); TOML "
                          f"files are UTF-8", field=field) from None
    except OSError as e:
        fail(f"cannot be read: {e.strerror or e}")
    except ValueError as e:  # an integer of more digits than Python converts (sys.int_info's limit)
        raise ConfigError(f"{path}: a number too long to read ({echo(str(e))}); numbers are at most "
                          f"{sys.get_int_max_str_digits()} digits", field=field) from None
    doc.path = str(path)
    return doc


UTF8_BOM = b"\xef\xbb\xbf"


def _file_kind(mode: int) -> str:
    """What a non-regular file is, in words (for the message)."""
    for test, name in ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a file"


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


def load_gains(path: str | Path) -> dict:
    """A gains file (``jaxhybrid tune``'s DIR/gains.toml, or any TOML with only a [gains] table) as
    an override: {"gains": {...}}, a :class:`TomlDocument` that remembers the file, so that an error
    in a value names it as one in --config does (:func:`source`); the values are checked with the
    rest of the config."""
    d = load_toml(path, field="--gains", what="--gains file")
    other = [k for k in d if k != "gains"]
    if other or not isinstance(d.get("gains"), dict):
        raise ConfigError(f"{path}: a gains file holds one [gains] table and nothing else"
                          + (f" (found [{other[0]}])" if other else ""), field="--gains")
    check_names(source(d), "gains", d["gains"], SCHEMA["gains"])
    out = TomlDocument({"gains": d["gains"]})
    out.path = d.path
    return out


def source(ov) -> str:
    """'FILE: ' for an override read from a file (a path or a :class:`TomlDocument`), else ''."""
    if isinstance(ov, (str, Path)):
        return f"{ov}: "
    return f"{ov.path}: " if isinstance(ov, TomlDocument) and ov.path else ""


def resolve(*overrides: dict | str | Path | None, other_sections: tuple = ()) -> dict:
    """Defaults, then each override (a dict or a TOML path) in order, then validation. An error
    in a value names the file that set it."""
    cfg, origin = defaults(), {}
    for ov in overrides:
        if ov is None:
            continue
        where = source(ov)
        if isinstance(ov, (str, Path)):
            ov = load_toml(ov)
        cfg = merge(cfg, ov, where, other_sections)
        origin.update({f"{sec}.{k}": where for sec, body in ov.items() for k in body})
    try:
        return validate(cfg)
    except ConfigError as e:
        where = origin.get(e.field, "")
        if where and not str(e).startswith(where):
            raise ConfigError(where + str(e), field=e.field) from None
        raise


def plain(v):
    """``v`` as the plain Python that TOML holds: numpy scalars and arrays as float, int, bool
    and (nested) lists, tuples as lists, tables as dicts without their None entries (an unset
    setting, e.g. task.points, is left out: the reader's default is None)."""
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items() if x is not None}
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def to_toml(doc: dict) -> str:
    """A document of tables (a resolved config, a run folder's snapshot: {section: {key: value}},
    a nested table written as [section.name]) as TOML, by tomli-w; floats are written as
    ``repr``, so ``tomllib.loads(to_toml(doc))`` gives the same numbers back."""
    return tomli_w.dumps(plain(doc))


def describe(schema: dict | None = None) -> str:
    """Every setting of ``schema`` (section -> fields; default: the experiment's) with its default
    and allowed range (for ``jaxhybrid config`` and the docs)."""
    lines = []
    for sec, fields in (SCHEMA if schema is None else schema).items():
        lines.append(f"[{sec}]")
        for k, f in fields.items():
            lines.append(f"  {k} = {f.default!r}  # {f.doc}; {f.range_text()}")
    return "\n".join(lines)
