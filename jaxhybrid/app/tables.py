"""The one table writer of the run folders (draws, envelopes, metrics, history, evaluation), in
the format ``--format`` chose (:func:`table_format`, checked once, before any work):

- ``csv`` (the default): CSV that pandas reads back exactly (floats as ``repr``, so they
  round-trip; NaN as ``nan``; None as an empty cell);
- ``parquet``: Parquet through pyarrow (the optional extra ``jaxhybrid[parquet]``): typed
  columns (float64/float32, int64, bool, string), NaN as NaN, None as null.

Every file is written atomically; a table keeps its stem (``draws.csv`` or ``draws.parquet``).
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from ..errors import ConfigError, did_you_mean
from ..files import write_atomic, write_text

FORMATS = ("csv", "parquet")


def table_format(name: str | None = "csv") -> str:
    """The checked table format (None: csv). An unknown name, or parquet without pyarrow, is a
    ConfigError naming ``--format``, raised before anything is computed."""
    name = "csv" if name is None else name
    if name not in FORMATS:
        raise ConfigError(f"--format {name!r}: unknown table format" + did_you_mean(name, FORMATS, "{!r}")
                          + f"; allowed: {', '.join(FORMATS)}", field="--format")
    if name == "parquet":
        try:
            import pyarrow  # noqa: F401
            import pyarrow.parquet  # noqa: F401
        except ImportError:
            raise ConfigError("--format parquet: needs pyarrow, which is not installed; "
                              "pip install 'jaxhybrid[parquet]' (or use --format csv)", field="--format") from None
    return name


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


def write_columns(path: Path, cols: dict, fmt: str = "csv") -> Path:
    """A table given as {column: per-row values} (all of one length), written to ``path`` with
    the suffix of ``fmt`` (a :func:`table_format`); returns the path written."""
    if fmt not in FORMATS:
        raise ValueError(f"table format {fmt!r}: not one of {FORMATS} (check it with table_format)")
    path = Path(path).with_suffix("." + fmt)
    if fmt == "parquet":
        _write_parquet(path, cols)
    else:
        write_text(path, csv_text(list(cols), zip(*cols.values())))
    return path


def write_rows(path: Path, rows: list[dict], index: str | None = None, fmt: str = "csv") -> Path:
    """A table given as one dict per row (the first row's keys are the columns); ``index`` names
    a first column holding each row's key when ``rows`` is a dict of dicts."""
    if isinstance(rows, dict):
        rows = [{index: k, **v} for k, v in rows.items()]
    return write_columns(path, {k: [r[k] for r in rows] for k in rows[0]}, fmt)


def _write_parquet(path: Path, cols: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq
    table = pa.table({str(k): _arrow_column(v) for k, v in cols.items()})
    write_atomic(path, lambda fh: pq.write_table(table, fh))


def _arrow_column(values):
    """One column: a numeric or bool numpy array as it is (float32 stays float32, NaN stays NaN);
    anything else from its Python values, None as null. A column of mixed kinds (say str and
    float) is written as the CSV's text of each cell."""
    import pyarrow as pa
    if isinstance(values, np.ndarray) and values.dtype.kind in "biuf":
        return pa.array(values)
    items = [x.item() if isinstance(x, np.generic) else x for x in
             (values.tolist() if isinstance(values, np.ndarray) else values)]
    try:
        return pa.array(items)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return pa.array([None if x is None else cell(x) for x in items], pa.string())
