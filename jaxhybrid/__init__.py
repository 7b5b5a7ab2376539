"""jaxhybrid: adaptive passivity-based hybrid pose/force control as a batched JAX simulator.

The Python API mirrors the CLI::

    import jaxhybrid as jh
    cfg = jh.resolve_config("my_case.toml")          # validated dict (defaults: the paper case)
    loop, params, draw = jh.build(cfg)               # static config, tunable params, drawn truth
    summary, records = jh.simulate(loop, params, draw)
    results = jh.reproduce("runs/reproduce")         # the paper case and its ablations
    jh.bench("runs/bench")
"""
from .closed_loop import Draw, LoopConfig, LoopState, Params, Record, init, rollout, step
from .config import ConfigError, describe as describe_config, resolve as resolve_config
from .control.controller import ControllerOptions, ControllerSettings, Gains, InitialEstimates
from .metrics import Summary, status_name, summary_to_dict
from .scenario import build, make_draw, make_params, set_precision
from .runner import simulate, simulate_batch
from .benchmark import bench
from .devices import use_cpu_cores
from .mjcf import arm_mjcf, write_mjcf
from .reproduction import reproduce

__version__ = "0.1.0"
