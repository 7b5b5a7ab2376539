"""``--executor ray``: a sweep's block cells as tasks on a Ray cluster (issue 34), and the same for
a rare-event study's levels (:func:`level_cells`) and ``tune``'s CMA-ES groups
(:func:`jaxhybrid.app.tune.population_groups`): :class:`RayTasks` is the one runner.

The command (the *driver*) owns the run folder exactly as a one-process run does: it checks the
config, pins ``config.toml`` and ``sweep.json``, holds the folder's lock, and writes every chunk
file and the report. Only the computation moves: each block cell of the run's grid
(:func:`jaxhybrid.sweep.executor.cells`, one device-sized block) is one Ray task, which runs
:func:`jaxhybrid.sweep.executor.compute_cell` (the function the local threads run, so a draw's
bits do not depend on who computes it) in a Ray worker process and returns the cell's arrays
through Ray's object store. The nodes need the same jaxhybrid environment (and the robot's
model file at the same path), not the run folder.

Faults: a task whose worker process or node dies is retried by Ray on any live worker
(``--retries``, Ray's ``max_retries``); a chunk is written once all its cells are back, so a
driver that dies loses only the cells in flight, and the same command resumes the folder.
A task's Python error is not retried (the same inputs give the same error): it stops the run
with the task's message.

Threads: a task asks Ray for one CPU and its worker process has one JAX CPU device; its XLA
thread pools are sized to that CPU (``NPROC``), so N tasks on an N-core node use N cores and
do not oversubscribe it (docs/performance.md). The workers get the driver's ``XLA_FLAGS``
(with one device), and each task returns its process's provenance digest: a node whose
versions, flags or instruction set differ from the run's is an error naming the node, never
a folder of mixed round-off.

Ray is optional (``pip install 'jaxhybrid[ray]'``) and imported only here, only when asked for.
"""
from __future__ import annotations

import collections
import contextlib
import hashlib
import os
import pickle
import socket
import warnings
from typing import NamedTuple

from ..errors import ConfigError, RunError
from ..loop.devices import available_cpus

RAY_HINT = "pip install 'jaxhybrid[ray]'"


class RaySettings(NamedTuple):
    """``--executor ray --address ADDR --retries N``."""

    address: str | None = None   # None: a local Ray instance on this machine (or $RAY_ADDRESS)
    retries: int = 3             # Ray's max_retries: reruns of a task whose worker process died
    compile_cache: str | None = None  # the workers' --compile-cache setting (None: each node's default)
    in_flight: int = 2           # tasks submitted per CPU of the cluster (the rest wait in the driver)


