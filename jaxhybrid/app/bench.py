"""``jaxhybrid bench``: closed-loop env-steps/s after warm-up (median of repeats).

An env-step is one time step of one draw. Schemes:

* ``kinematic``: the kinematic scheme (RK4: four evaluations of plant plus controller);
* ``cascade-chain`` / ``cascade-mjx``: the §5 cascade (kinematic law + its jvp, Slotine–Li with
  its regressor, adaptation) on the chain or the MJX plant, one sampled ``mj_step`` per step;
* ``plant-chain`` / ``plant-mjx``: the dynamic plant alone under a fixed PD torque law;
* ``sweep-block``: the Monte-Carlo sweep's block program (``jaxhybrid sweep``: the kinematic
  scheme with in-scan metrics, distinct draws of the default uncertainty model) on ONE device,
  batch = the block, over a 2-s horizon (a sweep runs one such block per device);
* ``tune-grad``: the tuner's per-draw gradient of J (``jaxhybrid tune``: the rollout, vmapped
  ``value_and_grad``, checkpointed as the tuner chooses for that batch,
  ``optimizer.gradient_segment``, recorded as ``gradient_segment``) and the tuner's forward pass
  alone, on every device, over a 2-s horizon; ``env_steps_per_s`` is the gradient's,
  ``grad_over_forward`` the time ratio: both programs are compiled first, then timed in
  alternation, and the ratio is the median over the rounds of gradient / forward;
* ``tune-grad-chain``: the same for the cascade on the chain plant, tuning ``K_d``, ``Lambda_d``,
  ``Gamma_d`` and ``Lambda`` (experiments/tune_cascade.toml's gains and plant);
* ``queue``: what the sweep's work queue costs per chunk, on the bench folder's file system (run
  it with ``--out`` on the shared folder a cluster would use): a claim, a claim that loses
  (the chunk is held), a lease renewal, writing a chunk of ``QUEUE_CHUNK_DRAWS`` draws of the
  paper sweep (its bytes per draw, from the sweep's plan), and listing the missing chunks among
  ``QUEUE_CHUNKS`` chunk files (verified by a new worker, re-stat'ed, and by name as each queue
  round does) (docs/performance.md's model for many hosts);
  once per bench, whatever ``--batches`` and ``--dtypes`` say;
* ``tune-step``: what one tuning iteration's gradient costs (``optimizer.batch_gradient`` with
  the default CVaR_0.9: the forward pass of the batch, then the gradients of its tail), against
  the forward pass alone; ``env_steps_per_s`` counts the batch's env-steps.

The timed program of the kinematic and cascade schemes is ``vmap`` of the rollout's record period
(:func:`jaxhybrid.loop.rollout.record_period`: the probe with sigma_min(J_hat), ``record_every``
steps and the non-finite guard, as every forward run executes them; ``--guard step`` times the
guard per step), that of the plant schemes ``vmap(step)``, each inside a ``fori_loop`` whose trip
count is a runtime value, so one compile serves the pilot and every repeat.

``--roofline`` and ``--profile`` (:mod:`jaxhybrid.app.roofline`): the machine's roofs, each step
scheme's XLA cost per env-step and ``roofline.png``; its kernels by time in ``kernels.csv``.
"""
from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import provenance
from ..errors import ConfigError
from ..files import write_text
from ..loop import cascade, devices, rollout, scenario
from ..loop.base import GUARDS
from ..plants.contact import no_contact
from ..sweep import block
from . import config, run_folder
from . import roofline as roofline_cost

SCHEMES = ("kinematic", "plant-chain", "cascade-chain", "plant-mjx", "cascade-mjx", "sweep-block", "tune-grad",
           "tune-grad-chain", "tune-step", "tune-cmaes", "queue")
# tune-grad-chain: the cascade tuner's plant and tuned gains (experiments/tune_cascade.toml), at their
# default values, which that file restates for its reader
TUNE_CASCADE = {"plant": {"kind": "chain"}, "tune": {"gains": ["K_d", "Lambda_d", "Gamma_d", "Lambda"]}}
ROBOT_SCHEMES = SCHEMES[:5]  # the schemes --robot applies to (sweep-block and tune-grad time the paper's programs)
SWEEP_BLOCK_HORIZON_S = 2.0
QUEUE_CHUNK_DRAWS = 1024   # the paper sweep's chunk (one block)
QUEUE_CHUNKS = 256         # chunk files on disk while a worker lists the missing ones


