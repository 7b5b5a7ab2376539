"""Use every CPU this process may run on: one JAX CPU device per usable core (its affinity and
cgroup quota, :func:`available_cpus`), and batches sharded across them.

XLA on CPU runs one program's small element-wise kernels on essentially one core; with
one CPU device per core and the draws sharded over a mesh, each core runs its own share
(measured 2.1x on 2 cores at batch 1024, see docs/performance.md).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


# XLA's newer CPU fusion emitters run this program's many small fused loops ~1.4x slower
# than the classic elemental emitter (measured, docs/performance.md).
CPU_CODEGEN_FLAGS = "--xla_cpu_use_fusion_emitters=false"


def cgroup_cpu_quota(root: str | Path = "/sys/fs/cgroup", proc_cgroup: str | Path = "/proc/self/cgroup"):
    """The CPU quota of this process's cgroup in CPUs (cgroup v2 ``cpu.max``, or v1
    ``cpu.cfs_quota_us / cpu.cfs_period_us``), or None when there is none."""
    root = Path(root)
    own = []
    try:  # cgroup v2: "0::/path/of/this/process"
        own = [line.split("::", 1)[1].strip().lstrip("/") for line in Path(proc_cgroup).read_text().splitlines()
               if line.startswith("0::")]
    except OSError:
        pass
    for folder in [root / o for o in own if o] + [root]:
        try:
            quota, period = (folder / "cpu.max").read_text().split()[:2]
            return None if quota == "max" else int(quota) / int(period)
        except (OSError, ValueError):
            continue
    try:
        quota = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        return None if quota <= 0 or period <= 0 else quota / period
    except (OSError, ValueError):
        return None


def available_cpus() -> int:
    """The CPUs this process may actually run on: its affinity mask (a batch job or a container
    pinned to 2 of 64 cores gets 2), capped by its cgroup's CPU quota (a quota of 1.5 CPUs gives
    1), at least 1. Not ``os.cpu_count()``, which counts the whole machine."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    quota = cgroup_cpu_quota()
    if quota is not None:
        n = min(n, int(quota))
    return max(1, n)


# XLA:CPU cuts a large loop into as many parallel tasks as the process has threads (its pass
# cpu-parallel-task-assigner sizes them by the cores it may use, NPROC or the affinity mask), and
# the cut changes float32 round-off: the paper sweep's draws differed between a process with one
# usable core and one with two, four or eight (measured, docs/performance.md). This project runs
# one program per device and one device per core, so the cut only time-shares a core; without it
# a draw's bits depend neither on the machine's core count nor on the process's thread pools
# (a queue or a cluster of unlike nodes, a resume on a bigger machine).
FIXED_PARALLELISM_PASS = "cpu-parallel-task-assigner"


def _with_list_item(flags: str, flag: str, item: str, present: Callable[[list[str]], bool]) -> str:
    """``XLA_FLAGS`` with ``item`` in the comma-separated list of ``--flag`` (added to the user's
    list, or as that flag), unless ``present(the list)`` says it is already there."""
    parts = flags.split()
    for i, f in enumerate(parts):
        name, _, value = f.partition("=")
        if name.lstrip("-") == flag:
            items = [x for x in value.split(",") if x]
            if not present(items):
                parts[i] = f"{name}={','.join(items + [item])}"
            return " ".join(parts)
    return " ".join(parts + [f"--{flag}={item}"])


def with_fixed_parallelism(flags: str) -> str:
    """``XLA_FLAGS`` with :data:`FIXED_PARALLELISM_PASS` among its disabled passes (added to a
    user's ``--xla_disable_hlo_passes`` list, or as that flag)."""
    return _with_list_item(flags, "xla_disable_hlo_passes", FIXED_PARALLELISM_PASS,
                           lambda passes: FIXED_PARALLELISM_PASS in passes)


