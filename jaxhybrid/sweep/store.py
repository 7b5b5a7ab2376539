"""The sweep's unit of storage: a *chunk*, a run of consecutive draws in one ``.npz`` file,
written atomically once all its blocks are back, and read back in draw order.

A :class:`ChunkStore` is handed to :func:`jaxhybrid.sweep.executor.execute` by the command that owns
the run folder; the library writes through it and nowhere else.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from ..errors import RunError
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
    """The chunk files of one run folder, ``DIR/chunks/START-STOP.npz``.

    Each chunk carries its manifest (``meta``: the run ``fingerprint``, ``start``, ``stop`` and
    the ``provenance`` digest of the process that computed it). A chunk is used only when its
    manifest names this run and the draw range its file name says; anything else in
    ``chunks/`` (a hand-made file, another run's chunk, a damaged file) is refused with
    :class:`~jaxhybrid.errors.RunError`, never silently mixed in. ``fingerprint=None`` (a reader
    without the run's config) accepts the chunks when they all carry one and the same
    fingerprint.
    """

    def __init__(self, folder, fingerprint: str | None = None, provenance: str | None = None):
        self.folder = Path(folder)
        self.chunks = self.folder / "chunks"
        self.fingerprint = fingerprint
        self.provenance = provenance
        self._checked: dict[tuple, dict] = {}  # (name, size, mtime) -> its manifest, once verified
        self._listed: set = set()

    def create(self) -> "ChunkStore":
        self.chunks.mkdir(parents=True, exist_ok=True)
        return self

    def path(self, start: int, stop: int) -> Path:
        return self.chunks / f"{start:09d}-{stop:09d}.npz"

    def existing(self) -> list[tuple[int, int, Path]]:
        """Every chunk file by name, each one's manifest verified (:meth:`manifest`)."""
        if not self.chunks.is_dir():
            return []
        found, listed = [], set()
        for f in self.chunks.iterdir():
            m = CHUNK_RE.match(f.name)
            if m:
                a, b = int(m.group(1)), int(m.group(2))
                listed.add(self._key(f))
                self.manifest(f, a, b)
                found.append((a, b, f))
        self._listed = listed
        return sorted(found)

    @staticmethod
    def _key(f: Path) -> tuple:
        st = f.stat()  # a file replaced under the same name is verified again
        return f.name, st.st_size, st.st_mtime_ns

    def manifest(self, f: Path, start: int, stop: int) -> dict:
        """The chunk's manifest, checked against this run's fingerprint and its file name."""
        key = self._key(f)
        if key in self._checked:
            return self._checked[key]
        hint = "move it out of the folder (or delete it) to recompute those draws, or use another --out"
        try:
            with np.load(f) as z:
                if "meta" not in z.files:
                    raise RunError(f"{f}: a chunk file without a run manifest (hand-made, or written by a "
                                   f"jaxhybrid before 0.2, whose folders cannot be resumed); {hint}", field="--out")
                meta = json.loads(bytes(z["meta"]).decode())
                if not isinstance(meta, dict):
                    raise ValueError("the manifest is not a JSON object")
        except RunError:
            raise
        except Exception as exc:  # a damaged or foreign file: zip, pickle or JSON errors
            raise RunError(f"{f}: an unreadable chunk file ({type(exc).__name__}: {exc}); {hint}",
                           field="--out") from None
        want = self.fingerprint
        if want is None:  # a reader without the config: every chunk must be of one run
            want = next((m.get("fingerprint") for m in self._checked.values()), meta.get("fingerprint"))
        if meta.get("fingerprint") != want:
            raise RunError(f"{f}: a chunk of another sweep (fingerprint {meta.get('fingerprint')}, this run "
                           f"{want}); {hint}", field="--out")
        if (meta.get("start"), meta.get("stop")) != (start, stop):
            raise RunError(f"{f}: its manifest holds draws {meta.get('start')}..{meta.get('stop')}, its name "
                           f"{start}..{stop}; {hint}", field="--out")
        self._checked[key] = meta
        return meta

    def covered(self) -> list[tuple[int, int]]:
        return [(a, b) for a, b, _ in self.existing()]

    def missing(self, n: int, verify: bool = True) -> list[tuple[int, int]]:
        """The draw ranges in [0, n) no chunk file holds. ``verify=False``: by the files' names
        alone (one directory read, no stat and no manifest: a queue worker's rounds, on a shared
        file system with thousands of chunks); whatever reads the results verifies every file."""
        if verify:
            return missing_ranges(self.covered(), n)
        if not self.chunks.is_dir():
            return missing_ranges([], n)
        with os.scandir(self.chunks) as it:
            named = [CHUNK_RE.match(e.name) for e in it]
        return missing_ranges([(int(m.group(1)), int(m.group(2))) for m in named if m], n)

    def provenances(self) -> list[str]:
        """The distinct provenance digests of the verified chunks (more than one: the run was
        resumed under other versions, with the override)."""
        return sorted({m.get("provenance") or "" for k, m in self._checked.items() if k in self._listed})

    def write(self, start: int, stop: int, arrays: dict) -> None:
        if self.fingerprint is None:
            raise ValueError("ChunkStore.write needs the run's fingerprint")
        meta = {"fingerprint": self.fingerprint, "start": int(start), "stop": int(stop),
                "provenance": self.provenance}
        arrays = {**arrays, "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
        path = self.path(start, stop)
        write_atomic(path, lambda fh: np.savez(fh, **arrays))
        self._checked[self._key(path)] = meta

    def load(self, n: int) -> dict[str, np.ndarray]:
        """Every chunk file's arrays, concatenated in draw order, for draws 0..n-1."""
        files = self.existing()
        todo = missing_ranges([(a, b) for a, b, _ in files], n)
        if todo:
            raise RunError(f"{self.folder}: draws {todo[0][0]}..{todo[0][1] - 1} have no chunk file yet",
                           field="--out")
        parts, at = [], 0
        for a, b, f in files:
            if b <= at or a >= n:
                continue
            try:
                with np.load(f) as z:
                    d = {k: z[k] for k in z.files if k != "meta"}
            except Exception as exc:  # a damaged data member (zip CRC, truncated array)
                raise RunError(f"{f}: an unreadable chunk file ({type(exc).__name__}: {exc}); move it out of the "
                               f"folder to recompute those draws", field="--out") from None
            if not np.array_equal(d.get("index"), np.arange(a, b)):
                raise RunError(f"{f}: its draw indices are not {a}..{b - 1}; move it out of the folder to "
                               f"recompute those draws", field="--out")
            lo = at - a  # overlap with what is already taken (only after a chunk-size change)
            hi = min(b, n) - a
            parts.append({k: v[lo:hi] for k, v in d.items()})
            at = min(b, n)
        keys = parts[0].keys()
        return {k: np.concatenate([p[k] for p in parts]) for k in keys}




class MemoryStore:
    """:class:`ChunkStore`'s interface in memory, for a sweep whose results stay in the process
    (``jaxhybrid.sweep(config)`` without ``out=``): the executor writes its chunks here, and
    nothing touches a file. ``chunks()``: (start, stop, arrays) in draw order (what a run folder's
    chunk files would hold)."""

    def __init__(self):
        self._chunks: dict[tuple[int, int], dict] = {}

    def covered(self) -> list[tuple[int, int]]:
        return sorted(self._chunks)

    def missing(self, n: int, verify: bool = True) -> list[tuple[int, int]]:
        return missing_ranges(self.covered(), n)

    def provenances(self) -> list[str]:
        return [""] if self._chunks else []

    def write(self, start: int, stop: int, arrays: dict) -> None:
        self._chunks[(int(start), int(stop))] = dict(arrays)

    def chunks(self) -> list[tuple[int, int, dict]]:
        return [(a, b, self._chunks[(a, b)]) for a, b in self.covered()]

    def load(self, n: int) -> dict[str, np.ndarray]:
        """Every chunk's arrays, concatenated in draw order, for draws 0..n-1."""
        todo = self.missing(n)
        if todo:
            raise ValueError(f"draws {todo[0][0]}..{todo[0][1] - 1} were not computed")
        parts = [{k: v[:min(b, n) - a] for k, v in d.items()} for a, b, d in self.chunks() if a < n]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
