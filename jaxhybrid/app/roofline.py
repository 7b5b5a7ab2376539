"""``jaxhybrid bench --roofline``: where a closed-loop program stands against this machine's limits.

Three pieces, each measured by XLA on the machine it runs on:

* :func:`ceilings`: the machine's roofs on every device at once: the arithmetic roof (a float
  matrix product of L2-resident operands, ``dot_gflops_s``: the vector units' practical peak),
  the bandwidth of a streaming pass ``y = a x + b`` over arrays that live in the L2 cache, the
  L3 cache and main memory (``l2_gbytes_s``, ``l3_gbytes_s``, ``dram_gbytes_s``), and what one
  iteration of a loop whose body is one kernel that does almost nothing costs (``kernel_us``, the
  loop's own condition included: an upper bound on one kernel's dispatch; XLA:CPU runs a program
  as a sequence of kernels, and a step of hundreds of small ones pays it per kernel); the flops and bytes of
  each come from XLA's own cost analysis of the program timed, not from a hand count;
* :func:`step_cost`: XLA's cost analysis of one compiled step (flops, bytes its fused kernels read
  and write, transcendentals, temporary buffers), per env-step;
* :func:`top_kernels`: a ``jax.profiler`` trace of a compiled program, its kernels (thunks) by
  time summed over the devices, each with the op it computes (the HLO's ``op_name``).

A program's arithmetic intensity is its flops over its bytes; its roof is
min(``dot_gflops_s``, intensity x bandwidth) for the level its working set lives in
(docs/performance.md, "The roofline").
"""
from __future__ import annotations

import collections
import re
import statistics
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# The streaming arrays per device, in bytes: in and out together well inside the level named
# (this machine: 1 MiB of L2 per core, 32 MiB of L3 shared), and main memory far beyond the L3.
LEVELS = {"l2": 128 * 1024, "l3": 2 * 1024 * 1024, "dram": 256 * 1024 * 1024}
DOT_N = 256       # the arithmetic roof's square operands per device (256 KiB each in float32: L2)
TINY_LANES = 8    # the per-kernel cost's vector: one cache line


