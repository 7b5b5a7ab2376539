"""``jaxhybrid sweep``: Monte-Carlo robustness sweeps, chunked, resumable and spread over devices.

The unit of computation is a *block*: ``block`` draws vmapped in one jitted program on one
device. Draw ``i`` is lane ``i mod block`` of some block; lanes never interact, and the block
program is the same whichever device runs it, so a draw's result does not depend on the chunk
size, the device count or the process count. (A program sharded by the SPMD partitioner over
several CPU devices differs from the one-device program in float32 round-off, ~3e-5 relative,
measured; so blocks are placed whole on each device with ``SingleDeviceSharding``.)

The unit of storage is a *chunk*: a run of consecutive draws written atomically to
``DIR/chunks/`` once all its blocks are back. A rerun of the same command skips every draw a
chunk file already holds, so a ``kill -9`` loses at most the chunks in flight, and the results
are bit-identical to an uninterrupted run. ``DIR/config.toml`` pins the sweep: a rerun with
another model or seed into the same folder is refused.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import queue
import re
import sys
import threading
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import SingleDeviceSharding

from . import config as config_mod
from . import runner, scenario, uncertainty
from .config import ConfigError, Field
from .progress import Progress
from .runner import loop_module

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

# Settings that change no result: they may differ between a run and its resume.
RESULT_NEUTRAL = ("draws", "chunk", "memory_budget_mb")
IN_FLIGHT_PER_DEVICE = 1


class Sweep(NamedTuple):
    cfg: dict                            # the resolved experiment config ([scenario] ... [metrics])
    model: uncertainty.UncertaintyModel
    settings: dict                       # the resolved [sweep] table


def resolve(*overrides) -> Sweep:
    """Defaults, then each override (a dict or a TOML path: experiment sections plus [sweep] and
    [uncertainty]) in order; every field validated before anything compiles."""
    sweep_tab, unc_tab, rest = {}, {}, []
    for ov in overrides:
        if ov is None:
            continue
        where = f"{ov}: " if isinstance(ov, (str, Path)) else ""
        d = config_mod.load_toml(ov) if isinstance(ov, (str, Path)) else copy.deepcopy(ov)
        d.pop("tune", None)  # a tuning config is a sweep config plus [tune] (jaxhybrid.tune)
        tab = d.pop("sweep", None) or {}
        config_mod.check_table(where, "sweep", tab, SWEEP_SCHEMA)  # names the file of a bad setting
        sweep_tab.update(tab)
        u = d.pop("uncertainty", None)
        if u is not None:
            if not isinstance(u, dict):
                raise ConfigError(f"{where}[uncertainty] must be a table")
            for k, v in u.items():
                unc_tab[k] = v
        rest.append(d)
    cfg = config_mod.resolve(*rest)
    settings = config_mod.check_table("", "sweep", sweep_tab, SWEEP_SCHEMA)
    model = uncertainty.parse(unc_tab, cfg["scenario"], cfg["plant"]["kind"])
    series_steps = settings["series_dt"] / (cfg["integrator"]["dt"] * cfg["integrator"]["record_every"])
    if abs(series_steps - round(series_steps)) > 1e-6 or series_stride(cfg, settings) < 1:
        raise ConfigError(f"sweep.series_dt = {settings['series_dt']!r}: must be a whole multiple of the "
                          f"record period integrator.dt * integrator.record_every = "
                          f"{cfg['integrator']['dt'] * cfg['integrator']['record_every']:g} s")
    return Sweep(cfg, model, settings)


def series_stride(cfg: dict, settings: dict) -> int:
    """Records per sample of the stored error series (sweep.series_dt over the record period)."""
    return int(round(settings["series_dt"] / (cfg["integrator"]["dt"] * cfg["integrator"]["record_every"])))


def snapshot(sw: Sweep) -> str:
    """The run folder's config.toml: everything that defines the results."""
    text = config_mod.to_toml(sw.cfg)
    text += "[sweep]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in sw.settings.items()) + "\n"
    m = sw.model.to_dict()
    text += f"[uncertainty]\nestimates = {_toml(m.pop('estimates'))}\n\n"
    for name, body in m.items():
        text += f"[uncertainty.{name}]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in body.items()) + "\n"
    return text


def _toml(v):
    return config_mod.to_toml({"x": {"v": v}}).splitlines()[1].split(" = ", 1)[1]


