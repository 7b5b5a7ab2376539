"""Fixed-step integrators over pytree states (SPEC §7).

``field(X, t) -> (X_dot, aux)``; every integrator returns the new state and the
aux of the first evaluation (the signals at the start of the step).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

INTEGRATORS = ("rk4", "euler", "sampled")


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def euler(field, X, t, dt):
    k1, aux = field(X, t)
    return _axpy(dt, k1, X), aux


def rk4(field, X, t, dt):
    k1, aux = field(X, t)
    k2, _ = field(_axpy(0.5 * dt, k1, X), t + 0.5 * dt)
    k3, _ = field(_axpy(0.5 * dt, k2, X), t + 0.5 * dt)
    k4, _ = field(_axpy(dt, k3, X), t + dt)
    incr = jax.tree_util.tree_map(lambda a, b, c, d: (a + 2 * b + 2 * c + d) / 6, k1, k2, k3, k4)
    return _axpy(dt, incr, X), aux


def rk4_rolled(field, X, t, dt):
    """:func:`rk4` with its four stages as a ``lax.scan``: the field is traced once instead of
    four times, so the program, and above all its gradient, compiles ~2x faster (measured for
    the tuner's gradient: 70 s against 125 s). Same arithmetic up to the order of the sum."""
    dtype = jax.tree_util.tree_leaves(X)[0].dtype

    def stage(carry, c):
        incr, k = carry
        k_new, aux = field(_axpy(c[0] * dt, k, X), t + c[0] * dt)
        return (_axpy(c[1], k_new, incr), k_new), aux

    zero = jax.tree_util.tree_map(jnp.zeros_like, X)
    coef = jnp.array([[0.0, 1 / 6], [0.5, 2 / 6], [0.5, 2 / 6], [1.0, 1 / 6]], dtype)
    (incr, _), aux = jax.lax.scan(stage, (zero, zero), coef)
    return _axpy(dt, incr, X), jax.tree_util.tree_map(lambda x: x[0], aux)
