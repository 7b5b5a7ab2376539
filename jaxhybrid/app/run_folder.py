"""One run per folder: the run-kind marker every command checks, and the exclusive lock a run
holds on its folder for its whole life.

A run folder holds one run of one command. :func:`claim` is what every command that writes a
run folder (``reproduce``, ``sweep``, ``tune``, ``bench``) does before it writes anything:

- ``--out ""`` is refused (it would write the run into the current folder; ``.`` says so on
  purpose), and so is a path that cannot be a folder (a file, a dangling symlink, a symlink
  loop, a path under a file), with a one-line reason;
- the folder's **kind** (``.jaxhybrid-run.json``, written when the folder is first claimed;
  for folders of earlier versions, the file that only that command writes: ``sweep.json``,
  ``tune.json`` or ``checkpoint.npz``, ``metrics.json``, ``bench.json``) must be the
  command's: a sweep never writes into a tune folder, and so on;
- the **lock** (``.jaxhybrid-lock``, an exclusive ``flock`` held until the run ends) must be
  free: a second run into the same folder, of any configuration, is refused at once and told
  which process holds it (pid, host, start time, command line, which the lock file records).
  The operating system releases the lock of a process that died (``kill -9``, a crash); the
  record it leaves is how the next run knows it takes over a *stale* lock
  (:attr:`Claim.stale`), and a resumable run then resumes.

Over a network filesystem the lock is the filesystem's ``flock`` (NFS maps it to its lock
manager); where the filesystem has no locks at all the claim is refused rather than run
unguarded. The workers of one sweep's work queue share one folder: each holds the lock shared
(``shared=True``, ``flock``'s LOCK_SH).
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import NamedTuple

from ..errors import ConfigError, RunError
from ..files import write_text

MARKER = ".jaxhybrid-run.json"
LOCK = ".jaxhybrid-lock"
KINDS = ("reproduce", "sweep", "tune", "bench", "falsify", "compare")
# What a folder of an earlier version (no marker) holds that only one command writes.
LEGACY = (("sweep.json", "sweep"), ("tune.json", "tune"), ("checkpoint.npz", "tune"),
          ("metrics.json", "reproduce"), ("timeseries.npz", "reproduce"), ("bench.json", "bench"))


class Claim(NamedTuple):
    folder: Path
    kind: str
    stale: dict | None  # the record of a holder that ended without releasing the lock, if any


def check_path(out, field: str = "--out") -> Path:
    """``out`` can be (or become) a run folder: not empty, not a file, not a dangling symlink or a
    symlink loop, not under a file. Raises :class:`ConfigError` naming ``field``; returns the path."""
    text = os.fspath(out)
    if not text.strip():
        raise ConfigError(f"{field} {text!r}: an empty folder name would write the run into the current folder; "
                          f"give a folder (e.g. runs/NAME), or '.' to mean the current folder", field=field)
    path = Path(text)
    try:
        os.stat(path)
    except FileNotFoundError:
        if os.path.islink(path):
            raise ConfigError(f"{field} {text}: a symbolic link to a missing target ({os.readlink(path)}); "
                              f"create the target folder or give another folder", field=field) from None
    except NotADirectoryError:  # 'afile/run': a file where a folder must be
        parent = next(q for q in path.parents if q.exists())
        raise ConfigError(f"{field} {text}: {parent} is a file, not a folder; give another folder",
                          field=field) from None
    except OSError as exc:
        raise ConfigError(f"{field} {text}: {_reason(exc)}; give another folder", field=field) from None
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{field} {text}: is a file; give a folder for the run (it is created if missing)",
                          field=field)
    return path


def _reason(exc: OSError) -> str:
    if exc.errno == errno.ELOOP:
        return "a symbolic link loop"
    return exc.strerror or str(exc)


def folder_kind(folder: Path) -> str | None:
    """The kind of run a folder holds (its marker, else an earlier version's files), or None."""
    marker = folder / MARKER
    if marker.is_file():
        try:
            kind = json.loads(marker.read_text()).get("kind")
        except (OSError, ValueError, AttributeError) as exc:
            raise RunError(f"{marker}: unreadable ({type(exc).__name__}); it says which command's run the folder "
                           f"holds: use another --out", field="--out") from None
        if kind in KINDS:
            return kind
        raise RunError(f"{marker}: names no known run kind ({kind!r}); use another --out", field="--out")
    for name, kind in LEGACY:
        if (folder / name).exists():
            return kind
    return None


def _check_kind(folder: Path, kind: str, field: str) -> None:
    have = folder_kind(folder) if folder.is_dir() else None
    if have is not None and have != kind:
        raise RunError(f"{folder}: holds a `jaxhybrid {have}` run; `jaxhybrid {kind}` does not write into another "
                       f"command's folder: use another --out", field=field)


def holder() -> dict:
    """What the lock file records of its holder."""
    return {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "argv": " ".join(sys.argv)}


def _read_record(fd: int) -> dict | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        raw = os.read(fd, 1 << 16)
        rec = json.loads(raw) if raw.strip() else None
        return rec if isinstance(rec, dict) else None
    except (OSError, ValueError):
        return None


def _holder_of(fd: int) -> str:
    """Who holds a busy lock: its record, or (none: shared holders write none) what it can be."""
    rec = _read_record(fd)
    return describe_holder(rec) if rec else "another process (a run starting, or a sweep's `--worker`s)"


def describe_holder(rec: dict | None) -> str:
    if not rec:
        return "another process"
    return (f"`jaxhybrid {rec.get('kind', '?')}` (pid {rec.get('pid', '?')} on host {rec.get('host', '?')}, "
            f"since {rec.get('started', '?')}: {rec.get('argv', '')})")


def precheck(out, kind: str, field: str = "--out", shared: bool = False) -> Path:
    """What :func:`claim` will refuse, checked at once and without writing anything, so a
    command says it before its validation and tracing (seconds) rather than after: the path, the
    folder's kind, a lock held by a running process, and a folder (or the nearest existing folder
    above it) that cannot be written. :func:`claim` checks all of it again, authoritatively."""
    folder = check_path(out, field)
    _check_kind(folder, kind, field)
    lock = folder / LOCK
    if lock.is_file():
        with contextlib.suppress(OSError):
            fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)
            try:
                fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RunError(f"{folder}: in use by {_holder_of(fd)}; one run per folder: "
                               f"wait until it ends, or use another --out", field=field) from None
            finally:
                os.close(fd)
    here = next(q for q in (folder, *folder.parents) if q.exists())
    if not os.access(here, os.W_OK | os.X_OK):
        reason = ("Read-only file system" if _read_only(here)
                  else "Permission denied: see its permissions and attributes (lsattr)")
        raise RunError(f"{field} {folder}: cannot write there ({reason} at {here}); give a folder you can write",
                       field=field)
    return folder


