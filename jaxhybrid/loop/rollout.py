"""The one rollout driver of both loops, and the jitted entry points (one draw, or a vmapped,
sharded batch of draws) with per-draw metrics.

Everything scans :func:`record_period` (observe, then ``record_every`` steps) over the horizon;
the variants differ only in what they keep: the full :class:`~jaxhybrid.loop.base.Record` (:func:`rollout`), the
metrics and a sparse error series (:func:`rollout_metrics`, the sweep), or the final
accumulators with the scan checkpointed for reverse mode (:func:`rollout_final`, the tuner).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import cascade, devices, kinematic, metrics
from .base import Draw, Loop, LoopConfig, Params

LOOPS = {"kinematic": kinematic.LOOP, "chain": cascade.LOOP, "mjx": cascade.LOOP}


def select(config: LoopConfig) -> Loop:
    """The loop that composes this config's plant: the kinematic scheme or the cascade (§5)."""
    return LOOPS[config.plant]


def record_period(config: LoopConfig, params: Params, draw: Draw, observe: str = "record"):
    """The scan body of one record period: observe (the loop's ``record`` or ``probe``, both
    with sigma_min), fold sigma_min(J_hat) into the metrics, then ``record_every`` steps."""
    loop = select(config)

    def period(state, _):
        state, obs = observed(config, params, draw, state, observe)
        state = jax.lax.fori_loop(0, config.record_every, lambda i, s: loop.step(config, params, draw, s), state)
        return state, obs
    return period


def observed(config: LoopConfig, params: Params, draw: Draw, state, observe: str = "record"):
    """(state with sigma_min(J_hat) folded into its metrics, the observation): a period's start."""
    obs = getattr(select(config), observe)(config, params, draw, state)
    return state._replace(acc=metrics.observe_sigma(config, state.acc, obs.sigma_min, obs.t)), obs


def rollout(config: LoopConfig, params: Params, draw: Draw):
    """Run the whole horizon: returns (final loop state, Record time series)."""
    return jax.lax.scan(record_period(config, params, draw), select(config).init(config, params, draw), None,
                        length=config.n_records)


