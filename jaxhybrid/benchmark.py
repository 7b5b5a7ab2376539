"""``jaxhybrid bench``: closed-loop env-steps/s after warm-up (median of repeats).

An env-step is one closed-loop time step of one draw (RK4: four evaluations of plant
plus controller). The timed program is ``vmap(step)`` inside a ``fori_loop`` whose trip
count is a runtime value, so one compile serves the pilot and every repeat.
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from . import closed_loop, config, devices, scenario


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__,
            "devices": [str(d) for d in jax.devices()]}


def _batched(tree, batch):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), tree)


def bench_point(dtype: str, batch: int, repeats: int = 3, seconds: float = 1.0, overrides=None) -> dict:
    cfg = config.resolve(overrides, {"integrator": {"dtype": dtype}})
    lc, params, draw = scenario.build(cfg)
    draws = _batched(draw, batch)
    # Spread the draws a little so no two lanes are identical.
    scale = 1.0 + 0.05 * jnp.linspace(-1.0, 1.0, batch, dtype=draws.est0.k_hat_s.dtype)
    draws = draws._replace(est0=draws.est0._replace(k_hat_s=draws.est0.k_hat_s * scale))
    draws, _ = devices.shard_batch(draws, batch) if batch % len(jax.devices()) == 0 else (draws, batch)
    init = jax.jit(jax.vmap(lambda d: closed_loop.init(lc, params, d)))
    vstep = jax.vmap(lambda d, s: closed_loop.step(lc, params, d, s))

    @jax.jit
    def run(draws, state, n):
        return jax.lax.fori_loop(0, n, lambda i, s: vstep(draws, s), state)

    state = jax.block_until_ready(init(draws))
    t0 = time.perf_counter()
    jax.block_until_ready(run(draws, state, 1))  # compile + one step
    compile_s = time.perf_counter() - t0
    pilot = 20
    t0 = time.perf_counter()
    jax.block_until_ready(run(draws, state, pilot))
    per_step = (time.perf_counter() - t0) / pilot
    n = max(10, min(lc.n_steps, int(seconds / max(per_step, 1e-9))))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(draws, state, n))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    n_dev = len(jax.devices()) if batch % len(jax.devices()) == 0 else 1
    return {"scheme": "kinematic", "integrator": lc.integrator, "dtype": dtype, "batch": batch, "devices": n_dev,
            "env_steps_per_s": batch * n / med, "compile_s": compile_s, "steps_per_repeat": n,
            "repeats": repeats, "median_s": med, "times_s": times}


def bench(out_dir="runs/bench", batches=(1, 64, 1024), dtypes=("float32", "float64"), repeats=3,
          seconds=1.0, log=print) -> list[dict]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    records = []
    for dtype in dtypes:
        for b in batches:
            r = bench_point(dtype, b, repeats, seconds)
            r["machine"] = info
            records.append(r)
            log(f"kinematic  {dtype}  batch {b:5d}: {r['env_steps_per_s']:12,.0f} env-steps/s  "
                f"(compile {r['compile_s']:.1f} s, median of {repeats} x {r['steps_per_repeat']} steps)")
    (out / "bench.json").write_text(json.dumps(records, indent=2))
    log(f"wrote {out / 'bench.json'}  ({info['cpu']}, {info['cores']} cores, jax {info['jax']})")
    return records
