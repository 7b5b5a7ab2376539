"""Running a sweep's blocks on every device and storing them chunk by chunk.

:func:`schedule` says which chunks a run still owes (the chunk grid is fixed by the run,
and a rerun skips every draw a chunk file already holds); :func:`execute` computes them. Two
grids: chunks (``sweep.chunk`` draws, the unit of storage and of a queue worker's claims) and block
cells (``block`` draws, the unit of computation). Draw i always runs in lane ``i mod block`` of
cell ``i // block``, so its bits depend neither on the chunk size nor on where a run resumed
(:mod:`jaxhybrid.sweep.block`). The work is grouped by cell: one block call per cell serves
every piece of the chunks asked for in it, one worker thread per device taking the next cell,
and each chunk goes to the :class:`~jaxhybrid.sweep.store.ChunkStore` once all its draws are
back. A ``kill -9`` loses at most the chunks in flight, and a resume is bit-identical to an
uninterrupted run. Progress goes to ``progress_fn(done, total, metrics)`` after each block call
(``done`` of the ``total`` draws of this call, padding lanes not counted; Brax's callback style;
metrics: ``draws_per_s`` and ``failures``, the draws so far whose status is not ok), never to a
stream.
"""
from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import numpy as np
from jax.sharding import SingleDeviceSharding

from ..loop.devices import DeviceThreads
from . import block
from .block import Plan, Sweep
from .store import ChunkStore, chunk_arrays, chunk_grid

ProgressFn = Callable[[int, int, dict], None]


class Schedule(NamedTuple):
    chunks: list       # (start, stop) of the chunks still missing, in order
    chunk: int         # the chunk size of the grid
    done_before: int   # draws already stored when the run (re)started


def schedule(sweep_case: Sweep, plan: Plan, store: ChunkStore) -> Schedule:
    """The chunks a run still owes: the grid is ``sweep.chunk`` draws (0: one block), fixed by
    the run alone, never by a process's device count, so every worker of a queue and every
    resume agree on it."""
    n = sweep_case.settings["draws"]
    chunk = chunk_size(sweep_case, plan)
    todo = chunk_grid(store.missing(n), chunk)
    return Schedule(todo, chunk, n - sum(b - a for a, b in todo))


def chunk_size(sweep_case: Sweep, plan: Plan) -> int:
    """Draws per chunk file: ``sweep.chunk``, or one block."""
    return sweep_case.settings["chunk"] or plan.block


class Executed(NamedTuple):
    computed: int      # draws computed by this call
    compute_s: float
    devices: int
    complete: bool     # False when stopped early (stop_after_chunks)


