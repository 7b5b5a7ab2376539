"""Reading and writing TOML: a config or gains file read safely (``load_toml``: never a
traceback, never a blocking read), the file that set a value (``source``), and a resolved config
or a run folder's snapshot written back (``plain``, ``to_toml``)."""
from __future__ import annotations

import errno
import os
import stat
import sys
import tomllib
from pathlib import Path

import numpy as np
import tomli_w

from ...errors import ConfigError
from .checks import check_names
from .schema import MAX_NEST, SCHEMA, echo

class TomlDocument(dict):
    """A parsed TOML file that remembers its ``path``, so that an error in a value it set names
    the file (:func:`resolve`), however the document was split up on the way."""

    path: str = ""


def load_toml(path: str | Path, field: str = "--config", what: str = "config file") -> TomlDocument:
    """A TOML file as a dict; a missing, unreadable, non-UTF-8 or malformed file, a directory and
    anything else that is not a regular file (a device such as /dev/null, a FIFO, a socket) or a
    symlink loop is a ConfigError naming it and ``field`` (never a traceback). The path is
    classified by ``os.stat`` before it is opened, and opened without blocking, so a FIFO never
    blocks the command and /dev/zero is never read.

    A UTF-8 byte-order mark at the start (what Notepad and other Windows editors write) is
    skipped: TOML forbids it, but it carries no content, and a file that looks right in the
    editor should read right."""
    path = Path(path)
    label = f"{what} {str(path)!r}"

    def fail(why):
        raise ConfigError(f"{label} {why}", field=field)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        fail("not found" + (" (a symlink to a missing file)" if path.is_symlink() else ""))
    except OSError as e:
        if e.errno == errno.ELOOP:
            fail("is a symlink loop (it never reaches a file); give a TOML file")
        fail(f"cannot be read: {e.strerror or e}")
    if stat.S_ISDIR(st.st_mode):
        fail("is a directory; give a TOML file")
    if not stat.S_ISREG(st.st_mode):
        fail(f"is not a regular file ({_file_kind(st.st_mode)}); give a TOML file")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        with open(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):  # replaced since the stat
                fail(f"is not a regular file ({_file_kind(os.fstat(fh.fileno()).st_mode)}); give a TOML file")
            bom = fh.read(len(UTF8_BOM)) == UTF8_BOM
            if not bom:
                fh.seek(0)
            doc = TomlDocument(tomllib.load(fh))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {echo(str(e))}", field=field) from None
    except RecursionError:  # tomllib recurses once per level of nested arrays or inline tables
        raise ConfigError(f"{path}: arrays or tables nested too deeply to read (hundreds of levels); no "
                          f"setting nests deeper than {MAX_NEST}", field=field) from None
    except UnicodeDecodeError as e:
        at = e.start + (len(UTF8_BOM) if bom else 0)
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {at}); TOML "
                          f"files are UTF-8", field=field) from None
    except OSError as e:
        fail(f"cannot be read: {e.strerror or e}")
    except ValueError as e:  # an integer of more digits than Python converts (sys.int_info's limit)
        raise ConfigError(f"{path}: a number too long to read ({echo(str(e))}); numbers are at most "
                          f"{sys.get_int_max_str_digits()} digits", field=field) from None
    doc.path = str(path)
    return doc


UTF8_BOM = b"\xef\xbb\xbf"


def _file_kind(mode: int) -> str:
    """What a non-regular file is, in words (for the message)."""
    for test, name in ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a file"


def load_gains(path: str | Path) -> dict:
    """A gains file (``jaxhybrid tune``'s DIR/gains.toml, or any TOML with only a [gains] table) as
    an override: {"gains": {...}}, a :class:`TomlDocument` that remembers the file, so that an error
    in a value names it as one in --config does (:func:`source`); the values are checked with the
    rest of the config."""
    d = load_toml(path, field="--gains", what="--gains file")
    other = [k for k in d if k != "gains"]
    if other or not isinstance(d.get("gains"), dict):
        raise ConfigError(f"{path}: a gains file holds one [gains] table and nothing else"
                          + (f" (found [{other[0]}])" if other else ""), field="--gains")
    check_names(source(d), "gains", {k: v for k, v in d["gains"].items() if not isinstance(v, dict)},
                SCHEMA["gains"])  # a [gains.<law>] table is checked with the config (checks._check_law)
    out = TomlDocument({"gains": d["gains"]})
    out.path = d.path
    return out


def source(ov) -> str:
    """'FILE: ' for an override read from a file (a path or a :class:`TomlDocument`), else ''."""
    if isinstance(ov, (str, Path)):
        return f"{ov}: "
    return f"{ov.path}: " if isinstance(ov, TomlDocument) and ov.path else ""


def plain(v):
    """``v`` as the plain Python that TOML holds: numpy scalars and arrays as float, int, bool
    and (nested) lists, tuples as lists, tables as dicts without their None entries (an unset
    setting, e.g. task.points, is left out: the reader's default is None)."""
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items() if x is not None}
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def to_toml(doc: dict) -> str:
    """A document of tables (a resolved config, a run folder's snapshot: {section: {key: value}},
    a nested table written as [section.name]) as TOML, by tomli-w; floats are written as
    ``repr``, so ``tomllib.loads(to_toml(doc))`` gives the same numbers back."""
    return tomli_w.dumps(plain(doc))
