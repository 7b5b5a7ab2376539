"""The task references of paper §6: the Lissajous p_d(t) and the desired force f_d."""
from __future__ import annotations

import jax.numpy as jnp


def lissajous(p0, t, radius, omega):
    """p_d(t) = p(0) + [0, r cos(2 w t), r sin(w t)] and its time derivative."""
    z = jnp.zeros_like(t)
    p_d = p0 + jnp.stack([z, radius * jnp.cos(2 * omega * t), radius * jnp.sin(omega * t)])
    p_d_dot = jnp.stack([z, -2 * omega * radius * jnp.sin(2 * omega * t),
                         omega * radius * jnp.cos(omega * t)])
    return p_d, p_d_dot
