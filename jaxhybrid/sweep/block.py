"""The sweep's unit of computation: a *block* of draws vmapped in one jitted program on one
device, and the plan that fixes it.

Draw ``i`` always runs in lane ``i mod block`` of block cell ``i // block`` (the fixed grid
``k * block`` of draws; :func:`jaxhybrid.sweep.executor.cells`), whatever the chunk size, the
resume point, the device count or the process count: XLA's vectorised CPU code rounds float32
differently in different lanes of one program (measured, draw 1 of a 2-s sweep at block 8:
peak |e_qv| 1.2222e-6 in lane 1, 1.1504e-6 in lane 0), so a draw's bits depend on its lane,
and its lane must not move. The cell's other lanes are other draws or padding (:func:`pad`:
copies of a real draw of the cell); lanes never interact, so their content does not touch a
draw's bits. The block program is the same whichever device runs it. (A program sharded by
the SPMD partitioner over several CPU devices differs from the one-device program in float32
round-off, ~3e-5 relative, measured; so blocks are placed whole on each device:
:mod:`jaxhybrid.sweep.executor`.)

Only what is drawn is batched (brax's ``in_axes`` tree): the block program takes the drawn
numbers with a leading axis and every other scenario number once, unbatched.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import SingleDeviceSharding

from ..errors import ConfigError
from ..loop import devices, rollout, scenario
from ..loop.devices import DeviceThreads, run_all, run_devices
from . import uncertainty


class Sweep(NamedTuple):
    """A resolved sweep: the experiment, the uncertainty model and the [sweep] settings."""

    cfg: dict                            # the resolved experiment config ([scenario] ... [metrics])
    model: uncertainty.UncertaintyModel
    settings: dict                       # the resolved [sweep] table (seed, draws, block, ...)
    rare: dict | None = None             # the resolved [rare] table (the estimator: jaxhybrid.app.rare)
    falsify: dict | None = None          # the resolved [falsify] table (the search: jaxhybrid.app.falsify)


def series_stride(cfg: dict, settings: dict) -> int:
    """Records per sample of the stored error series (sweep.series_dt over the record period)."""
    return int(round(settings["series_dt"] / (cfg["integrator"]["dt"] * cfg["integrator"]["record_every"])))


def make_draw(config, basis, numbers, key):
    """Draw i's truth and initial estimates from its numbers. ``basis``: the nominal scenario
    numbers the estimates scale (estimates = "nominal"), or None to scale the drawn truth
    (estimates = "truth")."""
    return scenario.make_draw(numbers, 0, config.plant, nominal=basis, key=key, robot=config.robot,
                               approach=config.controller.approach, surface=config.controller.surface,
                               dynamics=config.dynamics)


def in_axes(drawn: tuple[str, ...]) -> scenario.ScenarioNumbers:
    """The vmap axes of a block's numbers: 0 on the drawn fields, None on the rest."""
    return scenario.ScenarioNumbers(*[0 if k in drawn else None for k in scenario.ScenarioNumbers._fields])


def _evaluate(config, stride, params, basis, numbers, key):
    return rollout.rollout_metrics(config, params, make_draw(config, basis, numbers, key), stride)


def _block(config, stride, drawn, params, basis, numbers, keys):
    one = lambda n, k: _evaluate(config, stride, params, basis, n, k)
    return jax.vmap(one, in_axes=(in_axes(drawn), 0))(numbers, keys)


# (config, stride, drawn names) are static: one compiled program per sweep.
block_program = jax.jit(_block, static_argnums=(0, 1, 2))

IN_FLIGHT_PER_DEVICE = 1  # blocks in flight per device (sweep.executor: one worker thread each)
MAX_AUTO_BLOCK = 1024
SPLIT_CELLS = 2  # the cells a study's or a search's batch is cut into (split_width)


