"""``jaxhybrid sweep --method subset | ce``: a rare-event study of the sweep's failure probability
(:mod:`jaxhybrid.sweep.rare_study`, the estimators :mod:`jaxhybrid.sweep.rare`), and its run folder:

- ``config.toml`` and ``sweep.json``: the snapshot (with the ``[rare]`` table) and the fingerprint,
  as a plain sweep's (a different study in the same folder is refused);
- ``rare/NNN.npz``: every evaluated batch as it is computed (its points, drawn values and
  results). A rerun of the same command replays the stored batches and computes the rest: the
  estimate is identical to an uninterrupted run's;
- ``draws.csv``: one row per simulation (``sample``, ``batch``, ``stage``: the level or the
  iteration, the standard normal coordinates ``z_*``, then the plain sweep's columns: status,
  margins, metrics, drawn settings);
- ``summary.json`` (``rare``: the estimate, its CoV and interval, the simulations, the levels),
  ``report.md`` and ``levels.png`` (the margin quantiles per level or iteration).
"""
from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import numpy as np

from .. import provenance
from ..errors import ConfigError
from ..files import write_text
from ..sweep import block, rare, rare_study
from ..sweep.results import table
from . import run_folder, tables, uncertainty
from .batch_store import BatchStore

TAIL_Z = 8.0  # the study's draws are checked at z = +-TAIL_Z per coordinate before it starts


def settings_of(sweep_case: block.Sweep) -> rare_study.RareSettings:
    """The estimator settings of a resolved [rare] table."""
    r = sweep_case.rare
    return rare_study.RareSettings(
        method=r["method"], margin=r["margin"],
        subset=rare.SubsetSettings(samples_per_level=r["samples_per_level"], level_probability=r["level_probability"],
                                   chain=r["chain"], max_levels=r["max_levels"], spread=r["spread"], seed=r["seed"],
                                   confidence=r["confidence"]),
        ce=rare.CESettings(samples=r["ce_samples"], elite_fraction=r["elite_fraction"], iterations=r["ce_iterations"],
                           seed=r["seed"], confidence=r["confidence"]))


def batch_width(settings: rare_study.RareSettings) -> int:
    """The block width of a study: subset's chains per step (N p0) or CE's samples per iteration,
    split in two cells of whole vector lanes (:func:`jaxhybrid.sweep.block.split_width`: two
    devices run a chain step at once)."""
    s = settings.subset
    n = round(s.samples_per_level * s.level_probability) if settings.method == "subset" else settings.ce.samples
    return block.split_width(n)


class FolderCache(BatchStore):
    """The run folder's ``rare/`` batches (rare_study's cache, :class:`~jaxhybrid.app.batch_store.BatchStore`):
    the points Z, the drawn values (``p.*``) and the results (``m.*``)."""

    what = "study"

    def __init__(self, folder: Path, fingerprint: str):
        super().__init__(folder, "rare", fingerprint)

    def to_arrays(self, batch) -> dict:
        return {"Z": batch.Z, **{f"p.{k}": np.asarray(v) for k, v in batch.values.items()},
                **{f"m.{k}": np.asarray(v) for k, v in batch.summary.items()}}

    def from_arrays(self, tag: str, f):
        return rare_study.Batch(tag, f["Z"], {k[2:]: f[k] for k in f.files if k.startswith("p.")},
                                {k[2:]: f[k] for k in f.files if k.startswith("m.")})


def check_tails(sweep_case: block.Sweep) -> None:
    """Every drawn setting stays in its range out to z = +-TAIL_Z (a probability of ~1e-15 per
    side), before anything compiles: the chains explore the tails, and a value out of range
    there would stop a long study midway. An unbounded distribution on a bounded setting is
    refused here, naming it (a truncnormal keeps its shape inside the range)."""
    d = rare_study.dimension(sweep_case)
    Z = np.concatenate([np.eye(d) * TAIL_Z, -np.eye(d) * TAIL_Z])
    values = rare_study.values_of(sweep_case, Z)
    try:
        uncertainty.check_values(values, sweep_case.cfg, np.arange(len(Z)))
    except ConfigError as exc:
        raise ConfigError(f"{exc} (the rare-event methods reach z = +-{TAIL_Z:g} standard deviations: give the "
                          f"setting a bounded distribution, e.g. truncnormal)", field=exc.field) from None


