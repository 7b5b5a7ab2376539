"""The behaviour of a user's law from a file (``controller.law = "FILE.py:FUNCTION"``), checked
once at validation, before any compilation, on the config's own first state: its ``init`` and
``step`` run, return what :mod:`jaxhybrid.control.law` documents (u of shape (n,), a state
derivative shaped as the state, float arrays, finite at t = 0), and are pure under ``jax.jit``
(no output written while they trace; two traces give the same program, so no Python state, a
counter or a random draw, is baked into it). Each failure is one ConfigError naming the file and
the function."""
from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp
import numpy as np

from ...control import law as control_law
from ...errors import ConfigError
from ...loop import rollout, scenario

_FIELD = "controller.law"


def check_behaviour(cfg: dict, law: control_law.Law) -> None:
    """Run the checks of the module docstring for the resolved ``cfg`` whose law is ``law``."""
    spec = cfg["controller"]["law"]
    where = f"{_FIELD} = {spec!r}: "
    lc, params, draw = scenario.build(cfg)
    loop = rollout.select(lc)
    try:
        with _quiet(where + "init"):
            state = loop.init(lc, params, draw)
    except ConfigError:
        raise
    except Exception as e:  # noqa: BLE001 -- the user's error, in one line
        raise ConfigError(f"{where}init raised {type(e).__name__}: {e}", field=_FIELD) from None
    ctrl = state.ctrl if hasattr(state.ctrl, "ode") else state.ctrl.kin
    law_state = ctrl.ode.law
    _float_tree(law_state, where + "init returned a state")
    meas, _ = loop_plant_reading(lc, params, draw, state)
    t0 = jnp.zeros((), meas.p.dtype)
    if law.level == "torque":  # with the nominal gravity torque, as the cascade gives it
        from ...control import cascade as control_cascade
        from ...loop import cascade as loop_cascade
        known = control_cascade.known_with_gravity(loop_cascade.options(lc), params.settings, params.dsettings,
                                                   state.ctrl, meas, t0)[0]
    else:
        known = control_law.known(lc.controller, params.settings, ctrl, meas, t0)
    args = (params.gains.law, law_state, meas, known)
    try:
        with _quiet(where + "step"):
            first = law.step(*args)
            traces = [jax.make_jaxpr(lambda *a: law.step(*a))(*args) for _ in range(2)]  # a new function: traced anew
    except ConfigError:
        raise
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"{where}step raised {type(e).__name__}: {e}", field=_FIELD) from None
    if not (isinstance(first, tuple) and len(first) == 2):
        raise ConfigError(f"{where}step returned {type(first).__name__}; must return (state_dot, u)", field=_FIELD)
    state_dot, u = first
    n = lc.robot.n
    if np.shape(u) != (n,) or not jnp.issubdtype(jnp.result_type(u), jnp.floating):
        what = "the joint torques [N m]" if law.level == "torque" else "the joint rates [rad/s]"
        raise ConfigError(f"{where}step's u has shape {np.shape(u)} and dtype {jnp.result_type(u)}; must be a float "
                          f"array of shape ({n},), {what}", field=_FIELD)
    if jax.tree_util.tree_structure(state_dot) != jax.tree_util.tree_structure(law_state) or any(
            np.shape(a) != np.shape(b) for a, b in zip(jax.tree_util.tree_leaves(state_dot),
                                                       jax.tree_util.tree_leaves(law_state))):
        raise ConfigError(f"{where}step's state_dot {_shapes(state_dot)} is not shaped as the state "
                          f"{_shapes(law_state)} that init returned", field=_FIELD)
    _float_tree(state_dot, where + "step returned a state_dot")
    if not all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves((u, state_dot))):
        raise ConfigError(f"{where}step returns non-finite values at t = 0 (u = {np.asarray(u).tolist()})",
                          field=_FIELD)
    a, b = traces
    if str(a) != str(b) or len(a.consts) != len(b.consts) or any(
            not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a.consts, b.consts)):
        raise ConfigError(f"{where}step is not pure: two traces of it differ (it reads Python state that changes "
                          f"between calls, a counter or a random draw; under jax.jit it would run once, at the "
                          f"trace, not every step)", field=_FIELD)


def loop_plant_reading(lc, params, draw, state):
    """(measurement, contact) at the state's plant, as the loop's step reads it."""
    from ...loop import cascade, kinematic
    if lc.plant == "kinematic":
        return kinematic.plant(lc).observe(draw.truth, state.plant)
    return cascade.plant(lc).observe(draw.truth, state.plant)


@contextlib.contextmanager
def _quiet(what: str):
    """Run the user's function with stdout and stderr captured: any output is a Python side effect."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        yield
    if out.getvalue():
        text = out.getvalue().strip().splitlines()
        raise ConfigError(f"{what} writes output ({text[0][:60]!r} ...): a Python side effect, which under jax.jit "
                          f"runs once at the trace, not every step (jax.debug.print prints at run time)",
                          field=_FIELD)


def _float_tree(tree, what: str) -> None:
    for x in jax.tree_util.tree_leaves(tree):
        if not jnp.issubdtype(jnp.result_type(x), jnp.floating):
            raise ConfigError(f"{what} with a leaf of dtype {jnp.result_type(x)}; its leaves must be float arrays "
                              f"(the loop integrates them)", field=_FIELD)


def _shapes(tree) -> str:
    return str(jax.tree_util.tree_map(lambda x: tuple(np.shape(x)), tree))
