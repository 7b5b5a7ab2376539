"""The sweep's unit of storage: a *chunk*, a run of consecutive draws in one ``.npz`` file,
written atomically once all its blocks are back, and read back in draw order.

A :class:`ChunkStore` is handed to :func:`jaxhybrid.sweep.executor.execute` by the command that owns
the run folder; the library writes through it and nowhere else.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..files import write_atomic

CHUNK_RE = re.compile(r"^(\d{9})-(\d{9})\.npz$")


def missing_ranges(covered: list[tuple[int, int]], n: int) -> list[tuple[int, int]]:
    """The draw ranges in [0, n) that no (start, stop) of ``covered`` holds."""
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


def chunk_arrays(indices, summ, series, values) -> dict:
    """A chunk's arrays: ``index``, the summary ``m.*``, the series ``s.*``, the drawn ``p.*``."""
    out = {"index": np.asarray(indices, np.int64)}
    for k, v in summ._asdict().items():
        out[f"m.{k}"] = np.asarray(v)
    for k, v in series._asdict().items():
        out[f"s.{k}"] = np.asarray(v)
    for k, v in values.items():
        out[f"p.{k}"] = np.asarray(v)
    return out


class ChunkStore:
    """The chunk files of one run folder, ``DIR/chunks/START-STOP.npz``."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.chunks = self.folder / "chunks"

    def create(self) -> "ChunkStore":
        self.chunks.mkdir(parents=True, exist_ok=True)
        return self

    def path(self, start: int, stop: int) -> Path:
        return self.chunks / f"{start:09d}-{stop:09d}.npz"

    def existing(self) -> list[tuple[int, int, Path]]:
        if not self.chunks.is_dir():
            return []
        found = []
        for f in self.chunks.iterdir():
            m = CHUNK_RE.match(f.name)
            if m:
                found.append((int(m.group(1)), int(m.group(2)), f))
        return sorted(found)

    def covered(self) -> list[tuple[int, int]]:
        return [(a, b) for a, b, _ in self.existing()]

    def missing(self, n: int) -> list[tuple[int, int]]:
        return missing_ranges(self.covered(), n)

    def write(self, start: int, stop: int, arrays: dict) -> None:
        write_atomic(self.path(start, stop), lambda fh: np.savez(fh, **arrays))

    def load(self, n: int) -> dict[str, np.ndarray]:
        """Every chunk file's arrays, concatenated in draw order, for draws 0..n-1."""
        files = self.existing()
        todo = missing_ranges([(a, b) for a, b, _ in files], n)
        if todo:
            raise FileNotFoundError(f"{self.folder}: draws {todo[0][0]}..{todo[0][1] - 1} have no chunk file yet")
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


def load_results(out_dir, n: int) -> dict[str, np.ndarray]:
    """The results of draws 0..n-1 of the run folder ``out_dir`` (:meth:`ChunkStore.load`)."""
    return ChunkStore(out_dir).load(n)
