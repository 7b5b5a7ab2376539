"""Gradient-based gain tuning with optax over a distribution of uncertain robots (issue 5).

Each iteration runs the closed loop on a training batch of draws (the sweep's draws of the
training seed), takes the per-draw gradients of J through the whole rollout
(:mod:`jaxhybrid.tune.objective`), aggregates them (mean or CVaR_alpha), and applies one optax
step to the log-gains (:mod:`jaxhybrid.tune.gain_space`), then the box. :func:`train` runs the
iterations and reports each to a callback (the command writes the checkpoint, the history and
the progress line); it neither prints nor writes.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..loop import devices
from ..sweep.block import Plan, Sweep, batched, numbers_for, numbers_of, plan
from . import gain_space, objective

METHODS = ("gradient", "cmaes")
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "adabelief")
SCHEDULES = ("constant", "cosine", "exponential", "warmup_cosine")


def make_optimizer(s: dict):
    """(optax transformation, learning-rate schedule) of the [tune] settings ``s``."""
    import optax
    n, lr = s["iterations"], s["learning_rate"]
    if s["schedule"] == "constant":
        sched = optax.constant_schedule(lr)
    elif s["schedule"] == "cosine":
        sched = optax.cosine_decay_schedule(lr, n, alpha=s["final_lr_factor"])
    elif s["schedule"] == "exponential":
        sched = optax.exponential_decay(lr, transition_steps=n, decay_rate=max(s["final_lr_factor"], 1e-12))
    else:
        sched = optax.warmup_cosine_decay_schedule(0.0, lr, s["warmup_iterations"], n,
                                                   end_value=lr * s["final_lr_factor"])
    opt = {"adam": lambda: optax.adam(sched), "adamw": lambda: optax.adamw(sched),
           "sgd": lambda: optax.sgd(sched, momentum=s["momentum"] or None),
           "rmsprop": lambda: optax.rmsprop(sched), "adabelief": lambda: optax.adabelief(sched)}[s["optimizer"]]()
    parts = [optax.clip_by_global_norm(s["clip_norm"])] if s["clip_norm"] > 0 else []
    return optax.chain(*parts, opt), sched


class Extra(NamedTuple):
    """Training draws besides the sweep's (an adversarial round's: the worst points ``falsify``
    found): their drawn values {name: (m, *shape)} and noise keys (m, 2). A batch names row j by
    the index -1 - j (:func:`training_numbers`)."""

    values: dict
    keys: np.ndarray

    @property
    def count(self) -> int:
        return len(self.keys)


class Setup(NamedTuple):
    """What the tuning loop needs: the training sweep and its plan (the tuner's differentiable
    program), the space, the cost weights, the box, the [tune] settings, and the explicit draws
    every batch adds (:class:`Extra`; None: none)."""

    plan: Plan
    train: Sweep
    space: gain_space.GainSpace
    weights: objective.CostWeights
    lo: dict
    hi: dict
    settings: dict
    extra: Extra | None = None


def training_draws(settings: dict) -> int:
    """Draws the whole run trains on: one batch, or a fresh batch per iteration (resample)."""
    return (settings["iterations"] if settings["resample"] else 1) * settings["batch"]


# ----------------------------------------------------------------------------- adversarial rounds
# A run is ``adversarial_rounds + 1`` phases of ``iterations`` iterations each: phase 0 trains on
# the sweep's draws; before phase p >= 1 the caller adds the worst points it found with the gains
# of phase p - 1 (:func:`with_extra`), and the phase starts again from those gains with a fresh
# optimiser state, its schedule and training draws those of phase 0.

def total_iterations(settings: dict) -> int:
    return (settings["adversarial_rounds"] + 1) * settings["iterations"]


def phase_of(settings: dict, iteration: int) -> int:
    """The phase that iteration ``iteration`` (0-based; the total: the last phase's end) is in."""
    return min(iteration // settings["iterations"], settings["adversarial_rounds"])


def phase_bounds(settings: dict, phase: int) -> tuple[int, int]:
    """(first, end) iterations of ``phase`` (end exclusive)."""
    n = settings["iterations"]
    return phase * n, (phase + 1) * n


def phase_history(settings: dict, history: list, phase: int) -> list:
    """The history rows of ``phase``'s iterations."""
    first, end = phase_bounds(settings, phase)
    return history[first:end]


def with_extra(setup: Setup, values: dict, keys) -> Setup:
    """The setup whose every batch also holds the draws of ``values`` (every drawn field of the
    plan) with noise keys ``keys`` ((m, 2), or one (2,) for all)."""
    missing = [k for k in setup.plan.drawn if k not in values]
    if missing:
        raise ValueError(f"optimizer.with_extra: the extra draws lack the drawn settings {missing}")
    m = len(next(iter(values.values())))
    keys = np.asarray(keys, np.uint32)
    keys = np.tile(keys, (m, 1)) if keys.ndim == 1 else keys
    return setup._replace(extra=Extra({k: np.asarray(values[k], np.float64) for k in setup.plan.drawn}, keys))


def setup(train: Sweep, space: gain_space.GainSpace, settings: dict, weights: dict, lo: dict, hi: dict) -> Setup:
    sweep_plan = plan(train)
    sweep_plan = sweep_plan._replace(config=dataclasses.replace(sweep_plan.config, differentiable=True))
    as_dtype = lambda d: {k: jnp.asarray(v, sweep_plan.dtype) for k, v in d.items()}
    w = objective.CostWeights(**{k: jnp.asarray(v, sweep_plan.dtype) for k, v in weights.items()})
    return Setup(sweep_plan, train, space, w, as_dtype(lo), as_dtype(hi), settings)


_KEPT: dict = {}


def kept_bytes(setup: Setup) -> int:
    """Per draw, what the gradient's backward pass keeps without checkpoints
    (:func:`jaxhybrid.tune.objective.kept_bytes_per_draw`). Counted once per program (shapes
    only, ~1 s)."""
    plan = setup.plan
    key = (plan.config, jax.tree_util.tree_structure(plan.params),
           tuple((x.shape, str(x.dtype)) for x in jax.tree_util.tree_leaves(plan.params)))
    if key not in _KEPT:
        nums, keys, _ = numbers_for(setup.train, plan, np.arange(1))
        one = jax.tree_util.tree_map(lambda x: x[0], batched(plan, nums, 1))
        _KEPT[key] = objective.kept_bytes_per_draw(plan.config, plan.params, plan.basis, one, keys[0])
    return _KEPT[key]


def gradient_segment(setup: Setup, n: int) -> int:
    """The checkpointing of the gradient program for a call of n draws (the tuner's and the
    bench's one rule): none of the record periods (``segment`` 0: every step keeps its input, and
    an RK4 step with its own adjoint, ``Loop.own_adjoint``, its slopes) when the n draws' kept
    residuals fit in ``[tune] gradient_memory_gb``; else ``segment_records`` (docs/tuning.md,
    Memory)."""
    kept = kept_bytes(setup)
    if n * kept <= setup.settings["gradient_memory_gb"] * 2 ** 30:
        return 0
    return setup.settings["segment_records"]


def batch_indices(settings: dict, iteration: int) -> np.ndarray:
    """The sweep's draws of iteration ``iteration`` of a phase (0-based within it)."""
    b = settings["batch"]
    start = iteration * b if settings["resample"] else 0
    return np.arange(start, start + b)


def phase_indices(setup: Setup, iteration: int) -> np.ndarray:
    """The training batch of global iteration ``iteration``: the sweep's draws of its place in its
    phase, then every extra draw (-1, -2, ...)."""
    first, _ = phase_bounds(setup.settings, phase_of(setup.settings, iteration))
    own = batch_indices(setup.settings, iteration - first)
    m = 0 if setup.extra is None else setup.extra.count
    return np.concatenate([own, -1 - np.arange(m)])


def training_numbers(setup: Setup, indices) -> tuple:
    """(numbers, noise keys) of the training draws ``indices``: i >= 0 the training sweep's draw
    i, i < 0 row -1 - i of ``setup.extra``, in the given order."""
    plan, indices = setup.plan, np.asarray(indices, np.int64)
    own = indices >= 0
    if own.all():
        nums, keys, _ = numbers_for(setup.train, plan, indices)
        return nums, keys
    if setup.extra is None or np.any(-1 - indices[~own] >= setup.extra.count):
        raise ValueError(f"optimizer.training_numbers: no extra draw {indices[~own].tolist()}")
    rows = -1 - indices[~own]
    keys = np.zeros((len(indices), 2), np.uint32)
    keys[~own] = setup.extra.keys[rows]
    values = {k: np.zeros((len(indices),) + v.shape[1:]) for k, v in setup.extra.values.items()}
    for k, v in setup.extra.values.items():
        values[k][~own] = v[rows]
    if own.any():
        _, keys[own], drawn = numbers_for(setup.train, plan, indices[own])
        for k in values:
            values[k][own] = drawn[k]
    return numbers_of(plan, values), keys


def _batch(setup: Setup, indices):
    """The training draws ``indices`` as the batch programs take them (sharded over the devices):
    (numbers, keys, the padded batch size)."""
    plan, n = setup.plan, len(indices)
    nums, keys = training_numbers(setup, indices)
    (nums, keys), padded = devices.shard_batch((batched(plan, nums, n), keys), n)
    return nums, keys, padded


def batch_gradient(setup: Setup, theta: dict, indices) -> objective.BatchGradient:
    """J, flags and the aggregate's gradient (flat theta order) on the draws ``indices``.

    The mean takes every draw's gradient in one call. CVaR_alpha runs the forward pass of every
    draw (:func:`evaluate`), then the gradients of the draws in its tail only
    (:func:`jaxhybrid.tune.objective.tail_gradient`, in batches of
    :func:`~jaxhybrid.tune.objective.weighted_draws` rounded up to whole vector lanes,
    :func:`jaxhybrid.loop.devices.lane_batch`, filled with the next-worst draws): the same
    gradient, since the other draws' weights are zero, at ~1/8 of the gradients at alpha = 0.9
    (docs/tuning.md)."""
    s, n = setup.settings, len(indices)
    kind, alpha = s["aggregate"], s["cvar_alpha"]
    if kind == "mean":
        J, flags, G = _value_and_grads(setup, theta, indices)
        return objective.combine(J, flags, G, kind, alpha)._replace(gradient_draws=n)
    fwd = evaluate(setup, theta, indices)
    indices = np.asarray(indices)
    return objective.tail_gradient(fwd.J, fwd.flags, lambda rows: _value_and_grads(setup, theta, indices[rows])[2],
                                   devices.lane_batch(objective.weighted_draws(n, kind, alpha), n), kind, alpha,
                                   setup.space.size())


def _value_and_grads(setup: Setup, theta: dict, indices):
    """(J, flags, G): per-draw costs, status bits and flat gradients (B, P) of the draws ``indices``."""
    plan, n = setup.plan, len(indices)
    nums, keys, padded = _batch(setup, indices)
    J, flags, g = objective.batch_value_and_grad(plan.config, gradient_segment(setup, padded), setup.space,
                                                 setup.weights, theta, plan.params, plan.basis, nums, keys)
    G = np.concatenate([np.asarray(g[k], float).reshape(padded, -1)[:n] for k in setup.space.names], axis=1)
    return np.asarray(J)[:n], np.asarray(flags)[:n], G


def evaluate(setup: Setup, theta: dict, indices) -> objective.BatchGradient:
    """J, flags and the aggregate on the draws ``indices``, forward passes only (the gradient
    slot holds zeros): what a gradient-free method ranks."""
    plan, n = setup.plan, len(indices)
    nums, keys, _ = _batch(setup, indices)
    J, flags = objective.batch_value(plan.config, setup.settings["segment_records"], setup.space, setup.weights, theta,
                                     plan.params, plan.basis, nums, keys)
    return objective.combine(np.asarray(J)[:n], np.asarray(flags)[:n], np.zeros((n, setup.space.size())),
                             setup.settings["aggregate"], setup.settings["cvar_alpha"])


def step(opt, theta: dict, opt_state, grad: dict, lo: dict, hi: dict):
    """One optax step on the log-gains, then the box (a projection: the gains stay valid)."""
    import optax
    updates, opt_state = opt.update(grad, opt_state, theta)
    theta = optax.apply_updates(theta, updates)
    return {k: jnp.clip(v, lo[k], hi[k]) for k, v in theta.items()}, opt_state


class TrainState(NamedTuple):
    iteration: int     # iterations done
    theta: dict
    opt_state: object
    history: list      # one row (dict) per iteration done


def start(setup: Setup, opt) -> TrainState:
    """Iteration 0: theta = 0 (the config's gains) and a fresh optimiser state."""
    theta = gain_space.initial(setup.space, setup.plan.dtype)
    return TrainState(0, theta, opt.init(theta), [])


def history_row(setup: Setup, it: int, bg: objective.BatchGradient, theta: dict, start_gains: dict, *,
                grad_norm: float, skipped: bool, learning_rate: float, clipped: bool = False, **extra) -> dict:
    """One row of history.csv: iteration ``it`` (0-based) measured at ``theta`` (its loss, mean J
    over the finite draws, dropped draws, failures, and every gain entry in config units)."""
    finite = np.isfinite(bg.J)
    gains_now = gain_space.to_config(setup.space, theta, start_gains)
    return {"iteration": it + 1, "draws": len(bg.J), "loss": bg.loss,
            "mean_J": float(np.mean(bg.J[finite])) if finite.any() else float("nan"),
            "grad_norm": grad_norm, "clipped": clipped, "skipped": skipped,
            "dropped_draws": bg.dropped, "gradient_draws": bg.gradient_draws,
            "failures": int(np.count_nonzero(bg.flags)),
            "learning_rate": learning_rate, "seconds": 0.0, **extra,
            **dict(zip(setup.space.labels(), gain_space.entries(setup.space, gains_now).tolist()))}


def train(setup: Setup, state: TrainState, opt, sched, start_gains: dict,
          on_iteration: Callable[[TrainState], bool] | None = None) -> TrainState:
    """Run the iterations from ``state`` to the end of its phase (:func:`phase_of`; without
    adversarial rounds, to ``settings["iterations"]``). After each, the history gets a row (loss,
    mean J, |g|, the gains it was measured at, ...) and ``on_iteration(state)`` is called; it
    returns False to stop early. ``start_gains``: the config's [gains] (theta = 0)."""
    s = setup.settings
    phase = phase_of(s, state.iteration)
    first, end = phase_bounds(s, phase)
    theta, opt_state, history = state.theta, state.opt_state, list(state.history)
    for it in range(state.iteration, end):
        t0 = time.perf_counter()
        indices = phase_indices(setup, it)
        bg = batch_gradient(setup, theta, indices)
        gnorm = float(np.linalg.norm(bg.grad))
        usable = np.isfinite(bg.loss) and np.all(np.isfinite(bg.grad)) and bg.dropped < len(bg.J)
        row = history_row(setup, it, bg, theta, start_gains, grad_norm=gnorm, skipped=not usable,
                          clipped=bool(s["clip_norm"] > 0 and gnorm > s["clip_norm"]),
                          learning_rate=float(sched(it - first)), round=phase)
        if usable:
            theta, opt_state = step(opt, theta, opt_state, unflatten(setup.space, bg.grad, theta), setup.lo, setup.hi)
        row["seconds"] = round(time.perf_counter() - t0, 3)
        history.append(row)
        state = TrainState(it + 1, theta, opt_state, history)
        if on_iteration is not None and not on_iteration(state):
            break
    return state


def unflatten(space: gain_space.GainSpace, flat: np.ndarray, like: dict) -> dict:
    out, at = {}, 0
    for k in space.names:
        n = int(np.prod(space.shape(k)))
        out[k] = jnp.asarray(np.reshape(flat[at:at + n], space.shape(k)), like[k].dtype)
        at += n
    return out


def chosen_theta(space: gain_space.GainSpace, select: str, history: list, theta_last: dict,
                 start_gains: dict) -> tuple[dict, int]:
    """The gains to write: the last iterate, or the iterate with the lowest training loss (the
    history holds each iterate's gains next to the loss measured at them; with adversarial
    rounds, pass the last phase's rows, :func:`phase_history`: the phases' losses are over other
    batches). Returns (theta, its iteration, 1-based; 0 for the gains after the last step, never
    evaluated)."""
    if select == "last":
        return theta_last, 0
    losses = np.array([r["loss"] if np.isfinite(r["loss"]) else np.inf for r in history])
    best = int(np.argmin(losses))
    flat = [history[best][lab] for lab in space.labels()]
    dtype = jax.tree_util.tree_leaves(theta_last)[0].dtype
    return gain_space.from_entries(space, flat, start_gains, dtype), int(history[best]["iteration"])