def preflight(sweep_case: block.Sweep) -> rare_study.RareSettings:
    """A study's checks before anything compiles (the settings, the space, the tails); its settings."""
    settings = settings_of(sweep_case)
    rare_study.check_study(sweep_case, settings)
    check_tails(sweep_case)
    return settings


def run(out_dir, sweep_case: block.Sweep, pin, snapshots: tuple, progress: bool = True, figures: bool = True,
        table_format: str = "csv", progress_fn=None, ignore_provenance: bool = False, ray=None) -> dict:
    """Run (or resume) the study into ``out_dir``; returns what summary.json holds. ``pin``: the
    sweep command's folder pin (:func:`jaxhybrid.app.sweep.pin`), ``snapshots``: this run's and the
    defaults' config.toml texts (the report compares them); ``jaxhybrid.app.sweep.run`` passes both.
    ``progress_fn(stage, simulations, level)`` after each batch (a notebook's callback). ``ray``
    (:class:`~jaxhybrid.app.cluster.RaySettings`): each level's block cells are tasks on a Ray
    cluster; the estimator, the cache and every file stay in this process."""
    out = Path(out_dir)
    fmt = tables.table_format(table_format)
    t_start = time.perf_counter()
    settings = preflight(sweep_case)
    if not sweep_case.settings["block"]:
        sweep_case = sweep_case._replace(settings={**sweep_case.settings, "block": batch_width(settings)})
    plan = block.plan(sweep_case)
    with contextlib.ExitStack() as stack:
        ray_mod = None
        if ray is not None:  # connected before the folder is touched: an unreachable cluster changes nothing
            from . import cluster
            ray_mod = stack.enter_context(cluster.session(ray))
        stack.enter_context(run_folder.claim(out, "sweep"))
        record = pin(out, sweep_case, ignore_provenance)
        runner = None
        if ray_mod is not None:
            runner = cluster.level_cells(ray_mod, ray, sweep_case, provenance.digest(record["provenance"]))
        cache = FolderCache(out, record["fingerprint"])
        before = cache.stored()
        seen = {"sims": 0, "stage": None, "t": time.perf_counter()}
        label = f"{settings.method} {out.name}"
        if progress:
            print(f"{label}: a {settings.method} study of P[margin_{settings.margin} < 0] over "
                  f"{rare_study.dimension(sweep_case)} standard normal coordinates"
                  + (f" (resuming: {before} batches stored)" if before else ""), flush=True)

        def on_batch(stage, sims, level):
            if progress and stage != seen["stage"] and seen["stage"] is not None:
                print(f"  {_stage_name(settings.method, seen['stage'])}: {seen['sims']} simulations so far "
                      f"({time.perf_counter() - seen['t']:.0f} s)", flush=True)
            seen.update(stage=stage, sims=sims)
            if progress_fn is not None:
                progress_fn(stage, sims, level)

        def check(values):
            n = len(next(iter(values.values())))
            uncertainty.check_values(values, sweep_case.cfg, np.arange(n))

        t0 = time.perf_counter()
        est, batches = rare_study.study(sweep_case, plan, settings, cache=cache, check=check, progress=on_batch,
                                        runner=runner)
        compute_s = time.perf_counter() - t0
        summary = _finish(out, sweep_case, settings, est, batches, record, plan, fmt, figures,
                          computed=cache.count - before, compute_s=compute_s)
        summary["run"].update(wall_s=round(time.perf_counter() - t_start, 3), executor="ray" if runner else "local")
        write_text(out / "summary.json", json.dumps(summary, indent=1))
        from .report import write_rare
        write_rare(out, summary, *snapshots, figures)
    if progress:
        print(headline(summary, out, fmt))
    return summary


def _stage_name(method: str, stage: int) -> str:
    return f"level {stage}" if method == "subset" else f"iteration {stage}"


