"""A run folder's evaluated batches, stored as they are computed (the rare-event study's
``rare/``, falsify's ``evaluations/``): batch k is ``SUB/KKKK.npz`` with its tag and the run's
fingerprint beside the arrays. A search asks for its batches in order (:meth:`BatchStore.get`):
the stored one when its tag is the one asked for, else None (then computed and :meth:`put`), so a
rerun replays what is stored and computes the rest. A file of another run is refused."""
from __future__ import annotations

import abc
import json
from pathlib import Path

import numpy as np

from ..errors import RunError
from ..files import write_atomic


class BatchStore(abc.ABC):
    """The store; a subclass says how its batch is held in arrays (:meth:`to_arrays`,
    :meth:`from_arrays`)."""

    what = "batch"  # the error messages' name of a run ("study", "search")

    def __init__(self, folder: Path, sub: str, fingerprint: str):
        self.dir, self.fingerprint, self.count = Path(folder) / sub, fingerprint, 0
        self.dir.mkdir(parents=True, exist_ok=True)

    @abc.abstractmethod
    def to_arrays(self, batch) -> dict:
        """The batch's arrays by name (besides ``meta``)."""

    @abc.abstractmethod
    def from_arrays(self, tag: str, arrays) -> object:
        """The batch of ``tag`` from the stored arrays (an ``np.load`` of its file)."""

    def _path(self, k: int) -> Path:
        return self.dir / f"{k:04d}.npz"

    def get(self, tag: str):
        path = self._path(self.count)
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as f:
                meta = json.loads(str(f["meta"]))
                batch = self.from_arrays(meta["tag"], f)
        except (OSError, ValueError, KeyError) as exc:
            raise RunError(f"{path}: unreadable ({exc}); remove it to recompute it", field="--out") from None
        if meta.get("fingerprint") != self.fingerprint:
            raise RunError(f"{path}: a batch of another {self.what} (fingerprint {meta.get('fingerprint')}); use "
                           f"another --out", field="--out")
        if batch.tag != tag:
            return None
        self.count += 1
        return batch

    def put(self, tag: str, batch) -> None:
        arrays = {"meta": np.asarray(json.dumps({"tag": tag, "fingerprint": self.fingerprint})),
                  **self.to_arrays(batch)}
        write_atomic(self._path(self.count), lambda fh: np.savez(fh, **arrays))
        self.count += 1

    def stored(self) -> int:
        return len(list(self.dir.glob("*.npz")))