def packed(like):
    """(pack, unpack) of a pytree shaped as ``like``: its leaves as ONE flat array per dtype, and
    back (exact: a concatenate and a split).

    The tuner's scans carry the packed loop state (issue 15). Reverse mode on XLA:CPU pays per
    leaf of a scan's carry and residuals (JAX issue 40150: one stacked buffer, one
    dynamic-update-slice kernel per leaf and step), and the loop state has ~40 leaves, the
    controller's step hundreds of intermediates. ``jax.flatten_util.ravel_pytree`` would cast the
    int step counter and status bits to the float dtype; this keeps each dtype whole."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    info = [(jnp.result_type(x), jnp.shape(x)) for x in leaves]
    dtypes = sorted({d for d, _ in info}, key=str)

    def pack(tree):
        flat = jax.tree_util.tree_leaves(tree)
        return tuple(jnp.concatenate([jnp.ravel(x) for x, (d, _) in zip(flat, info) if d == dt])
                     for dt in dtypes)

    def unpack(arrays):
        pieces = {}
        for dt, a in zip(dtypes, arrays):
            sizes = [int(np.prod(shape)) for d, shape in info if d == dt]
            pieces[dt] = iter(jnp.split(a, np.cumsum(sizes)[:-1].tolist()))
        return jax.tree_util.tree_unflatten(treedef, [next(pieces[d]).reshape(shape) for d, shape in info])
    return pack, unpack


def rollout_final(config: LoopConfig, params: Params, draw: Draw, segment: int = 1):
    """The final loop state after the whole horizon, nothing else kept (the tuner's forward
    pass). ``segment`` = 0: no checkpoint of the record periods (the backward pass keeps every
    step's residuals, :func:`kept_bytes`); 1: each record period checkpointed
    (``jax.checkpoint``); k > 1: segments of k checkpointed periods, each segment checkpointed too
    (memory ~ n/k + k states, one more recompute).

    A loop with its own step adjoint (``Loop.own_adjoint``) keeps per step its input and its RK4
    slopes, and at ``segment`` = 0 runs the plain scan. Otherwise the scans carry the loop state
    packed (:func:`packed`) and every step without an adjoint of its own is checkpointed, so the
    backward pass stores one packed state per step and each step's adjoint is one straight
    program (docs/performance.md: with linalg.parts, 2-3.8x faster than the unpacked scan). The
    values do not depend on ``segment``."""
    state, n = select(config).init(config, params, draw), config.n_records
    x, body, unpack = _final_scan(config, params, draw, state, checkpointed=segment > 0)
    if segment <= 1:
        return unpack(jax.lax.scan(body, x, None, length=n)[0])
    outer, rem = divmod(n, segment)
    seg = jax.checkpoint(lambda x, _: (jax.lax.scan(body, x, None, length=segment)[0], None))
    x = jax.lax.scan(seg, x, None, length=outer)[0]
    if rem:
        x = jax.lax.scan(body, x, None, length=rem)[0]
    return unpack(x)


def _final_scan(config: LoopConfig, params: Params, draw: Draw, state, checkpointed: bool):
    """(carry, period body, unpack) of :func:`rollout_final`'s scan from the initial ``state``:
    the body probes, then runs ``record_every`` steps; ``checkpointed``: the body is a
    ``jax.checkpoint``."""
    loop = select(config)
    if loop.own_adjoint(config) and not checkpointed:
        period = record_period(config, params, draw, "probe")
        return state, lambda s, _: (period(s, None)[0], None), lambda s: s
    pack, unpack = packed(state)
    step = lambda x: pack(loop.step(config, params, draw, unpack(x)))
    if not loop.own_adjoint(config):
        step = jax.checkpoint(step)

    def period(x, _):
        x = pack(observed(config, params, draw, unpack(x), "probe")[0])
        return jax.lax.fori_loop(0, config.record_every, lambda i, x: step(x), x), None
    return pack(state), (jax.checkpoint(period) if checkpointed else period), unpack


def kept_bytes(config: LoopConfig, params: Params, draw: Draw) -> int:
    """Bytes the backward pass of :func:`rollout_final` with ``segment`` = 0 keeps for one draw:
    the residuals of one record period's VJP (shapes only, ``jax.eval_shape``: nothing runs)
    times the periods. Loop-invariant residuals (the draw, the gains) are counted in every period,
    so this is an upper bound."""
    def residuals(params, draw):
        state = select(config).init(config, params, draw)
        period = lambda p, x: _final_scan(config, p, draw, state, False)[1](x, None)[0]
        return jax.vjp(period, params, _final_scan(config, params, draw, state, False)[0])[1]
    residuals = jax.eval_shape(residuals, params, draw)
    per_period = sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(residuals))
    return per_period * config.n_records


class Series(NamedTuple):
    """Error magnitudes sampled every ``stride`` records: a sweep's envelope data."""

    xi_m: jax.Array         # |xi|, tangential position error in the true surface frame [m]
    force_err_N: jax.Array  # |f_n - f_d| [N]
    eqv: jax.Array          # |e_qv|


def rollout_metrics(config: LoopConfig, params: Params, draw: Draw, stride: int):
    """One rollout that keeps no time series beyond what the metrics need: returns
    (metrics.Summary, Series every ``stride`` records).

    The steps are those of :func:`rollout`; the metrics accumulate inside the scan, the estimates
    are probed at the record rate (the settle times need their history) and the controller's
    full field is evaluated only at the Series instants. Memory per draw: ~16 bytes x records.
    """
    loop = select(config)
    period = record_period(config, params, draw, "probe")

    def sample(state):
        rec = loop.record(config, params, draw, state)
        norm = lambda x: jnp.sqrt(jnp.sum(x * x))
        return Series(norm(rec.xi), jnp.abs(rec.f_n - rec.f_d), norm(rec.e_q[1:]))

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
    return summarize(config, draw, state, t, a_hat, k_hat), series


def summarize(config: LoopConfig, draw: Draw, final, t, a_hat, k_hat_s) -> metrics.Summary:
    """The SPEC §6 summary of a finished rollout from its final state and estimate history."""
    return metrics.summarize(final.acc, select(config).estimates(final), t, a_hat, k_hat_s,
                             draw.truth.a_k, draw.truth.contact.k_s)


def check_draws(config: LoopConfig, draws: Draw):
    """Static switches must match the draws: sensor noise is compiled in or out."""
    if not config.sensor_noise and np.any(np.asarray(draws.truth.noise_std) > 0):
        raise ValueError("a draw has truth.noise_std > 0 but LoopConfig.sensor_noise is False: "
                         "the noise would be silently ignored; build the LoopConfig with sensor_noise=True")


def simulate(config: LoopConfig, params: Params, draw: Draw):
    """One rollout: (metrics.Summary, Record time series)."""
    check_draws(config, draw)
    return _simulate(config, params, draw)


@functools.partial(jax.jit, static_argnums=0)
def _simulate(config, params, draw):
    final, rec = rollout(config, params, draw)
    return summarize(config, draw, final, rec.t, rec.a_hat, rec.k_hat_s), rec


@functools.partial(jax.jit, static_argnums=0)
def _simulate_vmapped(config, params, draws):
    return jax.vmap(lambda d: _simulate.__wrapped__(config, params, d))(draws)


def simulate_batch(config: LoopConfig, params: Params, draws: Draw):
    """vmap of :func:`simulate` over a batch of draws (leading axis on every Draw leaf),
    sharded over all JAX devices (see :func:`jaxhybrid.loop.devices.use_cpu_cores`)."""
    check_draws(config, draws)
    batch = jax.tree_util.tree_leaves(draws)[0].shape[0]
    draws, padded = devices.shard_batch(draws, batch)
    out = _simulate_vmapped(config, params, draws)
    if padded != batch:
        out = jax.tree_util.tree_map(lambda x: x[:batch], out)
    return out
