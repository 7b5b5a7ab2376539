"""Jitted entry points: one draw or a vmapped batch of draws, with per-draw metrics."""
from __future__ import annotations

import functools

import jax

from . import closed_loop, devices, metrics


@functools.partial(jax.jit, static_argnums=0)
def simulate(config: closed_loop.LoopConfig, params: closed_loop.Params, draw: closed_loop.Draw):
    """One rollout: (metrics.Summary, closed_loop.Record time series)."""
    final, rec = closed_loop.rollout(config, params, draw)
    summ = metrics.summarize(final.acc, final.ctrl.ode, rec.t, rec.a_hat, rec.k_hat_s)
    return summ, rec


@functools.partial(jax.jit, static_argnums=0)
def _simulate_vmapped(config, params, draws):
    return jax.vmap(lambda d: simulate.__wrapped__(config, params, d))(draws)


def simulate_batch(config: closed_loop.LoopConfig, params: closed_loop.Params, draws: closed_loop.Draw):
    """vmap of :func:`simulate` over a batch of draws (leading axis on every Draw leaf),
    sharded over all JAX devices (see :func:`jaxhybrid.devices.use_cpu_cores`)."""
    batch = jax.tree_util.tree_leaves(draws)[0].shape[0]
    draws, padded = devices.shard_batch(draws, batch)
    out = _simulate_vmapped(config, params, draws)
    if padded != batch:
        out = jax.tree_util.tree_map(lambda x: x[:batch], out)
    return out