def fingerprint(sw: Sweep) -> str:
    s = {k: v for k, v in sw.settings.items() if k not in RESULT_NEUTRAL}
    text = json.dumps([sw.cfg, s, sw.model.to_dict()], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- the block program

def make_draw(config, basis, numbers, key):
    """Draw i's truth and initial estimates from its numbers. ``basis``: the nominal scenario
    numbers the estimates scale (estimates = "nominal"), or None to scale the drawn truth
    (estimates = "truth")."""
    return scenario.make_draw(numbers, 0, config.plant, nominal=basis, key=key)


def _evaluate(config, stride, params, basis, numbers, key):
    return runner.rollout_metrics(config, params, make_draw(config, basis, numbers, key), stride)


def _block(config, stride, params, basis, numbers, keys):
    return jax.vmap(lambda n, k: _evaluate(config, stride, params, basis, n, k))(numbers, keys)


block_program = jax.jit(_block, static_argnums=(0, 1))


class Plan(NamedTuple):
    config: object     # LoopConfig
    params: object     # Params
    nominal: object    # ScenarioNumbers (unbatched): the [scenario] values the draws vary
    basis: object      # what the initial estimates scale: nominal, or None for the drawn truth
    stride: int
    dtype: object
    block: int


def plan(sw: Sweep) -> Plan:
    cfg = sw.cfg
    dtype = scenario.set_precision(cfg["integrator"]["dtype"])
    lc, params = scenario.make_config(cfg), scenario.make_params(cfg, dtype)
    nominal = scenario.scenario_numbers(cfg, dtype)
    noisy = cfg["scenario"]["force_noise_std"] > 0 or "force_noise_std" in sw.model.names
    lc = dataclasses.replace(lc, sensor_noise=bool(noisy))
    stride = series_stride(cfg, sw.settings)
    basis = nominal if sw.model.estimates == "nominal" else None
    block = sw.settings["block"] or auto_block(lc, params, nominal, basis, stride, sw.settings["memory_budget_mb"],
                                                 sw.settings["draws"])
    return Plan(lc, params, nominal, basis, stride, dtype, block)


MAX_AUTO_BLOCK = 1024


def bytes_per_draw(lc, params, nominal, basis, stride) -> int:
    """Memory of one lane, from shapes only (nothing compiled): the loop state, the probed
    estimates at the record rate (twice: the scan's stacked output and its reshaped copy) and
    the outputs."""
    loop = loop_module(lc)

    def one(n):
        draw = make_draw(lc, basis, n, jnp.zeros(2, jnp.uint32))
        state = loop.init(lc, params, draw)
        return state, loop.probe(lc, params, draw, state)
    state, probe = jax.eval_shape(one, nominal)
    out = jax.eval_shape(lambda n: _evaluate(lc, stride, params, basis, n, jnp.zeros(2, jnp.uint32)), nominal)
    size = lambda t: sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(t))
    return size(state) + 2 * lc.n_records * size(probe) + size(out)


