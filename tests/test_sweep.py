"""Monte-Carlo sweeps: the uncertainty model, resumability (a real kill -9), chunk-size,
device-count and process-count invariance, per-draw failure isolation, outputs, config errors.

The in-process exact-equality tests run in float64 (a float32 program traced with and without x64
need not round alike; tests/conftest.py gives each test the precision it asks for). The default
precision as users get it (float32, x64 off) is checked in subprocesses: a kill -9 and resume
against an uninterrupted run, bit for bit."""
from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxhybrid.app import cli, config, status, sweep
from jaxhybrid.app import uncertainty as uncertainty_table
from jaxhybrid.loop import metrics
from jaxhybrid.loop import rollout as runner
from jaxhybrid.sweep import block, statistics, store, uncertainty
from jaxhybrid.sweep.claims import ClaimStore
from jaxhybrid.errors import ConfigError

# 6 s: contact comes at ~4.4 s (the approach at f_d Lambda phi_hat(0) = 4 mm/s from an 18-mm
# gap), so the draws reach contact and the force law and both adaptations run in every test.
TINY = {"integrator": {"duration": 6.0, "dtype": "float64"}, "metrics": {"steady_start": 5.0},
        "sweep": {"draws": 14, "block": 4, "chunk": 4, "series_dt": 0.5},
        "uncertainty": {"friction": {"dist": "uniform", "mode": "absolute", "low": 0.0, "high": 0.2}}}
TINY32 = {**TINY, "integrator": {**TINY["integrator"], "dtype": "float32"}}