def _sharded(n_per_device: int, dtype) -> jax.Array:
    """A vector of n_per_device elements on each device (one shard per device)."""
    devs = jax.devices()
    mesh = jax.sharding.Mesh(np.array(devs), ("d",))
    x = jnp.linspace(0.5, 1.5, n_per_device * len(devs), dtype=dtype)
    return jax.device_put(x, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d")))


def _dot_body(x, a, b):
    return jnp.dot(x, x.T) * a + b  # its values stay bounded: a << 1 / DOT_N


def _batched_square(n: int, dtype) -> jax.Array:
    """An (n_devices, n, n) array, one square per device."""
    devs = jax.devices()
    mesh = jax.sharding.Mesh(np.array(devs), ("d",))
    x = jnp.broadcast_to(jnp.eye(n, dtype=dtype) * 0.5, (len(devs), n, n))
    return jax.device_put(x, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d")))


def _stream_body(x, a, b):
    return x * a + b


def _timed_loop(body, x, a, b, seconds: float, repeats: int):
    """(median seconds per iteration, XLA's cost analysis of one iteration) of ``x = body(x, a, b)``
    in a ``fori_loop`` whose trip count is a runtime value (one compile for the pilot and the repeats)."""
    run = jax.jit(lambda x, a, b, n: jax.lax.fori_loop(0, n, lambda i, x: body(x, a, b), x))
    cost = jax.jit(body).lower(x, a, b).compile().cost_analysis()
    jax.block_until_ready(run(x, a, b, 2))
    t0 = time.perf_counter()
    jax.block_until_ready(run(x, a, b, 10))
    n = max(10, int(seconds / max((time.perf_counter() - t0) / 10, 1e-9)))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(x, a, b, n))
        times.append((time.perf_counter() - t0) / n)
    return statistics.median(times), cost


def ceilings(dtype: str = "float32", seconds: float = 0.3, repeats: int = 3) -> dict:
    """This machine's roofs on every device at once (the module's doc): ``dot_gflops_s``,
    ``<level>_gbytes_s`` per level of :data:`LEVELS`, and ``kernel_us``. XLA's cost analysis of a
    program sharded over the devices counts one device's part, so its flops and bytes are
    multiplied by the devices."""
    dt = jnp.dtype(dtype)
    n_dev = len(jax.devices())
    a, b = jnp.asarray(1.0 / (4 * DOT_N), dt), jnp.asarray(0.5, dt)
    per_iter, cost = _timed_loop(jax.vmap(_dot_body, in_axes=(0, None, None)), _batched_square(DOT_N, dt),
                                 a, b, seconds, repeats)
    out = {"scheme": "roofline", "dtype": dtype, "devices": n_dev,
           "dot_flops_per_iteration": n_dev * float(cost["flops"]),
           "dot_gflops_s": n_dev * float(cost["flops"]) / per_iter / 1e9}
    a, b = jnp.asarray(0.999, dt), jnp.asarray(0.001, dt)
    for level, nbytes in LEVELS.items():
        per_iter, cost = _timed_loop(_stream_body, _sharded(nbytes // dt.itemsize, dt), a, b, seconds, repeats)
        out[f"{level}_bytes_per_iteration"] = n_dev * float(cost["bytes accessed"])
        out[f"{level}_gbytes_s"] = n_dev * float(cost["bytes accessed"]) / per_iter / 1e9
    out["kernel_us"] = _timed_loop(_stream_body, _sharded(TINY_LANES, dt), a, b, seconds, repeats)[0] * 1e6
    return out


def step_cost(compiled, env_steps: int) -> dict:
    """XLA's cost analysis of a compiled program that advances ``env_steps`` env-steps (a step of
    a batch on one device), per env-step: ``flops_per_env_step``, ``bytes_per_env_step`` (what its
    kernels read and write), ``transcendentals_per_env_step``, and the program's temporary
    buffers (``temp_bytes``: its working set beyond inputs and outputs)."""
    cost = compiled.cost_analysis()
    mem = compiled.memory_analysis()
    return {"flops_per_env_step": float(cost.get("flops", 0.0)) / env_steps,
            "bytes_per_env_step": float(cost.get("bytes accessed", 0.0)) / env_steps,
            "transcendentals_per_env_step": float(cost.get("transcendentals", 0.0)) / env_steps,
            "temp_bytes": int(getattr(mem, "temp_size_in_bytes", 0))}


_OP_NAME = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (?:[^\n]*?metadata=\{op_name=\"([^\"]*)\")?[^\n]*$", re.M)


def op_names(hlo_text: str) -> dict:
    """Instruction name -> its ``op_name`` (the JAX op it came from), from a compiled HLO text."""
    return {m.group(1): m.group(2) or "" for m in _OP_NAME.finditer(hlo_text)}


def top_kernels(call, hlo_text: str, per: int, top: int = 20) -> tuple[list[dict], dict]:
    """The kernels of ``call()`` (a compiled program's run) by time, from a ``jax.profiler`` trace,
    summed over every device's threads: (the ``top`` largest, each with ``kernel`` (the HLO
    instruction), ``op_name``, ``traced_us`` (per one of ``per`` units, e.g. steps), ``share`` (of
    all kernels' time) and ``calls`` (per unit); and the totals, ``kernels_per_step`` and
    ``traced_kernel_us_per_step``, over the devices). A kernel is an event named as an instruction
    of the program's HLO, less the control flow (while, conditional, call) whose body's kernels
    are counted themselves. Times are the trace's: the profiler adds its own cost to every kernel
    (~1 us here), so at small batches they are mostly that; the shares and counts are what to read.
    The trace goes to a temporary folder, removed after."""
    names = op_names(hlo_text)
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        try:
            jax.block_until_ready(call())
        finally:
            jax.profiler.stop_trace()
        files = sorted(Path(d).rglob("*.xplane.pb"))
        data = jax.profiler.ProfileData.from_file(str(files[-1]))
        ns, calls = collections.Counter(), collections.Counter()
        for plane in data.planes:
            for line in plane.lines:
                for ev in line.events:
                    if ev.name in names and not ev.name.startswith(("while", "conditional", "call")):
                        ns[ev.name] += ev.duration_ns
                        calls[ev.name] += 1
    total = sum(ns.values()) or 1
    rows = [{"kernel": k, "op_name": names.get(k, ""), "traced_us": v / 1e3 / per, "share": v / total,
             "calls": calls[k] / per} for k, v in ns.most_common(top)]
    scopes = collections.Counter()
    for k, v in ns.items():
        scopes[scope(names.get(k, ""))] += v / total
    return rows, {"kernels_per_step": sum(calls.values()) / per, "traced_kernel_us_per_step": total / 1e3 / per,
                  "share_by_scope": dict(scopes.most_common())}


def scope(op_name: str) -> str:
    """The innermost of the loop's named scopes (``jax.named_scope``: the paper's stages, e.g.
    ``inverse_kinematics_eq29``) an op ran in; outside them "where" for a ``jnp.where`` select (the
    contact switch, the non-finite guard), else "other"."""
    named = [p for p in re.findall(r"[A-Za-z_][\w.\-]*", op_name)
             if p not in ("jit", "vmap", "jvp", "transpose", "while", "body", "cond", "pjit") and not p.startswith("_")]
    names = [p for p in named if re.search(r"_(eq|sec)\d", p) or p in _OTHER_SCOPES]
    return names[-1] if names else "where" if "_where" in op_name else "other"


_OTHER_SCOPES = ("force_rate_filter", "nominal_gravity", "torque_limit", "velocity_filter")
