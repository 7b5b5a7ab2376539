"""The tuning objective (issue 5): a cost J per draw, its gradient through the whole rollout,
and its aggregate over a batch of draws (mean or CVaR_alpha).

J = (1/T) [ w_xi int|xi|^2 + w_f int(f_n - f_d)^2 + w_q int|e_qv|^2 + w_u int|u|^2
            + w_sep int_contact max(0, -d)^2 + w_sing int max(0, 1 - sigma_min(J_hat)/sigma_margin)^2 ]

over [cost_start, T], from the integrals the loop accumulates (``metrics.CostIntegrals``), so
the sweep reports the same J per draw that the tuner minimises. The separation term is the
smooth penalty of lost contact: the force error is flat (f_d) once the tool has left the
surface, the separation still has a slope back. The singular term is zero unless J_hat nears
a singularity, with the derivative u^T dJ_hat v of sigma_min.

Gradients are per draw (``vmap`` of ``value_and_grad``), and the aggregate's gradient is
sum_i (dA/dJ_i) grad J_i: a draw whose gradient is not finite is dropped from the batch and
counted, instead of poisoning it. Memory: ``segment`` picks what the backward pass keeps,
every step's input (0) or one loop state per record period or segment of periods, with the
steps inside recomputed (:func:`jaxhybrid.loop.rollout.rollout_final`); the tuner picks it per
call by ``tune.gradient_memory_gb`` (:func:`jaxhybrid.tune.optimizer.gradient_segment`).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from ..loop.base import Draw, LoopConfig, Params
from ..loop.metrics import CostIntegrals
from ..loop.rollout import kept_bytes, rollout_final
from ..sweep.block import make_draw
from . import gain_space

AGGREGATES = ("mean", "cvar")


class CostWeights(NamedTuple):
    """w of each term of J (traced: changing them does not recompile)."""

    xi: float          # [1/m^2]
    force: float       # [1/N^2]
    eqv: float         # [-]
    effort: float      # [s^2/rad^2]
    separation: float  # [1/m^2]
    singular: float    # [-]


def draw_cost(w: CostWeights, c: CostIntegrals, duration):
    """J of one draw (or of arrays of draws: plain arithmetic, numpy or jax)."""
    return (w.xi * c.xi2 + w.force * c.force_err2 + w.eqv * c.eqv2 + w.effort * c.effort2
            + w.separation * c.separation2 + w.singular * c.singular) / duration


def rollout_cost(config: LoopConfig, params: Params, draw: Draw, segment: int = 1):
    """The loop's final accumulators (their ``cost`` integrals and status flags) after the
    whole horizon, with nothing else kept: the forward pass of the objective (the scan
    checkpointed per ``segment``: :func:`jaxhybrid.loop.rollout.rollout_final`)."""
    return rollout_final(config, params, draw, segment).acc


def draw_loss(config, segment, space, weights, theta, base_params, basis, numbers, key):
    """(J, status flags) of one draw at gains theta (jaxhybrid.tune.gain_space)."""
    params = gain_space.from_unconstrained(space, theta, base_params)
    acc = rollout_cost(config, params, make_draw(config, basis, numbers, key), segment)
    return draw_cost(weights, acc.cost, config.horizon), acc.flags


def kept_bytes_per_draw(config, base_params, basis, numbers, key) -> int:
    """Memory the gradient's backward pass keeps per draw without checkpoints (``segment`` = 0,
    :func:`jaxhybrid.loop.rollout.kept_bytes`), for one draw's ``numbers`` and ``key``."""
    return kept_bytes(config, base_params, jax.eval_shape(lambda n, k: make_draw(config, basis, n, k), numbers, key))


def _batch_value_and_grad(config, segment, space, weights, theta, base_params, basis, numbers, keys):
    vg = jax.value_and_grad(draw_loss, argnums=4, has_aux=True)
    one = lambda n, k: vg(config, segment, space, weights, theta, base_params, basis, n, k)
    (J, flags), g = jax.vmap(one)(numbers, keys)
    return J, flags, g


def _batch_value(config, segment, space, weights, theta, base_params, basis, numbers, keys):
    one = lambda n, k: draw_loss(config, segment, space, weights, theta, base_params, basis, n, k)
    return jax.vmap(one)(numbers, keys)


def _population_value(config, segment, space, weights, thetas, base_params, basis, numbers, keys):
    """(J, flags), each (C, B): C candidates (a leading axis on every leaf of ``thetas``) times
    the same B draws (common random numbers: every candidate meets the same robots and noise)."""
    one = lambda theta: _batch_value(config, segment, space, weights, theta, base_params, basis, numbers, keys)
    return jax.vmap(one)(thetas)


# Per-draw J, flags and gradient for a batch of draws (leading axis on numbers and keys).
batch_value_and_grad = jax.jit(_batch_value_and_grad, static_argnums=(0, 1, 2))
batch_value = jax.jit(_batch_value, static_argnums=(0, 1, 2))
# Per-candidate, per-draw J and flags of C candidates x B draws in one program (CMA-ES's generations).
population_value = jax.jit(_population_value, static_argnums=(0, 1, 2))


