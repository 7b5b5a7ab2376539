"""The one rollout driver of both loops, and the jitted entry points (one draw, or a vmapped,
sharded batch of draws) with per-draw metrics.

Everything scans :func:`record_period` (observe, then ``record_every`` steps) over the horizon;
the variants differ only in what they keep: the full :class:`~jaxhybrid.loop.base.Record` (:func:`rollout`), the
metrics and a sparse error series (:func:`rollout_metrics`, the sweep), or the final
accumulators with the scan checkpointed for reverse mode (:func:`rollout_final`, the tuner).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import custom_vjp_primal_tree_values
from jax.extend.core import Literal

from . import cascade, devices, integrators, kinematic, metrics, realistic
from .base import Draw, Loop, LoopConfig, Params, period_guard

LOOPS = {"kinematic": kinematic.LOOP, "chain": cascade.LOOP, "mjx": cascade.LOOP}


def select(config: LoopConfig) -> Loop:
    """The loop that composes this config's plant: the kinematic scheme (its realistic loop with
    ``config.realistic``, loop.realistic) or the cascade (§5)."""
    if config.plant == "kinematic" and config.realistic:
        return realistic.LOOP
    return LOOPS[config.plant]


def record_period(config: LoopConfig, params: Params, draw: Draw, observe: str = "record"):
    """The scan body of one record period: observe (the loop's ``record`` or ``probe``, both
    with sigma_min), fold sigma_min(J_hat) into the metrics, then ``record_every`` steps, then
    the non-finite guard (:func:`jaxhybrid.loop.base.period_guard`, where the step has none)."""
    loop = select(config)

    def period(state, _):
        start, obs = observed(config, params, draw, state, observe)
        state = jax.lax.fori_loop(0, config.record_every, lambda i, s: loop.step(config, params, draw, s), start)
        return period_guard(config, loop.guarded, start, state), obs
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
    step's residuals, :func:`kept_bytes`); 1: one loop state kept per record period, the period
    recomputed in the backward pass; k > 1: one kept per segment of k periods, the segment
    recomputed (memory ~ n/k + k periods' residuals). The values do not depend on ``segment``.

    A loop with its own step adjoint (``Loop.own_adjoint``) runs the reverse mode of
    :func:`_adjoint_rollout`: per step its input state and RK4 slopes, per period its probe's
    linearization. Otherwise the scans carry the loop state packed (:func:`packed`) and every step is
    checkpointed, so the backward pass stores one packed state per step and each step's adjoint
    is one straight program (docs/performance.md: with linalg.parts, 2-3.8x faster than the
    unpacked scan)."""
    loop, n = select(config), config.n_records
    state = loop.init(config, params, draw)
    if loop.own_adjoint(config):
        return _adjoint_rollout(config, segment, params, draw, state)
    x, body, unpack = _final_scan(config, params, draw, state, checkpointed=segment > 0)
    if segment <= 1:
        return unpack(jax.lax.scan(body, x, None, length=n)[0])
    return unpack(checkpointed_segments(lambda x, m: jax.lax.scan(body, x, None, length=m)[0], x, n, segment))


def checkpointed_segments(periods: Callable, x, n: int, segment: int):
    """``periods(x, n)`` run as ``n // segment`` checkpointed segments of ``segment`` periods
    and a remainder of ``n % segment`` (JAX's reverse mode: one carry kept per segment, each
    segment recomputed in the backward pass). ``periods(x, m)``: the carry after m periods."""
    outer, rem = divmod(n, segment)
    seg = jax.checkpoint(lambda x, _: (periods(x, segment), None))
    x = jax.lax.scan(seg, x, None, length=outer)[0]
    return periods(x, rem) if rem else x


