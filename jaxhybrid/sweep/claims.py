"""The claims of a sweep's work queue (issue 34): any number of independent workers share one
run folder's chunk grid by claim files, with no coordinator and no collective.

A claim of a task (a chunk, ``START-STOP``, or ``finish``: the table, summary and report) is the
file ``claims/TASK.G.json``, G its *generation*. It is made whole in a private file and then
hard-linked to its name (``os.link`` fails when the name exists, atomically, on a local disk and
over NFS), so exactly one worker creates each generation, and a reader never sees half a claim.
It holds the worker's id, host and pid and the end of its *lease* (unix time)
(:func:`jaxhybrid.files.create_exclusive`). The worker renews
its lease while it works (rewriting its own generation's file, :meth:`ClaimStore.renew`); one
that dies or is stopped stops renewing, and once the lease has ended another worker takes the
task over by creating generation G + 1 (exclusively again: one winner). A task is done when its
result is on disk (a chunk's file, written atomically by :class:`~jaxhybrid.sweep.store.ChunkStore`);
a claim marked done (:meth:`ClaimStore.done`) only says so early, for ``finish`` and for status.

The store writes only under ``claims/`` of the folder the command hands it. Leases compare the
workers' clocks: hosts that share a folder need clocks in step to well under ``lease_s``
(NTP keeps them within milliseconds).
"""
from __future__ import annotations

import json
import os
import re
import socket
import time
from pathlib import Path
from typing import Callable, NamedTuple

from ..files import create_exclusive, write_text

CLAIM_RE = re.compile(r"^(?P<task>[A-Za-z0-9_-]+)\.(?P<gen>\d+)\.json$")


class Lease(NamedTuple):
    """One generation of a task's claim: who holds it and until when."""

    task: str
    generation: int
    worker: str
    host: str
    pid: int
    expires: float   # unix time the lease ends unless renewed
    done: bool = False

    def live(self, now: float) -> bool:
        return self.done or now < self.expires


def task_name(start: int, stop: int) -> str:
    """A chunk's task: its draw range, as its chunk file is named."""
    return f"{start:09d}-{stop:09d}"


def default_worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


class ClaimStore:
    """The claim files of one run folder, ``DIR/claims/``, as worker ``worker`` sees them.
    ``lease_s``: how long a claim holds without renewal; ``clock``: unix time (tests pass their
    own)."""

    def __init__(self, folder, worker: str, lease_s: float, clock: Callable[[], float] = time.time):
        self.folder = Path(folder) / "claims"
        self.worker = worker
        self.lease_s = float(lease_s)
        self.clock = clock

    def create(self) -> "ClaimStore":
        self.folder.mkdir(parents=True, exist_ok=True)
        return self

    def path(self, task: str, generation: int) -> Path:
        return self.folder / f"{task}.{generation}.json"

    def leases(self) -> dict[str, Lease]:
        """Every task's newest generation (for status)."""
        newest: dict[str, Lease] = {}
        for lease in self.history():
            if lease.task not in newest or lease.generation > newest[lease.task].generation:
                newest[lease.task] = lease
        return newest

    def history(self) -> list[Lease]:
        """Every generation of every task's claim, by task and generation (for status)."""
        found = []
        if self.folder.is_dir():
            for f in self.folder.iterdir():
                m = CLAIM_RE.match(f.name)
                if m:
                    found.append((m["task"], int(m["gen"])))
        return [x for x in (self._read(t, g) for t, g in sorted(found)) if x is not None]

    def current(self, task: str) -> Lease | None:
        """The task's newest generation, or None when nobody has claimed it."""
        g = self._newest(task)
        return None if g is None else self._read(task, g)

    def _newest(self, task: str) -> int | None:
        g = None
        while self.path(task, 0 if g is None else g + 1).exists():
            g = 0 if g is None else g + 1
        return g

    def _read(self, task: str, generation: int) -> Lease | None:
        try:
            d = json.loads(self.path(task, generation).read_text())
            return Lease(task, generation, str(d["worker"]), str(d["host"]), int(d["pid"]), float(d["expires"]),
                         bool(d.get("done", False)))
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError):
            # not a claim this code wrote (claims are whole when they appear): an expired one, so that
            # a damaged file delays its task by no more than one takeover
            return Lease(task, generation, "?", "?", -1, float("-inf"))

    def _write(self, lease: Lease, exclusive: bool) -> bool:
        body = json.dumps({"worker": lease.worker, "host": lease.host, "pid": lease.pid, "expires": lease.expires,
                           "done": lease.done})
        path = self.path(lease.task, lease.generation)
        if exclusive:
            return create_exclusive(path, body)
        write_text(path, body)
        return True

    def try_claim(self, task: str) -> Lease | None:
        """The task's lease for this worker, or None: it is held by a live lease of another
        worker, or done. A task nobody claimed gets generation 0; one whose lease ended is taken
        over with the next generation; either way only one worker wins (module docstring)."""
        now = self.clock()
        cur = self.current(task)
        if cur is not None:
            if cur.done or (cur.live(now) and (cur.worker, cur.pid) != (self.worker, os.getpid())):
                return None
            if cur.live(now):  # this worker's own live claim
                return cur
        lease = Lease(task, 0 if cur is None else cur.generation + 1, self.worker, socket.gethostname(),
                      os.getpid(), now + self.lease_s)
        return lease if self._write(lease, exclusive=True) else None

    def renew(self, lease: Lease) -> Lease | None:
        """The lease extended by lease_s from now, or None where another worker has taken the task
        over (a newer generation exists: this worker no longer holds it)."""
        if self.path(lease.task, lease.generation + 1).exists():
            return None
        new = lease._replace(expires=self.clock() + self.lease_s)
        self._write(new, exclusive=False)
        return new

    def done(self, lease: Lease) -> None:
        """Mark the task done (its result is on disk)."""
        self._write(lease._replace(done=True), exclusive=False)
