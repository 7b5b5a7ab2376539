"""A draw's numbers do not depend on how the sweep is cut (issue 30): draw i always runs in lane
``i mod block`` of the block cell ``i // block``, whatever the chunk size, the resume point or
the process count, so every per-draw array is byte-identical in float32 (x64 off, as users run
it; XLA CPU's vectorised code rounds float32 differently in different lanes of one program).

Every test here runs the one compiled block program (the same config, block width and static
settings), on a 2-s horizon, on one device."""
from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from jax.sharding import SingleDeviceSharding

from jaxhybrid.app import sweep
from jaxhybrid.sweep import block, executor, store

BLOCK = 8
DEVICES = jax.local_devices()[:1]  # one device: the block program is compiled once for the file
# 2 s: on a 1-s horizon the lanes happened to round alike (measured), on 2 s they do not. A 2-mm
# gap: most draws touch by 0.5 s, so the steady-state window [1, 2] s (after contact) has numbers.
LANES = {"integrator": {"duration": 2.0, "dtype": "float32"}, "metrics": {"steady_start": 1.0},
         "scenario": {"gap": 0.002},
         "sweep": {"draws": 96, "block": BLOCK, "series_dt": 0.5}}


@pytest.fixture(scope="module", autouse=True)
def float32_as_users_run_it():
    """x64 off for this file (another test may have turned it on), restored afterwards."""
    was = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    yield
    jax.config.update("jax_enable_x64", was)


_PLAN = block.plan


def _plan(sw):
    """block.plan, once for the file: it traces the whole rollout for its memory bounds (several
    seconds a call here); the Plan holds neither the draws nor the chunk (the block is explicit),
    so the sweeps of this file share one."""
    key = json.dumps([sw.cfg, {k: v for k, v in sw.settings.items() if k not in ("draws", "chunk")},
                      sw.model.to_dict()], sort_keys=True, default=str)
    if key not in _PLANS:
        _PLANS[key] = _PLAN(sw)
    return _PLANS[key]


_PLANS: dict = {}


@pytest.fixture(scope="module", autouse=True)
def one_plan():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sweep, "plan", _plan)
        yield


def _sweep(**settings):
    return sweep.resolve(LANES, {"sweep": settings})


def _run(out, progress_fn=None, stop_after_chunks=None, **settings):
    return sweep.run(out, _sweep(**settings), progress=False, figures=False, progress_fn=progress_fn,
                     devices=DEVICES, stop_after_chunks=stop_after_chunks)


def _same(got: dict, want: dict, n: int):
    assert got.keys() == want.keys()
    for k in got:
        assert len(got[k]) == n, k
        assert got[k].tobytes() == want[k][:n].tobytes(), k  # byte for byte (NaN payloads too)


