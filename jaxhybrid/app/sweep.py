"""``jaxhybrid sweep``: the command around the sweep library (:mod:`jaxhybrid.sweep`): the
``[sweep]`` and ``[uncertainty]`` tables, the run folder (``config.toml`` and ``sweep.json``
pin it; a different sweep in the same folder is refused), progress, and the report.
"""
from __future__ import annotations

import copy
import hashlib
import json
import time
from pathlib import Path

import jax
import numpy as np

from ..errors import ConfigError
from ..files import write_text
from ..sweep import executor
from ..sweep.block import Sweep, plan, series_stride
from ..sweep.store import ChunkStore
from ..sweep.uncertainty import draw_values
from . import config as config_mod
from . import uncertainty
from .config import Field
from .progress import Progress

SWEEP_SCHEMA = {
    "seed": Field(0, "seed of the draws: draw i depends only on (seed, i)", 0, 2**31 - 1, kind="int"),
    "draws": Field(4096, "number of draws", 1, 10**8, kind="int"),
    "block": Field(0, "draws vmapped per device in one compiled call (0: the largest power of two "
               "<= 1024 that fits memory_budget_mb and is not far above draws/2); part of the float32 round-off, pinned per run folder",
               0, 65536, kind="int"),
    "chunk": Field(0, "draws per checkpoint file (0: one block per device); does not change results",
               0, 10**8, kind="int"),
    "memory_budget_mb": Field(1024.0, "device memory for the blocks in flight, per device [MiB]",
                              1.0, 1e7),
    "series_dt": Field(0.1, "sampling period of the stored error series (the envelope figure) [s]",
                       0.0, 60.0, lo_open=True),
}

# The tables a sweep or tune config has beyond the experiment's (read here and by app.tune).
OTHER_SECTIONS = ("sweep", "uncertainty", "tune")

# Settings that change no result: they may differ between a run and its resume.
RESULT_NEUTRAL = ("draws", "chunk", "memory_budget_mb")


def resolve(*overrides) -> Sweep:
    """Defaults, then each override (a dict or a TOML path: experiment sections plus [sweep] and
    [uncertainty]) in order; every field validated before anything compiles."""
    sweep_tab, unc_tab, rest = {}, {}, []
    for ov in overrides:
        if ov is None:
            continue
        where = config_mod.source(ov)
        d = config_mod.load_toml(ov) if isinstance(ov, (str, Path)) else copy.deepcopy(ov)
        d.pop("tune", None)  # a tuning config is a sweep config plus [tune] (jaxhybrid.app.tune)
        tab = d.pop("sweep", None) or {}
        if not isinstance(tab, dict):
            raise ConfigError(f"{where}[sweep] must be a table of settings, got {tab!r}", field="sweep")
        config_mod.check_table(where, "sweep", tab, SWEEP_SCHEMA)  # names the file of a bad setting
        sweep_tab.update(tab)
        u = d.pop("uncertainty", None)
        if u is not None:
            if not isinstance(u, dict):
                raise ConfigError(f"{where}[uncertainty] must be a table", field="uncertainty")
            for k, v in u.items():
                unc_tab[k] = v
        rest.append(d)
    cfg = config_mod.resolve(*rest, other_sections=OTHER_SECTIONS)
    settings = config_mod.check_table("", "sweep", sweep_tab, SWEEP_SCHEMA)
    model = uncertainty.parse(unc_tab, cfg["scenario"], cfg["plant"]["kind"])
    series_steps = settings["series_dt"] / (cfg["integrator"]["dt"] * cfg["integrator"]["record_every"])
    if abs(series_steps - round(series_steps)) > 1e-6 or series_stride(cfg, settings) < 1:
        raise ConfigError(f"sweep.series_dt = {settings['series_dt']!r}: must be a whole multiple of the "
                          f"record period integrator.dt * integrator.record_every = "
                          f"{cfg['integrator']['dt'] * cfg['integrator']['record_every']:g} s", field="sweep.series_dt")
    return Sweep(cfg, model, settings)


