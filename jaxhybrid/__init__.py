"""jaxhybrid: adaptive passivity-based hybrid pose/force control as a batched JAX simulator.

The Python API mirrors the CLI, with the results in memory::

    import jaxhybrid as jh
    cfg = jh.resolve_config("my_case.toml")          # validated dict (defaults: the paper case)
    loop, params, draw = jh.build(cfg)               # static config, tunable params, drawn truth
    summary, records = jh.simulate(loop, params, draw)
    paper = jh.reproduce()                           # the paper case and its ablations: .metrics (DataFrame)
    swept = jh.sweep("my_sweep.toml", draws=256)     # .draws, .envelopes (DataFrames), .summary, .plot()
    tuned = jh.tune("my_tune.toml")                  # .gains, .history, .evaluation, .heldout
    laws = jh.compare("my_sweep.toml", laws=["paper", "admittance"])  # .comparison, .paired, .sweeps
    swept.save("runs/my_sweep")                      # the CLI's run folder; jh.load(DIR) reads any back
    jh.bench("runs/bench")

``jaxhybrid.sweep`` and ``jaxhybrid.tune`` are also the library's subpackages (``jaxhybrid.sweep.block``,
``jaxhybrid.tune.objective``): calling the module runs the function of :mod:`jaxhybrid.app.api`.

The parts, arrows one way (docs/design.md): app -> tune -> sweep -> loop -> control, plants ->
surface -> robot.
"""
from ._headless import choose_gl as _choose_gl

_choose_gl()  # before anything imports mujoco

import sys as _sys
import types as _types

from .app.bench import bench
from .app import api as _api
from .app.config import describe as describe_config, resolve as resolve_config
from .app.api import compare, reproduce
from .app.results import CompareResult, ReproduceResult, RunResult, SweepResult, TuneResult, load
from .app.sweep import load as load_sweep, resolve as resolve_sweep, run as run_sweep
from .app.tune import resolve as resolve_tune, run as run_tune
from .app.xla_flags import default_compile_cache as _default_compile_cache, set_compile_cache, use_cpu_cores
from .control import law
from .control.controller import ControllerOptions, ControllerSettings, Gains, InitialEstimates
from .control.law import Known, Law
from .errors import ConfigError
from .loop.base import Draw, Loop, LoopConfig, Params, Record
from .loop.gradients import value_and_grad
from .loop.metrics import Accumulators, CostIntegrals
from .loop.kinematic import LoopState, init, step
from .loop.metrics import Summary, status_name, summary_to_dict
from .loop.rollout import rollout, simulate, simulate_batch
from .loop.scenario import build, make_draw, make_params, set_precision
from .plants.base import Plant
from .robot.mjcf import arm_mjcf, write_mjcf



class _CallableModule(_types.ModuleType):
    """A subpackage that is also a function: ``jaxhybrid.sweep(config)`` runs
    :func:`jaxhybrid.app.api.sweep`, and ``jaxhybrid.sweep.block`` is still the library module."""

    def __call__(self, *args, **kwargs):
        return self.__dict__["_api_function"](*args, **kwargs)


for _name, _fn in (("sweep", _api.sweep), ("tune", _api.tune)):
    _module = _sys.modules[f"{__name__}.{_name}"]
    _module.__class__ = _CallableModule
    _module._api_function = _fn

__all__ = [
    "bench", "load", "value_and_grad", "set_compile_cache", "Accumulators", "CostIntegrals", "RunResult",
    "ReproduceResult", "SweepResult", "TuneResult", "CompareResult", "compare", "sweep", "tune",
    "describe_config", "resolve_config",
    "reproduce", "load_sweep", "resolve_sweep", "run_sweep", "resolve_tune", "run_tune", "use_cpu_cores",
    "ControllerOptions", "ControllerSettings", "Gains", "InitialEstimates", "ConfigError", "Draw", "Loop",
    "LoopConfig", "Params", "Record", "LoopState", "init", "step", "Summary", "status_name",
    "summary_to_dict", "rollout", "simulate", "simulate_batch", "build", "make_draw", "make_params",
    "set_precision", "Plant", "arm_mjcf", "write_mjcf", "law", "Law", "Known",
]
__version__ = "0.2.0"

_default_compile_cache()  # the persistent compile cache, on by default (set_compile_cache)
