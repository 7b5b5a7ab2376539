"""The controller interface (issue 37): a control law as two pure functions over what the
controller may see, and the baselines a reviewer expects, each an implementation of it.

A kinematic-level law (joint-rate command, the plant of eq. 5, or the desired joint rates of
the dynamic cascade's Slotine–Li loop, §5) is a :class:`Law`:

* ``init(meas, known) -> state``: its own continuous state (a pytree of float arrays, ``()``
  for none) from the first measurement;
* ``step(gains, state, meas, known) -> (state_dot, u)``: the state's time derivative and the
  joint-rate command u (n,) [rad/s]; the loop integrates the state together with the plant
  (RK4, Euler, or at the control period of the realistic loop), so a law is written in
  continuous time, like the paper's;
* ``gains``: its default gains, a dict of numbers or lists (``[gains.<name>]`` of a config
  overrides them; the tuner tunes them in log space, so they are positive).

``meas`` is the :class:`~jaxhybrid.robot.measurement.Measurement` (measured joint angles, tool
pose and force: never the truth); ``known`` is :class:`Known`, what the controller knows besides:
the task's references, the nominal constraint frame, the contact switch of SPEC §3 and the
nominal Jacobian (the kinematics at a_hat_k(0); a baseline does not adapt). :func:`joint_rates`
resolves a Cartesian twist with the configured inverse kinematics (eq. 29).

The loop reads the signals it reports (e_p, e_q, f_n, J_hat, ...) for every law the same way
(:meth:`Law.rates`), so the metrics of two laws are comparable. The paper's law stays the one of
:mod:`jaxhybrid.control.controller` (``ControllerOptions.law = None``): the same program as
before the interface, bit for bit.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from ..errors import ConfigError, did_you_mean
from ..robot import kinematics
from ..robot.linalg import dot, mtv, mv
from ..robot.measurement import Measurement
from . import controller, ik, pose

LEVELS = ("kinematic", "torque")  # a joint-rate command u [rad/s], or a joint torque tau [N m] (dynamic plants)


class Known(NamedTuple):
    """What a law may read besides the measurement at time t (all from measured signals, the task
    and the controller's nominal model; SI units, base frame b)."""

    t: jax.Array           # () time [s]
    in_contact: jax.Array  # () bool: the contact switch of SPEC §3 (measured f_n > contact_threshold, latched)
    p_d: jax.Array         # (3,) desired tool position (the task, §6) [m]
    p_d_dot: jax.Array     # (3,) its velocity [m/s]
    f_d: jax.Array         # () desired normal force [N]
    f_d_dot: jax.Array     # () its rate [N/s]
    R_bs: jax.Array        # (3, 3) the nominal constraint frame [t1, t2, n_in] (the approach frame before contact)
    omega_s: jax.Array     # (3,) its body rate [rad/s]
    R_d: jax.Array         # (3, 3) desired tool attitude (R_bs R_se after contact, R_be(0) before)
    p_dot: jax.Array       # (3,) filtered measured tool velocity [m/s]
    f_n: jax.Array         # () measured normal force along n_in = R_bs[:, 2] [N] (> 0 pressing)
    J: jax.Array           # (6, n) nominal geometric Jacobian at the measured theta (a_k = a_hat_k(0))
    damping: jax.Array     # () the IK's damping (controller.ik = "dls"; 0: the inverse)
    posture: jax.Array     # (n,) the null-space posture term k_0 (theta_rest - theta) of a redundant arm (0 for n = 6)
    settings: controller.ControllerSettings  # the controller's numeric settings (contact_threshold, tau_v, ...)
    gravity: Any = None    # (n,) a torque-level law's nominal gravity torque G(theta) [N m] (None: kinematic level)


@dataclasses.dataclass(frozen=True, eq=False)
class Law:
    """A control law (see the module docstring). Compared and hashed by identity: it is part of
    the static program (``ControllerOptions.law``)."""

    name: str
    init: Callable[[Measurement, Known], Any]
    step: Callable[[Any, Any, Measurement, Known], tuple]
    gains: dict
    level: str = "kinematic"
    doc: str = ""

    def init_state(self, options, settings, state: controller.ControllerState, meas0: Measurement):
        """controller.init for this law: the common state with the law's own in ``ode.law``."""
        return state._replace(ode=state.ode._replace(law=self.init(meas0, known(options, settings, state, meas0,
                                                                                 jnp.zeros((), meas0.p.dtype)))))

    def rates(self, options, gains, settings, state: controller.ControllerState, meas: Measurement, t,
              joint_rate=None):
        """controller.rates for this law: (ControllerODE rates, ControlOutput). The estimates
        a_hat_k, phi_hat and the force reference f_m hold (a baseline does not adapt); the
        velocity filter and estimator (a)'s filter run as for the paper's law; the outputs are
        the loop's reading of the command, the same for every law: v_h = J_p u, v_o = R_be^T J_o u,
        v_f = n_in . v_h, e_p = p_d - p, e_q of R_be against R_d, eps_f = f_n - f_d."""
        del joint_rate  # Unused: a baseline has no regressor.
        if self.level != "kinematic":
            raise ValueError(f"law {self.name!r} is a {self.level}-level law: it runs on a dynamic plant only")
        k, s = _known(options, settings, state, meas, t)
        law_dot, u = self.step(gains.law, state.ode.law, meas, k)
        return outputs(state, meas, k, s, u, law_dot)


def outputs(state: controller.ControllerState, meas: Measurement, k: Known, s: controller.Signals, u, law_dot):
    """(ControllerODE rates, ControlOutput) of a law (not the paper's) whose joint rates are u: the
    estimates and f_m hold, the filters run, the law's state moves at law_dot; the outputs are the
    loop's reading of u, the same for every law (:meth:`Law.rates`)."""
    ode = state.ode
    zeros = lambda x: jnp.zeros_like(x)
    d_ode = ode._replace(a_hat=zeros(ode.a_hat), phi_hat=zeros(ode.phi_hat), f_m=zeros(ode.f_m), z_v=s.p_dot,
                         n_f=s.n_f_dot, n_r=s.n_r_dot, law=law_dot)
    v_h = mv(k.J[:3], u)
    out = controller.ControlOutput(u=u, v_h=v_h, v_o=mtv(meas.R_be, mv(k.J[3:], u)), v_f=dot(k.R_bs[:, 2], v_h),
                                   e_p=k.p_d - meas.p, e_q=pose.orientation_error(meas.R_be, k.R_d), p_d=k.p_d,
                                   R_bs=k.R_bs, f_n=k.f_n, eps_f=k.f_n - k.f_d, J_hat=k.J, f_d=k.f_d)
    return d_ode, out


def known(options, settings, state: controller.ControllerState, meas: Measurement, t) -> Known:
    """:class:`Known` at (state, meas, t), by the paper's law's own signals (controller.signals)."""
    return _known(options, settings, state, meas, t)[0]


def _known(options, settings, state, meas, t):
    """(:class:`Known`, the controller.Signals it came from) at (state, meas, t)."""
    dtype = meas.p.dtype
    s = controller.signals(options, settings, state, meas, t)
    J = kinematics.jacobian(kinematics.chain(options.robot, meas.theta), state.ode.a_hat, dtype)
    damping = settings.dls_damping if options.ik == "dls" else jnp.zeros((), dtype)
    posture = (jnp.zeros_like(meas.theta) if options.robot.n == 6
               else settings.null_gain * (settings.theta_rest - meas.theta))
    k = Known(t=jnp.asarray(t, dtype), in_contact=state.in_contact, p_d=s.p_d, p_d_dot=s.p_d_dot,
              f_d=jnp.asarray(s.f_d, dtype), f_d_dot=jnp.asarray(s.f_d_dot, dtype), R_bs=s.R_bs, omega_s=s.omega_s,
              R_d=controller.desired_attitude(state, s.R_bs), p_dot=s.p_dot, f_n=s.f_n, J=J, damping=damping,
              posture=posture, settings=settings)
    return k, s


def joint_rates(known: Known, v, omega):
    """Eq. (29) for any law: the joint rates u (n,) of the tool twist (v [m/s], omega [rad/s], in b)
    through the nominal Jacobian, with the configured inverse (exact, or damped least squares) and
    for n > 6 the minimum-norm solution plus the null-space posture term."""
    v_k = jnp.concatenate([v, omega])
    if known.J.shape[1] == 6:
        return ik.joint_velocity(known.J, v_k, known.damping)
    return ik.redundant_joint_velocity(known.J, v_k, known.damping, known.posture)


def hybrid_twist(known: Known, meas: Measurement, K_p, K_o, v_n):
    """The twist of a hybrid force/position law in the nominal constraint frame (Raibert & Craig's
    selection S_p = diag(1, 1, 0), S_f = diag(0, 0, 1)): in the tangent plane the position law (9),
    v_p = p_d_dot + K_p (p_d - p); along n_in the law's normal velocity v_n; the attitude by (10),
    omega = R_be (R_be^T omega_d + K_o e_qv), omega_d = R_bs omega_s. Returns (v, omega) in b."""
    v_p, _ = pose.position_law(K_p, known.p_d, known.p_d_dot, meas.p)
    a = mtv(known.R_bs, v_p)
    v = mv(known.R_bs, jnp.stack([a[0], a[1], jnp.asarray(v_n, a.dtype)]))
    v_o, _ = pose.orientation_law(K_o, meas.R_be, known.R_d, mv(known.R_bs, known.omega_s))
    return v, mv(meas.R_be, v_o)


# -- the baselines --------------------------------------------------------------------------------

def _admittance_init(meas, known):
    del known  # Unused: the virtual velocity starts at rest.
    return {"v_n": jnp.zeros((), meas.p.dtype)}


def _admittance_step(gains, state, meas, known):
    """Admittance control along n_in: M v_n_dot + D v_n = f_d - f_n; position control in the
    tangent plane and attitude control as the paper's (9), (10); nominal kinematics."""
    v_n = state["v_n"]
    v, omega = hybrid_twist(known, meas, gains["K_p"], gains["K_o"], v_n)
    return {"v_n": (known.f_d - known.f_n - gains["D"] * v_n) / gains["M"]}, joint_rates(known, v, omega)


ADMITTANCE = Law(
    "admittance", _admittance_init, _admittance_step, {"K_p": 20.0, "K_o": 10.0, "M": 5.0, "D": 400.0},
    doc="admittance control (Hogan 1985; the ROS 2 admittance_controller's mass-damper along the force "
        "axis, its stiffness 0 there): M v_n_dot + D v_n = f_d - f_n, v_n the commanded normal velocity; "
        "position control (9) in the tangent plane, attitude (10); M [kg], D [N s/m], K_p, K_o [1/s]")


def _pi_init(meas, known):
    del known  # Unused: the integral starts at 0.
    return {"z": jnp.zeros((), meas.p.dtype)}


PI_FADE = 0.1  # the PI law's integral runs fully once f_n >= PI_FADE f_d (faded in from f_n = 0)


def _pi_step(gains, state, meas, known):
    """Explicit PI force control with a position loop (hybrid force/position): v_n = K_fp (f_d - f_n)
    + K_fi z, z_dot = w (f_d - f_n) with w = clip(f_n / (0.1 f_d), 0, 1): no integration in free
    space (no wind-up over the approach or a lost contact), the full integral once the tool presses
    with a tenth of f_d. The fade is continuous in the state, where a switch would make z jump by
    ~f_d per unit shift of the contact instant, a jump the tuner's pathwise gradient does not see."""
    err = known.f_d - known.f_n
    w = jnp.clip(known.f_n / (PI_FADE * known.f_d), 0.0, 1.0)
    v, omega = hybrid_twist(known, meas, gains["K_p"], gains["K_o"], gains["K_fp"] * err + gains["K_fi"] * state["z"])
    return {"z": w * err}, joint_rates(known, v, omega)


PI_FORCE = Law(
    "pi_force", _pi_init, _pi_step, {"K_p": 20.0, "K_o": 10.0, "K_fp": 2e-3, "K_fi": 0.03},
    doc="explicit PI force control in a hybrid force/position law (Raibert & Craig 1981): v_n = K_fp "
        "(f_d - f_n) + K_fi int w (f_d - f_n) dt, w = clip(f_n / (0.1 f_d), 0, 1) (no integration in free space), "
        "position control (9) in the tangent plane, attitude (10); K_fp [m/(N s)], K_fi [m/(N s^2)], K_p, K_o [1/s]")

def _impedance_init(meas, known):
    del meas, known  # Unused: the law keeps no state.
    return ()


def _impedance_step(gains, state, meas, known):
    """Cartesian impedance control with a force feed-forward, at the torque level: the wrench
    F = R_bs [K_t e_1 + D_t e_1', K_t e_2 + D_t e_2', f_d - D_n v_n] (e = R_bs^T (p_d - p) in the
    nominal frame, e' its rate from the measured joint rates through the nominal Jacobian, v_n the
    tool's normal velocity), the moment M = K_r R_be e_qv + D_r (omega_d - omega), and
    tau = J^T (F, M) + G_hat(theta), the nominal gravity torque."""
    del state  # Unused: no state.
    J, R = known.J, known.R_bs
    v, w = mv(J[:3], meas.theta_dot), mv(J[3:], meas.theta_dot)
    e, e_dot = mtv(R, known.p_d - meas.p), mtv(R, known.p_d_dot - v)
    f_s = jnp.stack([gains["K_t"] * e[0] + gains["D_t"] * e_dot[0], gains["K_t"] * e[1] + gains["D_t"] * e_dot[1],
                     known.f_d - gains["D_n"] * dot(R[:, 2], v)])
    e_q = pose.orientation_error(meas.R_be, known.R_d)
    m = gains["K_r"] * mv(meas.R_be, e_q[1:]) + gains["D_r"] * (mv(R, known.omega_s) - w)
    return (), mtv(J, jnp.concatenate([mv(R, f_s), m])) + known.gravity


IMPEDANCE = Law(
    "impedance", _impedance_init, _impedance_step, {"K_t": 2000.0, "D_t": 150.0, "D_n": 400.0, "K_r": 30.0,
                                                    "D_r": 3.0},
    level="torque",
    doc="Cartesian impedance control with a force feed-forward (Hogan 1985), torque level, dynamic plants only: "
        "tau = J^T (F, M) + G_hat, F a spring-damper K_t, D_t in the tangent plane and f_d - D_n v_n along n_in, "
        "M = K_r R_be e_qv + D_r (omega_d - omega); nominal kinematics and gravity; K_t [N/m], D_t, D_n [N s/m], "
        "K_r [N m], D_r [N m s/rad]")

BASELINES = {law.name: law for law in (ADMITTANCE, PI_FORCE, IMPEDANCE)}


# -- names and files ------------------------------------------------------------------------------

PAPER_LAWS = ("paper", "classical")  # the paper's own law (control.controller): eqs. (30)-(32), or (19)-(20)
NAMES = (*PAPER_LAWS, *BASELINES)
_FIELD = "controller.law"
_LOADED: dict = {}  # (path, mtime, size, function) -> Law: one object per file version, so one program


def is_file_spec(spec: str) -> bool:
    """Whether ``controller.law`` names a user's law in a file: ``FILE.py:FUNCTION``."""
    path, _, fn = spec.rpartition(":")
    return path.endswith(".py") and fn.isidentifier()


def of(spec: str) -> Law | None:
    """The law ``controller.law`` names: None for the paper's (``paper``, ``classical``: the
    controller of control.controller), a baseline by name, or a user's law from its file
    (:func:`load`). An unknown name is a ConfigError naming the allowed ones."""
    if spec in PAPER_LAWS:
        return None
    if spec in BASELINES:
        return BASELINES[spec]
    if is_file_spec(spec):
        return load(spec)
    raise ConfigError(f"{_FIELD} = {spec!r}: unknown law" + did_you_mean(spec, NAMES, "{!r}")
                      + f"; allowed: {', '.join(NAMES)}, or FILE.py:FUNCTION (a function returning a jaxhybrid.Law)",
                      field=_FIELD)


def load(spec: str) -> Law:
    """The :class:`Law` that ``FUNCTION()`` of the Python file ``FILE.py`` returns (``spec`` =
    ``"FILE.py:FUNCTION"``; a relative FILE is read from the working folder). Loaded once per
    version of the file (its path, modification time and size). Every failure is one
    ConfigError naming the file and the function: no file, an error on import, no such function,
    an error in it, or not a Law of the documented form (:func:`check_form`)."""
    import os
    from pathlib import Path
    path_text, _, fn = spec.rpartition(":")
    path = Path(path_text).expanduser()
    where = f"{_FIELD} = {spec!r}: "
    if not path.is_file():
        folder = "" if path.is_absolute() else f" (relative paths are read from the working folder {os.getcwd()})"
        raise ConfigError(f"{where}no file {path_text}{folder}", field=_FIELD)
    st = path.resolve().stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size, fn)
    if key not in _LOADED:
        _LOADED[key] = _load_file(path.resolve(), fn, where)
    return _LOADED[key]


