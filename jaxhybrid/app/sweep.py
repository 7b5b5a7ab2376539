"""``jaxhybrid sweep``: the command around the sweep library (:mod:`jaxhybrid.sweep`): the
``[sweep]`` and ``[uncertainty]`` tables, the run folder (``config.toml`` and ``sweep.json``
pin it; a different sweep in the same folder is refused), progress, and the report.
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import time
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import jax
import numpy as np

from .. import provenance
from ..errors import ConfigError, RunError
from ..files import create_exclusive, write_text
from ..sweep import executor
from ..sweep import block
from ..sweep.block import Sweep, plan, series_stride
from ..sweep.store import ChunkStore
from ..loop.scenario import drawable_settings
from ..sweep.uncertainty import draw_values
from ..loop.metrics import MARGIN_KINDS
from . import config as config_mod
from . import compare_schema, rare, run_folder, tables, uncertainty
from .config import Field
from .progress import Progress
from .tune_schema import check_tables

if TYPE_CHECKING:
    from .cluster import RaySettings

SWEEP_SCHEMA = {
    "seed": Field(0, "seed of the draws: draw i depends only on (seed, i)", 0, 2**31 - 1, kind="int"),
    "draws": Field(4096, "number of draws", 1, 10**8, kind="int"),
    "block": Field(0, "draws vmapped per device in one compiled call (0: the largest power of two "
               "<= 1024 that fits memory_budget_mb and is not far above draws/2); part of the float32 round-off, "
               "pinned per run folder",
               0, 65536, kind="int"),
    "chunk": Field(0, "draws per checkpoint file (0: one block); the grid every process of a run shares; "
               "does not change results", 0, 10**8, kind="int"),
    "memory_budget_mb": Field(1024.0, "device memory for the blocks in flight, per device [MiB]",
                              1.0, 1e7),
    "results_memory_mb": Field(8192.0, "host memory for the finished sweep's table of per-draw results [MiB]: "
                               "draws x (results of a draw) x 3 must fit; checked before any work", 1.0, 1e9),
    "series_dt": Field(0.1, "sampling period of the stored error series (the envelope figure) [s]",
                       0.0, 60.0, lo_open=True),
}

RARE_SCHEMA = {
    "method": Field("mc", "the failure-probability estimator (--method): mc, the plain Monte-Carlo sweep of "
                    "sweep.draws draws; subset, subset simulation; ce, cross-entropy importance sampling "
                    "(docs/rare.md)", choices=("mc", "subset", "ce"), kind="str"),
    "margin": Field("any", "the failure the estimate counts: a draw's margin of this kind is negative exactly when "
                    "it fails that way (any: any kind; draws.csv's margin_* columns)", choices=MARGIN_KINDS,
                    kind="str"),
    "samples_per_level": Field(1000, "subset: simulations per level (N)", 10, 10**7, kind="int"),
    "level_probability": Field(0.1, "subset: the conditional probability of each level (p0); N p0 chains of "
                               "1/p0 states", 0.0, 0.5, lo_open=True),
    "chain": Field("pcn", "subset: the Markov chain, pcn (adaptive preconditioned Crank-Nicolson) or metropolis "
                   "(component-wise modified Metropolis)", choices=("pcn", "metropolis"), kind="str"),
    "max_levels": Field(12, "subset: levels at most (p0^max_levels is the smallest probability it reaches)",
                        1, 50, kind="int"),
    "spread": Field(0.6, "subset: the chains' initial proposal scale (adapted to a 0.44 acceptance)", 0.0, 1.0,
                    lo_open=True),
    "ce_samples": Field(1000, "ce: simulations per iteration", 10, 10**7, kind="int"),
    "elite_fraction": Field(0.1, "ce: the share of each iteration's samples the proposal is refitted to", 0.0, 0.5,
                            lo_open=True),
    "ce_iterations": Field(20, "ce: iterations at most", 1, 200, kind="int"),
    "seed": Field(0, "seed of the estimator's random numbers", 0, 2**31 - 1, kind="int"),
    "confidence": Field(0.95, "the two-sided confidence of the reported interval", 0.0, 1.0, lo_open=True,
                        hi_open=True),
}

FALSIFY_SCHEMA = {
    "margin": Field("any", "the failure falsify maximises: it minimises the draws' margin of this kind (any: the "
                    "smallest of all kinds; negative = failed)", choices=MARGIN_KINDS, kind="str"),
    "starts": Field(4, "searches from the worst draws of the screen (multi-start)", 1, 1024, kind="int"),
    "screen": Field(64, "draws of the sweep (0 .. screen-1) whose margins pick the starts", 1, 65536, kind="int"),
    "iterations": Field(20, "projected-gradient (Adam) iterations per start", 0, 10000, kind="int"),
    "learning_rate": Field(0.05, "Adam's step in the box's unit coordinates (the box is [0, 1] per component)",
                           0.0, 1.0, lo_open=True),
    "z_box": Field(3.0, "the box of an unbounded distribution: a normal's mean +- z_box std, a lognormal's median "
                   "exp(+-z_box sigma) (bounded ones: their [low, high])", 0.0, 10.0, lo_open=True),
    "patience": Field(5, "a start whose lowest margin has not gone down for this many gradient iterations falls "
                      "back to CMA-ES (a margin that steps, such as contact_lost's whole milliseconds, can stall "
                      "the gradient inside one step)", 1, 10000, kind="int"),
    "cma_generations": Field(10, "CMA-ES generations for a start whose gradient was zero or not finite, or that "
                             "stalled (patience) (0: none)", 0, 10000, kind="int"),
    "cma_sigma": Field(0.2, "CMA-ES's initial step in the box's unit coordinates", 0.0, 1.0, lo_open=True),
    "seed": Field(0, "seed of CMA-ES's random numbers", 0, 2**31 - 1, kind="int"),
}

# The tables a sweep or tune config has beyond the experiment's (read here and by app.tune).
OTHER_SECTIONS = ("sweep", "uncertainty", "tune", "rare", "falsify", "compare")

# Settings that change no result: they may differ between a run and its resume.
RESULT_NEUTRAL = ("draws", "chunk", "memory_budget_mb", "results_memory_mb")

# Settings of earlier versions that are gone, with what replaced them (a clear error, not "unknown").
REMOVED_SETTINGS = {
    ("sweep", "peer_timeout_s"): "removed with --coordinator in jaxhybrid 0.3: the work queue's workers wait on "
                                 "leases instead (--worker, --lease; docs/sweeps.md); delete the setting",
}

# Draws whose values are checked at once before a run (a sweep of 1e8 draws is checked in
# slices of this many, in bounded memory).
CHECK_SLICE = 1 << 16


def resolve(*overrides) -> Sweep:
    """Defaults, then each override (a dict or a TOML path: experiment sections plus [sweep] and
    [uncertainty]) in order; every field validated before anything compiles."""
    sweep_tab, unc_tab, unc_where, rare_tab, falsify_tab, rest = {}, {}, {}, {}, {}, []
    for ov in overrides:
        if ov is None:
            continue
        where = config_mod.source(ov)
        d = config_mod.load_toml(ov) if isinstance(ov, (str, Path)) else copy.deepcopy(ov)
        if "tune" in d:  # a tuning config is a sweep config plus [tune]: checked, then left to the tuner
            check_tables(where, d.pop("tune"))
        if "compare" in d:  # a comparison's config: [compare] checked, then left to jaxhybrid compare
            compare_schema.check_table(where, d.pop("compare"))
        for name, schema, tab in (("sweep", SWEEP_SCHEMA, sweep_tab), ("rare", RARE_SCHEMA, rare_tab),
                                  ("falsify", FALSIFY_SCHEMA, falsify_tab)):
            tab.update(_settings_table(d, name, schema, where))
        u = d.pop("uncertainty", None)
        if u is not None:
            if not isinstance(u, dict):
                raise ConfigError(f"{where}[uncertainty] must be a table", field="uncertainty")
            for k, v in u.items():
                unc_tab[k] = v
                unc_where[k] = where  # an error in it names the file
        rest.append(d)
    cfg = config_mod.resolve(*rest, other_sections=OTHER_SECTIONS)
    settings = config_mod.check_table("", "sweep", sweep_tab, SWEEP_SCHEMA)
    model = uncertainty.parse(unc_tab, drawable_settings(cfg), cfg["plant"]["kind"], unc_where)
    series_steps = settings["series_dt"] / (cfg["integrator"]["dt"] * cfg["integrator"]["record_every"])
    if (not np.isfinite(series_steps) or abs(series_steps - round(series_steps)) > 1e-6
            or series_stride(cfg, settings) < 1):  # inf for a record period of ~1e-324 s: no round()
        raise ConfigError(f"sweep.series_dt = {settings['series_dt']!r}: must be a whole multiple of the "
                          f"record period integrator.dt * integrator.record_every = "
                          f"{cfg['integrator']['dt'] * cfg['integrator']['record_every']:g} s", field="sweep.series_dt")
    rare = config_mod.check_table("", "rare", rare_tab, RARE_SCHEMA)
    return Sweep(cfg, model, settings, rare, config_mod.check_table("", "falsify", falsify_tab, FALSIFY_SCHEMA))


def _settings_table(d: dict, name: str, schema: dict, where: str) -> dict:
    """``d``'s [name] table, popped and checked against ``schema`` (naming the file of a bad setting)."""
    tab = d.pop(name, {})  # not `or {}`: sweep = 0 or false is an error, not an empty table
    if not isinstance(tab, dict):
        raise ConfigError(f"{where}[{name}] must be a table of settings, got {name} = {config_mod.echo(tab)}",
                          field=name)
    for key in tab:
        if (name, key) in REMOVED_SETTINGS:
            raise ConfigError(f"{where}{name}.{key}: {REMOVED_SETTINGS[name, key]}", field=f"{name}.{key}")
    config_mod.check_table(where, name, tab, schema)
    return tab


