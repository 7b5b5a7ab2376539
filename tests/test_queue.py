"""The sweep's work queue (issue 34): claim files, leases and takeovers (jaxhybrid.sweep.claims), the
order a shard tries the chunks in (jaxhybrid.sweep.worker), and the folder lock shared by the
workers. Real processes (a stopped worker, two workers beside it) are in tests/test_sweep.py."""
from __future__ import annotations

import random
import threading

import pytest

from jaxhybrid.app import run_folder
from jaxhybrid.errors import RunError
from jaxhybrid.sweep import worker
from jaxhybrid.sweep.claims import ClaimStore, task_name


class Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def _contend(tmp_path, tasks, n_threads, clock=None):
    """Every thread (its own worker id) tries every task in its own order, all at once; returns the
    wins per task."""
    wins = {t: [] for t in tasks}
    lock, start = threading.Lock(), threading.Barrier(n_threads)

    def run(i):
        store = ClaimStore(tmp_path, f"w{i}", 60.0, clock or Clock())
        order = list(tasks)
        random.Random(i).shuffle(order)
        start.wait()
        for t in order:
            if store.try_claim(t) is not None:
                with lock:
                    wins[t].append(i)

    ClaimStore(tmp_path, "setup", 60.0).create()
    threads = [threading.Thread(target=run, args=(i,)) for i in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return wins


def test_claims_are_exclusive_under_contention(tmp_path):
    """Eight workers claiming 60 tasks at once: each task has exactly one winner, and its claim
    file names that winner."""
    tasks = [task_name(4 * k, 4 * k + 4) for k in range(60)]
    wins = _contend(tmp_path, tasks, 8)
    assert all(len(w) == 1 for w in wins.values()), {t: w for t, w in wins.items() if len(w) != 1}
    assert len({w[0] for w in wins.values()}) > 1  # the work did spread
    reader = ClaimStore(tmp_path, "reader", 60.0)
    for t, (i,) in wins.items():
        lease = reader.current(t)
        assert (lease.worker, lease.generation) == (f"w{i}", 0)
    assert not list((tmp_path / "claims").glob(".tmp-*"))  # no temporary file left behind


def test_an_ended_lease_is_taken_over_once_and_a_live_or_done_one_never(tmp_path):
    clock = Clock()
    a, b, c = (ClaimStore(tmp_path, name, 10.0, clock).create() for name in "abc")
    la = a.try_claim("finish")
    assert la.generation == 0 and a.try_claim("finish") == la  # its own live claim
    clock.t += 5
    assert b.try_claim("finish") is None  # a's lease holds for 10 s
    la = a.renew(la)
    clock.t += 9  # 14 s after the claim, 9 after the renewal: still held
    assert b.try_claim("finish") is None
    clock.t += 2  # a stopped renewing: its lease ended
    lb = b.try_claim("finish")
    assert lb.generation == 1 and lb.worker == "b"
    assert a.renew(la) is None  # a sees it was taken over
    assert c.try_claim("finish") is None  # b's lease is live
    b.done(lb)
    clock.t += 1e6
    assert c.try_claim("finish") is None and c.current("finish").done  # done stays done


def test_a_takeover_has_one_winner_under_contention(tmp_path):
    """Eight workers take over 30 tasks whose leases all ended: generation 1 of each, once."""
    clock = Clock()
    old = ClaimStore(tmp_path, "dead", 10.0, clock).create()
    tasks = [f"t{k}" for k in range(30)]
    for t in tasks:
        assert old.try_claim(t).generation == 0
    clock.t += 11
    wins = _contend(tmp_path, tasks, 8, clock)
    assert all(len(w) == 1 for w in wins.values())
    reader = ClaimStore(tmp_path, "reader", 10.0, clock)
    assert all(reader.current(t).generation == 1 for t in tasks)


def test_a_damaged_claim_counts_as_ended(tmp_path):
    store = ClaimStore(tmp_path, "w", 60.0, Clock()).create()
    (tmp_path / "claims" / "finish.0.json").write_text("{not json")
    lease = store.try_claim("finish")
    assert lease is not None and lease.generation == 1


def test_a_shard_tries_its_cells_first_then_helps():
    todo = [(4 * k, 4 * k + 4) for k in range(7)]
    assert worker.claim_order(todo, 4, (1, 3)) == [todo[1], todo[4], todo[0], todo[2], todo[3], todo[5], todo[6]]
    assert worker.claim_order(todo, 4, (0, 1)) == todo


def test_workers_share_the_folder_and_a_run_alone_is_refused_beside_them(tmp_path):
    """Queue workers hold the folder's lock shared: another worker joins, a run that wants the
    folder alone is refused (and a worker is refused beside such a run)."""
    out = tmp_path / "run"
    with run_folder.claim(out, "sweep", shared=True), run_folder.claim(out, "sweep", shared=True):
        with pytest.raises(RunError, match="in use by .*--worker"):
            with run_folder.claim(out, "sweep"):
                pass
    with run_folder.claim(out, "sweep"):
        with pytest.raises(RunError, match="a queue worker joins only workers"):
            with run_folder.claim(out, "sweep", shared=True):
                pass


@pytest.mark.parametrize("flags, match", [
    (["--shard", "2/2"], r"--shard 2/2: K must be in \[0, N\)"),
    (["--shard", "one/2"], r"--shard 'one/2': must be K/N"),
    (["--worker", "--lease", "0"], r"--lease 0: must be > 0"),
    (["--worker", "--method", "subset"], r"--worker: a plain sweep's queue"),
])
def test_bad_queue_flags_exit_2_naming_them(tmp_path, capsys, flags, match):
    import re

    from jaxhybrid.app import cli
    assert cli.main(["sweep", "--out", str(tmp_path / "run"), "--quiet", *flags]) == 2
    err = capsys.readouterr().err
    assert re.search(match, err), err
    assert not (tmp_path / "run" / "chunks").exists()