def _load_file(path, fn: str, where: str) -> Law:
    import hashlib
    import importlib.util
    name = "jaxhybrid_user_law_" + hashlib.sha256(str(path).encode()).hexdigest()[:12]
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    try:
        module_spec.loader.exec_module(module)
    except Exception as e:  # noqa: BLE001 -- any error of the user's file is reported, in one line
        raise ConfigError(f"{where}{path.name} raised {type(e).__name__} on import: {e}", field=_FIELD) from None
    make = getattr(module, fn, None)
    if not callable(make):
        found = sorted(k for k, v in vars(module).items() if callable(v) and getattr(v, "__module__", None) == name)
        raise ConfigError(f"{where}{path.name} has no function {fn}" + did_you_mean(fn, found)
                          + f" (its functions: {', '.join(found) or 'none'})", field=_FIELD)
    try:
        law = make()
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"{where}{path.name}:{fn}() raised {type(e).__name__}: {e}", field=_FIELD) from None
    check_form(law, f"{where}{path.name}:{fn}()")
    return law


def check_form(law, where: str) -> None:
    """A law's form, before anything runs: a :class:`Law` with a name (an identifier that is not
    a built-in law's), a known level, callable init and step, and gains a dict of names to
    finite numbers or lists of them."""
    import numpy as np
    if not isinstance(law, Law):
        raise ConfigError(f"{where} returned {type(law).__name__}; must return a jaxhybrid.Law(name, init, step, "
                          f"gains)", field=_FIELD)
    if not isinstance(law.name, str) or not law.name.isidentifier() or law.name in NAMES:
        raise ConfigError(f"{where}: Law.name = {law.name!r}: must be an identifier (its gains are the table "
                          f"[gains.<name>]) other than a built-in law's ({', '.join(NAMES)})", field=_FIELD)
    if law.level not in LEVELS:
        raise ConfigError(f"{where}: Law.level = {law.level!r}; allowed: {', '.join(LEVELS)}", field=_FIELD)
    for part in ("init", "step"):
        if not callable(getattr(law, part)):
            raise ConfigError(f"{where}: Law.{part} is not a function", field=_FIELD)
    if not isinstance(law.gains, dict):
        raise ConfigError(f"{where}: Law.gains = {type(law.gains).__name__}; must be a dict of gain names to "
                          f"numbers or lists of numbers", field=_FIELD)
    for k, v in law.gains.items():
        try:
            arr = np.asarray(v, float)
        except (TypeError, ValueError):
            arr = None
        if not isinstance(k, str) or not k.isidentifier() or arr is None or not np.all(np.isfinite(arr)) \
                or not np.all(arr > 0):
            raise ConfigError(f"{where}: Law.gains[{k!r}] = {v!r}: must be a positive finite number or a list "
                              f"of them under an identifier (the tuner scales gains in log space)", field=_FIELD)