def cells(chunks: list, width: int) -> list:
    """The block cells that hold the draws of ``chunks``, in order of first need: ``(c, pieces)``
    with cell ``c`` the draws ``[c * width, (c + 1) * width)`` and ``pieces`` the
    ``(chunk position, start, stop)`` parts of the chunks that fall in it, in draw order. One
    block call per cell serves every piece (so a chunk smaller than the block does not multiply
    the calls); draw i is lane ``i - c * width = i mod width``."""
    out: dict[int, list] = {}
    for ci, (a, b) in enumerate(chunks):
        s = a
        while s < b:
            e = min(b, (s // width + 1) * width)
            out.setdefault(s // width, []).append((ci, s, e))
            s = e
    return [(c, sorted(pieces, key=lambda x: x[1])) for c, pieces in out.items()]


class CellResult(NamedTuple):
    """One block cell's results: the ``(chunk position, start, stop)`` pieces it served (in draw
    order) and their draws' summaries, series and drawn values (host arrays, padding dropped)."""
    pieces: list
    summary: object
    series: object
    values: dict


def compute_cell(sweep_case: Sweep, plan: Plan, job, device=None, params=None, basis=None) -> CellResult:
    """The block program on one cell ``job = (c, pieces)`` of :func:`cells`: draw i in lane
    ``i - c * block``, the lanes no piece needs padded (:func:`~jaxhybrid.sweep.block.pad`), on
    ``device`` (default: the first local device) with ``params`` and ``basis`` already placed
    there (default: the plan's). The same function serves the local threads and a cluster's
    tasks (:mod:`jaxhybrid.app.cluster`), so a draw's bits do not depend on who runs it."""
    dev = device or jax.local_devices()[0]
    put = lambda x: jax.device_put(x, SingleDeviceSharding(dev))
    c, pieces = job
    idx = np.concatenate([np.arange(s, e) for _, s, e in pieces])
    lanes = idx - c * plan.block
    nums, keys, values = block.numbers_for(sweep_case, plan, idx)
    nums, keys = block.pad(plan, nums, keys, plan.block, lanes)
    res = block.block_program(plan.config, plan.stride, plan.drawn, put(plan.params) if params is None else params,
                              put(plan.basis) if basis is None else basis, put(nums), put(keys))
    summ, series = jax.tree_util.tree_map(lambda x: np.asarray(x)[lanes], res)
    return CellResult(pieces, summ, series, values)


def local_cells(sweep_case: Sweep, plan: Plan, jobs: list, devices=None) -> DeviceThreads:
    """The local runner of :func:`execute`: :class:`~jaxhybrid.loop.devices.DeviceThreads` over
    the cells, the plan's parameters and basis placed on each device once."""
    devs = list(devices or jax.local_devices())
    placed = block.placed(plan, devs)
    return DeviceThreads(jobs, lambda job, dev: compute_cell(sweep_case, plan, job, dev, *placed[dev]), devs)


def execute(sweep_case: Sweep, plan: Plan, store: ChunkStore, chunks: list, progress_fn: ProgressFn | None = None,
            devices=None, stop_after_chunks: int | None = None, runner=None) -> Executed:
    """Compute the draws of ``chunks`` and write each chunk to ``store`` once all its draws are back.

    The work is the block cells of the grid ``k * block`` that hold the chunks' draws
    (:func:`cells`): draw i runs in lane ``i mod block`` of cell ``i // block``, whatever the
    chunk size and the resume point, so its bits are always the same (XLA's vectorised code
    rounds float32 differently in different lanes). The cell's lanes this call does not need
    (draws of other chunks, of other workers, or past the last draw) are padding: copies of a
    needed draw of the cell (:func:`~jaxhybrid.sweep.block.pad`), dropped after the call.

    ``runner(jobs)``: what computes the cells, an object with ``devices`` (a count),
    ``results()`` (each cell's :class:`CellResult`, in any order) and ``close(wait)``; default
    :func:`local_cells` on ``devices`` (a cluster's tasks: :mod:`jaxhybrid.app.cluster`)."""
    total = sum(b - a for a, b in chunks)
    jobs = cells(chunks, plan.block)
    cells_of = runner or (lambda js: local_cells(sweep_case, plan, js, devices))
    parts: dict[int, list] = {}                   # chunk position -> its pieces back so far
    owed = {ci: b - a for ci, (a, b) in enumerate(chunks)}  # draws of each chunk not back yet
    written, computed, failures = 0, 0, 0
    t_compute = time.perf_counter()

    def write(ci):
        a, b = chunks[ci]
        got = sorted(parts.pop(ci), key=lambda x: x[0])
        cat = lambda xs: jax.tree_util.tree_map(lambda *v: np.concatenate(v), *xs)
        store.write(a, b, chunk_arrays(np.arange(a, b), cat([x[1] for x in got]), cat([x[2] for x in got]),
                                       {k: np.concatenate([x[3][k] for x in got]) for k in got[0][3]}))

    run = cells_of(jobs)
    early = False
    try:
        for pieces, summ, series, values in run.results():
            computed += sum(e - s for _, s, e in pieces)
            failures += int(np.count_nonzero(summ.flags))
            if progress_fn is not None:
                elapsed = time.perf_counter() - t_compute
                progress_fn(computed, total, {"draws_per_s": computed / elapsed if elapsed > 0 else 0.0,
                                              "failures": failures})
            at, ready = 0, []
            for ci, s, e in pieces:  # the cell's results, piece by piece (in draw order)
                take = lambda x, lo=at, hi=at + e - s: x[lo:hi]
                parts.setdefault(ci, []).append((s, jax.tree_util.tree_map(take, summ),
                                                 jax.tree_util.tree_map(take, series),
                                                 {k: take(v) for k, v in values.items()}))
                at += e - s
                owed[ci] -= e - s
                if not owed[ci]:
                    ready.append(ci)
            for ci in ready:  # every chunk whose last draws this cell brought, in draw order
                write(ci)
                written += 1
                if stop_after_chunks is not None and written >= stop_after_chunks:
                    early = True
                    return Executed(computed, time.perf_counter() - t_compute, run.devices, False)
    finally:
        run.close(wait=early)
    return Executed(computed, time.perf_counter() - t_compute, run.devices, True)