def _toml(tmp: Path, d: dict) -> Path:
    lines = []
    for sec, body in d.items():
        if sec == "uncertainty":
            for name, tab in body.items():
                lines.append(f"[uncertainty.{name}]")
                lines += [f"{k} = {json.dumps(v)}" for k, v in tab.items()]
            continue
        lines.append(f"[{sec}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in body.items()]
    p = tmp / "tiny.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def _same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted in-process run (all devices) and its results."""
    tmp = tmp_path_factory.mktemp("sweep")
    sw = sweep.resolve(TINY)
    summary = sweep.run(tmp / "ref", sw, progress=False)
    return tmp, sw, summary, sweep.load(tmp / "ref", 14)


def test_draw_depends_only_on_seed_and_index():
    cfg = config.resolve()
    m = uncertainty_table.parse(None, cfg["scenario"], "kinematic")
    all_ = uncertainty.draw_values(m, cfg["scenario"], 7, np.arange(300))
    some = uncertainty.draw_values(m, cfg["scenario"], 7, np.array([299, 5]))
    for k in all_:
        assert np.array_equal(some[k], all_[k][[299, 5]])
    other = uncertainty.draw_values(m, cfg["scenario"], 8, np.arange(300))
    assert not np.allclose(other["links"], all_["links"])
    # Drawing one more setting leaves the others' numbers alone.
    m2 = uncertainty_table.parse({"gap": {"dist": "normal", "mode": "absolute", "mean": 0.02, "std": 1e-3}},
                           cfg["scenario"], "kinematic")
    v2 = uncertainty.draw_values(m2, cfg["scenario"], 7, np.arange(300))
    assert np.array_equal(v2["links"], all_["links"]) and "gap" in v2


def test_default_is_the_papers_levels_and_distributions_have_their_moments():
    cfg = config.resolve()
    s = cfg["scenario"]
    m = uncertainty_table.parse(None, s, "kinematic")
    assert m.names == ("links", "stiffness") and m.estimates == "nominal"
    v = uncertainty.draw_values(m, s, 0, np.arange(20000))
    r = v["links"] / np.asarray(s["links"])
    assert r.min() >= 0.8 and r.max() <= 1.2 and abs(r.mean() - 1.0) < 0.005
    assert abs(np.std(r[:, 0]) - 0.4 / np.sqrt(12)) < 0.003
    assert abs(np.corrcoef(r[:, 0], r[:, 1])[0, 1]) < 0.03  # independent per link
    k = v["stiffness"] / s["stiffness"]
    assert k.min() >= 0.5 and k.max() <= 1.5
    spec = {"gap": {"dist": "normal", "mode": "absolute", "mean": 0.02, "std": 0.002},
            "radius": {"dist": "lognormal", "mode": "relative", "median": 1.0, "sigma": 0.1},
            "friction": {"dist": "truncnormal", "mode": "absolute", "mean": 0.1, "std": 0.1, "low": 0.0,
                         "high": 0.3}}
    v = uncertainty.draw_values(uncertainty_table.parse(spec, s, "kinematic"), s, 1, np.arange(20000))
    assert abs(v["gap"].mean() - 0.02) < 1e-4 and abs(v["gap"].std() - 0.002) < 1e-4
    assert abs(np.median(v["radius"]) / s["radius"] - 1.0) < 0.005
    assert abs(np.std(np.log(v["radius"])) - 0.1) < 0.003
    f = v["friction"]
    assert f.min() >= 0.0 and f.max() <= 0.3
    # The truncated normal's mean, against its closed form.
    from statistics import NormalDist
    N = NormalDist()
    a, b = (0.0 - 0.1) / 0.1, (0.3 - 0.1) / 0.1
    mean = 0.1 + 0.1 * (N.pdf(a) - N.pdf(b)) / (N.cdf(b) - N.cdf(a))
    assert abs(f.mean() - mean) < 2e-3


def _sweep_cli(cfg, out, devices=None, *extra):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    if devices:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return [sys.executable, "-m", "jaxhybrid.cli", "sweep", "--config", str(cfg), "--out", str(out), "--quiet",
            "--no-figures", *extra], env


def _kill_after_first_chunk(argv, env, out):
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not list((out / "chunks").glob("*.npz")) if (out / "chunks").exists() else True:
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.monotonic() - t0 < 300
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = [(a, b) for a, b, _ in store.ChunkStore(out).existing()]
    assert store.missing_ranges(done, 14), "the process finished before the kill: nothing was tested"


def test_resume_after_kill_is_bit_identical_across_devices_and_chunk_sizes(reference, tmp_path):
    tmp, sw, _, ref = reference
    cfg = _toml(tmp_path, TINY)
    out = tmp_path / "killed"
    # A one-device process, killed with SIGKILL once its first chunk is on disk.
    _kill_after_first_chunk(*_sweep_cli(cfg, out, 1), out)
    # Resume here (all devices) with another chunk size: the same draws, bit for bit.
    sweep.run(out, sweep.resolve(TINY, {"sweep": {"chunk": 6}}), progress=False, figures=False)
    _same(sweep.load(out, 14), ref)
    # Run twice / another chunk size from scratch: identical.
    sweep.run(tmp_path / "c3", sweep.resolve(TINY, {"sweep": {"chunk": 3}}), progress=False, figures=False)
    _same(sweep.load(tmp_path / "c3", 14), ref)


@pytest.mark.slow  # ~160 s (three CLI processes, two programs). The default run's siblings: tests/test_lanes.py
# (float32 with x64 off, chunk 1/3/8, extended and resumed at every chunk boundary: byte-identical) and
# test_resume_after_kill_is_bit_identical_across_devices_and_chunk_sizes (a SIGKILLed CLI process, resumed)
def test_float32_as_users_get_it_resumes_bit_identically(tmp_path):
    """The default precision with x64 off, in fresh processes (the CLI, as users run it): a
    one-device run killed after its first chunk and resumed on all devices with another chunk
    size equals an uninterrupted run, bit for bit; the draws reach contact. The three processes
    share JAX's persistent compilation cache (the same program, compiled once)."""
    cfg = _toml(tmp_path, TINY32)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    cache = {"JAXHYBRID_COMPILE_CACHE": str(tmp_path / "xla-cache")}  # the CLI's compile cache
    argv, env = _sweep_cli(cfg, cut, 1)
    _kill_after_first_chunk(argv, {**env, **cache}, cut)
    argv, env = _sweep_cli(cfg, whole)
    r = subprocess.run(argv, env={**env, **cache}, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    argv, env = _sweep_cli(cfg, cut, None, "--chunk", "6")
    r = subprocess.run(argv, env={**env, **cache}, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = sweep.load(whole, 14), sweep.load(cut, 14)
    _same(a, b)
    assert a["m.peak_xi_m"].dtype == np.float32
    assert np.all(np.isfinite(a["m.t_contact_s"])), "every draw reaches contact"
    assert (whole / "draws.csv").read_text() == (cut / "draws.csv").read_text()
    prov = json.loads((whole / "summary.json").read_text())["provenance"]["numeric"]
    assert prov["jax_enable_x64"] is False  # the subprocess ran as users do


def test_queue_workers_a_stopped_one_among_them_match_one_process(reference, tmp_path, capsys):
    """The work queue with real processes: worker A (a CLI process, leases of 4 s) is stopped
    (SIGSTOP) as soon as it holds a claim, before that chunk is on disk (it is compiling); worker
    B (a CLI process, ``--shard 1/2``) and worker C (this process) then join, together, take A's chunk over once
    its lease ends, and finish the run: one of them writes the table and the report, exactly
    once, and the other says so; draws.csv is the one-process run's, byte for byte; B's progress
    bar counts every worker's draws. A, continued, finds nothing left to do and ends cleanly."""
    tmp, sw, _, ref = reference
    cfg = _toml(tmp_path, TINY)
    out = tmp_path / "queue"
    reader = ClaimStore(out, "reader", 4.0)
    argv, env = _sweep_cli(cfg, out, 1, "--worker", "--lease", "4")
    a = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not reader.leases():
        assert a.poll() is None, a.stderr.read().decode()[-2000:]
        assert time.monotonic() - t0 < 300
        time.sleep(0.005)
    a.send_signal(signal.SIGSTOP)
    try:
        on_disk = {store.CHUNK_RE.match(f.name).group(0)[:-4] for f in (out / "chunks").glob("*.npz")}
        held = [t for t, lease in reader.leases().items() if not lease.done and t not in on_disk]
        assert held, "A wrote its chunk before the stop: nothing was tested"
        live = status.read(out)  # `jaxhybrid status` of the live run: A holds its chunk, its lease running
        (a_id,) = live["workers"]
        assert live["workers"][a_id]["holding"] == held == live["chunks_claimed_live"] and not live["finished"]
        assert 0 < live["lease_s_left"][held[0]] <= 4.0 and live["draws_done"] == 4 * len(on_disk)
        argv_b, env_b = _sweep_cli(cfg, out, 1, "--shard", "1/2", "--lease", "4")  # a job array's task 1 of 2
        argv_b.remove("--quiet")  # B's lines say whether it finished the run
        b = subprocess.Popen(argv_b, env=env_b, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        c = sweep.run(out, sweep.resolve(TINY), progress=False, figures=False,
                      worker=sweep.Worker(lease_s=4.0, worker_id="C", poll_s=0.2))
        b_out, b_err = b.communicate(timeout=400)
        assert b.returncode == 0, b_err[-2000:]
        # B's bar counts every worker's draws on disk: it ends at all 14, whoever computed them (or, when
        # C had taken everything over before B started, B's one line says all 14 are done)
        bars = [line for line in b_err.splitlines() if "all workers' draws]: " in line]
        assert bars and (" 14/14 draws" in bars[-1] or "(resuming: 14 of 14 already done)" in bars[-1]), b_err[-2000:]
        _same(sweep.load(out, 14), ref)
        assert (out / "draws.csv").read_text() == (tmp / "ref" / "draws.csv").read_text()
        leases = reader.leases()
        assert all(leases[t].generation >= 1 and leases[t].done for t in held)  # taken over from A
        finisher = leases["finish"]
        assert finisher.done and finisher.generation == 0  # finished once, by B or by C
        assert (c is not None) == (finisher.worker == "C") == ("another worker finished the run" in b_out)
    finally:
        a.send_signal(signal.SIGCONT)
    assert a.wait(timeout=400) == 0, a.stderr.read().decode()[-2000:]
    assert (out / "draws.csv").read_text() == (tmp / "ref" / "draws.csv").read_text()
    assert cli.main(["status", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"{out}: 14 of 14 draws on disk" in said and "finished" in said and f"worker {a_id}" in said


def _ray_workers_running(name: str = "ray::cell_task") -> list[int]:
    """The pids of the Ray worker processes running a cell task now (Ray titles a worker process
    by the task it runs)."""
    ps = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout
    return [int(line.split(None, 1)[0]) for line in ps.splitlines() if name in line and "ps -eo" not in line]


def test_ray_executor_a_killed_worker_is_retried_and_matches_one_process(reference, tmp_path, ray_tmpdir):
    """``--executor ray`` on a local Ray instance (one worker per core): a worker process is
    killed (SIGKILL) while it runs a cell's task; Ray reruns that task on another worker, the run
    finishes, and draws.csv is the one-process run's, byte for byte (the workers have one device
    and one XLA thread each, the reference two devices and the machine's threads)."""
    tmp, _, _, _ = reference
    cfg = _toml(tmp_path, TINY)
    out = tmp_path / "ray"
    argv, env = _sweep_cli(cfg, out, None, "--executor", "ray", "--retries", "2")
    env["RAY_TMPDIR"] = ray_tmpdir  # this test's Ray session files, removed after it
    driver = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0, killed = time.monotonic(), None
    try:
        while killed is None:
            assert driver.poll() is None, driver.stderr.read().decode()[-3000:]
            assert time.monotonic() - t0 < 300, "no Ray worker ran a cell task"
            running = _ray_workers_running()
            if running:
                killed = running[0]
                os.kill(killed, signal.SIGKILL)
            time.sleep(0.05)
        assert driver.wait(timeout=400) == 0, driver.stderr.read().decode()[-3000:]
    finally:
        if driver.poll() is None:
            driver.kill()
    assert (out / "draws.csv").read_text() == (tmp / "ref" / "draws.csv").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["draws_computed_now"] == 14


def test_ray_executor_flags_are_checked_before_any_work(tmp_path, capsys):
    """The cluster flags: --address and --retries belong to --executor ray, --retries has a
    range, and --executor ray does not go with --worker; jaxhybrid 0.2's --coordinator, --num-processes and
    --process-id say what replaced them; exit 2 naming them. tune's cluster flags are the same."""
    cfg = _toml(tmp_path, TINY)
    base = ["sweep", "--config", str(cfg), "--out", str(tmp_path / "x"), "--quiet"]
    cases = [(["--address", "auto"], "--address: goes with --executor ray"),
             (["--retries", "2"], "--retries: goes with --executor ray"),
             (["--executor", "ray", "--retries", "-1"], "--retries -1: must be in [0, 100]"),
             (["--executor", "ray", "--worker"], "--executor ray and --worker"),
             (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "1"],
              "--coordinator: removed in jaxhybrid 0.3 with the jax.distributed processes: the work queue replaces "
              "them; run `jaxhybrid sweep ... --shard K/P`"),
             (["--process-id", "1"], "--process-id: removed in jaxhybrid 0.3")]
    tune = ["tune", "--config", str(cfg), "--out", str(tmp_path / "x"), "--quiet"]  # tune has the same flags
    cases += [(["--address", "auto"], "--address: goes with --executor ray"),
              (["--executor", "ray", "--retries", "101"], "--retries 101: must be in [0, 100]")]
    for i, (extra, said) in enumerate(cases):
        assert cli.main((base if i < len(cases) - 2 else tune) + extra) == 2, extra
        err = capsys.readouterr().err
        assert said in err and err.count("\n") == 1, err
    assert not (tmp_path / "x").exists()


def test_the_sweep_program_equals_the_full_recorded_rollout(reference):
    """The sweep's lean rollout (metrics in the scan, the field only at the series instants)
    gives the metrics and series of the full recorded rollout that ``reproduce`` runs."""
    _, sw, _, ref = reference
    p = block.plan(sw)
    nums, keys, _ = block.numbers_for(sw, p, np.arange(4))
    draws = jax.vmap(lambda n, k: block.make_draw(p.config, p.basis, n, k))(block.batched(p, nums, len(keys)), keys)
    summ, rec = jax.tree_util.tree_map(np.asarray, runner.simulate_batch(p.config, p.params, draws))
    assert np.all(np.isfinite(summ.peak_xi_m))  # a non-empty steady window: the peaks are compared
    for k, v in summ._asdict().items():
        np.testing.assert_allclose(ref[f"m.{k}"][:4], v, rtol=1e-9, atol=1e-14, err_msg=k)
    series = {"xi_m": np.linalg.norm(rec.xi, axis=-1), "force_err_N": np.abs(rec.f_n - float(p.params.settings.f_d)),
              "eqv": np.linalg.norm(rec.e_q[..., 1:], axis=-1)}
    for k, v in series.items():
        np.testing.assert_allclose(ref[f"s.{k}"][:4], v[:, ::p.stride], rtol=1e-9, atol=1e-14, err_msg=k)


def test_a_non_finite_draw_leaves_the_others_alone(reference):
    _, sw, _, _ = reference
    p = block.plan(sw)
    nums, keys, _ = block.numbers_for(sw, p, np.arange(4))
    bad = nums._replace(links=nums.links.copy())
    bad.links[1] = np.nan
    run = lambda n: jax.tree_util.tree_map(np.asarray, block.block_program(p.config, p.stride, p.drawn, p.params,
                                                                           p.basis, n, keys))
    (s_ok, series_ok), (s_bad, series_bad) = run(nums), run(bad)
    assert s_bad.flags[1] & metrics.NON_FINITE and not s_ok.flags[1] & metrics.NON_FINITE
    for k, v in s_ok._asdict().items():
        w = getattr(s_bad, k)
        assert np.array_equal(np.delete(v, 1, 0), np.delete(w, 1, 0), equal_nan=True), k
    same = jax.tree_util.tree_map(lambda a, b: np.array_equal(np.delete(a, 1, 0), np.delete(b, 1, 0), equal_nan=True),
                                  series_ok, series_bad)
    assert all(jax.tree_util.tree_leaves(same))  # the other draws' series too


def test_outputs_table_summary_and_figures(reference):
    tmp, sw, summary, ref = reference
    out = tmp / "ref"
    with open(out / "draws.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 14 and [int(r["draw"]) for r in rows] == list(range(14))
    for col in ("status", "flags", "peak_xi_m", "peak_force_err_N", "peak_eqv", "t_contact_s", "links_0",
                "links_2", "stiffness", "friction", "settle_time_per_param_s_k_s"):
        assert col in rows[0], col
    # Exact round trip of the floats.
    assert np.array_equal(np.array([float(r["rms_xi_m"]) for r in rows]), ref["m.rms_xi_m"], equal_nan=True)
    assert np.array_equal(np.array([float(r["friction"]) for r in rows]), ref["p.friction"])
    s = json.loads((out / "summary.json").read_text())
    assert s == json.loads(json.dumps(summary))
    flags = ref["m.flags"]
    assert np.all(np.isfinite(ref["m.t_contact_s"])) and np.all(ref["m.t_contact_s"] < 6.0)  # contact reached
    # the failure margins: negative exactly where the status is not ok (loop.metrics.failure_margins)
    assert np.array_equal(np.array([float(r["margin_any"]) for r in rows]) < 0, flags != 0)
    assert all(f"margin_{k}" in rows[0] for _, k in metrics.STATUS_KINDS)
    assert s["failure"] == statistics.failure_summary(flags)
    assert s["metrics"]["rms_xi_m"] == statistics.metric_summary(ref["m.rms_xi_m"])
    for name in ("envelopes.png", "histograms.png", "sensitivity.png", "envelopes.csv", "config.toml"):
        assert (out / name).stat().st_size > 0, name
    # The snapshot re-runs the same sweep.
    assert sweep.fingerprint(sweep.resolve(out / "config.toml")) == sweep.fingerprint(
        sw._replace(settings={**sw.settings, "block": 4}))


def _copy_run(reference, to: Path, drop: slice = slice(0)) -> Path:
    """A copy of the reference run folder without its tables, less the chunk files ``drop`` picks."""
    shutil.copytree(reference[0] / "ref", to, ignore=shutil.ignore_patterns("*.csv", "*.parquet"))
    for f in sorted((to / "chunks").glob("*.npz"))[drop]:
        f.unlink()
    return to


def _same_as_the_csv(parquet_path: Path, csv_path: Path):
    """The Parquet table holds the CSV's columns and values (floats exactly, NaN as NaN)."""
    import pyarrow.parquet as pq
    got = pq.read_table(parquet_path).to_pydict()
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(got) == list(rows[0]) and all(len(v) == len(rows) for v in got.values())
    for k, col in got.items():
        want = [r[k] for r in rows]
        if isinstance(col[0], str):
            assert col == want, k
        else:
            back = np.array([float(x) for x in want])
            assert np.array_equal(np.array(col, float), back, equal_nan=True), k
            assert all(type(x) is (bool if w in ("True", "False") else int if re.fullmatch(r"-?\d+", w) else float)
                       for x, w in zip(col, want)), k


def test_progress_fn_sees_every_block_of_a_resumed_run_and_parquet_tables(reference, tmp_path):
    """The Python API's ``progress_fn(done, total, metrics)``: called after each block of the
    draws this call computes (a resume: the missing ones), ``done`` rising to ``total``; and
    ``table_format="parquet"`` writes draws.parquet and envelopes.parquet, the CSV's values."""
    tmp, sw, _, ref = reference
    out = _copy_run(reference, tmp_path / "resumed", slice(1, 3))  # draws 4..11 to compute again
    seen = []
    summary = sweep.run(out, sw, progress=False, figures=False, table_format="parquet",
                        progress_fn=lambda done, total, m: seen.append((done, total, m)))
    _same(sweep.load(out, 14), ref)
    assert [(d, t) for d, t, _ in seen] == [(4, 8), (8, 8)]  # two blocks of 4
    for _, _, m in seen:
        assert m["done_before"] == 6 and m["draws_per_s"] > 0 and isinstance(m["failures"], int)
    flags = np.concatenate([ref["m.flags"][4:8], ref["m.flags"][8:12]])
    assert seen[-1][2]["failures"] == int(np.count_nonzero(flags))
    assert summary["failure"] == statistics.failure_summary(ref["m.flags"])
    assert not (out / "draws.csv").exists() and not (out / "envelopes.csv").exists()
    _same_as_the_csv(out / "draws.parquet", tmp / "ref" / "draws.csv")
    _same_as_the_csv(out / "envelopes.parquet", tmp / "ref" / "envelopes.csv")


def test_cli_sweep_format_parquet(reference, tmp_path, capsys):
    """``jaxhybrid sweep --format parquet`` (a finished folder: nothing to compute) writes the
    tables as Parquet and says so; ``--format`` is checked like any setting."""
    tmp, *_ = reference
    from conftest import expect_exit_2

    from jaxhybrid.app import cli
    out = _copy_run(reference, tmp_path / "done")
    cfg = _toml(tmp_path, TINY)
    assert cli.main(["sweep", "--config", str(cfg), "--out", str(out), "--no-figures", "--format", "parquet"]) == 0
    captured = capsys.readouterr()
    assert f"wrote {out}/draws.parquet, summary.json, envelopes.parquet" in captured.out
    assert "0 draws to run (resuming: 14 of 14 already done)" in captured.err
    _same_as_the_csv(out / "draws.parquet", tmp / "ref" / "draws.csv")
    assert not (out / "draws.csv").exists()
    expect_exit_2(capsys, ["sweep", "--config", str(cfg), "--out", str(out), "--format", "xls"],
                  "--format 'xls'", "allowed: csv, parquet")


def test_report_md_and_a_rerun_of_the_finished_folder_rewrites_it(reference, tmp_path):
    """report.md: the changed settings, the headline metrics and failure bounds as summary.json
    holds them, the status counts and the figures; a rerun of the finished folder (nothing to
    compute) writes it again, saying that it drew no figures."""

    from report_checks import check_report, close, interval, section, table

    from jaxhybrid.sweep.results import HEADLINE
    tmp, sw, _, _ = reference
    out = tmp / "ref"
    changed, unchanged = ["integrator.duration", "sweep.draws", "uncertainty.friction"], ["integrator.dt", "sweep.seed"]
    md = check_report(out, changed, unchanged)
    s = json.loads((out / "summary.json").read_text())
    metrics_table, failures = table(md, "Headline", 0), table(md, "Headline", 1)
    assert list(metrics_table) == list(HEADLINE)
    for k, row in metrics_table.items():
        assert int(row["finite draws"]) == s["metrics"][k]["n"]
        for q in ("p50", "p95", "p99"):
            close(row[q], s["metrics"][k][q])
    assert list(failures) == [k for k in s["failure"] if k != "draws"]
    for kind, row in failures.items():
        f = s["failure"][kind]
        assert int(row["draws"]) == f["count"]
        close(row["probability"], f["probability"])
        close(row["95 % upper bound (Clopper–Pearson)"], f["upper95"])
        assert interval(row["95 % CI (Wilson)"]) == pytest.approx(f["ci95"], rel=6e-4)
    assert {k: int(r["draws"]) for k, r in table(md, "Status").items()} == s["status_counts"]
    assert re.findall(r"!\[[^\]]*\]\(([^)]+)\)", section(md, "Figures")) == ["envelopes.png", "histograms.png",
                                                                           "sensitivity.png"]
    again = tmp_path / "again"
    shutil.copytree(out, again)
    (again / "report.md").unlink()
    sweep.run(again, sw, progress=False, figures=False)
    md = check_report(again, changed, unchanged)
    assert "`--no-figures`" in section(md, "Figures") and "earlier run" in section(md, "Figures")
    assert "0 of 14 (resumed or already complete)" in section(md, "Run")


def test_a_folder_of_another_sweep_is_refused(reference):
    tmp, sw, _, _ = reference
    with pytest.raises(ConfigError, match="another configuration"):
        sweep.run(tmp / "ref", sweep.resolve(TINY, {"sweep": {"seed": 1}}), progress=False)


@pytest.mark.parametrize("over, match", [
    ({"uncertainty": {"linkz": {"dist": "uniform"}}}, r"uncertainty.linkz.*did you mean uncertainty.links"),
    ({"uncertainty": {"links": {"dist": "unifrom"}}}, r"uncertainty.links.dist.*did you mean 'uniform'"),
    ({"uncertainty": {"links": {"dist": "uniform", "low": 1.2, "high": 0.8}}}, r"uncertainty.links.low.*< "),
    ({"uncertainty": {"links": {"dist": "uniform", "low": [0.8, 0.9], "high": 1.2}}}, r"links.low.*shape"),
    ({"uncertainty": {"links": {"dist": "normal", "mean": 1.0}}}, r"needs 'std'"),
    ({"uncertainty": {"links": {"dist": "normal", "mean": 1.0, "std": 0.1, "mode": "relativ"}}},
     r"uncertainty.links.mode"),
    ({"uncertainty": {"masses": {"dist": "uniform", "low": 0.9, "high": 1.1}}}, r"uncertainty.masses.*kinematic"),
    ({"uncertainty": {"estimates": "truths"}}, r"uncertainty.estimates.*did you mean 'truth'"),
    ({"sweep": {"drawz": 3}}, r"sweep.drawz.*did you mean sweep.draws"),
    ({"sweep": {"draws": 0}}, r"sweep.draws = 0.*allowed"),
    ({"sweep": {"series_dt": 0.015}}, r"sweep.series_dt.*multiple"),
])
def test_bad_sweep_config_names_the_field(over, match):
    with pytest.raises(ConfigError, match=match):
        sweep.resolve(over)


def test_a_draw_outside_the_settings_range_is_refused_before_compiling():
    sw = sweep.resolve({"sweep": {"draws": 500}, "uncertainty": {
        "stiffness": {"dist": "normal", "mode": "relative", "mean": 1.0, "std": 0.5}}})
    with pytest.raises(ConfigError, match=r"uncertainty.stiffness: draw \d+ gives scenario.stiffness"):
        sweep.check(sw, np.arange(500))
    sw = sweep.resolve({"uncertainty": {"estimates": "truth", "stiffness_hat_scale": {
        "dist": "uniform", "low": 0.1, "high": 1.0}}})
    with pytest.raises(ConfigError, match=r"k_hat_s\(0\).*k_hat_min"):
        sweep.check(sw, np.arange(100))


def test_cli_sweep_help_and_error_exit(tmp_path, capsys):
    from jaxhybrid.app import cli
    with pytest.raises(SystemExit):
        cli.main(["sweep", "--help"])
    assert "--draws" in capsys.readouterr().out
    p = tmp_path / "bad.toml"
    p.write_text("[uncertainty.stiffness]\ndist = 'uniform'\nlow = 2\nhigh = 1\n")
    assert cli.main(["sweep", "--config", str(p), "--out", str(tmp_path / "o")]) == 2
    assert "uncertainty.stiffness.low" in capsys.readouterr().err
    # a setting of jaxhybrid 0.2 that is gone says what replaced it, naming the file
    p.write_text("[sweep]\npeer_timeout_s = 60\n")
    assert cli.main(["sweep", "--config", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"{p}" in err and "sweep.peer_timeout_s: removed with --coordinator" in err and "--lease" in err


def test_initial_estimates_scale_the_nominal_robot_or_the_drawn_truth():
    for estimates in ("nominal", "truth"):
        sw = sweep.resolve({"sweep": {"draws": 3, "block": 4}, "uncertainty": {"estimates": estimates}})
        p = block.plan(sw)
        nums, keys, values = block.numbers_for(sw, p, np.arange(3))
        d = jax.vmap(lambda n, k: block.make_draw(p.config, p.basis, n, k))(block.batched(p, nums, len(keys)), keys)
        s = sw.cfg["scenario"]
        links = values["links"] if estimates == "truth" else np.broadcast_to(s["links"], (3, 3))
        k_s = values["stiffness"] if estimates == "truth" else np.full(3, s["stiffness"])
        assert not np.allclose(values["links"], np.broadcast_to(s["links"], (3, 3)))  # the truth is drawn
        np.testing.assert_allclose(d.est0.a_hat, s["links_hat_scale"] * links, rtol=1e-6)
        np.testing.assert_allclose(d.est0.k_hat_s, s["stiffness_hat_scale"] * k_s, rtol=1e-6)
        np.testing.assert_allclose(d.truth.a_k, values["links"], rtol=1e-6)


def test_load_gives_the_folder_in_memory_as_dataframes(reference, tmp_path):
    """jaxhybrid.load(DIR): a sweep folder's summary.json as a dict and its tables as DataFrames,
    with draws.csv's columns and values exactly (the floats round-trip), equal to the table built
    from the chunks; a table written again as Parquet is read from the newer file; a folder that
    holds no finished run is refused naming it."""
    import jaxhybrid
    from jaxhybrid.errors import RunError
    from jaxhybrid.sweep.results import table
    tmp, _, summary, res = reference
    run = jaxhybrid.load(tmp / "ref")
    assert run.kind == "sweep" and run.summary == json.loads(json.dumps(summary)) and set(run.tables) == {
        "draws", "envelopes"}
    with open(tmp / "ref" / "draws.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(run.draws.columns) == list(rows[0]) and len(run.draws) == len(rows) == 14
    for name, col in table(res).items():  # every column, as the chunks hold it
        got = run.draws[name].to_numpy()
        assert (list(got) == list(col)) if col.dtype.kind in "OUS" else np.array_equal(got, col, equal_nan=True), name
    assert np.array_equal(run.envelopes["t_s"], np.arange(len(run.envelopes)) * TINY["sweep"]["series_dt"])
    with pytest.raises(AttributeError, match="has no table 'history'; it has: draws, envelopes"):
        run.history
    import shutil
    copy = tmp_path / "copy"
    shutil.copytree(tmp / "ref", copy)
    from jaxhybrid.app import tables
    tables.write_columns(copy / "draws", {"draw": np.arange(3)}, "parquet")  # newer than draws.csv
    assert list(jaxhybrid.load(copy).draws["draw"]) == [0, 1, 2]
    (copy / "summary.json").unlink()
    with pytest.raises(RunError, match="without summary.json: the run has not finished"):
        jaxhybrid.load(copy)
    with pytest.raises(RunError, match="not a jaxhybrid run folder"):
        jaxhybrid.load(tmp_path)


def test_a_sweep_in_memory_is_the_run_folders_and_saves_to_it(reference, tmp_path):
    """jaxhybrid.sweep(config) without out=: the same draws as the run folder's, bit for bit (the
    executor's cells and lanes), as DataFrames, with nothing written; .save(DIR) writes the folder
    the command would (jaxhybrid.load reads it back equal), and a folder of another sweep is
    refused; what needs a folder says so."""
    import pandas as pd
    import jaxhybrid
    from jaxhybrid.errors import ConfigError, RunError
    tmp, _, summary, res = reference
    before = set(Path.cwd().iterdir())
    r = jaxhybrid.sweep(TINY, progress=False)
    assert set(Path.cwd().iterdir()) == before and r.folder is None
    ref = jaxhybrid.load(tmp / "ref")
    pd.testing.assert_frame_equal(r.draws, ref.draws)
    pd.testing.assert_frame_equal(r.envelopes, ref.envelopes)
    strip = lambda d: {k: v for k, v in json.loads(json.dumps(d)).items() if k not in ("run", "provenance")}
    assert strip(r.summary) == strip(summary)
    assert r.summary["provenance"]["fingerprint"] == summary["provenance"]["fingerprint"]
    for k, v in res.items():
        assert np.array_equal(r.results[k], v, equal_nan=v.dtype.kind in "fc"), k
    ts = r.timeseries
    assert ts["xi_m"].shape == (14, len(ts["t_s"])) and np.array_equal(ts["t_s"], ref.envelopes["t_s"])
    r.save(tmp_path / "saved", figures=False)
    back = jaxhybrid.load(tmp_path / "saved")
    assert type(back).__name__ == "SweepResult"
    pd.testing.assert_frame_equal(back.draws, r.draws)
    assert (tmp_path / "saved" / "draws.csv").read_bytes() == (tmp / "ref" / "draws.csv").read_bytes()
    assert [f.get_label() for f in r.plot()] == ["envelopes", "histograms", "sensitivity"]
    other = jaxhybrid.sweep(TINY, draws=4, seed=3, progress=False)
    with pytest.raises(RunError, match="holds a sweep of another configuration"):
        other.save(tmp_path / "saved")
    with pytest.raises(ConfigError, match="rare.method = 'subset': a rare-event study runs in a run folder"):
        jaxhybrid.sweep([TINY, {"rare": {"method": "subset"}}])
    with pytest.raises(ConfigError, match="progress = 'yes'"):
        jaxhybrid.sweep(TINY, progress="yes")


def test_the_sweep_figures_say_what_they_show(reference):
    """envelopes.png and sensitivity.png by content: a title with the draw counts, units on every
    axis, a legend entry for every band, line and marker (the figures before had none of it)."""
    from jaxhybrid.app import sweep_figures
    from jaxhybrid.sweep.results import envelopes
    tmp, sw, summary, res = reference
    flags = res["m.flags"].astype(np.int64)
    fig = sweep_figures.envelopes_figure(envelopes(res, TINY["sweep"]["series_dt"]), summary["steady_start_s"],
                                         14, 14)
    assert fig._suptitle.get_text() == "Tracking errors over time, 14 draws"
    axes = fig.axes
    assert [a.get_ylabel() for a in axes] == ["|xi| [mm]", "|f_n - f_d| [N]", "|e_qv| [-]"]
    assert axes[-1].get_xlabel() == "t [s]"
    assert [t.get_text() for t in axes[0].get_legend().get_texts()] == [
        "5-95 % of the draws", "median", "steady window starts"]
    lines = [ln for ln in axes[0].get_lines() if ln.get_label() == "median"]
    np.testing.assert_allclose(lines[0].get_ydata(), envelopes(res, 0.5)["xi_m_p50"] * 1e3)
    fig = sweep_figures.sensitivity_figure(res, sw.model.names, flags)
    assert fig._suptitle.get_text() == (f"Peak errors against the drawn parameters: 14 draws, "
                                        f"{int(np.count_nonzero(flags))} with a status flag")
    assert all("[" in a.get_xlabel() for a in fig.axes[-len(fig.axes) // 3:])  # the bottom row: units
    assert all("[" in a.get_ylabel() for a in fig.axes if a.get_ylabel())
    assert fig.axes[0].get_legend() is not None


def test_the_your_robot_notebook_runs(reference):
    """docs/notebooks/your_robot.ipynb (a model file to a sweep's DataFrame): every code cell
    executed, its asserts its checks, in this process, where the reference fixture compiled its
    program (a model-file path gives the same LoopConfig; tests/notebooks.py)."""
    from notebooks import run_notebook
    run_notebook("your_robot")