def rare_method(sweep_case: Sweep) -> str:
    """The study's estimator: ``[rare] method`` (mc without a [rare] table)."""
    return (sweep_case.rare or {}).get("method", "mc")


def grid_table(text: str) -> dict:
    """The override of ``--grid NAME=V1,V2,...``: {"uncertainty": {NAME: a grid of the values}}
    (checked further by :func:`jaxhybrid.app.uncertainty.parse`, as the same table in a file)."""
    name, eq, rest = text.partition("=")
    values = []
    for v in rest.split(","):
        try:
            values.append(float(v))
        except ValueError:
            values = None
            break
    if not eq or not name.strip() or not values:
        raise ConfigError(f"--grid {text}: must be NAME=V1,V2,... with numbers, e.g. --grid delay=0,1,2,4,8",
                          field="--grid")
    values = [int(v) if v == int(v) else v for v in values]
    return {"uncertainty": {name.strip(): {"dist": "grid", "mode": "absolute", "values": values}}}


# Rough env-steps/s of one CPU device running the sweep's block program in float32 (the 2-core
# reference machine of docs/performance.md); float64 runs at ~0.75x. Only for the dry run's
# estimate: `jaxhybrid bench --schemes sweep-block` measures a machine.
REFERENCE_RATE = {"kinematic": 3.9e5, "chain": 2.8e5, "mjx": 1.1e5}
FLOAT64_FACTOR = 0.75


