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
import threading
from pathlib import Path


def write_atomic(path: Path, write) -> None:
    """Write via a temporary file in the same folder, fsync, rename: a reader (or a rerun after
    kill -9) sees the old state or the whole new file, never a part. ``write(fh)`` gets a binary
    file; :func:`write_text` is the text form."""
    path = Path(path)
    tmp = _tmp(path)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        commit(tmp, path)
    except BaseException:  # an error or Ctrl-C mid-write: the old file stays, the part goes
        tmp.unlink(missing_ok=True)
        raise


def _tmp(path: Path) -> Path:
    """A private temporary name beside ``path`` (per process and thread)."""
    return path.with_name(f".tmp-{os.getpid()}-{threading.get_ident()}-{path.name}")


def create_exclusive(path: Path, text: str) -> bool:
    """Create ``path`` with ``text`` unless it exists, atomically: the whole file is written under
    a private name and hard-linked to ``path`` (``os.link`` fails where the name exists, on a
    local disk and over NFS), so of several writers exactly one wins and no reader sees a part.
    Returns whether this call created it."""
    path = Path(path)
    tmp = _tmp(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(text.encode())
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        return True
    finally:
        tmp.unlink(missing_ok=True)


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
