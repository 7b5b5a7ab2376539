"""Jitted entry points: one draw or a vmapped batch of draws, with per-draw metrics."""
from __future__ import annotations

import functools

from typing import NamedTuple

import jax
import jax.numpy as jnp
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


class Series(NamedTuple):
    """Error magnitudes sampled every ``stride`` records: a sweep's envelope data."""

    xi_m: jax.Array         # |xi|, tangential position error in the true surface frame [m]
    force_err_N: jax.Array  # |f_n - f_d| [N]
    eqv: jax.Array          # |e_qv|


def rollout_metrics(config: closed_loop.LoopConfig, params: closed_loop.Params, draw: closed_loop.Draw,
                    stride: int):
    """One rollout that keeps no time series beyond what the metrics need: returns
    (metrics.Summary, Series every ``stride`` records).

    The steps are those of ``rollout``; the metrics accumulate inside the scan, the estimates
    are probed at the record rate (the settle times need their history) and the controller's
    full field is evaluated only at the Series instants. Memory per draw: ~16 bytes x records.
    """
    loop = loop_module(config)
    period = closed_loop.record_period(config, params, draw, loop.step, loop.probe)

    def sample(state):
        rec = loop.record(config, params, draw, state)
        norm = lambda x: jnp.sqrt(jnp.sum(x * x))
        return Series(norm(rec.xi), jnp.abs(rec.f_n - params.settings.f_d), norm(rec.e_q[1:]))

    def sample_period(state, _, n=stride):
        series = sample(state)
        state, probes = jax.lax.scan(period, state, None, length=n)
        return state, (series, (probes.t, probes.a_hat, probes.k_hat_s))

    n_full, rem = divmod(config.n_records, stride)
    state, (series, est) = jax.lax.scan(sample_period, loop.init(config, params, draw), None, length=n_full)
    est = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), est)
    if rem:  # the last, shorter sample period
        state, (s_last, e_last) = sample_period(state, None, n=rem)
        cat = lambda a, b: jnp.concatenate([a, b[None] if b.ndim < a.ndim else b])
        series = jax.tree_util.tree_map(cat, series, s_last)
        est = jax.tree_util.tree_map(cat, est, e_last)
    t, a_hat, k_hat = est
    summ = metrics.summarize(state.acc, kinematic_ode(state.ctrl), t, a_hat, k_hat,
                             draw.truth.a_k, draw.truth.contact.k_s)
    return summ, series