def machine() -> dict:
    """The machine and what changes the numbers (:func:`jaxhybrid.provenance.provenance`)."""
    prov = provenance.provenance()
    m = prov["machine"]
    return {"cpu": m["cpu"], "cores": m["cores"], "usable_cores": m["usable_cores"], "platform": m["platform"],
            "python": m["python"], "jax": prov["numeric"]["jax"], "devices": [str(d) for d in jax.devices()],
            "provenance": prov["numeric"]}


def _batched(tree, batch):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), tree)


def _plant_only(lc, params):
    """init/step of the dynamic plant alone under tau = 20 (theta0 - q) - 2 qd (no contact)."""
    plant = cascade.plant(lc)

    def step(d, s):
        tau = 20.0 * (d.truth.theta0 - s.q) - 2.0 * s.qd
        return plant.step(d.truth, s, tau, no_contact(s.q.dtype), lc.dt)
    return (lambda d: plant.init(d.truth)), step


def _median_time(call, repeats):
    """(median, times, compile_s) of ``call``: the first call (compile and warm-up) timed apart."""
    return _interleaved_times({"": call}, repeats)[""]


def _interleaved_times(calls: dict, repeats: int) -> dict:
    """Per named call, (median, times, compile_s): each is called once first (compile and warm-up,
    timed apart), then all are timed in alternation, ``repeats`` rounds of one call each. A drift
    of the machine's speed during the measurement (here +-15 %, at times 2x between minutes)
    then slows every program of a round alike, rather than the one whose block it fell in."""
    compile_s, times = {}, {name: [] for name in calls}
    for name, call in calls.items():
        t0 = time.perf_counter()
        call()
        compile_s[name] = time.perf_counter() - t0
    for _ in range(repeats):
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - t0)
    return {name: (statistics.median(times[name]), times[name], compile_s[name]) for name in calls}


def paired_ratio(times, reference_times) -> float:
    """The median over rounds of times[i] / reference_times[i] (:func:`_interleaved_times`'s rounds)."""
    return statistics.median(t / r for t, r in zip(times, reference_times, strict=True))


def bench_sweep_block(dtype: str, batch: int, repeats: int = 3, guard: str = "period") -> dict:
    """The sweep's block program on one device: ``batch`` distinct draws, 2 s of simulated time."""
    from . import sweep
    sweep_case = sweep.resolve({"integrator": {"dtype": dtype, "duration": SWEEP_BLOCK_HORIZON_S, "guard": guard},
                                "sweep": {"block": batch, "draws": batch}})
    plan = block.plan(sweep_case)
    nums, keys, _ = block.numbers_for(sweep_case, plan, np.arange(batch))
    dev = jax.devices()[0]
    nums, keys = jax.device_put((nums, keys), dev)
    call = lambda: jax.block_until_ready(block.block_program(plan.config, plan.stride, plan.drawn, plan.params,
                                                             plan.basis, nums, keys))
    med, times, compile_s = _median_time(call, repeats)
    n = plan.config.n_steps
    return {"scheme": "sweep-block", "integrator": plan.config.integrator, "dt": plan.config.dt, "dtype": dtype,
            "batch": batch, "devices": 1, "env_steps_per_s": batch * n / med, "compile_s": compile_s,
            "steps_per_repeat": n, "repeats": repeats, "median_s": med, "times_s": times, "guard": guard}