def segments_forward(periods: Callable, x, n: int, segment: int):
    """The forward pass of a written-out reverse mode over ``n`` periods kept per segment of
    ``segment`` periods: (the carry after n periods, (each whole segment's input carry, the
    remainder's input carry)). ``periods(x, m)``: the carry after m periods."""
    outer, rem = divmod(n, segment)
    x, starts = jax.lax.scan(lambda x, _: (periods(x, segment), x), x, None, length=outer)
    last = x
    return (periods(x, rem) if rem else x), (starts, last)


def segments_backward(residuals: Callable, reverse: Callable, carry, saved, n: int, segment: int):
    """The backward pass of :func:`segments_forward`: the remainder, then each segment from the
    last to the first, its residuals recomputed from its saved input. ``residuals(x, m)``: (the
    carry after m periods, their residuals); ``reverse(carry, residuals)``: the cotangent carry
    before those periods from the one after them."""
    starts, last = saved
    outer, rem = divmod(n, segment)
    if rem:
        carry = reverse(carry, residuals(last, rem)[1])
    return jax.lax.scan(lambda c, x: (reverse(c, residuals(x, segment)[1]), None), carry, starts, reverse=True)[0]


def _final_scan(config: LoopConfig, params: Params, draw: Draw, state, checkpointed: bool):
    """(carry, period body, unpack) of :func:`rollout_final`'s scan from the initial ``state``
    for a loop without a step adjoint of its own: the body probes, then runs ``record_every``
    checkpointed steps; ``checkpointed``: the body is a ``jax.checkpoint``."""
    loop = select(config)
    pack, unpack = packed(state)
    step = jax.checkpoint(lambda x: pack(loop.step(config, params, draw, unpack(x))))

    def period(x, _):
        start = observed(config, params, draw, unpack(x), "probe")[0]
        x = jax.lax.fori_loop(0, config.record_every, lambda i, x: step(x), pack(start))
        return pack(period_guard(config, loop.guarded, start, unpack(x))), None
    return pack(state), (jax.checkpoint(period) if checkpointed else period), unpack


def _dataflow(closed, flagged) -> list[bool]:
    """Which outputs of a traced function (``jax.make_jaxpr``) depend on its inputs flagged in
    ``flagged`` (a bool per input leaf): an equation's outputs depend on its inputs, an input
    passed straight through only on itself."""
    dep = {v for v, f in zip(closed.jaxpr.invars, flagged, strict=True) if f}
    for eqn in closed.jaxpr.eqns:
        if any(not isinstance(v, Literal) and v in dep for v in eqn.invars):
            dep.update(eqn.outvars)
    return [not isinstance(v, Literal) and v in dep for v in closed.jaxpr.outvars]


def perturbed_state(config: LoopConfig, params: Params, draw: Draw, state, params_flags, state_flags):
    """The loop state's leaves that the flagged leaves of params and state reach over the rollout
    (a bool per leaf): the fixpoint of the dataflow of one step and one probe (:func:`_dataflow`).
    The others (the measured p(0), the nominal surface, ...) hold no derivative, and the backward
    pass of :func:`_adjoint_rollout` carries no cotangent for them."""
    loop = select(config)
    shapes = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)),
                                    (params, draw, state))
    n_d = len(jax.tree_util.tree_leaves(draw))
    traced = [jax.make_jaxpr(lambda p, d, s: loop.step_with_slopes(config, p, d, s)[0])(*shapes),
              jax.make_jaxpr(lambda p, d, s: observed(config, p, d, s, "probe")[0])(*shapes)]
    flags = list(state_flags)
    while True:
        reached = [_dataflow(c, list(params_flags) + [False] * n_d + flags) for c in traced]
        new = [f or a or b for f, a, b in zip(flags, *reached, strict=True)]
        if new == flags:
            return flags
        flags = new


@functools.partial(jax.tree_util.register_static)
@dataclasses.dataclass(frozen=True)
class _Flags:
    """Which leaves of params and of the loop state are differentiated (a residual with no array)."""

    params: tuple
    state: tuple


