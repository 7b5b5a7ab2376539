"""A run folder in memory: ``jaxhybrid.load(DIR)`` (issue 35, its first part).

Every command writes its run folder (docs/design.md); :func:`load` reads one back, whatever its
kind (the folder's ``.jaxhybrid-run.json`` marker), as a :class:`RunResult`: its JSON record as a
dict (``.summary``) and each table the command wrote as a pandas DataFrame, by the table's file
name (``.draws`` of a sweep, ``.history`` of a tuning run, ``.metrics`` of ``reproduce``, ...),
with the column names of the CSV or Parquet file. A table written in both formats (a rerun with
``--format``) is read from the newer file. Nothing is computed and nothing is written.

pandas is a dependency for this (README, Dependencies): the tables researchers analyse are
DataFrames, and ``pd.DataFrame(load_sweep(DIR))`` could not hold the per-draw series arrays
(2-D); here the series stay in ``load_sweep``'s dict and the tables are flat.
"""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import RunError
from . import run_folder, tables

# kind -> (its JSON record, the tables it may write): what each command's folder holds.
CONTENTS = {
    "sweep": ("summary.json", ("draws", "envelopes", "margin")),
    "tune": ("tune.json", ("history", "evaluation")),
    "reproduce": ("metrics.json", ("metrics",)),
    "falsify": ("summary.json", ("worst", "history")),
    "bench": ("bench.json", ()),
}


class RunResult:
    """A finished run folder: ``kind`` (sweep, tune, reproduce, falsify, bench), ``folder``, the
    JSON record ``summary`` (summary.json, tune.json, metrics.json or bench.json as a dict or
    list), and ``tables`` {name: DataFrame}; each table is also an attribute (``result.draws``)."""

    def __init__(self, kind: str, folder: Path, summary, frames: dict):
        self.kind, self.folder, self.summary, self.tables = kind, folder, summary, frames

    def __getattr__(self, name):
        frames = self.__dict__.get("tables", {})
        if name in frames:
            return frames[name]
        raise AttributeError(f"{type(self).__name__} of a {self.__dict__.get('kind')} folder has no table {name!r}; "
                             f"it has: {', '.join(frames) or 'none'}")

    def __repr__(self) -> str:
        shapes = ", ".join(f"{k} {v.shape[0]}x{v.shape[1]}" for k, v in self.tables.items())
        return f"RunResult({self.kind}, {str(self.folder)!r}; {shapes or 'no tables'})"


def load(folder) -> RunResult:
    """The run folder ``folder`` in memory (see the module docstring). A folder that holds no
    finished run (no marker, or no record yet: an interrupted run) is a RunError naming it."""
    import pandas as pd
    out = Path(folder)
    kind = run_folder.folder_kind(out) if out.is_dir() else None
    if kind is None:
        raise RunError(f"{out}: not a jaxhybrid run folder (no {run_folder.MARKER})", field="folder")
    record, names = CONTENTS[kind]
    if not (out / record).is_file():
        raise RunError(f"{out}: a {kind} folder without {record}: the run has not finished (rerun the same "
                       f"command to finish it)", field="folder")
    summary = json.loads((out / record).read_text())
    frames = {}
    for name in names:
        files = [p for p in (out / f"{name}.{fmt}" for fmt in tables.FORMATS) if p.is_file()]
        if files:
            newest = max(files, key=lambda p: p.stat().st_mtime_ns)
            frames[name] = pd.read_parquet(newest) if newest.suffix == ".parquet" else pd.read_csv(newest)
    return RunResult(kind, out, summary, frames)