def bench_tune_grad(dtype: str, batch: int, repeats: int = 3, scheme: str = "tune-grad") -> dict:
    """The tuner's batch gradient and its forward pass: ``batch`` distinct draws, 2 s."""
    from ..tune import gain_space, objective, optimizer
    from . import tune
    over = [TUNE_CASCADE] if scheme == "tune-grad-chain" else []
    tune_case = tune.resolve(*over, {"integrator": {"dtype": dtype, "duration": SWEEP_BLOCK_HORIZON_S},
                                     "tune": {"batch": batch}})
    setup = tune.setup_of(tune_case)
    plan = setup.plan
    nums, keys, _ = block.numbers_for(setup.train, plan, np.arange(batch))
    (nums, keys), _ = devices.shard_batch((block.batched(plan, nums, batch), keys), batch)
    theta = gain_space.initial(tune_case.space, plan.dtype)
    seg = optimizer.gradient_segment(setup, batch)  # the tuner's choices: its gradient program and its forward one
    args = (plan.config, seg, tune_case.space, setup.weights, theta, plan.params, plan.basis, nums, keys)
    fwd_args = (plan.config, tune_case.settings["segment_records"], *args[2:])
    extra = {}
    if scheme == "tune-step":
        grad_call = lambda: extra.update(
            gradient_draws=optimizer.batch_gradient(setup, theta, np.arange(batch)).gradient_draws)
    else:
        grad_call = lambda: jax.block_until_ready(objective.batch_value_and_grad(*args))
    timed = _interleaved_times({"forward": lambda: jax.block_until_ready(objective.batch_value(*fwd_args)),
                                "gradient": grad_call}, repeats)
    fwd, fwd_times, fwd_compile = timed["forward"]
    grad, times, compile_s = timed["gradient"]
    n = plan.config.n_steps
    return {**extra, "scheme": scheme, "integrator": plan.config.integrator, "dt": plan.config.dt, "dtype": dtype,
            "batch": batch, "devices": len(jax.devices()), "env_steps_per_s": batch * n / grad,
            "forward_env_steps_per_s": batch * n / fwd, "grad_over_forward": paired_ratio(times, fwd_times),
            "compile_s": compile_s, "forward_compile_s": fwd_compile, "steps_per_repeat": n, "repeats": repeats,
            "median_s": grad, "times_s": times, "forward_median_s": fwd, "forward_times_s": fwd_times,
            "gains": list(tune_case.space.names), "segment_records": tune_case.settings["segment_records"],
            "gradient_segment": seg}


def bench_tune_cmaes(dtype: str, batch: int, repeats: int = 3, guard: str = "period") -> dict:
    """One CMA-ES generation's evaluation (the default population of the paper's tuned entries,
    ``batch`` training draws, 2 s): as the tuner runs it (calls of population_block candidates x
    the draws, one per device at once) against one forward batch per candidate (jaxhybrid 0.3's
    way), interleaved."""
    from ..tune import cmaes, gain_space, optimizer
    from . import tune
    tune_case = tune.resolve({"integrator": {"dtype": dtype, "duration": SWEEP_BLOCK_HORIZON_S, "guard": guard},
                              "tune": {"batch": batch, "method": "cmaes"}})
    setup = tune.setup_of(tune_case)
    lam = cmaes.popsize(tune_case.settings, tune_case.space.size())
    es = cmaes.strategy(setup)
    cand, idx = np.asarray(es.ask()), np.arange(batch)
    group = cmaes.population_block(tune_case.settings, lam, len(jax.devices()))
    like = gain_space.initial(tune_case.space, setup.plan.dtype)
    per_candidate = lambda: [optimizer.evaluate(setup, optimizer.unflatten(tune_case.space, x, like), idx)
                             for x in cand]
    timed = _interleaved_times({"population": lambda: cmaes.population_losses(setup, cand, idx, group),
                                "per_candidate": per_candidate}, repeats)
    med, times, compile_s = timed["population"]
    old, old_times, old_compile = timed["per_candidate"]
    n = setup.plan.config.n_steps
    return {"scheme": "tune-cmaes", "integrator": setup.plan.config.integrator, "dt": setup.plan.config.dt,
            "dtype": dtype, "batch": batch, "candidates": lam, "population_block": group,
            "devices": len(jax.devices()), "env_steps_per_s": lam * batch * n / med,
            "per_candidate_env_steps_per_s": lam * batch * n / old,
            "speedup_over_per_candidate": paired_ratio(old_times, times), "compile_s": compile_s,
            "per_candidate_compile_s": old_compile, "steps_per_repeat": n, "repeats": repeats, "median_s": med,
            "times_s": times, "per_candidate_median_s": old, "per_candidate_times_s": old_times, "guard": guard}


