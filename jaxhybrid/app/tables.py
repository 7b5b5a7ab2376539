"""The one table writer: CSV that pandas reads back exactly (floats as ``repr``, so they
round-trip; NaN as ``nan``; None as an empty cell), written atomically."""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from ..files import write_text


def cell(x) -> str:
    if x is None:
        return ""
    if isinstance(x, (str, np.str_)):
        return str(x)
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return repr(float(x))


def csv_text(header, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([cell(x) for x in row])
    return buf.getvalue()


def write_columns(path: Path, cols: dict) -> None:
    """A table given as {column: per-row values} (all of one length)."""
    write_text(path, csv_text(list(cols), zip(*cols.values())))


def write_rows(path: Path, rows: list[dict], index: str | None = None) -> None:
    """A table given as one dict per row (the first row's keys are the columns); ``index`` names
    a first column holding each row's key when ``rows`` is a dict of dicts."""
    if isinstance(rows, dict):
        rows = [{index: k, **v} for k, v in rows.items()]
    header = list(rows[0])
    write_text(path, csv_text(header, ([r[k] for k in header] for r in rows)))