def snapshot(sw: Sweep) -> str:
    """The run folder's config.toml: everything that defines the results."""
    m = sw.model.to_dict()
    tables = {"sweep": sw.settings, "uncertainty": {"estimates": m.pop("estimates")},
              **{f"uncertainty.{name}": body for name, body in m.items()}}
    return config_mod.to_toml(sw.cfg) + extra_tables(tables)


def extra_tables(tables: dict) -> str:
    """TOML of the tables a run adds after the experiment config, one blank line after each."""
    return "".join(config_mod.to_toml({name: body}) + "\n" for name, body in tables.items())


def fingerprint(sw: Sweep) -> str:
    s = {k: v for k, v in sw.settings.items() if k not in RESULT_NEUTRAL}
    text = json.dumps([sw.cfg, s, sw.model.to_dict()], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def check(sw: Sweep, indices) -> None:
    """Every draw's values are in range, before anything compiles (cheap: host numpy)."""
    values = draw_values(sw.model, sw.cfg["scenario"], sw.settings["seed"], indices)
    uncertainty.check_values(values, sw.cfg["scenario"], sw.cfg["controller"], indices)
    uncertainty.check_estimates(values, sw.cfg["scenario"], sw.cfg["controller"], sw.model.estimates, indices)


def pin(out: Path, sw: Sweep, process_index: int) -> None:
    """config.toml + sweep.json pin what the folder holds; a different sweep is refused."""
    meta = out / "sweep.json"
    fp = fingerprint(sw)
    if meta.exists():
        old = json.loads(meta.read_text())
        if old["fingerprint"] != fp:
            raise ConfigError(f"{out}: holds a sweep of another configuration (fingerprint {old['fingerprint']}, "
                              f"this one {fp}; see {out / 'config.toml'}); use another --out, or the same "
                              f"config (only sweep.draws, sweep.chunk and sweep.memory_budget_mb may change)",
                              field="--out")
    if process_index == 0:
        write_text(out / "config.toml", snapshot(sw))
        write_text(meta, json.dumps({"fingerprint": fp, "block": sw.settings["block"]}, indent=1))


def pinned_block(out_dir) -> int | None:
    """The block size a run folder was started with (a resume must keep it)."""
    meta = Path(out_dir) / "sweep.json"
    return json.loads(meta.read_text())["block"] if meta.exists() else None


def run(out_dir, sw: Sweep, progress: bool = True, devices=None, process_index: int = 0,
        process_count: int = 1, figures: bool = True, stop_after_chunks: int | None = None) -> dict | None:
    """Run (or resume) the sweep into ``out_dir``; returns the summary dict (process 0), or None
    from the other processes of a multi-process run and when stopped early."""
    from . import sweep_report
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store = ChunkStore(out).create()
    n = sw.settings["draws"]
    check(sw, np.arange(n))
    if not sw.settings["block"] and pinned_block(out):  # a resume keeps the folder's block size
        sw = sw._replace(settings={**sw.settings, "block": pinned_block(out)})
    p = plan(sw)
    sw = sw._replace(settings={**sw.settings, "block": p.block})
    pin(out, sw, process_index)

    devs = list(devices or jax.local_devices())
    sched = executor.schedule(sw, p, store, len(devs), process_index, process_count)
    total = sum(b - a for a, b in sched.chunks)
    bar = Progress(total, n_done=sched.done_before, n_all=n, enabled=progress,
                   label=f"sweep {out.name}" + (f" [process {process_index}/{process_count}]"
                                                 if process_count > 1 else ""))
    ex = executor.execute(sw, p, store, sched.chunks, progress_fn=bar.progress_fn, devices=devs,
                           stop_after_chunks=stop_after_chunks)
    bar.close()
    if not ex.complete or process_index != 0:
        return None
    if process_count > 1:
        executor.wait_for_all(store, n)
    summary = sweep_report.finish(out, sw, p, devices=len(devs), process_count=process_count,
                                  wall_s=time.perf_counter() - t_start, computed=total, compute_s=ex.compute_s,
                                  figures=figures)
    if progress:
        print(sweep_report.headline(summary, out))
    return summary
