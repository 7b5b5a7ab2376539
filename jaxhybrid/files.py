"""Atomic file writes: every file the package writes goes through here, so that a reader (or a
rerun after ``kill -9``) sees the old state or the whole new file, never a part."""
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
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:  # an error or Ctrl-C mid-write: the old file stays, the part goes
        tmp.unlink(missing_ok=True)
        raise
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
    except OSError:
        pass


def write_text(path: Path, text: str) -> None:
    """:func:`write_atomic` of a UTF-8 text."""
    write_atomic(path, lambda fh: fh.write(text.encode()))
