"""Runs in memory, for notebooks (issue 35): ``jaxhybrid.reproduce``, ``jaxhybrid.sweep``,
``jaxhybrid.tune`` and ``jaxhybrid.compare``.

Each takes a config (None: the paper case; a TOML path; a dict of sections; or a list of them,
applied in order), runs the command's computation and returns its result object
(:mod:`jaxhybrid.app.results`) without writing anything: the tables as pandas DataFrames with
the CSV's column names, the JSON record as a dict, the time series as numpy arrays. ``out=DIR``
writes the command's run folder as well (exactly what the CLI writes: ``jaxhybrid.load(DIR)``
reads it back equal); a result's ``.save(DIR)`` writes it afterwards.

``progress``: False (silent, the default of :func:`reproduce`), True (the CLI's bar or lines
on stderr, the default of :func:`sweep` and :func:`tune`), or a callable ``progress(done,
total, metrics)`` (the commands' ``progress_fn``).

What needs a run folder says so before any work: a rare-event study (``rare.method`` subset or
ce), the tuner's adversarial rounds and its held-out rare-event study (their stored batches are
how they resume); give ``out=``.
"""
from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from .. import provenance
from ..errors import ConfigError
from ..sweep import executor
from ..sweep.store import MemoryStore
from . import compare as compare_mod
from . import config as config_mod
from . import reproduce as reproduce_mod
from . import sweep as sweep_mod
from . import sweep_report, tables
from . import tune as tune_mod
from .progress import Progress
from .results import CompareResult, ReproduceResult, SweepResult, TuneResult, load


def overrides(config, gains=None) -> list:
    """The config argument as the list of overrides the resolvers take: None (the defaults), a
    TOML path, a dict, or a list or tuple of them; then ``gains`` (a [gains] dict, or a gains
    TOML file such as a tuning run's gains.toml)."""
    items = [] if config is None else list(config) if isinstance(config, (list, tuple)) else [config]
    for x in items:
        if not isinstance(x, (str, Path, dict)):
            raise ConfigError(f"config: {type(x).__name__} {x!r}: not a config; allowed: None, a TOML path, a dict "
                              f"of sections, or a list of them", field="config")
    if gains is not None:
        if isinstance(gains, dict):
            items.append({"gains": dict(gains)})
        elif isinstance(gains, (str, Path)):
            items.append(config_mod.load_gains(gains))
        else:
            raise ConfigError(f"gains: {type(gains).__name__}: allowed: a dict of gains or a gains TOML file",
                              field="gains")
    return items


def _progress(progress):
    """(show the CLI's output, the callback or None) of a ``progress`` argument."""
    if callable(progress):
        return False, progress
    if not isinstance(progress, bool):
        raise ConfigError(f"progress = {progress!r}: allowed: True, False or a callable(done, total, metrics)",
                          field="progress")
    return progress, None


# ----------------------------------------------------------------------------- reproduce

def reproduce(config=None, runs=None, *, gains=None, out=None, figures: bool = True, video: bool = False,
              table_format: str = "csv", progress=False) -> ReproduceResult:
    """The paper case (or the config's case) and its ablations (``runs``: names of
    ``jaxhybrid.app.reproduce.ALL_RUNS``; None: the plant's defaults), simulated in memory.

    Returns a :class:`~jaxhybrid.app.results.ReproduceResult`: ``.metrics`` (one row per run),
    ``.summary`` (metrics.json's dict), ``.timeseries`` ({run: {signal: array}}), ``.plot()``,
    ``.save(DIR)``. ``out``: also write the run folder (``figures``, ``video`` and
    ``table_format`` as ``jaxhybrid reproduce``'s flags)."""
    fmt = tables.table_format(table_format)  # every check before any compilation
    show, fn = _progress(progress)
    base = config_mod.resolve(*overrides(config, gains))
    cfgs = reproduce_mod.run_configs(base, runs)
    if video and out is not None:
        from . import render
        render.check_can_render()
    lines = []

    def log(line):  # one line per run done
        lines.append(line)
        if show:
            print(line)
        if fn is not None:
            fn(len(lines), len(cfgs), {"line": line})

    results, series = reproduce_mod.compute(cfgs, log)
    result = ReproduceResult(base, cfgs, results, series)
    if out is not None:
        result.save(out, figures=figures, video=video, table_format=fmt)
    return result


# ----------------------------------------------------------------------------- sweep

