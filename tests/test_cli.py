"""The command line: --help, reproduce's run folder, export-mjcf, bench, config errors."""
import json
import re
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import SHORT
from report_checks import check_report, section, table

from jaxhybrid.app import cli, config
from jaxhybrid.app.reproduce import TABLE_COLUMNS


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "jaxhybrid.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for cmd in ["reproduce", "bench", "sweep", "tune", "falsify", "export-mjcf", "config"]:
        assert cmd in out.stdout
    out = subprocess.run([sys.executable, "-m", "jaxhybrid", "reproduce", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--config" in out.stdout and "--out" in out.stdout


def test_a_reader_that_leaves_the_pipe_early_is_no_error():
    """`jaxhybrid config | head`, at its sharpest: a reader that closes the pipe before the first line
    (`true` reads nothing and exits while Python starts); the command ends with 0 and says nothing on
    stderr (no "Broken pipe", no traceback)."""
    out = subprocess.run(f"{sys.executable} -m jaxhybrid config | true; exit ${{PIPESTATUS[0]}}", shell=True,
                         executable="/bin/bash", capture_output=True, text=True)
    assert out.returncode == 0 and out.stderr == "", (out.returncode, out.stderr)


def test_the_margin_flag_names_every_failure_kind():
    """--margin's help names the kinds the config checks (metrics.MARGIN_KINDS; the parser imports no JAX)."""
    from jaxhybrid.app.cli import MARGIN_NAMES
    from jaxhybrid.loop.metrics import MARGIN_KINDS
    assert ("any",) + MARGIN_NAMES == MARGIN_KINDS


def test_config_error_exits_2_with_the_field_name(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[integrator]\ndt = 0\n")
    assert cli.main(["reproduce", "--config", str(p), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "integrator.dt" in err and "allowed" in err
    assert not (tmp_path / "r").exists()  # nothing ran


def test_reproduce_writes_run_folder(tmp_path):
    cfg = tmp_path / "short.toml"
    cfg.write_text(config.to_toml(config.resolve(SHORT)))
    out = tmp_path / "run"
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(out),
                     "--runs", "paper", "no_force_adaptation"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m) == {"paper", "no_force_adaptation"}
    keys = {"peak_xi_m", "rms_xi_m", "peak_force_err_N", "rms_force_err_N", "peak_eqv", "rms_eqv",
            "t_contact_s", "settle_time_s", "a_hat_final", "k_hat_s_final", "min_sigma_jhat", "status"}
    assert keys <= set(m["paper"])
    assert m["paper"]["status"] == "ok" and len(m["paper"]["a_hat_final"]) == 3
    assert m["paper"]["peak_sigma"] is None and m["paper"]["plant"] == "kinematic"
    # gamma_f = 0 freezes k_hat_s at its initial value
    assert m["no_force_adaptation"]["k_hat_s_final"] == pytest.approx(5000.0, rel=1e-5)
    ts = np.load(out / "timeseries.npz")
    assert ts["paper/f_n"].shape == ts["paper/t"].shape and ts["paper/xi"].shape[1] == 3
    for f in ["fig1_errors.png", "fig2_controls.png", "fig3_trajectory.png"]:
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert config.resolve(out / "config.toml") == config.resolve(cfg)  # the snapshot reloads
    header = (out / "metrics.csv").read_text().splitlines()[0]
    assert header.startswith("run,") and "peak_xi_m" in header
    # report.md: the changed settings, the metrics table as metrics.json holds it, the figures
    md = check_report(out, changed=["integrator.duration", "metrics.steady_start"], unchanged=["integrator.dt"])
    tab = table(md, "Metrics")
    assert list(tab) == ["paper", "no_force_adaptation"]
    assert "`gains.gamma_f = 0`" in table(md, "What was run", 1)["no_force_adaptation"]["changes"]
    for run, row in tab.items():
        for (key, label, spec, *scale), cell in zip(TABLE_COLUMNS, list(row.values())[1:]):
            v = m[run][key]
            if spec == "{}" or v is None:
                assert cell == (str(v) if v is not None else "-"), (run, key)
                continue
            digits, kind = re.fullmatch(r"\{:\.(\d)([fe])\}", spec).groups()
            tol = 0.51 * 10.0 ** -int(digits)
            assert float(cell) == pytest.approx(v * (scale[0] if scale else 1.0), **(
                {"abs": tol} if kind == "f" else {"rel": tol})), (run, key, cell, v)
    assert table(md, "Status")["ok"]["count"] == "2"
    for f in ["fig1_errors.png", "fig2_controls.png", "fig3_trajectory.png"]:
        assert f"]({f})" in section(md, "Figures")


def test_export_mjcf_loads_in_mujoco(tmp_path):
    path = tmp_path / "arm.xml"
    assert cli.main(["export-mjcf", str(path)]) == 0
    m = mujoco.MjModel.from_xml_path(str(path))
    assert m.njnt == 6 and m.nu == 6


def test_bench_writes_records(tmp_path):
    assert cli.main(["bench", "--out", str(tmp_path), "--batches", "2", "--dtypes", "float32",
                     "--seconds", "0.05", "--schemes", "kinematic", "plant-chain"]) == 0
    recs = json.loads((tmp_path / "bench.json").read_text())
    assert [r["scheme"] for r in recs] == ["kinematic", "plant-chain"]
    for r in recs:
        assert {"scheme", "dtype", "batch", "env_steps_per_s", "compile_s", "integrator", "dt"} <= set(r)
        assert r["batch"] == 2 and r["env_steps_per_s"] > 0 and r["machine"]["cores"] >= 1
    assert recs[1]["integrator"] == "sampled+mj_step(euler)"
    assert cli.main(["bench", "--out", str(tmp_path), "--schemes", "cascade-gpu"]) == 2


def test_bench_queue_times_the_work_queues_file_operations_once(tmp_path, capsys, monkeypatch):
    """``--schemes queue``: one record (not one per dtype and batch) of the queue's file
    operations on the --out folder, positive times, the paper chunk's size; the scratch files gone
    (32 chunks here, 256 by default: the same operations, fewer of them)."""
    from jaxhybrid.app import bench
    monkeypatch.setattr(bench, "QUEUE_CHUNKS", 32)
    assert cli.main(["bench", "--out", str(tmp_path), "--batches", "2", "4", "--dtypes", "float32", "float64",
                     "--schemes", "queue"]) == 0
    (r,) = json.loads((tmp_path / "bench.json").read_text())
    assert r["scheme"] == "queue" and r["chunks"] == 32 and r["chunk_draws"] == 1024 and r["chunk_mib"] > 0
    for k in ("claim_ms", "lost_claim_ms", "renew_ms", "write_chunk_ms", "first_list_ms", "list_ms", "round_list_ms"):
        assert r[k] > 0, k
    assert not (tmp_path / "queue").exists() and "queue: claim" in capsys.readouterr().out


def test_bench_times_the_gradient_and_forward_in_alternation(monkeypatch):
    """tune-grad's ratio: both programs compiled first, then timed round by round, and the ratio
    the median of the rounds' gradient / forward. Against a clock whose speed halves every round
    (a drifting machine), a gradient that costs 5 forward passes reads exactly 5 (timed as two
    blocks, forward then gradient, the same clock would give 20)."""
    from jaxhybrid.app import bench
    clock, speed, log = [0.0], [1.0], []
    cost = {"forward": 1.0, "gradient": 5.0}

    def call(name):
        def run():
            log.append(name)
            clock[0] += cost[name] * speed[0]
            if name == "gradient":
                speed[0] *= 2.0  # the next round runs at half the speed
        return run
    monkeypatch.setattr(bench.time, "perf_counter", lambda: clock[0])
    timed = bench._interleaved_times({"forward": call("forward"), "gradient": call("gradient")}, repeats=3)
    assert log == ["forward", "gradient"] * 4  # compile and warm-up, then 3 rounds
    (f_med, f_times, _), (g_med, g_times, _) = timed["forward"], timed["gradient"]
    assert f_times == [2.0, 4.0, 8.0] and g_times == [10.0, 20.0, 40.0]
    assert bench.paired_ratio(g_times, f_times) == 5.0
    assert g_med / f_med == 5.0


def test_reproduce_plant_chain_reports_sigma(tmp_path):
    """--plant chain runs the cascade: the same metrics.json keys plus peak_sigma, and the
    no_dynamic_adaptation ablation; the kinematic scheme reports peak_sigma as null."""
    cfg = tmp_path / "short.toml"
    cfg.write_text(config.to_toml(config.resolve(SHORT)))
    out = tmp_path / "run"
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(out), "--plant", "chain",
                     "--runs", "paper", "no_dynamic_adaptation", "--no-figures"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for run in ("paper", "no_dynamic_adaptation"):
        assert m[run]["status"] == "ok" and m[run]["plant"] == "chain"
        assert m[run]["peak_sigma"] > 0 and m[run]["integrator"] == "sampled+mj_step(euler)"
    assert m["no_dynamic_adaptation"]["peak_sigma"] > 2 * m["paper"]["peak_sigma"]
    # In contact, the static term Y_s a_hat_k carries the contact reaction: with its sign
    # flipped or the term dropped, the steady |sigma| is ~0.1-0.2 rad/s (measured), not < 0.05.
    assert m["paper"]["peak_sigma"] < 0.05 and m["paper"]["peak_force_err_N"] < 2.0
    assert m["paper"]["reference_accel"] == "jvp" and m["paper"]["torque_limit_Nm"] is None
    assert config.resolve(out / "config.toml")["plant"]["kind"] == "chain"
    md = check_report(out, changed=["plant.kind", "integrator.duration"], unchanged=["integrator.dt"])
    assert "--no-figures" in section(md, "Figures") and "![" not in md
    assert cli.main(["reproduce", "--out", str(out), "--runs", "no_dynamic_adaptation"]) == 2  # kinematic


def test_reproduce_format_parquet_writes_the_metrics_table_as_parquet(tmp_path):
    """--format parquet: metrics.parquet (no metrics.csv) holds metrics.json's values, typed."""
    import pyarrow.parquet as pq
    cfg = tmp_path / "short.toml"
    cfg.write_text(config.to_toml(config.resolve(SHORT)))
    out = tmp_path / "run"
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(out), "--runs", "paper", "--no-figures",
                     "--format", "parquet"]) == 0
    assert not (out / "metrics.csv").exists()
    m = json.loads((out / "metrics.json").read_text())["paper"]
    (row,) = pq.read_table(out / "metrics.parquet").to_pylist()
    assert row["run"] == "paper" and row["status"] == "ok" and row["peak_sigma"] is None
    assert row["peak_xi_m"] == m["peak_xi_m"] and row["a_hat_final_3"] == m["a_hat_final"][2]


@pytest.mark.parametrize("command, extra", [("reproduce", ["--runs", "paper"]), ("sweep", ["--draws", "4"]),
                                            ("tune", ["--iterations", "1", "--heldout-draws", "0"])])
def test_format_parquet_without_pyarrow_exits_2_before_any_work(command, extra, tmp_path, capsys, monkeypatch):
    from conftest import EAGER_HELPERS, CompileWatch, expect_exit_2
    out = tmp_path / "o"
    with CompileWatch() as compiled:
        expect_exit_2(capsys, [command, "--out", str(out), "--format", "Parquet", *extra],
                      "--format 'Parquet': unknown table format (did you mean 'parquet'?); allowed: csv, parquet")
        monkeypatch.setitem(sys.modules, "pyarrow", None)  # as if pyarrow were not installed
        expect_exit_2(capsys, [command, "--out", str(out), "--format", "parquet", *extra],
                      "--format parquet: needs pyarrow", "pip install 'jaxhybrid[parquet]'")
    assert set(compiled) <= EAGER_HELPERS, compiled
    assert not out.exists()  # nothing ran


def test_reproduce_in_memory_is_the_run_folders_and_saves_to_it(tmp_path):
    """jaxhybrid.reproduce(config) without out=: the runs in memory, nothing written; its metrics
    are the CLI's metrics.json, and .save(DIR) writes the folder jaxhybrid.load reads back equal
    (the metrics DataFrame, the JSON record, every time series)."""
    import pandas as pd
    import jaxhybrid
    from jaxhybrid.app import run_folder
    from jaxhybrid.errors import ConfigError, RunError
    runs = ["paper", "no_force_adaptation"]
    before = set(Path.cwd().iterdir())
    r = jaxhybrid.reproduce(SHORT, runs=runs)
    assert set(Path.cwd().iterdir()) == before  # nothing written
    assert list(r.metrics["run"]) == runs and r.metrics.loc[0, "status"] == "ok"
    assert r.metrics.loc[1, "k_hat_s_final"] == pytest.approx(5000.0, rel=1e-5)  # gamma_f = 0 freezes it
    cfg = tmp_path / "short.toml"
    cfg.write_text(config.to_toml(config.resolve(SHORT)))
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(tmp_path / "cli"), "--runs", *runs,
                     "--no-figures"]) == 0
    assert json.loads((tmp_path / "cli" / "metrics.json").read_text()) == json.loads(json.dumps(r.summary))
    r.save(tmp_path / "saved", figures=False)
    back = jaxhybrid.load(tmp_path / "saved")
    assert type(back).__name__ == "ReproduceResult" and back.summary == json.loads(json.dumps(r.summary))
    pd.testing.assert_frame_equal(back.metrics, r.metrics)
    pd.testing.assert_frame_equal(back.metrics, jaxhybrid.load(tmp_path / "cli").metrics)
    for run in runs:
        assert set(back.timeseries[run]) == set(r.timeseries[run])
        for k, v in r.timeseries[run].items():
            assert np.array_equal(back.timeseries[run][k], v), (run, k)
    assert [f.get_label() for f in back.plot()] == ["fig1_errors", "fig2_controls", "fig3_trajectory"]
    with run_folder.claim(tmp_path / "tuned", "tune"):
        pass
    with pytest.raises(RunError, match="tune"):  # a folder of another command is refused
        r.save(tmp_path / "tuned")
    with pytest.raises(ConfigError, match="--runs 'papr': unknown run"):
        jaxhybrid.reproduce(SHORT, runs=["papr"])
    with pytest.raises(ConfigError, match="config: int 3: not a config"):
        jaxhybrid.reproduce(3)


def test_the_paper_case_notebook_runs():
    """docs/notebooks/paper_case.ipynb (the paper case and its figures): every code cell executed, its asserts
    its checks, in this process, where its programs are compiled already (this file's SHORT reproduce;
    tests/notebooks.py)."""
    from notebooks import run_notebook
    run_notebook("paper_case")
