"""Provenance: what, beyond the config, changes a run's numbers, recorded in every run folder
and compared when a run resumes.

Results depend on the library versions (XLA's code generation, MuJoCo's model compiler, the
random-bit algorithm), on ``XLA_FLAGS`` and on the instruction set XLA compiles for (an AVX-512
and an AVX2 machine round float32 differently). :func:`provenance` collects these as
``numeric`` (compared on resume: a difference is refused unless overridden) and ``machine``
(reported only). A sweep adds its block width; the tuner its device count.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform

# The distributions whose versions change the numbers.
DISTRIBUTIONS = ("jaxhybrid", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy")

# The instruction-set extensions XLA's CPU backend selects code by (x86 and Arm).
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw", "avx512vl",
             "avx512_vnni", "avx512_bf16", "avx512_fp16", "avx_vnni", "amx_tile",
             "asimd", "asimdhp", "sve", "sve2", "bf16", "i8mm")

# XLA flags that place work on devices but change no per-draw number (a sweep's block runs on one
# device whatever the count); left out of the comparison.
NEUTRAL_XLA_FLAGS = ("--xla_force_host_platform_device_count",)


def version(dist: str) -> str | None:
    """The installed version of a distribution, or None."""
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpuinfo() -> tuple[str, set[str]]:
    """(model name, feature flags) from /proc/cpuinfo ('' and {} where there is none)."""
    model, flags = "", set()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if key in ("model name", "hardware") and not model:
                    model = value.strip()
                elif key in ("flags", "features") and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    return model or platform.processor() or platform.machine(), flags


def cpu_isa() -> str:
    """The architecture and the instruction-set extensions present, e.g. 'x86_64 avx avx2 fma'."""
    _, flags = _cpuinfo()
    return " ".join([platform.machine()] + [f for f in ISA_FLAGS if f in flags])


def xla_flags() -> str:
    """``XLA_FLAGS`` as it will be read, sorted, without the flags that change no number."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    return " ".join(sorted(f for f in flags if f.split("=")[0] not in NEUTRAL_XLA_FLAGS))


def provenance(**numeric_extra) -> dict:
    """``{"numeric": {...}, "machine": {...}}``. ``numeric`` holds what changes the numbers: the
    versions of :data:`DISTRIBUTIONS`, ``XLA_FLAGS``, ``jax_threefry_partitionable``, the CPU's
    instruction set, and ``numeric_extra`` (the caller's, e.g. ``block=1024``); ``machine`` the
    CPU model, usable cores, platform and Python, for the report."""
    import jax

    numeric = {d.replace("-", "_"): version(d) for d in DISTRIBUTIONS}
    # x64 is process-wide: a float32 program traced with it on rounds differently.
    numeric.update(XLA_FLAGS=xla_flags(), jax_threefry_partitionable=bool(jax.config.jax_threefry_partitionable),
                   jax_enable_x64=bool(jax.config.jax_enable_x64), cpu_isa=cpu_isa(), **numeric_extra)
    model, _flags = _cpuinfo()
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    machine = {"cpu": model, "cores": os.cpu_count(), "usable_cores": usable, "platform": platform.platform(),
               "python": platform.python_version(), "hostname": platform.node()}
    return {"numeric": numeric, "machine": machine}


def digest(prov: dict) -> str:
    """A short hash of the ``numeric`` entries (what a chunk file carries)."""
    return hashlib.sha256(json.dumps(prov["numeric"], sort_keys=True).encode()).hexdigest()[:12]


def differences(old: dict, new: dict) -> list[str]:
    """The ``numeric`` entries that differ, as 'name: old -> new' (keys missing on one side too)."""
    a, b = old.get("numeric", {}), new.get("numeric", {})
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def check(old: dict | None, new: dict, where: str, earlier: list, ignore: bool) -> list:
    """The one resume rule of every run folder: ``old`` (the folder's provenance, None when it
    was written before provenance was recorded) against ``new`` (this process's). A difference
    is a :class:`~jaxhybrid.errors.RunError` saying what differs, unless ``ignore``
    (``--ignore-provenance``); returns the earlier provenances to keep (``earlier`` plus ``old``
    when it differed)."""
    from .errors import RunError
    if not old or "numeric" not in old:
        diff = ["no provenance recorded (a folder of an earlier jaxhybrid)"]
    else:
        diff = differences(old, new)
    if diff and not ignore:
        raise RunError(f"{where}: written with other versions, flags or CPU (" + "; ".join(diff) + "); the "
                       "numbers may differ in round-off. Use another --out, or --ignore-provenance to resume "
                       "anyway (the run folder then records both)", field="--out")
    return list(earlier) + ([old] if diff and old else [])
