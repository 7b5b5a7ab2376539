"""Spring contact along the surface normal with smoothed Coulomb friction (SPEC §3, eq. 21)."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..robot.linalg import dot
from ..surface import Surface, inward_normal, penetration


class ContactTruth(NamedTuple):
    surface: Surface    # TRUE surface
    k_s: jax.Array      # stiffness [N/m]
    mu: jax.Array       # Coulomb friction coefficient
    v_eps: jax.Array    # friction smoothing speed [m/s]


class ContactState(NamedTuple):
    f: jax.Array      # (3,) force the tool exerts on the surface [N]
    f_n: jax.Array    # () normal force k_s max(d, 0) [N]
    n_in: jax.Array   # (3,) true inward normal
    depth: jax.Array  # () penetration d [m]


def contact_force(c: ContactTruth, p, p_dot) -> ContactState:
    """f = f_n n_in + mu f_n v_t / sqrt(|v_t|^2 + v_eps^2).

    Friction on the tool opposes its sliding velocity v_t (SPEC's -mu f_n v_t/|v_t|);
    by reaction, the force the tool exerts on the surface (what the sensor reads)
    carries it with the opposite sign. The smoothing keeps f differentiable at v_t = 0.
    """
    n = inward_normal(c.surface, p)
    d = penetration(c.surface, p)
    f_n = c.k_s * jnp.maximum(d, 0.0)
    v_t = p_dot - dot(p_dot, n) * n
    slip = v_t / jnp.sqrt(dot(v_t, v_t) + c.v_eps * c.v_eps)
    return ContactState(f_n * n + c.mu * f_n * slip, f_n, n, d)


def sensor_noise(key, std, k, dtype):
    """Force-sensor noise of step k: i.i.d. normal per axis, from fold_in(key, k), so a draw's
    noise does not depend on the batch it runs in."""
    return std * jax.random.normal(jax.random.fold_in(key, k), (3,), dtype)


def no_contact(dtype) -> ContactState:
    """Zero force, no surface (a plant stepped without contact, e.g. the plant-only benchmark)."""
    z3, z = jnp.zeros(3, dtype), jnp.zeros((), dtype)
    return ContactState(z3, z, z3, z)


class SensorTruth(NamedTuple):
    """The force sensor's own errors beyond its noise (the realistic loop, loop.realistic)."""

    bias: jax.Array  # (3,) constant offset in the sensor's (the tool's) frame e [N]: f + R_be bias
    tau: jax.Array   # () time constant of its first-order low-pass filter [s] (0: none)


def filter_gain(tau, dt):
    """alpha of the sensor's low-pass filter y_k = alpha x_k + (1 - alpha) y_(k-1) sampled at dt:
    the exact zero-order-hold discretisation of tau y' = x - y, alpha = 1 - exp(-dt / tau); 1
    (no filter: y_k = x_k exactly) at tau = 0."""
    safe = jnp.where(tau > 0, tau, 1.0)
    return jnp.where(tau > 0, -jnp.expm1(-dt / safe), 1.0)


def sensor_reading(sensor: SensorTruth, f, R_be, y_prev, alpha):
    """The force sensor's output at a step: the force f (with its noise) plus the bias, turned
    with the tool (R_be bias), through the low-pass filter from its last output y_prev."""
    x = f + R_be @ sensor.bias
    return alpha * x + (1.0 - alpha) * y_prev