def aggregate_weights(J: np.ndarray, kind: str, alpha: float) -> np.ndarray:
    """dA/dJ_i of the aggregate A = sum_i a_i J_i over the draws with finite J.

    "mean": a_i = 1/n. "cvar": CVaR_alpha, the mean of the worst (1 - alpha) fraction, with a
    fractional weight on the draw at the boundary (the sample form of Rockafellar & Uryasev:
    k = (1 - alpha) n draws counted, never fewer than one)."""
    J = np.asarray(J, float)
    ok = np.isfinite(J)
    a = np.zeros_like(J)
    n = int(ok.sum())
    if n == 0:
        return a
    if kind == "mean":
        a[ok] = 1.0 / n
        return a
    k = _tail(n, alpha)
    idx = np.flatnonzero(ok)
    order = idx[np.argsort(-J[idx], kind="stable")]
    full = int(np.floor(k))
    a[order[:full]] = 1.0 / k
    if full < n and k > full:
        a[order[full]] = (k - full) / k
    return a


def _tail(n: int, alpha: float) -> float:
    """k, the number of draws CVaR_alpha counts among n (fractional; never under one)."""
    return max((1.0 - alpha) * n, 1.0)


def weighted_draws(n: int, kind: str, alpha: float) -> int:
    """The most draws of a batch of n with a nonzero weight dA/dJ_i (:func:`aggregate_weights`):
    n for the mean, ceil(k) for CVaR_alpha (k = (1 - alpha) n; fewer finite draws, fewer)."""
    return n if kind == "mean" else min(n, int(np.ceil(_tail(n, alpha))))


def aggregate(J: np.ndarray, kind: str, alpha: float) -> float:
    """The mean or CVaR_alpha of J over the draws with finite J (NaN when there is none)."""
    J = np.asarray(J, float)
    if not np.any(np.isfinite(J)):
        return float("nan")
    a = aggregate_weights(J, kind, alpha)
    return float(np.sum(a[np.isfinite(J)] * J[np.isfinite(J)]))


class BatchGradient(NamedTuple):
    loss: float          # the aggregate over the usable draws
    J: np.ndarray        # (B,) per-draw cost
    flags: np.ndarray    # (B,) status bits
    grad: np.ndarray     # (P,) the aggregate's gradient in the flat theta (zeros if no draw is usable)
    dropped: int         # draws left out: non-finite J or gradient
    gradient_draws: int = 0  # draws whose gradient was computed (the tail only, for CVaR)


def combine(J, flags, G, kind: str, alpha: float) -> BatchGradient:
    """The aggregate and its gradient from per-draw J and gradients G (B, P), dropping the
    draws whose J or gradient is not finite."""
    J, G = np.asarray(J, float), np.asarray(G, float)
    usable = np.isfinite(J) & np.all(np.isfinite(G), axis=1)
    Ju = np.where(usable, J, np.nan)
    a = aggregate_weights(Ju, kind, alpha)
    grad = a[usable] @ G[usable] if usable.any() else np.zeros(G.shape[1])
    return BatchGradient(aggregate(Ju, kind, alpha), J, np.asarray(flags), grad, int((~usable).sum()))


def tail_gradient(J, flags, grads_of, capacity: int, kind: str, alpha: float, size: int) -> BatchGradient:
    """:func:`combine` with the per-draw gradients asked for only where they count: the draws
    whose weight dA/dJ_i is nonzero (for CVaR_alpha the worst ceil(k) draws, ~10 % of the batch
    at alpha = 0.9; the others' gradients are multiplied by zero). J and flags come from the
    forward pass of every draw.

    ``grads_of(rows)`` returns the (capacity, size) gradients of the draws ``rows``: always
    ``capacity`` of them (one compiled program), the rows beyond the weighted ones filled with
    the next-worst draws (then repeats). A weighted draw whose gradient is not finite is dropped,
    as :func:`combine` drops it, and the weights are taken again; a draw that then enters the
    tail uses its filler gradient, or gets one in a further call. So the result is
    :func:`combine`'s on the full gradients whenever no unweighted draw has a non-finite
    gradient, and such a draw (weight zero) is not dropped here. ``gradient_draws``: the draws
    whose gradient was computed."""
    J = np.asarray(J, float)
    n = len(J)
    G, have, done = np.zeros((n, size)), np.zeros(n, bool), {}
    finite = np.flatnonzero(np.isfinite(J))
    ranked = finite[np.argsort(-J[finite], kind="stable")]  # worst first: the fillers' order
    while True:
        usable = np.isfinite(J) & np.all(np.isfinite(G), axis=1)
        need = np.flatnonzero((aggregate_weights(np.where(usable, J, np.nan), kind, alpha) > 0) & ~have)
        if need.size == 0:
            break
        missing = [i for i in need if i not in done]
        for start in range(0, len(missing), capacity):
            rows = missing[start:start + capacity]
            fill = [i for i in ranked if i not in done and i not in rows][:capacity - len(rows)]
            rows = np.array(rows + fill + [rows[-1]] * (capacity - len(rows) - len(fill)))
            out = np.asarray(grads_of(rows), float)
            for i, g in zip(rows, out):
                done.setdefault(int(i), g)
        G[need] = [done[i] for i in need]
        have[need] = True
    return combine(J, flags, G, kind, alpha)._replace(gradient_draws=len(done))