def sweep(config=None, *, draws: int | None = None, seed: int | None = None, gains=None, grid=None,
          block: int | None = None, out=None, figures: bool = True, table_format: str = "csv", progress=True,
          devices=None) -> SweepResult:
    """A Monte-Carlo sweep of ``draws`` draws of the config's ``[uncertainty]`` model, in memory.

    ``grid``: a stability-margin grid, ``{"delay": [0, 4, 8]}`` or the CLI's ``"delay=0,4,8"``.
    Returns a :class:`~jaxhybrid.app.results.SweepResult`: ``.draws`` (one row per draw: status,
    metrics, margins, the drawn parameters), ``.envelopes``, ``.summary`` (summary.json's dict),
    ``.timeseries``, ``.plot()``, ``.save(DIR)``. ``out``: run into that folder instead, as
    ``jaxhybrid sweep --out`` does (resumable; a rare-event study needs it)."""
    fmt = tables.table_format(table_format)
    show, fn = _progress(progress)
    case = sweep_case(config, draws=draws, seed=seed, gains=gains, grid=grid, block=block)
    if out is not None:
        sweep_mod.run(out, case, progress=show, progress_fn=fn, figures=figures, table_format=fmt, devices=devices)
        return load(out)
    if sweep_mod.rare_method(case) != "mc":
        raise ConfigError(f"rare.method = {sweep_mod.rare_method(case)!r}: a rare-event study runs in a run folder "
                          f"(its stored batches are how it resumes); give out=DIR", field="rare.method")
    return run_in_memory(case, show, fn, devices)


def sweep_case(config=None, *, draws=None, seed=None, gains=None, grid=None, block=None):
    """The checked sweep (:func:`jaxhybrid.app.sweep.resolve`) of :func:`sweep`'s arguments."""
    over = {k: v for k, v in (("draws", draws), ("seed", seed), ("block", block)) if v is not None}
    if isinstance(grid, dict):
        if len(grid) != 1:
            raise ConfigError(f"grid = {grid!r}: one setting and its values, {{name: [v1, v2, ...]}}", field="grid")
        (name, values), = grid.items()
        grid = f"{name}=" + ",".join(str(v) for v in np.atleast_1d(values))
    grid_tab = sweep_mod.grid_table(grid) if grid is not None else None
    return sweep_mod.resolve(*overrides(config, gains), {"sweep": over} if over else None, grid_tab)


def run_in_memory(case, show: bool = True, fn=None, devices=None, label: str = "sweep (in memory)") -> SweepResult:
    """Compute a plain sweep's draws on the local devices into a :class:`MemoryStore` (the same
    cells, lanes and bits as a run folder's) and its tables and summary."""
    t_start = time.perf_counter()
    case, plan = sweep_mod.preflight(None, case)
    n = case.settings["draws"]
    store = MemoryStore()
    sched = executor.schedule(case, plan, store)
    bar = Progress(n, enabled=show, label=label)

    def on_block(done, total, metrics):
        bar.progress_fn(done, total, metrics)
        if fn is not None:
            fn(done, total, {**metrics, "done_before": 0})

    try:
        ex = executor.execute(case, plan, store, sched.chunks, progress_fn=on_block,
                              devices=list(devices or jax.local_devices()))
    finally:
        bar.close()
    res = store.load(n)
    record = {"fingerprint": sweep_mod.fingerprint(case), "provenance": provenance.provenance(block=plan.block),
              "earlier_provenance": []}
    cols, env, summary = sweep_report.outputs(case, plan, res, record, ex.devices, n, ex.compute_s)
    summary["run"]["wall_s"] = round(time.perf_counter() - t_start, 3)
    return SweepResult(case, res, summary, cols, env, store=store)


# ----------------------------------------------------------------------------- tune

def tune(config=None, *, iterations: int | None = None, batch: int | None = None, heldout_draws: int | None = None,
         method: str | None = None, out=None, figures: bool = True, table_format: str = "csv",
         progress=True) -> TuneResult:
    """Gain tuning (``[tune]``: the gradient tuner or CMA-ES) in memory, then the before/after
    evaluation on ``tune.heldout_draws`` held-out draws (two in-memory sweeps).

    Returns a :class:`~jaxhybrid.app.results.TuneResult`: ``.gains`` (the tuned [gains] table),
    ``.history`` (one row per iteration), ``.evaluation`` (before/after), ``.summary``
    (tune.json's dict), ``.heldout`` ({"before", "after": SweepResult}), ``.plot()``,
    ``.save(DIR)``. ``out``: run into that folder instead, as ``jaxhybrid tune --out`` does
    (checkpointed and resumable; adversarial rounds and a held-out rare-event study need it)."""
    fmt = tables.table_format(table_format)
    show, fn = _progress(progress)
    over = {k: v for k, v in (("iterations", iterations), ("batch", batch), ("heldout_draws", heldout_draws),
                              ("method", method)) if v is not None}
    case = tune_mod.resolve(*overrides(config), {"tune": over} if over else None)
    if out is not None:
        tune_mod.run(out, case, progress=show, progress_fn=fn, figures=figures, table_format=fmt)
        return load(out)
    s = case.settings
    for name, bad in (("adversarial_rounds", s["adversarial_rounds"] > 0), ("heldout_method", s["heldout_method"] !=
                                                                              "mc")):
        if bad:
            raise ConfigError(f"tune.{name} = {s[name]!r}: runs in a run folder (its rounds and studies are run "
                              f"folders of their own); give out=DIR", field=f"tune.{name}")
    return tune_in_memory(case, show, fn)