class _Adjoint(NamedTuple):
    """The pieces of :func:`_adjoint_rollout` for one (config, params, draw), over packed states."""

    periods: Callable      # (x, m) -> x after m record periods
    residuals: Callable    # (x, m) -> (x after m periods, their residuals)
    reverse: Callable      # ((ct_x, params_bar), residuals) -> (ct_x, params_bar) before those periods
    pack: Callable
    unpack: Callable
    ct: tuple              # (flat, unflat) of the state's cotangents (:func:`integrators.cotangent_leaves`)
    ct_params: tuple       # (flat, unflat) of the params' cotangents


def _adjoint(config: LoopConfig, params: Params, draw: Draw, state, flags: _Flags | None = None) -> _Adjoint:
    loop = select(config)
    pack, unpack = packed(state)
    ct_pack, ct_unpack = integrators.cotangent_leaves(state, None if flags is None else flags.state)
    p_pack, p_unpack = integrators.cotangent_leaves(params, None if flags is None else flags.params)
    observe = lambda p, s: observed(config, p, draw, s, "probe")[0]
    trees = None if flags is None else tuple(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(t), f)
                                             for t, f in ((params, flags.params), (state, flags.state)))
    step = lambda x: (lambda s, K: (pack(s), K))(*loop.step_with_slopes(config, params, draw, unpack(x)))

    def period(x, _):
        return jax.lax.fori_loop(0, config.record_every, lambda i, x: step(x)[0],
                                 pack(observe(params, unpack(x)))), None

    def period_residuals(x, _):
        def one(y, _):
            y_new, K = step(y)
            return y_new, (y, K)
        s, observe_back = integrators.flagged_vjp(observe, (params, unpack(x)), trees)
        x_new, (xs, Ks) = jax.lax.scan(one, pack(s), None, length=config.record_every)
        return x_new, (observe_back, xs, Ks)

    def period_reverse(carry, res):
        observe_back, xs, Ks = res

        def one(c, r):
            ct_x, p_bar = c
            p_step, s_bar = loop.step_vjp(config, params, draw, unpack(r[0]), r[1], ct_unpack(ct_x), trees)
            return (ct_pack(s_bar), _add(p_bar, p_pack(p_step))), None
        (ct_x, p_bar), _ = jax.lax.scan(one, carry, (xs, Ks), reverse=True)
        p_obs, s_bar = observe_back(ct_unpack(ct_x))
        return (ct_pack(s_bar), _add(p_bar, p_pack(p_obs))), None

    return _Adjoint(periods=lambda x, m: jax.lax.scan(period, x, None, length=m)[0],
                    residuals=lambda x, m: jax.lax.scan(period_residuals, x, None, length=m),
                    reverse=lambda carry, res: jax.lax.scan(period_reverse, carry, res, reverse=True)[0],
                    pack=pack, unpack=unpack, ct=(ct_pack, ct_unpack), ct_params=(p_pack, p_unpack))


def _batched_as(tree, ref):
    """tree, its values unchanged, made to depend on the float scalar ``ref`` (plus
    :func:`integrators.zeros_as`): under ``vmap`` with ref batched every leaf is, so the scans
    that carry it batch their bodies in one pass (the rollout's scans nest three deep, and each
    extra pass of an outer body re-batches the inner ones)."""
    z = integrators.zeros_as(ref)
    same = lambda x: x | (z != 0) if jnp.result_type(x) == jnp.bool_ else x + z.astype(jnp.result_type(x))
    return jax.tree_util.tree_map(same, tree)


def _first_float(tree):
    """A float scalar of tree (a batched one under ``vmap`` where tree is: :func:`_batched_as`)."""
    return next(x for x in jax.tree_util.tree_leaves(tree)
                if jnp.issubdtype(jnp.result_type(x), jnp.inexact)).ravel()[0]