def mc_draws(p: float, cov: float) -> float | None:
    """The plain Monte-Carlo draws that reach the same CoV at p: (1 - p) / (p cov^2)."""
    if not p > 0 or not np.isfinite(cov) or cov <= 0:
        return None
    return float((1 - p) / (p * cov * cov))


def _stages(batches) -> np.ndarray:
    """Each batch's level (subset: 'level L step S' is level L) or iteration (ce: 'iteration K')."""
    return np.array([int(b.tag.split()[1]) for b in batches])


def draws_table(sweep_case: block.Sweep, batches) -> dict:
    """draws.csv's columns: sample, batch, stage, the z_* coordinates, then the plain sweep's table."""
    n = [len(b.Z) for b in batches]
    res = {"index": np.arange(sum(n)),  # the store's layout (sweep.store.chunk_arrays): m.* results, p.* values
           **{f"m.{k}": np.concatenate([b.summary[k] for b in batches]) for k in batches[0].summary},
           **{f"p.{k}": np.concatenate([b.values[k] for b in batches]) for k in batches[0].values}}
    cols = table(res)
    cols.pop("draw")
    Z = np.concatenate([b.Z for b in batches])
    stage = np.repeat(_stages(batches), n)
    head = {"sample": np.arange(sum(n)), "batch": np.repeat(np.arange(len(batches)), n), "stage": stage}
    head.update({name: Z[:, i] for i, name in enumerate(rare_study.column_names(sweep_case))})
    return {**head, **cols}


def _finish(out, sweep_case, settings, est, batches, record, plan, fmt, figures, computed, compute_s) -> dict:
    tables.write_columns(out / "draws", draws_table(sweep_case, batches), fmt)
    cfg = sweep_case.cfg
    r = est.to_dict()
    r["mc_draws_for_the_same_cov"] = mc_draws(est.probability, est.cov)
    summary = {
        "method": settings.method, "margin": settings.margin, "rare": r,
        "dimension": rare_study.dimension(sweep_case), "coordinates": rare_study.column_names(sweep_case),
        "seed": sweep_case.rare["seed"], "plant": cfg["plant"]["kind"], "dtype": cfg["integrator"]["dtype"],
        "horizon_s": cfg["integrator"]["duration"], "dt_s": cfg["integrator"]["dt"],
        "uncertainty": sweep_case.model.to_dict(),
        "sensor_noise": "one realisation (draw 0 of sweep.seed) for every simulation" if plan.config.sensor_noise
        else "none",
        "run": {"block": plan.block, "batches": len(batches), "batches_computed_now": computed,
                "compute_s": round(compute_s, 3), "wall_s": None, "machine": record["provenance"]["machine"]["cpu"]},
        "provenance": {**record["provenance"], "fingerprint": record["fingerprint"],
                       "earlier": record["earlier_provenance"]},
    }
    if figures:
        from .sweep_figures import levels_figure
        levels_figure(out / "levels.png", est, settings.method, settings.margin)
    return summary


def headline(summary: dict, out, fmt: str = "csv") -> str:
    r = summary["rare"]
    p, (lo, hi) = r["probability"], r["interval"]
    name = {"subset": "subset simulation", "ce": "cross-entropy importance sampling"}[summary["method"]]
    if p:
        line = (f"failure probability {p:.3g} ({name}; CoV {r['cov']:.2f}, {100 * r['confidence']:g} % interval "
                f"{lo:.3g}-{hi:.3g}; {r['simulations']} simulations, plain Monte Carlo needs ~"
                f"{r['mc_draws_for_the_same_cov']:.3g} draws for that CoV)")
    else:
        bound = r["upper_bound"]
        line = (f"no failure found ({name}, {r['simulations']} simulations)"
                + (f"; one-sided {100 * r['confidence']:g} % upper bound {bound:.3g}" if bound is not None else ""))
    return (f"wrote {out}/draws.{fmt}, summary.json, report.md and levels.png ({summary['run']['wall_s']:.1f} s)\n"
            f"{line}")
