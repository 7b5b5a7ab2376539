"""A finished sweep's run folder outputs: ``draws.csv`` (one row per draw), ``summary.json``,
``envelopes.csv`` and the figures, all from the chunk files (the tables as ``.parquet`` with
``--format parquet``)."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..files import write_text
from ..sweep.results import HEADLINE, envelopes, summarize, table
from ..sweep.statistics import clopper_pearson_upper, margin
from .tables import write_columns


def finish(out: Path, sweep_case, plan, store, record: dict, devices: int, wall_s: float, computed: int,
           compute_s: float, figures: bool = True, fmt: str = "csv", executor: str = "local", workers: int = 1) -> dict:
    """``store``: the run's verified ChunkStore; ``record``: what sweep.json holds (the provenance);
    ``fmt``: the tables' format (:func:`jaxhybrid.app.tables.table_format`). ``executor``: local,
    queue or ray, with ``workers`` (processes, or Ray's CPUs) of ``devices`` each."""
    t0 = time.perf_counter()
    res = store.load(sweep_case.settings["draws"])
    cols, env, summary = outputs(sweep_case, plan, res, record, devices, computed, compute_s, executor, workers,
                                 len(store.provenances()))
    write_columns(out / "draws", cols, fmt)
    write_columns(out / "envelopes", env, fmt)
    if "margin" in summary:
        write_columns(out / "margin", summary["margin"], fmt)
    if figures:
        from . import sweep_figures
        sweep_figures.write_all(out, res, env, summary, sweep_case.model.names)
    summary["run"]["wall_s"] = round(wall_s + time.perf_counter() - t0, 3)
    write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def outputs(sweep_case, plan, res: dict, record: dict, devices: int = 1, computed: int = 0, compute_s: float = 0.0,
            executor: str = "local", workers: int = 1, chunk_provenances: int = 1) -> tuple[dict, dict, dict]:
    """A finished sweep's (draws table, envelopes, summary) from its per-draw results ``res``
    (:meth:`ChunkStore.load`'s dict): what draws.csv, envelopes.csv and summary.json hold (the
    summary's ``run.wall_s`` still None). Writes nothing: the run folder's :func:`finish` and the
    in-memory ``jaxhybrid.sweep`` share it."""
    summary = summarize(res)
    grid = sweep_case.model.grid
    if grid is not None:  # a stability-margin sweep: failure probability per grid value
        summary["margin"] = margin_table(res, grid)
    cfg = sweep_case.cfg
    summary = {
        "draws": sweep_case.settings["draws"], "seed": sweep_case.settings["seed"], "plant": cfg["plant"]["kind"],
        "dtype": cfg["integrator"]["dtype"], "horizon_s": cfg["integrator"]["duration"],
        "dt_s": cfg["integrator"]["dt"], "steady_start_s": cfg["metrics"]["steady_start"],
        "uncertainty": sweep_case.model.to_dict(), **summary,
        "metric_draws": "the draws that stayed finite (status other than non_finite)",
        "run": {"block": plan.block, "executor": executor, "devices_per_process": devices, "processes": workers,
                "draws_computed_now": computed, "compute_s": round(compute_s, 3),
                "draws_per_s": round(computed / compute_s, 3) if computed and compute_s > 0 else None,
                "wall_s": None, "machine": record["provenance"]["machine"]["cpu"]},
        "provenance": {**record["provenance"], "fingerprint": record["fingerprint"],
                       "earlier": record["earlier_provenance"], "chunk_provenances": chunk_provenances},
    }
    return table(res), envelopes(res, sweep_case.settings["series_dt"]), summary


def margin_table(res: dict, grid) -> dict:
    """margin.csv's columns (JSON-ready lists): the grid setting's value as the grid gives it (one
    column per component of a vector setting, one where every component is the same; in relative
    mode named NAME_relative: the factor on the nominal value), then
    :func:`jaxhybrid.sweep.statistics.margin`'s counts and bounds, draw i counted at grid value
    i % len(values)."""
    values = grid.arg("values")
    m = margin(np.asarray(res["index"]) % len(values), res["m.flags"], len(values))
    flat = values.reshape(len(values), -1)
    name = grid.name + ("_relative" if grid.mode == "relative" else "")
    same = bool(np.all(flat == flat[:, :1]))
    cols = {name: flat[:, 0]} if same else {f"{name}_{i}": flat[:, i] for i in range(flat.shape[1])}
    clean = lambda x: [None if isinstance(v, float) and not np.isfinite(v) else v for v in np.asarray(x).tolist()]
    return {k: clean(v) for k, v in {**cols, **m}.items()}


def headline(summary: dict, out, fmt: str = "csv") -> str:
    f = summary["failure"]["any"]
    # a summary.json of an earlier version has no upper95: the same bound from its counts
    upper = f.get("upper95", clopper_pearson_upper(f["count"], summary["failure"]["draws"]))
    lines = [f"wrote {out}/draws.{fmt}, summary.json, envelopes.{fmt} and figures "
             f"({summary['draws']} draws, {summary['run']['wall_s']:.1f} s)",
             f"failure probability {f['probability']:.4f} (95 % CI {f['ci95'][0]:.4f}-{f['ci95'][1]:.4f} Wilson; "
             f"one-sided 95 % upper bound {upper:.4f} Clopper-Pearson; {f['count']} of {summary['failure']['draws']})"]
    if "margin" in summary:
        m = summary["margin"]
        name = next(iter(m))
        lines.append(f"margin ({out}/margin.{fmt}): failure probability per {name} = " + ", ".join(
            f"{v:g}: {p:.3f} [{lo:.3f}, {hi:.3f}]" for v, p, lo, hi in
            zip(m[name], m["probability"], m["ci95_low"], m["ci95_high"]) if p is not None))
    for k in HEADLINE:
        m = summary["metrics"].get(k)
        if m and m["p95"] is not None:
            lines.append(f"  {k}: p50 {m['p50']:.4g}  p95 {m['p95']:.4g}  p99 {m['p99']:.4g}")
    return "\n".join(lines)