def import_ray():
    """The ``ray`` module, or a ConfigError naming ``--executor`` and how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--executor ray: Ray is not installed ({RAY_HINT})", field="--executor") from None
    return ray


def worker_env(nproc: int = 1) -> dict:
    """The environment of the tasks' worker processes: the driver's ``XLA_FLAGS`` with one CPU
    device, and ``NPROC`` (the size of XLA's CPU thread pools) = the task's CPUs."""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    return {"XLA_FLAGS": " ".join(flags + ["--xla_force_host_platform_device_count=1"]), "NPROC": str(int(nproc))}


@contextlib.contextmanager
def session(settings: RaySettings):
    """Ray, connected to ``settings.address`` (a local instance started when None, on the cores
    this process may use), for the block's duration; then disconnected (a local instance
    stopped: the command ends with ``os._exit``, which would skip Ray's own exit handler and
    leave its processes behind). A caller that connected already keeps its connection."""
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    local = settings.address is None and not os.environ.get("RAY_ADDRESS")
    try:
        with warnings.catch_warnings():  # JAX's warning on fork: Ray's subprocess exec()s at once
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            # a local instance gets this process's affinity and cgroup quota (a batch job's share), one task each
            ray.init(address=settings.address, runtime_env={"env_vars": worker_env()}, include_dashboard=False,
                     log_to_driver=False, configure_logging=False, **({"num_cpus": available_cpus()} if local else {}))
    except ConnectionError as exc:
        raise ConfigError(f"--address {settings.address}: cannot reach a Ray cluster there ({exc}); start one "
                          f"with `ray start --head` or give its address", field="--address") from None
    except (OSError, RuntimeError, ValueError) as exc:  # a local instance that could not start
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RunError(f"--executor ray: Ray did not start ({first})", field="--executor") from None
    try:
        yield ray
    finally:
        ray.shutdown()


# ----------------------------------------------------------------------------- the tasks

_PREPARED: dict = {}  # (robot digest, the case) -> (its plan or setup, this process's provenance digest)


def prepared(case, cfg: dict, robot_digest: str, compile_cache: str | None, build):
    """``(what build(case) built, this process's provenance digest)``: ``build`` returns that and
    the block width its programs run at (part of the provenance), built once per process for the
    latest case (a worker serves one run at a time), and refused when this node's robot model
    file is not the run's (``robot_digest``: the driver's :func:`~jaxhybrid.app.config.robot_digest`
    of ``cfg``)."""
    from .. import provenance
    from .config import robot_digest as digest_of
    from .xla_flags import use_compile_cache
    key = (robot_digest, hashlib.sha256(pickle.dumps(case)).hexdigest())
    if key not in _PREPARED:
        here = digest_of(cfg)
        if here != robot_digest:
            raise RunError(f"node {socket.gethostname()}: the robot's model file {cfg['robot']['model']} "
                           f"differs here from the run's (digest {here}, the run's {robot_digest}); give every "
                           f"node the same files", field="--executor")
        try:
            use_compile_cache(compile_cache)
        except ConfigError:
            pass  # no cache on this node: compile
        _PREPARED.clear()
        built, block = build(case)  # first: a float64 plan turns x64 on, which the provenance records
        _PREPARED[key] = (built, provenance.digest(provenance.provenance(block=block)))
    return _PREPARED[key]


def _sweep_plan(sweep_case):
    from ..sweep import block
    plan = block.plan(sweep_case)
    return plan, plan.block


def cell_task(sweep_case, robot_digest: str, job, compile_cache: str | None):
    """One block cell of a sweep in a Ray worker: ``(CellResult, provenance digest, node name)``
    (:func:`jaxhybrid.sweep.executor.compute_cell`, the function the local threads run)."""
    from ..sweep import executor
    plan, digest = prepared(sweep_case, sweep_case.cfg, robot_digest, compile_cache, _sweep_plan)
    return executor.compute_cell(sweep_case, plan, job), digest, socket.gethostname()


def values_cell_task(sweep_case, robot_digest: str, job, compile_cache: str | None):
    """One block cell of draws given by their values (a rare-event study's level) in a Ray worker:
    ``((at, summary arrays), provenance digest, node name)``
    (:func:`jaxhybrid.sweep.block.compute_values_cell`, the function the local threads run)."""
    from ..sweep import block
    plan, digest = prepared(sweep_case, sweep_case.cfg, robot_digest, compile_cache, _sweep_plan)
    return block.compute_values_cell(plan, job), digest, socket.gethostname()


def cluster_cpus(ray) -> int:
    """The CPUs of the connected Ray cluster (at least 1): one task each at a time."""
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


class RayTasks:
    """A runner (:class:`jaxhybrid.loop.devices.DeviceThreads`'s ``devices``, ``results()``,
    ``close()``) on Ray: ``task(case, robot digest, job, compile cache)`` for each job, at most
    ``in_flight`` x the cluster's CPUs submitted at once, results yielded as they come back
    (checked against the run's provenance ``digest``). ``cfg``: the case's experiment config (its
    robot), ``what(job)``: the job in an error message."""

    def __init__(self, ray, settings: RaySettings, task, case, cfg: dict, digest: str, jobs: list, what=repr):
        self.ray, self.digest, self._what = ray, digest, what
        self.devices = cluster_cpus(ray)
        self._task = ray.remote(num_cpus=1, max_retries=settings.retries, retry_exceptions=False)(task)
        self._case = ray.put(case)
        from .config import robot_digest
        self._robot, self._cache = robot_digest(cfg), settings.compile_cache
        self._todo = collections.deque(jobs)
        self._window = max(1, settings.in_flight * self.devices)
        self._pending: dict = {}

    def _submit(self):
        while self._todo and len(self._pending) < self._window:
            job = self._todo.popleft()
            self._pending[self._task.remote(self._case, self._robot, job, self._cache)] = job

    def results(self):
        ray = self.ray
        self._submit()
        while self._pending:
            ready, _ = ray.wait(list(self._pending), num_returns=1)
            job = self._pending.pop(ready[0])
            try:
                result, digest, node = ray.get(ready[0])
            except ray.exceptions.RayTaskError as exc:  # the task's own error: its message, as it is
                cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
                if isinstance(cause, ConfigError):
                    raise cause from None
                raise RunError(f"--executor ray: the task of {self._what(job)} failed: "
                               f"{type(cause).__name__}: {cause}", field="--executor") from None
            except ray.exceptions.RayError as exc:  # its worker died more often than --retries
                raise RunError(f"--executor ray: the task of {self._what(job)} was lost ({type(exc).__name__}: "
                               f"{str(exc).splitlines()[0] if str(exc) else ''}) after --retries; what is "
                               f"finished is kept: rerun the same command", field="--retries") from None
            if digest != self.digest:
                raise RunError(f"--executor ray: node {node} computes with other versions, XLA flags or CPU "
                               f"instruction set than this run (provenance {digest}, the run's {self.digest}); "
                               f"its numbers would differ in round-off: give every node the same environment",
                               field="--executor")
            self._submit()
            yield result

    def close(self, wait: bool) -> None:
        """Cancel the tasks that have not come back (their results are not kept; a rerun computes
        them), whether the run stopped early (``wait``) or on an error."""
        del wait  # nothing of this process runs a task: there is nothing to wait for
        for ref in list(self._pending):
            self.ray.cancel(ref)
        self._pending.clear()
        self._todo.clear()


def sweep_cells(ray, settings: RaySettings, sweep_case, digest: str):
    """The runner of :func:`jaxhybrid.sweep.executor.execute`: each block cell a task."""
    return lambda jobs: RayTasks(ray, settings, cell_task, sweep_case, sweep_case.cfg, digest, jobs,
                                 what=lambda job: f"draws {_span(job)}")


def level_cells(ray, settings: RaySettings, sweep_case, digest: str):
    """The runner of :func:`jaxhybrid.sweep.block.run_values` (a rare-event study's levels)."""
    return lambda jobs: RayTasks(ray, settings, values_cell_task, sweep_case, sweep_case.cfg, digest, jobs,
                                 what=lambda job: f"the batch's draws {job.at}..{job.at + len(job.keys) - 1}")


def _span(job) -> str:
    c, pieces = job
    return f"{pieces[0][1]}..{pieces[-1][2] - 1}"