# XLA:CPU runs each fused op of a program as a thunk, ~25-80 ns of dispatch each at this loop's
# sizes (a step of one draw is ~700 of them forward, ~2000 with its gradient), except a while loop
# whose buffers total at most a threshold of bytes: that loop is compiled as ONE kernel (XLA's
# SmallWhileLoopHoistingPass, an ``xla_cpu_small_call``). XLA's threshold is 1 KiB, which no loop
# here meets. At :data:`SMALL_LOOP_BYTES` the record periods, RK4 stages and step loops of one draw
# or a small batch are such loops: batch 1 runs 3-12x faster, the tuner's gradient 1.5-8x; but the
# small programs of short work compile longer (one draw's rollout up to +7 s; the test suite took
# 21 % longer) and float32 round-off changes (docs/performance.md, "Small loops as one kernel"). So
# it is a choice, ``use_cpu_cores(small_loop_bytes=...)``, not yet the default.
SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
SMALL_LOOP_BYTES = 1 << 20


def with_small_loops(flags: str, nbytes: int = SMALL_LOOP_BYTES) -> str:
    """``XLA_FLAGS`` with :data:`SMALL_LOOP_OPTION` = ``nbytes`` among XLA's backend extra options
    (added to a user's ``--xla_backend_extra_options`` list, or as that flag); a user's own
    threshold is kept."""
    return _with_list_item(flags, "xla_backend_extra_options", f"{SMALL_LOOP_OPTION}={int(nbytes)}",
                           lambda options: any(o.partition("=")[0] == SMALL_LOOP_OPTION for o in options))