def bench_point(dtype: str, batch: int, repeats: int = 3, seconds: float = 1.0, overrides=None,
                scheme: str = "kinematic", roofline: bool = False, profile: bool = False,
                guard: str = "period") -> dict:
    """One scheme at one batch and dtype. ``roofline`` (the step schemes: kinematic, plant-*,
    cascade-*): also XLA's cost of one step alone (:func:`roofline.step_cost`) and the rates it
    implies; ``profile``: also the step program's kernels by time (:func:`roofline.top_kernels`).
    ``guard``: integrator.guard of the loop, sweep-block and tune-cmaes schemes (the tuner's
    gradients guard every step whatever it says)."""
    if scheme == "sweep-block":
        return bench_sweep_block(dtype, batch, repeats, guard)
    if scheme == "tune-cmaes":
        return bench_tune_cmaes(dtype, batch, repeats, guard)
    if scheme.startswith("tune-"):
        return bench_tune_grad(dtype, batch, repeats, scheme)
    plant = "kinematic" if scheme == "kinematic" else scheme.split("-")[1]
    cfg = config.resolve(overrides, {"integrator": {"dtype": dtype, "guard": guard}, "plant": {"kind": plant}})
    lc, params, draw = scenario.build(cfg)
    draws = _batched(draw, batch)
    # Spread the draws a little so no two lanes are identical.
    scale = 1.0 + 0.05 * jnp.linspace(-1.0, 1.0, batch, dtype=draws.est0.k_hat_s.dtype)
    draws = draws._replace(est0=draws.est0._replace(k_hat_s=draws.est0.k_hat_s * scale))
    if plant != "kinematic":  # and the masses, so per-draw dynamics are exercised
        draws = draws._replace(truth=draws.truth._replace(masses=draws.truth.masses * scale[:, None]))
    draws, _ = devices.shard_batch(draws, batch) if batch % len(jax.devices()) == 0 else (draws, batch)
    per = 1  # env-steps of one timed iteration: a plant step, or a loop's record period
    if scheme.startswith("plant-"):
        init_one, step_one = _plant_only(lc, params)
        cost_one = step_one
    else:
        loop = rollout.select(lc)
        init_one = lambda d: loop.init(lc, params, d)
        step_one = lambda d, s: rollout.record_period(lc, params, d, "probe")(s, None)[0]
        cost_one = lambda d, s: loop.step(lc, params, d, s)  # XLA's cost analysis counts a loop's body once
        per = lc.record_every
    init = jax.jit(jax.vmap(init_one))
    vstep = jax.vmap(step_one)

    @jax.jit
    def run(draws, state, n):
        return jax.lax.fori_loop(0, n, lambda i, s: vstep(draws, s), state)

    state = jax.block_until_ready(init(draws))
    t0 = time.perf_counter()
    jax.block_until_ready(run(draws, state, 1))  # compile + one step
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(run(draws, state, 2))
    pilot = max(2, min(20, int(2.0 * seconds / max(time.perf_counter() - t0, 1e-9))))  # slow MJX: few
    t0 = time.perf_counter()
    jax.block_until_ready(run(draws, state, pilot))
    per_step = (time.perf_counter() - t0) / pilot
    n = max(5, min(lc.n_steps // per, int(seconds / max(per_step, 1e-9))))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(draws, state, n))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    n_dev = len(jax.devices()) if batch % len(jax.devices()) == 0 else 1
    integ = lc.integrator if plant == "kinematic" else f"sampled+mj_step({lc.plant_integrator})"
    out = {"scheme": scheme, "integrator": integ, "dt": lc.dt, "dtype": dtype, "batch": batch, "devices": n_dev,
           "env_steps_per_s": batch * n * per / med, "compile_s": compile_s, "steps_per_repeat": n * per,
           "repeats": repeats, "median_s": med, "times_s": times, "guard": lc.guard}
    if roofline:  # one device's step: its share of the batch
        shard = lambda t: jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct((batch // n_dev,) + x.shape[1:], x.dtype), t)
        out.update(roofline_cost.step_cost(jax.jit(jax.vmap(cost_one)).lower(shard(draws), shard(state)).compile(),
                                           batch // n_dev))
        out["gflops_s"] = out["flops_per_env_step"] * out["env_steps_per_s"] / 1e9
        out["gbytes_s"] = out["bytes_per_env_step"] * out["env_steps_per_s"] / 1e9
    if profile:
        k = max(1, min(n, 20 // per))
        text = run.lower(draws, state, k).compile().as_text()
        out["top_kernels"], totals = roofline_cost.top_kernels(lambda: run(draws, state, k), text, k * per)
        out.update(totals)
    return out


def bench_queue(folder: Path, repeats: int = 3) -> dict:
    """The work queue's file operations in ``folder/queue`` (created, then removed): each the
    median over ``QUEUE_CHUNKS`` operations (the listing: over ``repeats``), in milliseconds."""
    import shutil

    from ..sweep.claims import ClaimStore, task_name
    from ..sweep.store import ChunkStore
    from . import sweep as sweep_app
    work = Path(folder) / "queue"
    shutil.rmtree(work, ignore_errors=True)
    per_draw = block.plan(sweep_app.resolve()).result_bytes
    words = max(1, per_draw * QUEUE_CHUNK_DRAWS // 4)
    rng = np.random.default_rng(0)
    arrays = {"index": np.arange(QUEUE_CHUNK_DRAWS, dtype=np.int64),
              "m.results": rng.standard_normal(words).astype(np.float32)}  # the chunk's bytes, incompressible
    mine, other = ClaimStore(work, "bench-a", 120.0).create(), ClaimStore(work, "bench-b", 120.0)
    store = ChunkStore(work, "bench", "bench").create()
    timed = lambda f: (lambda t0: (f(), time.perf_counter() - t0)[1])(time.perf_counter())
    ms = lambda xs: 1e3 * statistics.median(xs)
    tasks = [(k * QUEUE_CHUNK_DRAWS, (k + 1) * QUEUE_CHUNK_DRAWS) for k in range(QUEUE_CHUNKS)]
    leases, claim, lose, renew, write = [], [], [], [], []
    try:
        for a, b in tasks:
            claim.append(timed(lambda: leases.append(mine.try_claim(task_name(a, b)))))
            lose.append(timed(lambda: other.try_claim(task_name(a, b))))
            renew.append(timed(lambda: mine.renew(leases[-1])))
            write.append(timed(lambda: store.write(a, b, arrays)))
        n = QUEUE_CHUNKS * QUEUE_CHUNK_DRAWS
        first = [timed(lambda: ChunkStore(work, "bench").missing(n)) for _ in range(repeats)]  # a new worker
        reader = ChunkStore(work, "bench")
        reader.missing(n)
        listing = [timed(lambda: reader.missing(n)) for _ in range(repeats)]  # manifests known
        names = [timed(lambda: reader.missing(n, verify=False)) for _ in range(repeats)]  # a queue round
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"scheme": "queue", "folder": str(folder), "chunk_draws": QUEUE_CHUNK_DRAWS,
            "chunk_mib": round(per_draw * QUEUE_CHUNK_DRAWS / 2**20, 3), "chunks": QUEUE_CHUNKS,
            "claim_ms": ms(claim), "lost_claim_ms": ms(lose), "renew_ms": ms(renew), "write_chunk_ms": ms(write),
            "first_list_ms": ms(first), "list_ms": ms(listing), "round_list_ms": ms(names),
            "repeats": repeats}


def _kernels_csv(records) -> str:
    """kernels.csv: one row per kernel of each profiled record (:func:`roofline.top_kernels`)."""
    import csv
    import io
    buf = io.StringIO()
    cols = ["robot", "scheme", "dtype", "batch", "rank", "kernel", "op_name", "traced_us_per_step", "share",
            "calls_per_step"]
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in records:
        for i, k in enumerate(r.get("top_kernels", []), 1):
            w.writerow([r.get("robot"), r["scheme"], r["dtype"], r["batch"], i, k["kernel"], k["op_name"],
                        f"{k['traced_us']:.4g}", f"{k['share']:.4g}", f"{k['calls']:.4g}"])
    return buf.getvalue()


def roofline_figure(records):
    """The roofline: GFLOP/s against arithmetic intensity (flops per byte its kernels move), the
    machine's roofs (per dtype: the multiply-add roof and the L2, L3 and memory slopes) and each
    costed record as a point."""
    import matplotlib.pyplot as plt

    from .figures import _RC
    with plt.rc_context(_RC):
        fig, ax = plt.subplots(figsize=(6.0, 4.2))
        roofs = [r for r in records if r["scheme"] == "roofline"]
        points = [r for r in records if "gflops_s" in r]
        intensity = [r["flops_per_env_step"] / r["bytes_per_env_step"] for r in points if r["bytes_per_env_step"]]
        lo, hi = min(intensity + [0.05]) / 4, max(intensity + [50.0]) * 4
        xs = np.geomspace(lo, hi, 200)
        for roof, style in zip(roofs, ["-", "--"]):
            for level, color in (("l2", "0.15"), ("l3", "0.45"), ("dram", "0.7")):  # roofs in greys
                bw = roof[f"{level}_gbytes_s"]
                peak = roof["dot_gflops_s"]
                ax.plot(xs, np.minimum(peak, bw * xs), style, color=color, lw=1.0,
                        label=f"{roof['dtype']}: {level.upper()} {bw:.0f} GB/s, roof {peak:.0f} GFLOP/s")
        for r in points:
            ai = r["flops_per_env_step"] / r["bytes_per_env_step"]
            ax.plot(ai, r["gflops_s"], "o" if r["dtype"] == "float32" else "s", ms=5,
                    label=f"{r['scheme']} {r['dtype']} batch {r['batch']}: {r['gflops_s']:.1f} GFLOP/s")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("arithmetic intensity [flop / byte moved by the kernels]")
        ax.set_ylabel("GFLOP/s (XLA's flop count)")
        ax.set_title(f"Roofline: {len(points)} costed programs, {roofs[0]['devices'] if roofs else '?'} devices")
        ax.legend(fontsize=6, loc="lower right")
    return fig


def check_request(batches, repeats: int, seconds: float, schemes, robot: str | None) -> tuple:
    """The schemes a bench request times (None: all that apply to ``robot``), after its flags'
    rules: ConfigError naming the flag, before any work."""
    from .sweep import SWEEP_SCHEMA
    if not 3 <= repeats <= 1000:
        raise ConfigError(f"--repeats {repeats}: must be in [3, 1000]", field="--repeats")
    widest = SWEEP_SCHEMA["block"].hi  # a bench batch is a sweep block at most
    if any(not 1 <= b <= widest for b in batches):
        raise ConfigError(f"--batches {list(batches)}: every batch size must be in [1, {widest}]", field="--batches")
    if not 0.01 <= seconds <= 600:  # also refuses nan
        raise ConfigError(f"--seconds {seconds!r}: the target time of one repeat must be in [0.01, 600] s",
                          field="--seconds")
    bad = [x for x in (schemes or []) if x not in SCHEMES]
    if bad:
        raise ConfigError(f"--schemes {bad[0]!r}: unknown scheme; allowed: {', '.join(SCHEMES)}", field="--schemes")
    paper = robot in (None, "paper")
    schemes = tuple(schemes or (SCHEMES if paper else ROBOT_SCHEMES))
    other = [x for x in schemes if x not in ROBOT_SCHEMES + ("queue",)]
    if not paper and other:
        raise ConfigError(f"--robot {robot}: --schemes {other[0]} times the paper case's own sweep or tuning "
                          f"program; allowed with --robot: {', '.join(ROBOT_SCHEMES)}", field="--robot")
    return schemes


def bench(out_dir="runs/bench", batches=(1, 64, 1024), dtypes=("float32", "float64"), repeats=3,
          seconds=1.0, schemes=None, log=print, robot: str | None = None, roofline: bool = False,
          profile: bool = False, guard: str = "period") -> list[dict]:
    """``robot``: robot.model of the kinematic and plant/cascade schemes (None: the paper's arm);
    ``schemes``: None, every scheme that applies to it (:func:`check_request`). ``roofline``: the
    machine's roofs per dtype first (a "roofline" record, :func:`roofline.ceilings`), each step
    scheme's cost per env-step, and ``roofline.png``; ``profile``: each step scheme's kernels by
    time in its record and in ``kernels.csv``. ``guard``: integrator.guard (:func:`bench_point`)."""
    schemes = check_request(batches, repeats, seconds, schemes, robot)
    if guard not in GUARDS:
        raise ConfigError(f"--guard {guard!r}: allowed: {', '.join(GUARDS)}", field="--guard")
    over = None if robot is None else {"robot": {"model": robot}}
    out = Path(out_dir)
    from .xla_flags import compile_cache_setting, set_compile_cache
    kept = compile_cache_setting()
    set_compile_cache("off")  # bench times compiles: it never reads the persistent cache
    try:
        with run_folder.claim(out, "bench"):  # a bench folder, locked until the bench ends
            return _bench_claimed(out, batches, dtypes, repeats, seconds, schemes, log, robot, over, roofline,
                                  profile, guard)
    finally:
        set_compile_cache(kept)


def _bench_claimed(out, batches, dtypes, repeats, seconds, schemes, log, robot, over, roofline=False,
                   profile=False, guard="period") -> list[dict]:
    info = machine()
    records = []
    # All float32 points first: the first float64 point turns x64 on for the process.
    if "queue" in schemes:  # file operations: once, not per dtype and batch
        r = {**bench_queue(out, repeats), "machine": info}
        records.append(r)
        log(f"queue: claim {r['claim_ms']:.2f} ms, lost claim {r['lost_claim_ms']:.2f} ms, renew "
            f"{r['renew_ms']:.2f} ms, write a {r['chunk_draws']}-draw chunk ({r['chunk_mib']:.2f} MiB) "
            f"{r['write_chunk_ms']:.1f} ms, list {r['chunks']} chunks {r['list_ms']:.1f} ms (a new worker: "
            f"{r['first_list_ms']:.1f} ms; a queue round, by name: {r['round_list_ms']:.2f} ms) ({out})")
        write_text(out / "bench.json", json.dumps(records, indent=2))
    for dtype in sorted(dtypes, key=lambda d: d != "float32"):
        if roofline:
            if dtype == "float64":
                jax.config.update("jax_enable_x64", True)  # as the first float64 point would
            r = {**roofline_cost.ceilings(dtype, seconds=min(seconds, 0.3), repeats=repeats), "machine": info}
            records.append(r)
            log(f"roofline  {dtype}: {r['dot_gflops_s']:.1f} GFLOP/s (matrix product), streaming "
                f"L2 {r['l2_gbytes_s']:.1f}, L3 {r['l3_gbytes_s']:.1f}, memory {r['dram_gbytes_s']:.1f} GB/s, "
                f"{r['kernel_us']:.2f} us per kernel, {r['devices']} devices")
        for scheme in (x for x in schemes if x != "queue"):
            for b in batches:
                step_scheme = scheme in ROBOT_SCHEMES
                r = bench_point(dtype, b, repeats, seconds, overrides=over, scheme=scheme,
                                roofline=roofline and step_scheme, profile=profile and step_scheme, guard=guard)
                r["robot"] = robot or "paper"
                r["machine"] = info
                records.append(r)
                extra = (f", {r['grad_over_forward']:.1f}x the forward pass" if "grad_over_forward" in r else
                         f", {r['speedup_over_per_candidate']:.2f}x one batch per candidate"
                         if "speedup_over_per_candidate" in r else "")
                if "gflops_s" in r:
                    extra += (f"; {r['flops_per_env_step']:,.0f} flops and {r['bytes_per_env_step']:,.0f} bytes per "
                              f"env-step: {r['gflops_s']:.1f} GFLOP/s, {r['gbytes_s']:.1f} GB/s")
                if "kernels_per_step" in r:
                    extra += f"; {r['kernels_per_step']:,.0f} kernels per step"
                log(f"{robot or 'paper':6s} {scheme:13s}  {dtype}  batch {b:5d}: "
                    f"{r['env_steps_per_s']:12,.0f} env-steps/s  "
                    f"(compile {r['compile_s']:.1f} s, median of {repeats} x {r['steps_per_repeat']} steps{extra})")
                # bench.json is rewritten (atomically) after every point: an interrupted bench keeps
                # what it measured
                write_text(out / "bench.json", json.dumps(records, indent=2))
    write_text(out / "bench.json", json.dumps(records, indent=2))
    if profile:
        write_text(out / "kernels.csv", _kernels_csv(records))
    if roofline:
        from .figures import save
        save(roofline_figure(records), out, "roofline.png")
    log(f"wrote {out / 'bench.json'}  ({info['cpu']}, {info['cores']} cores, jax {info['jax']})")
    return records
