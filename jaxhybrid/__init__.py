"""jaxhybrid: adaptive passivity-based hybrid pose/force control as a batched JAX simulator.

The Python API mirrors the CLI::

    import jaxhybrid as jh
    cfg = jh.resolve_config("my_case.toml")          # validated dict (defaults: the paper case)
    loop, params, draw = jh.build(cfg)               # static config, tunable params, drawn truth
    summary, records = jh.simulate(loop, params, draw)
    results = jh.reproduce("runs/reproduce")         # the paper case and its ablations
    run = jh.load("runs/reproduce")                  # any run folder: .summary, its tables as DataFrames
    jh.bench("runs/bench")

The parts, arrows one way (docs/design.md): app -> tune -> sweep -> loop -> control, plants ->
surface -> robot.
"""
from ._headless import choose_gl as _choose_gl

_choose_gl()  # before anything imports mujoco

from .app.bench import bench
from .app.config import describe as describe_config, resolve as resolve_config
from .app.reproduce import reproduce
from .app.results import RunResult, load
from .app.sweep import load as load_sweep, resolve as resolve_sweep, run as run_sweep
from .app.tune import resolve as resolve_tune, run as run_tune
from .app.xla_flags import use_cpu_cores
from .control.controller import ControllerOptions, ControllerSettings, Gains, InitialEstimates
from .errors import ConfigError
from .loop.base import Draw, Loop, LoopConfig, Params, Record
from .loop.kinematic import LoopState, init, step
from .loop.metrics import Summary, status_name, summary_to_dict
from .loop.rollout import rollout, simulate, simulate_batch
from .loop.scenario import build, make_draw, make_params, set_precision
from .plants.base import Plant
from .robot.mjcf import arm_mjcf, write_mjcf

__all__ = [
    "bench", "load", "RunResult", "describe_config", "resolve_config", "reproduce", "load_sweep", "resolve_sweep",
    "run_sweep",
    "resolve_tune", "run_tune", "use_cpu_cores", "ControllerOptions", "ControllerSettings", "Gains",
    "InitialEstimates", "ConfigError", "Draw", "Loop", "LoopConfig", "Params", "Record", "LoopState", "init",
    "step", "Summary", "status_name", "summary_to_dict", "rollout", "simulate", "simulate_batch", "build",
    "make_draw", "make_params", "set_precision", "Plant", "arm_mjcf", "write_mjcf",
]
__version__ = "0.2.0"
