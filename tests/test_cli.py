"""The command line: --help, reproduce's run folder, export-mjcf, bench, config errors."""
import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest
from conftest import SHORT

from jaxhybrid.app import cli, config


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "jaxhybrid.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for cmd in ["reproduce", "bench", "export-mjcf", "config"]:
        assert cmd in out.stdout
    out = subprocess.run([sys.executable, "-m", "jaxhybrid", "reproduce", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--config" in out.stdout and "--out" in out.stdout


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
    assert cli.main(["reproduce", "--out", str(out), "--runs", "no_dynamic_adaptation"]) == 2  # kinematic