def _read_only(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False


@contextlib.contextmanager
def claim(out, kind: str, field: str = "--out", shared: bool = False):
    """Hold ``out`` as a ``kind`` run folder for the ``with`` block (see the module docstring):
    the folder is created, its kind checked and recorded, and its lock taken;
    the lock is released when the block ends, however it ends. ``shared``: the lock shared
    instead (``flock``'s LOCK_SH: the workers of one sweep's queue hold it together, and a run
    that wants the folder alone is refused while any of them runs, as they are while it runs).
    Yields a :class:`Claim`."""
    assert kind in KINDS, kind
    folder = check_path(out, field)
    _check_kind(folder, kind, field)  # before the folder is touched
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise RunError(f"{field} {folder}: cannot write there ({_reason(exc)}); give a folder you can write",
                       field=field) from None
    stale, locked = None, False
    try:
        if shared:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RunError(f"{folder}: in use by {describe_holder(_read_record(fd))}, a run that holds the "
                               f"folder alone; a queue worker joins only workers: wait until it ends, or use "
                               f"another --out", field=field) from None
            except OSError as exc:
                raise RunError(f"{field} {folder}: cannot lock {LOCK} there ({_reason(exc)}; a filesystem "
                               f"without file locks); use a folder on a local disk", field=field) from None
        else:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                locked = True
            except BlockingIOError:
                raise RunError(f"{folder}: in use by {_holder_of(fd)}; one run per folder: wait "
                               f"until it ends, or use another --out", field=field) from None
            except OSError as exc:
                raise RunError(f"{field} {folder}: cannot lock {LOCK} there ({_reason(exc)}; a filesystem "
                               f"without file locks); use a folder on a local disk", field=field) from None
            stale = _read_record(fd)  # a record left behind: its holder ended without releasing
            _write_record(fd, {**holder(), "kind": kind})
        _check_kind(folder, kind, field)  # again under the lock: a run of another kind may have just begun
        if not (folder / MARKER).exists():
            write_text(folder / MARKER, json.dumps({"kind": kind, "format": 1}) + "\n")
        yield Claim(folder, kind, stale)
    finally:
        if locked:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)  # a clean end leaves no record (a record left = a stale lock)
        os.close(fd)  # releases the flock


def _write_record(fd: int, rec: dict) -> None:
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, json.dumps(rec).encode())
    with contextlib.suppress(OSError):
        os.fsync(fd)