def split_width(n: int, cells: int = SPLIT_CELLS) -> int:
    """The block width of the batches of n draws a rare-event study or falsify runs (through
    :func:`run_values`): ``cells`` cells of whole vector lanes (``devices.LANES``), at most
    MAX_AUTO_BLOCK, so that two devices run a batch at once. It does not depend on the device
    count (a draw's bits depend on its lane: module docstring)."""
    per = -(-n // cells)
    return int(min(-(-per // devices.LANES) * devices.LANES, MAX_AUTO_BLOCK))
# Copies of the per-draw results held at once while a finished sweep's report is built (the
# chunks, their concatenation, the table's columns).
RESULT_COPIES = 3


class Plan(NamedTuple):
    config: object     # LoopConfig
    params: object     # Params
    nominal: object    # ScenarioNumbers (unbatched): the [scenario] values the draws vary
    basis: object      # what the initial estimates scale: nominal, or None for the drawn truth
    stride: int
    dtype: object
    block: int
    drawn: tuple       # the drawn ScenarioNumbers fields (batched in a block)
    lane_bytes: int    # memory of one draw in flight (lane_bytes)
    result_bytes: int  # bytes of one draw's results


def plan(sweep_case: Sweep) -> Plan:
    """The compiled program's inputs of a sweep: LoopConfig, Params, the nominal numbers and the
    block width (``sweep.block``, or the auto rule of :func:`auto_block`)."""
    cfg = sweep_case.cfg
    dtype = scenario.set_precision(cfg["integrator"]["dtype"])
    lc, params = scenario.make_config(cfg), scenario.make_params(cfg, dtype)
    nominal = scenario.scenario_numbers(cfg, dtype)
    noisy = cfg["scenario"]["force_noise_std"] > 0 or "force_noise_std" in sweep_case.model.names
    lc = dataclasses.replace(lc, sensor_noise=bool(noisy))
    if any(name in scenario.REALISTIC_NUMBERS for name in sweep_case.model.names):  # drawn: the realistic loop
        lc = dataclasses.replace(lc, realistic=True, max_delay=max_delay(sweep_case, lc))
    if lc.plant != "kinematic" and any(name in scenario.JOINT_FRICTION_NUMBERS for name in sweep_case.model.names):
        lc = dataclasses.replace(lc, joint_friction=True)  # drawn: stepped per draw
    stride = series_stride(cfg, sweep_case.settings)
    basis = nominal if sweep_case.model.estimates == "nominal" else None
    drawn = tuple(k for k in scenario.ScenarioNumbers._fields if k in sweep_case.model.names)
    lane, out = lane_bytes(lc, params, nominal, basis, stride)
    budget = sweep_case.settings["memory_budget_mb"]
    block = sweep_case.settings["block"] or auto_block(lane, budget, sweep_case.settings["draws"])
    sweep_plan = Plan(lc, params, nominal, basis, stride, dtype, block, drawn, lane, out)
    if memory_in_flight(sweep_plan) > budget * 2**20:
        raise ConfigError(f"sweep.block = {block}: {block} draws in flight need ~{block * lane / 2**20:.0f} MiB "
                          f"per device, over sweep.memory_budget_mb = {budget:g}; allowed: block <= "
                          f"{max(1, int(budget * 2**20 // (IN_FLIGHT_PER_DEVICE * lane)))} (or raise the budget)",
                          field="sweep.block")
    need = results_memory(sweep_plan, sweep_case.settings["draws"])
    limit = sweep_case.settings["results_memory_mb"] * 2**20
    if need > limit:
        raise ConfigError(f"sweep.draws = {sweep_case.settings['draws']}: the finished table of per-draw results needs "
                          f"~{need / 2**20:.0f} MiB of host memory ({out} bytes a draw, x{RESULT_COPIES} while "
                          f"the report is built), over sweep.results_memory_mb = "
                          f"{sweep_case.settings['results_memory_mb']:g}; "
                          f"allowed: draws <= {max(1, int(limit // (RESULT_COPIES * out)))} (or a larger "
                          f"sweep.series_dt, or raise the limit)", field="sweep.draws")
    return sweep_plan


def max_delay(sweep_case: Sweep, lc) -> int:
    """The delay line's static length - 1: the nominal delay's, or the largest a drawn delay can take
    (its distribution is bounded: jaxhybrid.app.uncertainty)."""
    d = next((d for d in sweep_case.model.parameters if d.name == "delay"), None)
    if d is None:
        return lc.max_delay
    top = uncertainty.upper_bound(d, sweep_case.cfg["controller"]["delay"])
    return max(lc.max_delay, int(scenario.whole_delay(top, scenario.MAX_DELAY)))


def memory_in_flight(plan: Plan) -> int:
    """Device memory of the blocks in flight on one device [bytes]."""
    return IN_FLIGHT_PER_DEVICE * plan.block * plan.lane_bytes


def results_memory(plan: Plan, draws: int) -> int:
    """Host memory of a finished sweep's per-draw results while its report is built [bytes]."""
    return RESULT_COPIES * plan.result_bytes * draws


_LANE_BYTES: dict = {}  # lane_bytes by (lc, stride, the inputs' shapes): tracing the rollout takes seconds


def _shapes(tree):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((np.shape(x), str(jnp.result_type(x))) for x in leaves)


def lane_bytes(lc, params, nominal, basis, stride) -> tuple[int, int]:
    """(memory of one lane in flight, bytes of its results), from shapes only (nothing compiled).
    A lane holds the loop state, the probed estimates at the record rate (twice: the scan's
    stacked output and its reshaped copy) and the outputs; its results are the outputs. A
    function of the static config and the inputs' shapes, so computed once per process for each."""
    key = (lc, stride, _shapes((params, nominal, basis)))
    if key not in _LANE_BYTES:
        _LANE_BYTES[key] = _lane_bytes(lc, params, nominal, basis, stride)
    return _LANE_BYTES[key]


def _lane_bytes(lc, params, nominal, basis, stride) -> tuple[int, int]:
    loop = rollout.select(lc)

    def one(n):
        draw = make_draw(lc, basis, n, jnp.zeros(2, jnp.uint32))
        state = loop.init(lc, params, draw)
        return state, loop.probe(lc, params, draw, state)
    state, probe = jax.eval_shape(one, nominal)
    out = jax.eval_shape(lambda n: _evaluate(lc, stride, params, basis, n, jnp.zeros(2, jnp.uint32)), nominal)
    size = lambda t: sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(t))
    return size(state) + 2 * lc.n_records * size(probe) + size(out), size(out)


def auto_block(lane: int, budget_mb: float, draws: int) -> int:
    """The largest power of two <= MAX_AUTO_BLOCK that fits the memory budget (``lane`` bytes a
    draw, :func:`lane_bytes`) and is not far above half the draws (wider blocks vectorise
    better: 0.31 M env-steps/s per device at 256, 0.49 M at 1024, measured; a small sweep is not
    padded to a wide block). It does not depend on the device count, so one-device and
    many-device runs share their round-off."""
    fit = int(budget_mb * 2**20 // (IN_FLIGHT_PER_DEVICE * lane))
    if fit < 1:
        raise ConfigError(f"sweep.memory_budget_mb = {budget_mb!r}: one draw needs ~{lane / 2**20:.1f} MiB "
                          f"x {IN_FLIGHT_PER_DEVICE} in flight; allowed: >= "
                          f"{IN_FLIGHT_PER_DEVICE * lane / 2**20:.1f}", field="sweep.memory_budget_mb")
    want = max(1, -(-int(draws) // 2))
    b = 1
    while b * 2 <= min(fit, MAX_AUTO_BLOCK) and b < want:
        b *= 2
    return b


def numbers_for(sweep_case: Sweep, plan: Plan, indices) -> tuple[scenario.ScenarioNumbers, np.ndarray, dict]:
    """The block program's inputs for draws ``indices``: (numbers, noise keys, drawn values).
    The drawn fields have a leading draw axis; the others are the plan's nominal, unbatched."""
    values = uncertainty.draw_values(sweep_case.model, scenario.drawable_settings(sweep_case.cfg),
                                     sweep_case.settings["seed"], indices)
    return (numbers_of(plan, values), uncertainty.noise_keys(sweep_case.settings["seed"], indices, sweep_case.model),
            values)


def numbers_of(plan: Plan, values: dict) -> scenario.ScenarioNumbers:
    """The numbers of draws given by their drawn values ({name: (n, *shape)}, every field of
    ``plan.drawn``): those in the plan's dtype with their draw axis, the rest the plan's nominal."""
    return scenario.ScenarioNumbers(**{name: (np.asarray(values[name]).astype(plan.dtype) if name in plan.drawn
                                              else getattr(plan.nominal, name))
                                       for name in scenario.ScenarioNumbers._fields})


def batched(plan: Plan, numbers: scenario.ScenarioNumbers, n: int) -> scenario.ScenarioNumbers:
    """Every field with a leading axis of n (the nominal ones broadcast): for a program that
    vmaps every leaf, such as the tuner's."""
    return scenario.ScenarioNumbers(**{
        k: (v if k in plan.drawn else np.broadcast_to(np.asarray(v), (n,) + np.shape(v)))
        for k, v in numbers._asdict().items()})


def placed(plan: Plan, devices=None) -> dict:
    """{device: (the plan's params, its basis) on that device}, for the devices the threads of
    :class:`~jaxhybrid.loop.devices.DeviceThreads` over ``devices`` (default: all local) run on."""
    put = lambda x, d: jax.device_put(x, SingleDeviceSharding(d))
    return {d: (put(plan.params, d), put(plan.basis, d))
            for d in dict.fromkeys(run_devices(devices or jax.local_devices()))}


class ValuesCell(NamedTuple):
    """One block cell of :func:`run_values`: draws ``at .. at + m - 1`` of the batch, given by
    their drawn values ({name: (m, *shape)}) and noise keys ((m, 2))."""
    at: int
    values: dict
    keys: np.ndarray


def values_cells(plan: Plan, values: dict, keys) -> list[ValuesCell]:
    """The cells of :func:`run_values`: ``plan.block`` draws each (the last one shorter), draw k
    in lane k mod block of cell k // block. ``keys``: (n, 2), or one (2,) for all."""
    n = len(next(iter(values.values())))
    keys = np.asarray(keys, np.uint32)
    keys = np.tile(keys, (n, 1)) if keys.ndim == 1 else keys
    return [ValuesCell(at, {name: np.asarray(values[name][at:at + plan.block]) for name in plan.drawn},
                       keys[at:at + plan.block]) for at in range(0, n, plan.block)]


def compute_values_cell(plan: Plan, job: ValuesCell, device=None, params=None, basis=None) -> tuple[int, dict]:
    """``(job.at, the cell's Summary fields as host arrays)``: the block program on one
    :class:`ValuesCell`, padded to ``plan.block`` lanes (:func:`pad`), on ``device`` (default the
    first local one) with ``params`` and ``basis`` placed there (default: the plan's). The local
    threads and a cluster's tasks run this same function, so a draw's bits do not depend on who
    runs it."""
    dev = device or jax.local_devices()[0]
    put = lambda x: jax.device_put(x, SingleDeviceSharding(dev))
    m = len(job.keys)
    nums, k = pad(plan, numbers_of(plan, job.values), job.keys, plan.block)
    summ, _ = block_program(plan.config, plan.stride, plan.drawn, put(plan.params) if params is None else params,
                            put(plan.basis) if basis is None else basis, put(nums), put(k))
    return job.at, jax.tree_util.tree_map(lambda x: np.asarray(x)[:m], summ._asdict())


def run_values(plan: Plan, values: dict, keys, devices=None, runner=None) -> dict:
    """The per-draw results (host arrays by Summary field) of draws given by their drawn values
    ({name: (n, *shape)}, every field of ``plan.drawn``) and noise keys ((n, 2), or one (2,) for
    all): the block program over the cells of :func:`values_cells`, the last one padded. The
    cells run on the local devices at once (``devices``; default all), one cell in flight per
    device, as the sweep's executor runs them (the bits do not depend on the device count: a
    draw's lane does not move), or on ``runner(cells)`` (a cluster's runner,
    :mod:`jaxhybrid.app.cluster`, yielding :func:`compute_values_cell`'s results)."""
    jobs = values_cells(plan, values, keys)
    if runner is None:
        devs = list(devices or jax.local_devices())
        on = placed(plan, devs)
        runner = lambda js: DeviceThreads(js, lambda job, dev: compute_values_cell(plan, job, dev, *on[dev]), devs)
    out = [r for _, r in sorted(run_all(runner(jobs)), key=lambda x: x[0])]
    return {k: np.concatenate([o[k] for o in out]) for k in out[0]}


def pad(plan: Plan, numbers: scenario.ScenarioNumbers, keys: np.ndarray, width: int, lanes=None):
    """The block program's ``width`` lanes from the inputs of some draws of one block cell: the
    k-th draw goes to lane ``lanes[k]`` (ascending, distinct; default ``0, 1, ...``), and every
    other lane is padding, a copy of the nearest draw below it (above it, before the first), so
    every lane computes a real draw's numbers. Lanes are independent (the padding's content
    does not touch the other lanes' bits; tested), and the padding is dropped after the call."""
    n = len(keys)
    lanes = np.arange(n) if lanes is None else np.asarray(lanes)
    if n < 1 or len(lanes) != n or np.any(np.diff(lanes) <= 0) or lanes[0] < 0 or lanes[-1] >= width:
        raise ValueError(f"block.pad: lanes {lanes.tolist()} of {n} draws are not ascending in [0, {width})")
    if n == width:
        return numbers, keys
    src = np.maximum(np.searchsorted(lanes, np.arange(width), side="right") - 1, 0)  # the draw each lane runs
    take = lambda x: np.asarray(x)[src]
    numbers = scenario.ScenarioNumbers(**{k: (take(v) if k in plan.drawn else v) for k, v in numbers._asdict().items()})
    return numbers, take(keys)
