"""Gradient-free gain tuning with CMA-ES (issue 15, the baseline at equal cost).

The same search space as the gradient tuner (the log-gains theta of
:mod:`jaxhybrid.tune.gain_space`, the same box), the same objective (the aggregate, mean or
CVaR_alpha, of the per-draw cost J over the same training draws), forward passes only: a
generation's candidates in groups of ``tune.population_block``, each group one program over its
candidates x the draws (:data:`jaxhybrid.tune.objective.population_value`), one group per device
at once or per cluster task (:func:`population_losses`). CMA-ES is Hansen's
reference implementation, the ``cma`` package: its box handling (``bounds``, a transformation
into the box) keeps every candidate valid, and its normal draws come from a NumPy generator
seeded by ``tune.seed``, so a run is deterministic.

A generation evaluates ``popsize`` candidates. The state kept between generations is the
history of what was asked and told (candidates and their aggregates): resuming replays it
through a fresh ``CMAEvolutionStrategy`` with the same seed, which reproduces the strategy
exactly (checked on every replayed generation) without pickling library objects. Nothing here
prints or writes (``verb_log = 0``).
"""
from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import numpy as np
from jax.sharding import SingleDeviceSharding

from . import gain_space, objective
from ..loop.devices import DeviceThreads, run_all
from ..sweep.block import batched
from .optimizer import (Setup, TrainState, history_row, phase_bounds, phase_indices, phase_of, training_numbers,
                        unflatten)

def default_popsize(n: int) -> int:
    """CMA-ES's default population, 4 + floor(3 ln n) (Hansen 2016, Table 1)."""
    return 4 + int(3 * np.log(n))


def popsize(settings: dict, n: int) -> int:
    """Candidates per generation: ``tune.popsize``, or the default for n tuned entries when 0."""
    return settings["popsize"] or default_popsize(n)


def _flat_box(setup: Setup) -> tuple[np.ndarray, np.ndarray]:
    return gain_space.flatten(setup.space, setup.lo), gain_space.flatten(setup.space, setup.hi)


def strategy(setup: Setup, x0=None, phase: int = 0):
    """A fresh ``cma.CMAEvolutionStrategy`` at the flat theta ``x0`` (None: 0, the config's
    gains); an adversarial round's ``phase`` p >= 1 draws its candidates from the seed (seed, p)."""
    import cma
    s = setup.settings
    n = setup.space.size()
    lo, hi = _flat_box(setup)
    rng = np.random.default_rng(s["seed"] if phase == 0 else [s["seed"], phase])
    opts = {"bounds": [lo.tolist(), hi.tolist()], "popsize": popsize(s, n),
            "randn": lambda *shape: rng.standard_normal(shape), "seed": np.nan, "verbose": -9,
            "verb_disp": 0, "verb_log": 0, "maxiter": s["iterations"], "tolfun": 0.0, "tolx": 0.0,
            "tolfunhist": 0.0, "tolstagnation": 10**9, "CMA_stds": None}
    return cma.CMAEvolutionStrategy(np.zeros(n) if x0 is None else np.asarray(x0, float), s["sigma0"], opts)


def start(setup: Setup) -> TrainState:
    """Generation 0: theta = 0, nothing asked yet. ``opt_state`` holds the history of the
    strategy: (candidates (G, popsize, P), their aggregates (G, popsize))."""
    n = setup.space.size()
    lam = popsize(setup.settings, n)
    theta = gain_space.initial(setup.space, setup.plan.dtype)
    return TrainState(0, theta, (np.zeros((0, lam, n)), np.zeros((0, lam))), [])


def replay(setup: Setup, state: TrainState, x0=None):
    """The strategy after the generations of ``state``'s phase done so far (``opt_state`` holds
    them), rebuilt from ``x0`` (the phase's start, flat; None: 0) by asking and telling again;
    a generation that does not ask the stored candidates is a RuntimeError (another library
    version or seed: the run would not be the one checkpointed)."""
    phase = phase_of(setup.settings, state.iteration)
    es = strategy(setup, x0, phase)
    X, F = (np.asarray(a, float) for a in state.opt_state)
    for g in range(len(X)):
        asked = np.asarray(es.ask())
        if not np.allclose(asked, X[g], rtol=1e-12, atol=1e-12):
            raise RuntimeError(f"CMA-ES replay: generation {g + 1} asks other candidates than the checkpoint's")
        es.tell(list(X[g]), F[g].tolist())
    return es


class Group(NamedTuple):
    """Candidates ``group * block ..`` of a generation, as one vmapped call over candidates x
    draws: ``candidates`` (block, P) flat thetas (a short last group padded with copies of its
    last candidate, so every call has one shape), ``count`` of them real, on the training draws
    ``indices`` and with the run's ``extra`` draws (:class:`~jaxhybrid.tune.optimizer.Extra`)."""
    group: int
    candidates: np.ndarray
    count: int
    indices: np.ndarray
    extra: object = None


