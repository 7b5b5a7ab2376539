"""Fixed-step integrators over pytree states (SPEC §7).

``field(X, t) -> (X_dot, aux)``; every integrator returns the new state and the
aux of the first evaluation (the signals at the start of the step).
"""
from __future__ import annotations

import jax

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
