"""The realistic loop's timing (issue 31): a controller sampled every control period, its
command held between samples (zero-order hold) and applied a whole number of periods late.

``Timing`` is per draw (drawable like any uncertainty, :mod:`jaxhybrid.sweep.uncertainty`);
the delay line's length is static (``LoopConfig.max_delay``). The line holds the commands of
the last ``max_delay + 1`` samples, newest first: the one applied over the period from sample
j is the one computed at sample j - d. Before the first d commands arrive the actuators hold
the first one (the line starts filled with it).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Timing(NamedTuple):
    """The control period and the actuation delay of one draw (floats, as drawn)."""

    period: jax.Array  # () control period [s]; rounded to a whole number of plant steps, at least one
    delay: jax.Array   # () actuation delay [control periods]; rounded to a whole number in [0, max_delay]


def steps_per_period(period, dt):
    """Plant steps per control period: round(period / dt), at least 1 (numpy or jax)."""
    xp = jnp if isinstance(period, jax.Array) else np
    return xp.maximum(xp.round(xp.asarray(period) / dt), 1)


def whole_delay(delay, max_delay: int):
    """The delay in whole control periods: round(delay), clipped to [0, max_delay] (numpy or jax)."""
    xp = jnp if isinstance(delay, jax.Array) else np
    return xp.clip(xp.round(xp.asarray(delay)), 0, max_delay)


def schedule(timing: Timing, dt: float, max_delay: int, k):
    """(whether step k is a sample, the period's steps N, the delay d) of a draw: int32 N and d."""
    every = steps_per_period(timing.period, dt).astype(jnp.int32)
    d = whole_delay(timing.delay, max_delay).astype(jnp.int32)
    return k % every == 0, every, d


def push(line, command, first):
    """The delay line after a sample that computed ``command``: newest first; at the first
    sample (``first``) every slot holds it."""
    shifted = jnp.concatenate([command[None], line[:-1]], axis=0)
    return jnp.where(first, jnp.broadcast_to(command, line.shape), shifted)


def applied(line, d):
    """The command the actuators hold: the one computed d samples ago."""
    return jax.lax.dynamic_index_in_dim(line, d, axis=0, keepdims=False)