def population_block(settings: dict, lam: int, devices: int) -> int:
    """Candidates per call: ``tune.population_block``, or (0) the ``lam`` candidates split evenly
    over ``devices`` (the local devices, or a cluster's CPUs)."""
    return min(settings["population_block"] or -(-lam // max(1, devices)), lam)


def groups(setup: Setup, candidates: np.ndarray, indices, block: int) -> list[Group]:
    """The calls of one generation: ``block`` candidates each (:class:`Group`)."""
    candidates, indices = np.asarray(candidates, float), np.asarray(indices)
    out = []
    for g, at in enumerate(range(0, len(candidates), block)):
        part = candidates[at:at + block]
        pad = np.repeat(part[-1:], block - len(part), axis=0)
        out.append(Group(g, np.concatenate([part, pad]), len(part), indices, setup.extra))
    return out


def group_values(setup: Setup, job: Group, device=None) -> tuple[int, np.ndarray, np.ndarray]:
    """``(group, J, flags)``, J and flags (count, n): the group's candidates on its draws, one
    program over candidates x draws (:data:`jaxhybrid.tune.objective.population_value`) on
    ``device`` (default the first local one). The local threads and a cluster's tasks
    (:mod:`jaxhybrid.app.cluster`) run this same function, so a candidate's loss does not depend
    on who computes it."""
    plan, n = setup.plan, len(job.indices)
    put = lambda x: jax.device_put(x, SingleDeviceSharding(device or jax.local_devices()[0]))
    like = gain_space.initial(setup.space, plan.dtype)
    thetas = [unflatten(setup.space, x, like) for x in job.candidates]
    stacked = {k: np.stack([np.asarray(t[k]) for t in thetas]) for k in setup.space.names}
    nums, keys = training_numbers(setup, job.indices)
    J, flags = objective.population_value(plan.config, setup.settings["segment_records"], setup.space, setup.weights,
                                          put(stacked), put(plan.params), put(plan.basis),
                                          put(batched(plan, nums, n)), put(keys))
    return job.group, np.asarray(J)[:job.count], np.asarray(flags)[:job.count]


def population_losses(setup: Setup, candidates: np.ndarray, indices, block: int,
                      runner=None) -> list[objective.BatchGradient]:
    """Each candidate's aggregate and per-draw J on the training draws ``indices`` (the
    gradient's slot holds zeros: none is computed): the generation in calls of ``block``
    candidates x the draws (:func:`groups`), one call per local device at once, or on
    ``runner(groups)`` (a cluster's, yielding :func:`group_values`'s results)."""
    if runner is None:
        devs = jax.local_devices()
        runner = lambda js: DeviceThreads(js, lambda job, dev: group_values(setup, job, dev), devs)
    got = sorted(run_all(runner(groups(setup, candidates, indices, block))), key=lambda r: r[0])
    J, flags = np.concatenate([r[1] for r in got]), np.concatenate([r[2] for r in got])
    s, P = setup.settings, setup.space.size()
    return [objective.combine(J[c], flags[c], np.zeros((J.shape[1], P)), s["aggregate"], s["cvar_alpha"])
            for c in range(len(candidates))]


def _fitness(losses: list[float]) -> list[float]:
    """What CMA-ES ranks: the aggregate, a non-finite one worse than every finite one."""
    f = np.asarray(losses, float)
    fin = np.isfinite(f)
    worst = (np.max(f[fin]) + abs(np.max(f[fin])) + 1.0) if fin.any() else 1.0
    return np.where(fin, f, worst).tolist()


def train(setup: Setup, state: TrainState, start_gains: dict,
          on_iteration: Callable[[TrainState], bool] | None = None, x0=None, runner=None,
          block: int | None = None) -> TrainState:
    """Run the generations from ``state`` to the end of its phase (without adversarial rounds,
    ``settings["iterations"]``), the strategy centred at ``x0`` (the phase's start, flat; None:
    0) when the phase began. After each, the history gets a row for the generation's best
    candidate (its loss, mean J and gains: the rows the gradient tuner writes, ``grad_norm``
    NaN, ``learning_rate`` the step size sigma) and ``on_iteration(state)`` is called; it
    returns False to stop early. A generation's candidates run in calls of ``block`` candidates x
    the batch (default :func:`population_block` over the local devices), on the local devices or
    on ``runner`` (:func:`population_losses`)."""
    s = setup.settings
    phase = phase_of(s, state.iteration)
    _, end = phase_bounds(s, phase)
    es = replay(setup, state, x0)
    X, F = (np.asarray(a, float) for a in state.opt_state)
    history = list(state.history)
    like = gain_space.initial(setup.space, setup.plan.dtype)
    theta = state.theta
    block = block or population_block(s, popsize(s, setup.space.size()), len(jax.local_devices()))
    for it in range(state.iteration, end):
        t0 = time.perf_counter()
        sigma = float(es.sigma)
        cand = np.asarray(es.ask())
        evals = population_losses(setup, cand, phase_indices(setup, it), block, runner)
        fit = _fitness([e.loss for e in evals])
        es.tell(list(cand), fit)
        best = int(np.argmin(fit))
        bg = evals[best]
        theta = unflatten(setup.space, cand[best], like)
        row = history_row(setup, it, bg, theta, start_gains, grad_norm=float("nan"), skipped=not np.isfinite(bg.loss),
                          learning_rate=sigma, round=phase, evaluations=len(cand))
        row["seconds"] = round(time.perf_counter() - t0, 3)
        history.append(row)
        X, F = np.concatenate([X, cand[None]]), np.concatenate([F, np.asarray(fit)[None]])
        state = TrainState(it + 1, theta, (X, F), history)
        if on_iteration is not None and not on_iteration(state):
            break
    return state