def _add(a, b):
    return [x + y for x, y in zip(a, b, strict=True)]


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _adjoint_rollout(config: LoopConfig, segment: int, params: Params, draw: Draw, state):
    """The final state after ``config.n_records`` record periods from ``state``, for a loop with
    its own step adjoint (``Loop.step_with_slopes``, ``Loop.step_vjp``), with the whole rollout's
    reverse mode written out (issue 15): the forward pass keeps, per step, its packed input state
    and RK4 slopes, and per period its probe's linearization (``segment`` = 0), or only every
    ``segment``-th period's input state, each segment's residuals recomputed in the backward pass;
    the backward pass runs the steps' VJPs and the periods' probe VJPs in reverse, carrying the
    cotangents of the perturbed leaves only (:func:`perturbed_state`). JAX neither linearizes nor
    transposes a scan of the rollout, nor re-batches their bodies under ``vmap``; the draw is not
    differentiated."""
    adj = _adjoint(config, params, draw, state)
    return adj.unpack(adj.periods(_batched_as(adj.pack(state), _first_float(draw)), config.n_records))


def _adjoint_rollout_fwd(config, segment, params, draw, state):
    perturbed = lambda t: tuple(x.perturbed for x in jax.tree_util.tree_leaves(t))
    p_flags, s_flags = perturbed(params), perturbed(state)
    params, draw, state = custom_vjp_primal_tree_values((params, draw, state))
    flags = _Flags(p_flags, tuple(perturbed_state(config, params, draw, state, p_flags, s_flags)))
    adj, n = _adjoint(config, params, draw, state, flags), config.n_records
    x = _batched_as(adj.pack(state), _first_float(draw))
    if segment <= 0:
        x, res = adj.residuals(x, n)
        return adj.unpack(x), (params, draw, state, flags, res)
    x, saved = segments_forward(adj.periods, x, n, segment)
    return adj.unpack(x), (params, draw, state, flags, saved)


def _adjoint_rollout_bwd(config, segment, res, ct):
    params, draw, state, flags, saved = res
    adj, n = _adjoint(config, params, draw, state, flags), config.n_records
    (ct_pack, ct_unpack), (p_pack, p_unpack) = adj.ct, adj.ct_params
    carry = _batched_as((ct_pack(ct), p_pack(jax.tree_util.tree_map(jnp.zeros_like, params))), _first_float(saved))
    if segment <= 0:
        carry = adj.reverse(carry, saved)
    else:
        carry = segments_backward(adj.residuals, adj.reverse, carry, saved, n, segment)
    ct_x, p_bar = carry
    return p_unpack(p_bar), None, ct_unpack(ct_x)


_adjoint_rollout.defvjp(_adjoint_rollout_fwd, _adjoint_rollout_bwd, symbolic_zeros=True)


def kept_bytes(config: LoopConfig, params: Params, draw: Draw) -> int:
    """Bytes the backward pass of :func:`rollout_final` with ``segment`` = 0 keeps for one draw:
    the residuals of the record periods (shapes only, ``jax.eval_shape``: nothing runs). For a
    loop without its own step adjoint, one period's VJP residuals times the periods, counting the
    loop-invariant ones (the draw, the gains) in every period: an upper bound."""
    if select(config).own_adjoint(config):
        def residuals(params, draw):
            state = select(config).init(config, params, draw)
            adj = _adjoint(config, params, draw, state)
            return adj.residuals(adj.pack(state), config.n_records)[1]
        return _nbytes(jax.eval_shape(residuals, params, draw))

    def residuals(params, draw):
        state = select(config).init(config, params, draw)
        period = lambda p, x: _final_scan(config, p, draw, state, False)[1](x, None)[0]
        return jax.vjp(period, params, _final_scan(config, params, draw, state, False)[0])[1]
    return _nbytes(jax.eval_shape(residuals, params, draw)) * config.n_records


def _nbytes(tree) -> int:
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree))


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
    return metrics.summarize(config, final.acc, select(config).estimates(final), t, a_hat, k_hat_s,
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
