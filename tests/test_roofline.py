"""``jaxhybrid bench --roofline --profile`` (issue 36 item 1): the machine's roofs with XLA's own
flop and byte counts against their closed forms, the step's cost per env-step, the kernels of a
trace matched to the program's HLO, and the bench's files."""
from __future__ import annotations

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np

from jaxhybrid.app import cli, roofline


def test_the_roofs_count_what_their_programs_do(monkeypatch):
    """``ceilings``' flops and bytes are XLA's cost analysis of the timed programs, times the
    devices (the analysis counts one device's part of a sharded program): the matrix roof's
    iteration is n_dev (2 n^3 + 2 n^2) flops (the product, then a x + b on its n^2 entries), a
    streaming iteration reads its array and the two scalars and writes the array, n_dev (2 S + 2
    itemsize) bytes for S bytes per device. The rates are positive and finite."""
    monkeypatch.setattr(roofline, "LEVELS", {"l2": 64 * 1024, "l3": 256 * 1024, "dram": 1024 * 1024})
    monkeypatch.setattr(roofline, "DOT_N", 64)
    r = roofline.ceilings("float32", seconds=0.02, repeats=3)
    n_dev, n = len(jax.devices()), 64
    assert r["devices"] == n_dev and r["dtype"] == "float32"
    assert r["dot_flops_per_iteration"] == n_dev * (2 * n ** 3 + 2 * n ** 2)
    for level, nbytes in roofline.LEVELS.items():
        assert r[f"{level}_bytes_per_iteration"] == n_dev * (2 * nbytes + 2 * 4), level
    for k in ("dot_gflops_s", "l2_gbytes_s", "l3_gbytes_s", "dram_gbytes_s", "kernel_us"):
        assert np.isfinite(r[k]) and r[k] > 0, k


def test_op_names_maps_every_instruction_of_a_compiled_program():
    """Each instruction of a compiled program's HLO text is named, with the JAX op it came from
    (a function's name reaches it through jax.named_scope)."""
    def f(x):
        with jax.named_scope("my_scope"):
            return jnp.sin(x) * 2.0 + jnp.cos(x)
    text = jax.jit(f).lower(jnp.ones(8)).compile().as_text()
    names = roofline.op_names(text)
    fusions = [k for k in names if "fusion" in k and not k.startswith("fused_")]
    assert fusions and any("my_scope" in names[k] for k in fusions), names


def test_bench_roofline_and_profile_write_the_costs_kernels_and_figure(tmp_path):
    """One kinematic point with --roofline --profile: a roofline record first, the step's XLA cost
    per env-step with the rates it implies (GFLOP/s = flops per env-step x env-steps/s), the
    kernels of its trace (HLO instructions, shares of the kernels' time summing to at most 1 over
    the top ones, sorted; all of them by the loop's named scopes, summing to 1), kernels.csv with
    the same rows, and roofline.png."""
    assert cli.main(["bench", "--out", str(tmp_path), "--batches", "2", "--dtypes", "float32", "--seconds", "0.05",
                     "--schemes", "kinematic", "--roofline", "--profile"]) == 0
    roof, point = json.loads((tmp_path / "bench.json").read_text())
    assert roof["scheme"] == "roofline" and roof["dot_gflops_s"] > 0
    assert point["scheme"] == "kinematic" and point["flops_per_env_step"] > 1e3 and point["bytes_per_env_step"] > 1e3
    assert point["transcendentals_per_env_step"] > 0  # the arm's cos/sin at every RK4 stage
    assert np.isclose(point["gflops_s"], point["flops_per_env_step"] * point["env_steps_per_s"] / 1e9)
    assert np.isclose(point["gbytes_s"], point["bytes_per_env_step"] * point["env_steps_per_s"] / 1e9)
    kernels = point["top_kernels"]
    shares = [k["share"] for k in kernels]
    assert kernels and shares == sorted(shares, reverse=True) and 0 < sum(shares) <= 1 + 1e-9
    assert point["kernels_per_step"] >= sum(k["calls"] for k in kernels) > 0
    assert all(not k["kernel"].startswith("while") for k in kernels)
    by_scope = point["share_by_scope"]  # every kernel's time, by the paper's stage it computes
    assert np.isclose(sum(by_scope.values()), 1.0) and "inverse_kinematics_eq29" in by_scope, by_scope
    rows = list(csv.DictReader((tmp_path / "kernels.csv").open()))
    assert [r["kernel"] for r in rows] == [k["kernel"] for k in kernels]
    assert (tmp_path / "roofline.png").stat().st_size > 10_000
