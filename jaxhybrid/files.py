"""Atomic file writes, so that a reader (or a rerun after ``kill -9``) sees the old state or the
whole new file, never a part.

Every file the package writes goes through here: the run folders' tables (CSV, Parquet), JSON,
TOML, ``timeseries.npz``, the tuner's checkpoint, the sweep's chunks, ``report.md``, the PNG
figures (``app.figures.save``), ``animate --still``'s PNG, ``export-mjcf``'s and
``robot.mjcf.write_mjcf``'s MJCF (:func:`write_atomic`), and the videos, which ffmpeg writes by
file name to a temporary name that :func:`commit` then puts in place. (The run folder's lock file,
``app.run_folder``, is the one file written in place: it is a lock, not a result.)"""
from __future__ import annotations

import os
from pathlib import Path


def write_atomic(path: Path, write) -> None:
    """Write via a temporary file in the same folder, fsync, rename: a reader (or a rerun after
    kill -9) sees the old state or the whole new file, never a part. ``write(fh)`` gets a binary
    file; :func:`write_text` is the text form."""
    path = Path(path)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        commit(tmp, path)
    except BaseException:  # an error or Ctrl-C mid-write: the old file stays, the part goes
        tmp.unlink(missing_ok=True)
        raise


def commit(tmp: Path, path: Path) -> None:
    """Put the complete file ``tmp`` (in ``path``'s folder) in place as ``path``: fsync it, rename
    it over ``path``, fsync the folder."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    try:
        fd = os.open(Path(path).parent, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
    except OSError:
        pass


def write_text(path: Path, text: str) -> None:
    """:func:`write_atomic` of a UTF-8 text."""
    write_atomic(path, lambda fh: fh.write(text.encode()))