def _chunks(out) -> list:
    return [(a, b) for a, b, _ in store.ChunkStore(out).existing()]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted 96-draw run (chunk = one block) and its per-draw results."""
    out = tmp_path_factory.mktemp("lanes") / "ref"
    _run(out)
    ref = sweep.load(out)
    assert ref["m.peak_xi_m"].dtype == np.float32 and len(ref["index"]) == 96
    return out, ref


def test_the_other_lanes_do_not_touch_a_draws_float32_bits(reference):
    """The premise of the tests below: the content of the other lanes of a block (the padding,
    other draws) does not touch a draw's bits. Whether a draw computed in another lane of the
    same block program has other bits (round-off, grown over the rollout) depends on how XLA
    vectorises the step: it had with the RK4 stages written out four times (the lane grid's
    reason), and has not in this block since the stages are one scan (2026-12-25); the grid
    keeps every draw in its lane, so a sweep reproduces itself either way. Here: draw i moved to
    lane i + 1 is itself in lane i to float32 round-off (its bits not asserted), and draws 3.. in
    their own lanes with other neighbours are equal to the bit."""
    _, ref = reference
    sw = _sweep()
    p = _plan(sw)
    put = lambda x: jax.device_put(x, SingleDeviceSharding(DEVICES[0]))  # as the executor places a block

    def lanes(indices):
        nums, keys, _ = block.numbers_for(sw, p, np.asarray(indices))
        res = block.block_program(p.config, p.stride, p.drawn, put(p.params), put(p.basis), put(nums), put(keys))
        summ, series = jax.tree_util.tree_map(np.asarray, res)
        return {**{f"m.{k}": v for k, v in summ._asdict().items()},
                **{f"s.{k}": v for k, v in series._asdict().items()}}

    shifted = lanes(np.roll(np.arange(BLOCK), 1))  # draw i in lane i + 1
    for k in shifted:  # the same draws, whichever bits the lane gives: equal to float32 round-off grown
        np.testing.assert_allclose(shifted[k][1:], ref[k][:BLOCK - 1], rtol=1e-3, atol=1e-6, err_msg=k)
    other = lanes([3] * 3 + list(range(3, BLOCK)))  # other neighbours; draws 3.. in their own lanes
    for k in other:
        assert other[k][3:].tobytes() == ref[k][3:BLOCK].tobytes(), k


@pytest.mark.parametrize("chunk", [1, 3])
def test_the_chunk_size_changes_no_draw(reference, tmp_path, chunk):
    """Chunks of 1 and 3 draws give the chunk-8 run's arrays byte for byte; one block call per
    block cell, however many chunks it serves (a chunk smaller than the block does not
    multiply the calls), and each chunk in its own file."""
    _, ref = reference
    calls = []
    _run(tmp_path / "c", lambda done, total, m: calls.append((done, total)), draws=16, chunk=chunk)
    _same(sweep.load(tmp_path / "c"), ref, 16)
    assert calls == [(8, 16), (16, 16)]
    assert _chunks(tmp_path / "c") == store.chunk_grid([(0, 16)], chunk)


def test_an_extended_run_equals_an_uninterrupted_one(reference, tmp_path):
    """90 draws, then the same folder rerun with 96: draws 90..95 fill lanes 2..7 of the cell
    that draws 88 and 89 (lanes 0, 1) were computed in; the 96 equal the uninterrupted run."""
    _, ref = reference
    out = tmp_path / "ext"
    _run(out, draws=90)
    assert _chunks(out)[-1] == (88, 90)
    calls = []
    _run(out, lambda done, total, m: calls.append((done, total, m["done_before"])), draws=96)
    assert calls == [(6, 6, 90)]
    assert _chunks(out)[-2:] == [(88, 90), (90, 96)]
    _same(sweep.load(out), ref, 96)


def test_a_resume_at_every_chunk_boundary_equals_the_uninterrupted_run(reference, tmp_path):
    """One chunk per call (stop_after_chunks=1), rerun until done: every call resumes at the
    next chunk boundary (3, 6, 9, 12, 15; chunk 6..8 crosses the cell edge at 8) and computes the rest of that
    cell's draws, the lanes already stored now padding; the 16 draws equal the uninterrupted
    run's. The stop leaves exactly one more chunk (the chunks of the same cell that are ready
    too are dropped, not written)."""
    _, ref = reference
    n, chunk = 16, 3
    grid = store.chunk_grid([(0, n)], chunk)
    out = tmp_path / "one_by_one"
    for k in range(1, len(grid)):
        assert _run(out, draws=n, chunk=chunk, stop_after_chunks=1) is None
        assert len(_chunks(out)) == k  # exactly one chunk more, the blocks in flight dropped
    assert _run(out, draws=n, chunk=chunk) is not None
    assert _chunks(out) == grid
    _same(sweep.load(out), ref, n)


@pytest.mark.parametrize("chunk, procs", [(3, 2), (4, 3)])
def test_workers_compute_only_the_cells_of_their_chunks(reference, tmp_path, chunk, procs):
    """Workers that each take the chunks k mod procs (a queue's shards, each claiming its own):
    each computes the cells that hold its chunks' draws (chunks of 3: every cell, each shared;
    chunks of 4 over 3 workers: two of the three cells each), one call per cell, into one
    folder; the union equals the one-worker run."""
    _, ref = reference
    n = 24
    sw = _sweep(draws=n, chunk=chunk)
    p = _plan(sw)
    st = store.ChunkStore(tmp_path / "mp", "fp").create()
    grid = executor.schedule(sw, p, st).chunks
    for rank in range(procs):
        mine = [c for c in grid if (c[0] // chunk) % procs == rank]
        cells = sorted({d // BLOCK for a, b in mine for d in range(a, b)})
        calls = []
        ex = executor.execute(sw, p, st, mine, lambda done, total, m: calls.append(done), devices=DEVICES)
        assert ex.complete and ex.computed == sum(b - a for a, b in mine)
        assert len(calls) == len(cells) and calls[-1] == ex.computed
    _same(st.load(n), ref, n)
