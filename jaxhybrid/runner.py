"""Jitted entry points: one draw or a vmapped batch of draws, with per-draw metrics."""
from __future__ import annotations

import functools

import jax
import numpy as np

from . import cascade_loop, closed_loop, devices, metrics


def loop_module(config: closed_loop.LoopConfig):
    """The loop that composes this config's plant: the kinematic scheme or the cascade."""
    return closed_loop if config.plant == "kinematic" else cascade_loop


def kinematic_ode(ctrl_state):
    """The kinematic controller's ODE state (a_hat_k, phi_hat, ...) of either loop."""
    return ctrl_state.kin.ode if hasattr(ctrl_state, "kin") else ctrl_state.ode


def check_draws(config: closed_loop.LoopConfig, draws: closed_loop.Draw):
    """Static switches must match the draws: sensor noise is compiled in or out."""
    if not config.sensor_noise and np.any(np.asarray(draws.truth.noise_std) > 0):
        raise ValueError("a draw has truth.noise_std > 0 but LoopConfig.sensor_noise is False: "
                         "the noise would be silently ignored; build the LoopConfig with sensor_noise=True")


def simulate(config: closed_loop.LoopConfig, params: closed_loop.Params, draw: closed_loop.Draw):
    """One rollout: (metrics.Summary, closed_loop.Record time series)."""
    check_draws(config, draw)
    return _simulate(config, params, draw)


@functools.partial(jax.jit, static_argnums=0)
def _simulate(config, params, draw):
    final, rec = loop_module(config).rollout(config, params, draw)
    summ = metrics.summarize(final.acc, kinematic_ode(final.ctrl), rec.t, rec.a_hat, rec.k_hat_s,
                             draw.truth.a_k, draw.truth.contact.k_s)
    return summ, rec


@functools.partial(jax.jit, static_argnums=0)
def _simulate_vmapped(config, params, draws):
    return jax.vmap(lambda d: _simulate.__wrapped__(config, params, d))(draws)


def simulate_batch(config: closed_loop.LoopConfig, params: closed_loop.Params, draws: closed_loop.Draw):
    """vmap of :func:`simulate` over a batch of draws (leading axis on every Draw leaf),
    sharded over all JAX devices (see :func:`jaxhybrid.devices.use_cpu_cores`)."""
    check_draws(config, draws)
    batch = jax.tree_util.tree_leaves(draws)[0].shape[0]
    draws, padded = devices.shard_batch(draws, batch)
    out = _simulate_vmapped(config, params, draws)
    if padded != batch:
        out = jax.tree_util.tree_map(lambda x: x[:batch], out)
    return out
