"""The CPU code-generation flag, set only where the installed XLA accepts it.

``--xla_cpu_use_fusion_emitters=false`` runs this project's closed loop ~1.4x faster on CPU
(docs/performance.md), but XLA is retiring it, and an unknown flag in ``XLA_FLAGS`` aborts the
process at start-up. So before setting it the command asks a child process whether this jaxlib
starts with it (~1.5 s, once per jaxlib version: the answer is cached in the user's cache
folder, ``$JAXHYBRID_CACHE_DIR`` or ``$XDG_CACHE_HOME/jaxhybrid``, else ``~/.cache/jaxhybrid``),
and runs without it, saying so once, where it does not.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from .. import provenance
from ..files import write_text
from ..loop import devices
from ..loop.devices import CPU_CODEGEN_FLAGS

_PROBE = "from jax._src.lib import xla_client as xc; xc.make_cpu_client()"


def cache_dir() -> Path:
    """The user's cache folder for jaxhybrid (``JAXHYBRID_CACHE_DIR`` moves it)."""
    if os.environ.get("JAXHYBRID_CACHE_DIR"):
        return Path(os.environ["JAXHYBRID_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxhybrid"


def _jaxlib_version() -> str:
    return provenance.version("jaxlib") or "unknown"


def _starts(flags: str, timeout_s: float) -> bool | None:
    """Whether a fresh process with ``XLA_FLAGS=flags`` starts XLA's CPU client; None when it
    could not be told (no child process, a time-out)."""
    env = {**os.environ, "XLA_FLAGS": flags}
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.returncode == 0


def probe(flag: str, timeout_s: float = 120.0) -> bool | None:
    """Whether XLA accepts ``flag`` (an unknown flag aborts start-up): True, False, or None when
    the answer is not definite (the child failed without the flag too, or timed out), which is
    never cached."""
    with_flag = _starts(flag, timeout_s)
    if with_flag:
        return True
    if with_flag is None or not _starts("", timeout_s):
        return None
    return False


def accepted(flag: str, probe_fn=None) -> bool:
    """:func:`probe`, cached per (jaxlib version, flag) in :func:`cache_dir` when definite (an
    unwritable cache only means probing again next time); an indefinite answer counts as no."""
    key = f"jaxlib {_jaxlib_version()} {flag}"
    path = cache_dir() / "xla_flags.json"
    try:
        known = json.loads(path.read_text())
    except (OSError, ValueError):
        known = {}
    if isinstance(known, dict) and isinstance(known.get(key), bool):
        return known[key]
    ok = (probe_fn or probe)(flag)
    if ok is None:
        return False
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, json.dumps({**(known if isinstance(known, dict) else {}), key: ok}, indent=1))
    except OSError:
        pass
    return ok


def setup_devices(n: int | None = None, log=lambda text: print(text, file=sys.stderr),
                  small_loop_bytes: int | None = None) -> int:
    """:func:`~jaxhybrid.loop.devices.use_cpu_cores` (``n`` devices, default one per usable core,
    ``small_loop_bytes`` as there) with the codegen flag only where XLA takes it (left alone when
    ``XLA_FLAGS`` already names it). Call before the first JAX computation. Returns the device count."""
    from jax._src import xla_bridge
    if xla_bridge.backends_are_initialized():
        return devices.use_cpu_cores(n)
    use = devices.codegen_flag_given() or accepted(CPU_CODEGEN_FLAGS)
    if not use:
        log(f"jaxhybrid: this XLA (jaxlib {_jaxlib_version()}) does not accept {CPU_CODEGEN_FLAGS}; running "
            f"without it (the closed loop may be ~1.4x slower, docs/performance.md)")
    return devices.use_cpu_cores(n, codegen_flags=use, small_loop_bytes=small_loop_bytes)


def use_cpu_cores(n: int | None = None, codegen_flags: bool = True, small_loop_bytes: int | None = None) -> int:
    """The public form (``jaxhybrid.use_cpu_cores``): ``n`` CPU devices (default: one per usable
    core), with ``codegen_flags`` the codegen flag where XLA accepts it (:func:`setup_devices`),
    and with ``small_loop_bytes`` (e.g. ``1 << 20``) every loop over at most that many bytes of
    buffers run as one kernel: one draw or a small batch 3-12x faster, its compile longer
    (:data:`~jaxhybrid.loop.devices.SMALL_LOOP_BYTES`, docs/performance.md)."""
    if codegen_flags:
        return setup_devices(n, small_loop_bytes=small_loop_bytes)
    return devices.use_cpu_cores(n, small_loop_bytes=small_loop_bytes)


# ----------------------------------------------------------------------------- compile cache

COMPILE_CACHE_ENV = "JAXHYBRID_COMPILE_CACHE"
CACHE_OFF = ("off", "none", "0", "false", "no")
# Programs that compile faster than this are not worth a disk entry (JAX's own default is 1 s;
# the closed loop's small helper programs compile in 0.1-0.5 s each and add up on a repeat run).
CACHE_MIN_COMPILE_S = 0.2


def compile_cache_dir(setting: str | None = None) -> Path | None:
    """Where JAX's persistent compilation cache lives: ``setting`` (the ``--compile-cache``
    flag), else ``$JAXHYBRID_COMPILE_CACHE``, else JAX's own ``$JAX_COMPILATION_CACHE_DIR``,
    else ``cache_dir()/xla``; None when the first of them that is set says ``off`` (or none,
    0, false, no)."""
    value = setting if setting is not None else os.environ.get(COMPILE_CACHE_ENV) or \
        os.environ.get("JAX_COMPILATION_CACHE_DIR")  # JAX's own variable, where ours is unset
    if value is None or value.strip() == "":
        return cache_dir() / "xla"
    if value.strip().lower() in CACHE_OFF:
        return None
    return Path(value).expanduser()


def use_compile_cache(setting: str | Path | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in :func:`compile_cache_dir` (a repeat run
    loads its compiled programs from disk instead of compiling them again); returns the folder,
    or None when the cache is off. Call before the first compilation. A folder that cannot be
    created turns the cache off, with a ConfigError naming ``--compile-cache``."""
    import jax
    from ..errors import ConfigError
    path = compile_cache_dir(None if setting is None else str(setting))
    if path is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--compile-cache {path}: cannot create the folder ({e.strerror or e}); give a writable "
                          f"folder, or 'off' (or set {COMPILE_CACHE_ENV}=off)", field="--compile-cache") from None
    if not path.is_dir():
        raise ConfigError(f"--compile-cache {path}: is a file; give a folder, or 'off'", field="--compile-cache")
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    return path


def set_compile_cache(setting: str | Path | None = None) -> Path | None:
    """``jaxhybrid.set_compile_cache``: JAX's persistent compilation cache in the folder
    ``setting`` (None: the default of :func:`compile_cache_dir`; "off": no cache), at any time:
    JAX decides at its first compile whether the cache is used, so this also resets that
    decision. On by default from ``import jaxhybrid`` (``$JAXHYBRID_COMPILE_CACHE=off`` or
    ``set_compile_cache("off")`` turn it off). Returns the folder, or None when off."""
    path = use_compile_cache(setting)
    try:
        from jax._src import compilation_cache
        compilation_cache.reset_cache()
    except (ImportError, AttributeError):  # a JAX without it: the setting holds from the next process on
        pass
    return path


def compile_cache_setting() -> str:
    """The cache's current setting, for :func:`set_compile_cache` to restore (its folder, or "off")."""
    import jax
    if not jax.config.jax_enable_compilation_cache or not jax.config.jax_compilation_cache_dir:
        return "off"
    return str(jax.config.jax_compilation_cache_dir)


def default_compile_cache() -> Path | None:
    """``import jaxhybrid``'s default: the cache on in :func:`compile_cache_dir` (the environment's
    setting, else the user's cache folder); a folder that cannot be made leaves it off, quietly
    (importing never fails for the cache)."""
    from ..errors import ConfigError
    try:
        return use_compile_cache()
    except ConfigError:
        return None