def auto_block(lc, params, nominal, basis, stride, budget_mb, draws) -> int:
    """The largest power of two <= MAX_AUTO_BLOCK that fits the memory budget and is not far
    above half the draws (wider blocks vectorise better: 0.31 M env-steps/s per device at 256,
    0.49 M at 1024, measured; a small sweep is not padded to a wide block). It does not depend on
    the device count, so one-device and many-device runs share their round-off."""
    per = bytes_per_draw(lc, params, nominal, basis, stride)
    fit = int(budget_mb * 2**20 // (IN_FLIGHT_PER_DEVICE * per))
    if fit < 1:
        raise ConfigError(f"sweep.memory_budget_mb = {budget_mb!r}: one draw needs ~{per / 2**20:.1f} MiB "
                          f"x {IN_FLIGHT_PER_DEVICE} in flight; allowed: >= "
                          f"{IN_FLIGHT_PER_DEVICE * per / 2**20:.1f}")
    want = max(1, -(-int(draws) // 2))
    b = 1
    while b * 2 <= min(fit, MAX_AUTO_BLOCK) and b < want:
        b *= 2
    return b


def numbers_for(sw: Sweep, p: Plan, indices) -> tuple[scenario.ScenarioNumbers, np.ndarray, dict]:
    """The block program's inputs for draws ``indices``: (numbers, noise keys, drawn values)."""
    n = len(indices)
    values = uncertainty.draw_values(sw.model, sw.cfg["scenario"], sw.settings["seed"], indices)
    fields = {}
    for name in scenario.ScenarioNumbers._fields:
        base = np.asarray(getattr(p.nominal, name))
        v = values.get(name)
        fields[name] = (np.broadcast_to(base, (n,) + base.shape) if v is None else v).astype(p.dtype)
    return scenario.ScenarioNumbers(**fields), uncertainty.noise_keys(sw.settings["seed"], indices), values


def check(sw: Sweep, indices) -> None:
    """Every draw's values are in range, before anything compiles (cheap: host numpy)."""
    values = uncertainty.draw_values(sw.model, sw.cfg["scenario"], sw.settings["seed"], indices)
    uncertainty.check_values(values, sw.cfg["scenario"], sw.cfg["controller"], indices)
    uncertainty.check_estimates(values, sw.cfg["scenario"], sw.cfg["controller"], sw.model.estimates, indices)


# ----------------------------------------------------------------------------- chunk files

CHUNK_RE = re.compile(r"^(\d{9})-(\d{9})\.npz$")


def chunk_path(out: Path, start: int, stop: int) -> Path:
    return out / "chunks" / f"{start:09d}-{stop:09d}.npz"


def existing_chunks(out: Path) -> list[tuple[int, int, Path]]:
    d = out / "chunks"
    if not d.is_dir():
        return []
    found = []
    for f in d.iterdir():
        m = CHUNK_RE.match(f.name)
        if m:
            found.append((int(m.group(1)), int(m.group(2)), f))
    return sorted(found)


def write_atomic(path: Path, write) -> None:
    """Write via a temporary file in the same folder, fsync, rename: a reader (or a rerun after
    kill -9) sees the old state or the whole new file, never a part."""
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    with open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
    except OSError:
        pass


def _chunk_arrays(indices, summ, series, values) -> dict:
    out = {"index": np.asarray(indices, np.int64)}
    for k, v in summ._asdict().items():
        out[f"m.{k}"] = np.asarray(v)
    for k, v in series._asdict().items():
        out[f"s.{k}"] = np.asarray(v)
    for k, v in values.items():
        out[f"p.{k}"] = np.asarray(v)
    return out


def missing_ranges(covered: list[tuple[int, int]], n: int) -> list[tuple[int, int]]:
    todo, at = [], 0
    for a, b in sorted(covered):
        if a > at:
            todo.append((at, min(a, n)))
        at = max(at, b)
        if at >= n:
            break
    if at < n:
        todo.append((at, n))
    return [(a, b) for a, b in todo if b > a]


def chunk_grid(todo, chunk: int) -> list[tuple[int, int]]:
    """Split the missing ranges on the fixed grid k * chunk (the same in every process)."""
    out = []
    for a, b in todo:
        k = a
        while k < b:
            stop = min(b, (k // chunk + 1) * chunk)
            out.append((k, stop))
            k = stop
    return out


# ----------------------------------------------------------------------------- running

def run(out_dir, sw: Sweep, progress: bool = True, devices=None, process_index: int = 0,
        process_count: int = 1, figures: bool = True, stop_after_chunks: int | None = None) -> dict | None:
    """Run (or resume) the sweep into ``out_dir``; returns the summary dict (process 0), or None
    from the other processes of a multi-process run and when stopped early."""
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "chunks").mkdir(exist_ok=True)
    n = sw.settings["draws"]
    check(sw, np.arange(n))
    if not sw.settings["block"] and pinned_block(out):  # a resume keeps the folder's block size
        sw = sw._replace(settings={**sw.settings, "block": pinned_block(out)})
    p = plan(sw)
    sw = sw._replace(settings={**sw.settings, "block": p.block})
    _pin(out, sw, process_index)

    devs = list(devices or jax.local_devices())
    chunk = sw.settings["chunk"] or p.block * len(devs) * max(process_count, 1)
    covered = [(a, b) for a, b, _ in existing_chunks(out)]
    todo = chunk_grid(missing_ranges(covered, n), chunk)
    mine = [c for c in todo if (c[0] // chunk) % process_count == process_index]
    total = sum(b - a for a, b in mine)
    bar = Progress(total, n_done=n - sum(b - a for a, b in todo), n_all=n, enabled=progress,
                   label=f"sweep {out.name}" + (f" [process {process_index}/{process_count}]"
                                                 if process_count > 1 else ""))
    params = {d: jax.device_put(p.params, SingleDeviceSharding(d)) for d in devs}
    basis = {d: jax.device_put(p.basis, SingleDeviceSharding(d)) for d in devs}

    # Blocks of every chunk in order. One worker thread per device takes the next block, runs it
    # and waits for it: one block in flight per device (the CPU client runs every dispatched
    # program at once, so more in flight only time-shares the cores and leaves a lone tail).
    jobs = []
    for ci, (a, b) in enumerate(mine):
        for s in range(a, b, p.block):
            jobs.append((ci, s, min(s + p.block, b)))
    results, written = {}, 0
    t_compute = time.perf_counter()
    job_iter, lock, stop = iter(jobs), threading.Lock(), threading.Event()
    done: queue.Queue = queue.Queue()

    def run_block(dev, job):
        ci, s, e = job
        nums, keys, values = numbers_for(sw, p, np.arange(s, e))
        pad = p.block - (e - s)
        if pad:  # repeat the last draw: lanes are independent, the padding is dropped
            nums = jax.tree_util.tree_map(lambda x: np.concatenate([x, np.repeat(x[-1:], pad, 0)]), nums)
            keys = np.concatenate([keys, np.repeat(keys[-1:], pad, 0)])
        put = lambda x: jax.device_put(x, SingleDeviceSharding(dev))
        res = block_program(p.config, p.stride, params[dev], basis[dev], put(nums), put(keys))
        summ, series = jax.tree_util.tree_map(lambda x: np.asarray(x)[: e - s], res)
        return ci, s, e, summ, series, values

    def worker(dev):
        try:
            while not stop.is_set():
                with lock:
                    job = next(job_iter, None)
                if job is None:
                    break
                done.put(run_block(dev, job))
        except BaseException as exc:  # reported by the main thread
            done.put(exc)
        finally:
            done.put(None)

    threads = [threading.Thread(target=worker, args=(d,), daemon=True) for d in devs[:max(1, len(jobs))]]
    for t in threads:
        t.start()
    try:
        alive = len(threads)
        while alive:
            item = done.get()
            if item is None:
                alive -= 1
                continue
            if isinstance(item, BaseException):
                raise item
            ci, s, e, summ, series, values = item
            results.setdefault(ci, []).append((s, e, summ, series, values))
            bar.update(e - s)
            a, b = mine[ci]
            if sum(e2 - s2 for s2, e2, *_ in results[ci]) == b - a:
                parts = sorted(results.pop(ci), key=lambda x: x[0])
                cat = lambda xs: jax.tree_util.tree_map(lambda *v: np.concatenate(v), *xs)
                arrays = _chunk_arrays(np.arange(a, b), cat([x[2] for x in parts]), cat([x[3] for x in parts]),
                                       {k: np.concatenate([x[4][k] for x in parts]) for k in parts[0][4]})
                write_atomic(chunk_path(out, a, b), lambda fh: np.savez(fh, **arrays))
                written += 1
                if stop_after_chunks is not None and written >= stop_after_chunks:
                    bar.close()
                    return None
    finally:
        stop.set()
        # After an early stop, let the blocks in flight end (not written); on an exception or
        # Ctrl-C leave at once: the finished chunks are on disk, the rest reruns.
        for t in threads:
            t.join(timeout=None if not sys.exc_info()[0] else 0)
    bar.close()
    compute_s = time.perf_counter() - t_compute
    if process_index != 0:
        return None
    if process_count > 1:
        _wait_for_all(out, n)
    from . import sweep_report
    return sweep_report.finish(out, sw, p, devices=len(devs), process_count=process_count,
                               wall_s=time.perf_counter() - t_start, computed=total, compute_s=compute_s,
                               figures=figures, progress=progress)


def _pin(out: Path, sw: Sweep, process_index: int) -> None:
    """config.toml + sweep.json pin what the folder holds; a different sweep is refused."""
    meta = out / "sweep.json"
    fp = fingerprint(sw)
    if meta.exists():
        old = json.loads(meta.read_text())
        if old["fingerprint"] != fp:
            raise ConfigError(f"{out}: holds a sweep of another configuration (fingerprint {old['fingerprint']}, "
                              f"this one {fp}; see {out / 'config.toml'}); use another --out, or the same "
                              f"config (only sweep.draws, sweep.chunk and sweep.memory_budget_mb may change)")
    if process_index == 0:
        write_atomic(out / "config.toml", lambda fh: fh.write(snapshot(sw).encode()))
        write_atomic(meta, lambda fh: fh.write(json.dumps({"fingerprint": fp, "block": sw.settings["block"]},
                                                          indent=1).encode()))


def pinned_block(out_dir) -> int | None:
    """The block size a run folder was started with (a resume must keep it)."""
    meta = Path(out_dir) / "sweep.json"
    return json.loads(meta.read_text())["block"] if meta.exists() else None


def _wait_for_all(out: Path, n: int, poll_s: float = 0.5, timeout_s: float = 7 * 24 * 3600) -> None:
    t0 = time.monotonic()
    while missing_ranges([(a, b) for a, b, _ in existing_chunks(out)], n):
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"{out}: the other processes' chunks did not arrive")
        time.sleep(poll_s)


def load_results(out_dir, n: int) -> dict[str, np.ndarray]:
    """Every chunk file's arrays, concatenated in draw order, for draws 0..n-1."""
    out = Path(out_dir)
    files = existing_chunks(out)
    todo = missing_ranges([(a, b) for a, b, _ in files], n)
    if todo:
        raise FileNotFoundError(f"{out}: draws {todo[0][0]}..{todo[0][1] - 1} have no chunk file yet")
    parts, at = [], 0
    for a, b, f in files:
        if b <= at or a >= n:
            continue
        with np.load(f) as z:
            d = {k: z[k] for k in z.files}
        lo = at - a  # overlap with what is already taken (only after a chunk-size change)
        hi = min(b, n) - a
        parts.append({k: v[lo:hi] for k, v in d.items()})
        at = min(b, n)
    keys = parts[0].keys()
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}