def tune_in_memory(case, show: bool = True, fn=None, evaluate: bool = True) -> TuneResult:
    """Tune ``case`` (:func:`jaxhybrid.app.tune.resolve`) in memory; ``evaluate``: then the
    before/after held-out sweeps (``tune.heldout_draws`` > 0)."""
    from ..tune import cmaes
    from ..tune.optimizer import make_optimizer, start, train
    t_start = time.perf_counter()
    s = case.settings
    setup = tune_mod.setup_of(case)
    prov, block, _ = tune_mod.run_provenance(case, setup)
    labels, total = case.space.labels(), s["iterations"]
    gradient = s["method"] == "gradient"
    opt, sched = make_optimizer(s)
    state = start(setup, opt) if gradient else cmaes.start(setup)
    tune_mod._log(show, f"tune (in memory): {total} iterations, {s['batch']} draws each, {s['method']}, gains "
                        f"{', '.join(case.space.names)} (the first compiles: minutes)")

    def on_iteration(st) -> bool:
        tune_mod._log(show, tune_mod._line(st.history[-1], total, labels))
        if fn is not None:
            fn(st.iteration, total, dict(st.history[-1]))
        return True

    start_gains = case.sweep.cfg["gains"]
    if gradient:
        state = train(setup, state, opt, sched, start_gains, on_iteration)
    else:
        state = cmaes.train(setup, state, start_gains, on_iteration, block=block)
    result, note = tune_mod.selected(case, state.theta, state.history)
    heldout = {}
    if evaluate and s["heldout_draws"] > 0:
        rows = {}
        for name, gains in (("before", None), ("after", result["gains"])):
            heldout[name] = run_in_memory(tune_mod.heldout_sweep(case, gains), show, None,
                                          label=f"held-out sweep, {name} (in memory)")
            rows[name] = tune_mod.heldout_row(case, heldout[name].summary, heldout[name].results)
        result["heldout"] = tune_mod.evaluation(case, rows)
        if show:
            print(tune_mod.format_evaluation(result["heldout"]))
    result["run"] = {"wall_s": round(time.perf_counter() - t_start, 3), "executor": "local",
                     "median_iteration_s": float(np.median([r["seconds"] for r in state.history])),
                     "devices": len(jax.devices())}
    result["provenance"] = {**prov, "fingerprint": tune_mod.fingerprint(case), "earlier": []}
    return TuneResult(case, result, state.history, heldout, state=state, prov=prov, note=note)


# ----------------------------------------------------------------------------- compare

def compare(config=None, laws=None, *, tuned: bool = False, draws: int | None = None, out=None,
            figures: bool = True, table_format: str = "csv", progress=True) -> CompareResult:
    """Control laws on the same draws, paired (``jaxhybrid compare``, docs/laws.md), in memory:
    ``laws`` (``[controller] law`` values or ``"FILE.py:FUNCTION"``; the first is the reference of
    the paired differences; None: the config's ``[compare] laws``, else paper, classical,
    admittance, pi_force), each swept on the config's draws or, ``tuned``, first
    tuned on the same training draws and swept on the same held-out draws (``draws``: their
    number).

    Returns a :class:`~jaxhybrid.app.results.CompareResult`: ``.comparison`` (one row per law),
    ``.paired`` (each law against the first), ``.summary`` (compare.json's dict), ``.sweeps``
    ({law: SweepResult}), ``.tuning`` ({law: TuneResult}), ``.plot()``, ``.save(DIR)``. ``out``:
    run into that folder instead, as ``jaxhybrid compare --out`` does (resumable)."""
    fmt = tables.table_format(table_format)
    show, fn = _progress(progress)
    cmp = compare_mod.resolve(*overrides(config), laws=laws, tuned=tuned, draws=draws)
    if out is not None:
        compare_mod.run(out, cmp, progress=show, figures=figures, table_format=fmt, progress_fn=fn)
        return load(out)
    tuning, sweeps = {}, {}
    for name in cmp.laws:
        gains = None
        if cmp.tuned:
            tuning[name] = tune_in_memory(cmp.cases[name], show, fn, evaluate=False)
            gains = tuning[name].gains
        sweeps[name] = run_in_memory(compare_mod.evaluation_sweep(cmp, name, gains), show, fn,
                                     label=f"{name} (in memory)")
    result = compare_mod.compare(cmp, {k: r.results for k, r in sweeps.items()}, {k: r.case for k, r in sweeps.items()})
    return CompareResult(cmp, result, sweeps, tuning)