def use_cpu_cores(n: int | None = None, codegen_flags: bool = False, small_loop_bytes: int | None = None) -> int:
    """Ask JAX for ``n`` CPU devices (default: :func:`available_cpus`) and, with ``codegen_flags``
    and unless XLA_FLAGS already says otherwise, the faster CPU code generator (an XLA that no
    longer knows the flag aborts at start-up: :func:`jaxhybrid.app.xla_flags.setup_devices`
    checks first). Always turns XLA's parallel task assignment off (:data:`FIXED_PARALLELISM_PASS`:
    the numbers then do not depend on the core count). ``small_loop_bytes``: XLA runs a loop
    over at most this many bytes of buffers as one kernel (:func:`with_small_loops`; e.g.
    :data:`SMALL_LOOP_BYTES`; None: XLA's own 1 KiB). Call before the first JAX computation;
    afterwards it changes nothing. Returns the number of devices JAX will use."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return len(jax.devices())
    flags = os.environ.get("XLA_FLAGS", "")
    new = with_fixed_parallelism(flags)
    if small_loop_bytes is not None:
        new = with_small_loops(new, small_loop_bytes)
    if codegen_flags and not codegen_flag_given():
        new = (new + " " + CPU_CODEGEN_FLAGS).strip()
    os.environ["XLA_FLAGS"] = new
    if "xla_force_host_platform_device_count" in flags:
        return len(jax.devices())
    n = n or available_cpus()
    jax.config.update("jax_num_cpu_devices", int(n))
    return n


def codegen_flag_given() -> bool:
    """Whether ``XLA_FLAGS`` already sets the fusion-emitter flag (a user's choice always wins)."""
    return CPU_CODEGEN_FLAGS.split("=")[0].lstrip("-") in os.environ.get("XLA_FLAGS", "")


def batch_sharding():
    """Sharding of a leading batch axis over all devices (None with a single device)."""
    devs = jax.devices()
    if len(devs) == 1:
        return None
    return NamedSharding(Mesh(np.array(devs), ("draws",)), PartitionSpec("draws"))


def shard_batch(tree, batch: int):
    """Pad the leading axis to a multiple of the device count (repeating the last draw) and
    shard it; returns (tree, padded size). The padding is sliced off by the caller."""
    sh = batch_sharding()
    if sh is None:
        return tree, batch
    n = len(jax.devices())
    padded = -(-batch // n) * n
    if padded != batch:
        tree = jax.tree_util.tree_map(
            lambda x: np.concatenate([x, np.repeat(np.asarray(x)[-1:], padded - batch, axis=0)]), tree)
    return jax.device_put(tree, sh), padded


LANES = 8  # draws per device that a vmapped program's loops take whole (measured: 13 a device ran slower than 16)


def lane_batch(n: int, cap: int) -> int:
    """n draws rounded up to LANES per device, at most ``cap`` (itself rounded up to the device
    count): the size of a batch that may take extra draws for free. XLA:CPU vectorises a
    vmapped loop over the draws; a device's count that is not a multiple of the vector width
    runs remainder loops (the tuner's gradient: 26 draws took 1.37 s, 32 draws 1.07 s,
    docs/performance.md)."""
    d = len(jax.devices())
    up = lambda m, q: -(-m // q) * q
    return min(up(n, LANES * d), up(cap, d))


def run_devices(devices) -> list:
    """The device each of :class:`DeviceThreads`' threads runs its programs on, one thread per
    given device: on CPU every thread runs on the first device. An XLA:CPU executable carries its
    device assignment, so a program run on two CPU devices is compiled twice (measured: 21 s
    more for a sweep's block program, the persistent cache does not share it), while the CPU
    client runs concurrent executions of one device's program side by side (two threads on one
    device: the throughput of two devices, measured; docs/performance.md). Other platforms'
    devices are distinct chips: each thread gets its own."""
    devices = list(devices)
    return [devices[0]] * len(devices) if devices and all(d.platform == "cpu" for d in devices) else devices


class DeviceThreads:
    """Jobs over the local devices: one worker thread per device takes the next job and runs
    ``compute(job, device)`` (XLA releases the GIL while a program runs), so one program is in
    flight per device (the CPU client runs every dispatched program at once, so more in flight
    only time-shares the cores and leaves a lone tail); the device a thread computes on is
    :func:`run_devices`' (on CPU the first, for every thread: one compile). :meth:`results`
    yields each job's result as it is back, in completion order (a thread's error is raised
    there); :meth:`close` stops handing out jobs. This is the local runner of every batch of
    independent calls (a sweep's block cells, a rare-event level's cells, a CMA-ES generation's
    candidate groups); a cluster's runner (:mod:`jaxhybrid.app.cluster`) has the same ``devices``,
    ``results()`` and ``close()``."""

    def __init__(self, jobs, compute, devices=None):
        import queue
        import threading
        jobs = list(jobs)
        devs = list(devices or jax.local_devices())
        self.devices = len(devs)
        job_iter, lock, self._stop = iter(jobs), threading.Lock(), threading.Event()
        self._done: queue.Queue = queue.Queue()

        def worker(dev):
            try:
                while not self._stop.is_set():
                    with lock:
                        job = next(job_iter, None)
                    if job is None:
                        break
                    self._done.put((compute(job, dev),))
            except BaseException as exc:  # reported by the consuming thread
                self._done.put(exc)
            finally:
                self._done.put(None)

        self._threads = [threading.Thread(target=worker, args=(d,), daemon=True)
                         for d in run_devices(devs)[:max(1, len(jobs))]]
        for t in self._threads:
            t.start()

    def results(self):
        alive = len(self._threads)
        while alive:
            item = self._done.get()
            if item is None:
                alive -= 1
            elif isinstance(item, BaseException):
                raise item
            else:
                yield item[0]

    def close(self, wait: bool) -> None:
        """Stop; ``wait``: let the programs in flight end (an early stop), else leave at once (an
        error or Ctrl-C: what is back is kept by the caller, the rest reruns)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=None if wait else 0)


def run_all(runner) -> list:
    """Every result of ``runner`` (a :class:`DeviceThreads` or a cluster's runner), then closed."""
    try:
        return list(runner.results())
    finally:
        runner.close(wait=False)