def planned_work(sweep_case: Sweep, devices: int) -> dict:
    """What a run of ``sweep_case`` will do, from shapes only (nothing compiled): draws, block, blocks,
    chunks, memory per device and for the results, steps, and a rough time on ``devices``."""
    sweep_plan = plan(sweep_case)
    n = sweep_case.settings["draws"]
    chunk = executor.chunk_size(sweep_case, sweep_plan)
    rate = REFERENCE_RATE[sweep_case.cfg["plant"]["kind"]] * (FLOAT64_FACTOR if sweep_plan.dtype == np.float64 else 1.0)
    env_steps = n * sweep_plan.config.n_steps
    return {"draws": n, "block": sweep_plan.block, "blocks": -(-n // sweep_plan.block), "chunk": chunk,
            "chunks": -(-n // chunk), "devices": devices, "steps_per_draw": sweep_plan.config.n_steps,
            "env_steps": env_steps,
            "memory_per_device_mib": _sig(block.memory_in_flight(sweep_plan) / 2**20),
            "memory_budget_mib": sweep_case.settings["memory_budget_mb"],
            "results_memory_mib": _sig(block.results_memory(sweep_plan, n) / 2**20),
            "estimated_s": _sig(env_steps / (rate * devices))}


def _sig(x: float) -> float:
    """x to 3 significant digits (the dry run's estimates)."""
    return float(f"{x:.3g}")


def format_work(work: dict, title: str = "planned work") -> str:
    """The dry run's lines (``jaxhybrid config --config``), as TOML comments."""
    lines = [f"# {title} (nothing compiled; time: a rough estimate from docs/performance.md's reference "
             f"machine, `jaxhybrid bench --schemes sweep-block` measures yours):"]
    lines += [f"#   {k} = {v}" for k, v in work.items()]
    return "\n".join(lines)


def snapshot(sweep_case: Sweep, extra: dict | None = None) -> str:
    """The run folder's config.toml: everything that defines the results."""
    return config_mod.to_toml(snapshot_tables(sweep_case, extra))


def snapshot_tables(sweep_case: Sweep, extra: dict | None = None) -> dict:
    """What config.toml holds, as tables: the experiment's, then [sweep] and [uncertainty] (with
    one [uncertainty.NAME] per drawn setting), and ``extra``: the tables of another command on
    the sweep (falsify's [falsify])."""
    tabs = {**sweep_case.cfg, "sweep": sweep_case.settings, "uncertainty": sweep_case.model.to_dict()}
    if rare_method(sweep_case) != "mc":  # a plain sweep's snapshot (and fingerprint) has no [rare]
        tabs["rare"] = sweep_case.rare
    return {**tabs, **(extra or {})}


def fingerprint(sweep_case: Sweep, extra: dict | None = None) -> str:
    s = {k: v for k, v in sweep_case.settings.items() if k not in RESULT_NEUTRAL}
    parts = [sweep_case.cfg, s, sweep_case.model.to_dict(), config_mod.robot_digest(sweep_case.cfg)]
    if rare_method(sweep_case) != "mc":
        parts.append(sweep_case.rare)
    if extra:
        parts.append(extra)
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def check(sweep_case: Sweep, indices) -> None:
    """Every draw's values are in range, before anything compiles (cheap: host numpy), in slices
    of :data:`CHECK_SLICE` draws so that the memory does not grow with the draws."""
    for at in range(0, len(indices), CHECK_SLICE):  # indices: an array or a range (never materialised)
        part = np.asarray(indices[at:at + CHECK_SLICE])
        values = draw_values(sweep_case.model, drawable_settings(sweep_case.cfg), sweep_case.settings["seed"], part)
        uncertainty.check_values(values, sweep_case.cfg, part)
        uncertainty.check_estimates(values, sweep_case.cfg["scenario"], sweep_case.cfg["controller"],
                                    sweep_case.model.estimates, part)


def read_record(out: Path, name: str = "sweep.json") -> dict | None:
    """The folder's sweep.json (or the record ``name`` of another command), or None; a damaged one
    is a RunError naming it."""
    meta = Path(out) / name
    if not meta.exists():
        return None
    try:
        rec = json.loads(meta.read_text())
        if not isinstance(rec, dict) or not isinstance(rec.get("fingerprint"), str):
            raise ValueError("no fingerprint")
        return rec
    except (OSError, ValueError) as exc:
        raise RunError(f"{meta}: unreadable ({exc}); it pins what the folder holds: use another --out",
                       field="--out") from None


def snapshot_differences(old_tables: dict, new_tables: dict, ignore: tuple = ()) -> list[str]:
    """The settings where a run folder's config snapshot (``old_tables``: its config.toml) and this
    run's (``new_tables``) differ, as 'tune.learning_rate: 0.05 in the folder, 0.1 now', in the
    order of the new snapshot. ``ignore``: dotted names of sections or settings that may differ
    (a resume's result-neutral ones). Compared and written by the report's one config diff
    (:func:`jaxhybrid.app.report.differences` and :func:`~jaxhybrid.app.report.value`; here, not
    in app.config, which the report imports). Used by the sweep's and the tuner's refusals."""
    from .report import differences as diff, value
    skip = lambda name: any(name == i or name.startswith(i + ".") for i in ignore)
    out = []
    for name, new, old in diff(new_tables, old_tables):
        if not skip(name):
            a, b = value(old), value(new)
            if a == b:  # equal to 10 digits: every digit
                a, b = repr(old), repr(new)
            out.append(f"{name}: {a} in the folder, {b} now")
    return out


def changed_settings(snapshot_path: Path, new_snapshot: str, ignore: tuple = (), limit: int = 3) -> str:
    """What a refused resume says about the folder: the first ``limit`` :func:`snapshot_differences`
    between the folder's snapshot file and this run's snapshot (TOML text), or why there are none
    to name (an unreadable snapshot; equal settings, so the robot's model file changed)."""
    try:
        old = config_mod.load_toml(snapshot_path, field="--out", what="the run folder's config snapshot")
    except ConfigError:
        return f"its {snapshot_path} cannot be compared"
    found = snapshot_differences(old, tomllib.loads(new_snapshot), ignore)
    if not found:
        return "every setting is the same, so the robot's model file changed since"
    more = f"; and {len(found) - limit} more (see {snapshot_path})" if len(found) > limit else ""
    return "; ".join(found[:limit]) + more


def pin(out: Path, sweep_case: Sweep, ignore_provenance: bool = False, extra: dict | None = None,
        record_name: str = "sweep.json", first_writer: bool = False) -> dict:
    """config.toml + sweep.json pin what the folder holds: a different sweep is refused, and so
    is a resume under other versions, flags or CPU (:func:`jaxhybrid.provenance.check`) unless
    ``ignore_provenance`` (``--ignore-provenance``; sweep.json then keeps the earlier ones).
    Returns what sweep.json holds. ``extra`` and ``record_name``: another command's tables in the snapshot
    and the fingerprint (:func:`snapshot_tables`), and its record file (falsify.json).
    ``first_writer``: the queue's workers, which start in any order: the first to pin a new
    folder creates the record exclusively, and every other is checked against it."""
    fp = fingerprint(sweep_case, extra)
    prov = provenance.provenance(block=sweep_case.settings["block"])
    old = read_record(out, record_name)
    record = {"fingerprint": fp, "block": sweep_case.settings["block"], "provenance": prov, "earlier_provenance": []}
    if old is not None:
        if old["fingerprint"] != fp:
            changed = changed_settings(out / "config.toml", snapshot(sweep_case, extra),
                                       ignore=tuple(f"sweep.{k}" for k in RESULT_NEUTRAL))
            raise RunError(f"{out}: holds a sweep of another configuration ({changed}); use another --out, or "
                           f"the same config (only " + ", ".join(f"sweep.{k}" for k in RESULT_NEUTRAL) + " may change)",
                           field="--out")
        record["earlier_provenance"] = provenance.check(old.get("provenance"), prov, str(out / record_name),
                                                        old.get("earlier_provenance", []), ignore_provenance)
    if first_writer and old is None:
        out.mkdir(parents=True, exist_ok=True)
        if not create_exclusive(out / record_name, json.dumps(record, indent=1)):  # another worker was first
            return pin(out, sweep_case, ignore_provenance, extra, record_name, first_writer)
        write_text(out / "config.toml", snapshot(sweep_case, extra))
        return record
    write_text(out / "config.toml", snapshot(sweep_case, extra))
    write_text(out / record_name, json.dumps(record, indent=1))
    return record


def chunk_store(out: Path, record: dict) -> ChunkStore:
    """The chunk files of the folder ``out`` pinned to ``record`` (:func:`pin`), created if new:
    a chunk of another fingerprint or provenance is not this run's."""
    return ChunkStore(out, record["fingerprint"], provenance.digest(record["provenance"])).create()


def pinned_block(out_dir) -> int | None:
    """The block size a run folder was started with (a resume must keep it)."""
    rec = read_record(Path(out_dir))
    return rec.get("block") if rec else None


def load(out_dir, n: int | None = None) -> dict[str, np.ndarray]:
    """The per-draw results of a sweep's run folder (draws 0..n-1; default: all the folder's
    ``sweep.draws``), checked against the run's fingerprint in sweep.json."""
    out = Path(out_dir)
    rec = read_record(out)
    if rec is None:
        raise RunError(f"{out}: no sweep.json; not a sweep's run folder", field="--out")
    if n is None:
        n = config_mod.load_toml(out / "config.toml")["sweep"]["draws"]
    return ChunkStore(out, rec["fingerprint"]).load(n)


def preflight(out: Path | None, sweep_case: Sweep) -> tuple[Sweep, object]:
    """What a run checks before it touches the folder: the block it keeps (a resume keeps the
    folder's; ``out=None``: a sweep in memory), the plan's bounds on memory (instant), every
    draw's values (in slices). Returns (the sweep with its block, the plan)."""
    if not sweep_case.settings["block"] and out is not None and pinned_block(out):
        sweep_case = sweep_case._replace(settings={**sweep_case.settings, "block": pinned_block(out)})
    sweep_plan = plan(sweep_case)
    check(sweep_case, range(sweep_case.settings["draws"]))
    return sweep_case._replace(settings={**sweep_case.settings, "block": sweep_plan.block}), sweep_plan


def run(out_dir, sweep_case: Sweep, progress: bool = True, devices=None, figures: bool = True,
        stop_after_chunks: int | None = None,
        ignore_provenance: bool = False, table_format: str = "csv",
        progress_fn: executor.ProgressFn | None = None, worker: "Worker | None" = None,
        ray: "RaySettings | None" = None) -> dict | None:
    """Run (or resume) the sweep into ``out_dir``; returns the summary dict, or None when stopped
    early (and from a queue worker that did not finish the run).

    ``progress``: the bar on stderr and the closing lines. ``progress_fn(done, total, metrics)``
    is called as well (say, by a notebook), after each block: ``done`` of the ``total`` draws
    this call computes (a resume skips the stored ones), ``metrics`` = {"draws_per_s": this
    call's rate, "failures": draws of this call whose status is not ok, "done_before": draws
    stored before this call}. ``table_format``: "csv" or "parquet", the format of draws and
    envelopes (``--format``).

    ``worker``: run as one worker of the folder's work queue (:class:`Worker`, ``--worker``):
    claim chunks until none is missing, alongside any other workers of the same run; the worker
    that then claims the ``finish`` task writes the table and the report and returns the summary,
    the others return None. ``ray``: compute the blocks (a rare-event study's levels) as tasks on a Ray cluster
    (:class:`~jaxhybrid.app.cluster.RaySettings`, ``--executor ray``); this process still owns
    the folder and writes every file."""
    out = Path(out_dir)
    fmt = tables.table_format(table_format)  # before any work
    if worker is not None and rare_method(sweep_case) != "mc":
        raise ConfigError("--worker: a plain sweep's queue (not with --method subset|ce)", field="--worker")
    if ray is not None and worker is not None:
        raise ConfigError("--executor ray and --worker: one or the other (Ray schedules the blocks itself)",
                          field="--executor")
    if worker is not None:
        return _run_worker(out, sweep_case, worker, progress, devices, figures, stop_after_chunks, ignore_provenance,
                           fmt, progress_fn)
    if rare_method(sweep_case) != "mc":
        return rare.run(out, sweep_case, pin, (snapshot(sweep_case), snapshot(resolve())), progress=progress,
                        figures=figures, table_format=fmt, ignore_provenance=ignore_provenance, ray=ray)
    return _run(out, sweep_case, progress, devices, figures, stop_after_chunks, ignore_provenance, fmt, progress_fn,
                ray)


def _run(out, sweep_case, progress, devices, figures, stop_after_chunks, ignore_provenance, fmt="csv",
         progress_fn=None, ray=None):
    t_start = time.perf_counter()
    sweep_case, plan = preflight(out, sweep_case)
    with contextlib.ExitStack() as stack:
        runner = None
        if ray is not None:  # connected before the folder is touched: an unreachable cluster changes nothing
            from . import cluster
            ray_mod = stack.enter_context(cluster.session(ray))
            runner = lambda record: cluster.sweep_cells(ray_mod, ray, sweep_case,
                                                        provenance.digest(record["provenance"]))
        # The folder is claimed only once the run is known to be valid: its kind checked, and its lock
        # held until the run ends, so no second run ever writes into it meanwhile.
        with run_folder.claim(out, "sweep"):
            return _run_claimed(out, sweep_case, plan, t_start, progress, devices, figures, stop_after_chunks,
                                ignore_provenance, fmt, progress_fn, runner)


class Worker(NamedTuple):
    """A worker of a sweep's work queue (``--worker``, ``--shard K/N``, ``--lease S``)."""

    shard: tuple = (0, 1)        # (K, N): try grid cells k mod N = K first (a job array's task K of N)
    lease_s: float = 120.0       # a claim holds this long without renewal (the heartbeat renews it every third)
    worker_id: str | None = None  # None: HOST:PID
    poll_s: float = 1.0          # the wait between looks when every missing chunk is held by a live lease


def _run_worker(out, sweep_case, w: Worker, progress, devices, figures, stop_after_chunks, ignore_provenance, fmt,
                progress_fn):
    from . import sweep_report
    from ..sweep import worker as queue
    from ..sweep.claims import ClaimStore, default_worker_id
    t_start = time.perf_counter()
    sweep_case, sweep_plan = preflight(out, sweep_case)
    n = sweep_case.settings["draws"]
    with run_folder.claim(out, "sweep", shared=True):
        record = pin(out, sweep_case, ignore_provenance, first_writer=True)
        store = chunk_store(out, record)
        worker_id = w.worker_id or default_worker_id()
        claims = ClaimStore(out, worker_id, w.lease_s).create()
        devs = list(devices or jax.local_devices())
        before = n - sum(b - a for a, b in store.missing(n))
        bar = Progress(n - before, n_done=before, n_all=n, enabled=progress,
                       label=f"sweep {out.name} [worker {worker_id}; all workers' draws]")

        def on_block(done, total_now, metrics):  # the bar: the run's draws on disk, by every worker
            bar.progress_fn(metrics["draws_on_disk"] - before, total_now, metrics)
            if progress_fn is not None:
                progress_fn(done, total_now, {**metrics, "done_before": before})

        try:
            worked = queue.work(sweep_case, sweep_plan, store, claims, w.shard, on_block, devs, w.poll_s,
                                stop_after_chunks)
        finally:
            bar.close()
        if not worked.complete:
            return None
        lease = queue.finish_claim(claims, w.poll_s)
        if lease is None:
            if progress:
                print(f"sweep {out.name}: every chunk is on disk; another worker finished the run", flush=True)
            return None
        with queue.heartbeat(claims, [lease]):
            summary = sweep_report.finish(out, sweep_case, sweep_plan, store, record, devices=len(devs),
                                          executor="queue", workers=len({x.worker for x in claims.history()}),
                                          wall_s=time.perf_counter() - t_start,
                                          computed=worked.computed, compute_s=worked.compute_s, figures=figures,
                                          fmt=fmt)
            from .report import write_sweep
            write_sweep(out, summary, snapshot(sweep_case), snapshot(resolve()), figures)
        claims.done(lease)
    if progress:
        print(sweep_report.headline(summary, out, fmt))
    return summary


def _run_claimed(out, sweep_case, plan, t_start, progress, devices, figures, stop_after_chunks, ignore_provenance,
                 fmt, progress_fn, runner=None):
    from . import sweep_report
    n = sweep_case.settings["draws"]
    record = pin(out, sweep_case, ignore_provenance)
    store = chunk_store(out, record)

    devs = list(devices or jax.local_devices())
    sched = executor.schedule(sweep_case, plan, store)
    total = sum(b - a for a, b in sched.chunks)
    bar = Progress(total, n_done=sched.done_before, n_all=n, enabled=progress, label=f"sweep {out.name}")

    def on_block(done, total_now, metrics):
        bar.progress_fn(done, total_now, metrics)
        if progress_fn is not None:
            progress_fn(done, total_now, {**metrics, "done_before": sched.done_before})

    try:
        ex = executor.execute(sweep_case, plan, store, sched.chunks, progress_fn=on_block, devices=devs,
                              stop_after_chunks=stop_after_chunks, runner=runner and runner(record))
    finally:
        bar.close()  # also on an error or Ctrl-C: the bar's line ends
    if not ex.complete:
        return None
    summary = sweep_report.finish(out, sweep_case, plan, store, record, devices=1 if runner else ex.devices,
                                  executor="ray" if runner else "local", workers=ex.devices if runner else 1,
                                  wall_s=time.perf_counter() - t_start, computed=total, compute_s=ex.compute_s,
                                  figures=figures, fmt=fmt)
    from .report import write_sweep  # report.md: rewritten by every run that completes, resumed or not
    write_sweep(out, summary, snapshot(sweep_case), snapshot(resolve()), figures)
    if progress:
        print(sweep_report.headline(summary, out, fmt))
    return summary
