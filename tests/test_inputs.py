"""Bad input gets a one-line message and exit code 2 naming what is wrong, never a traceback,
and before any work (issue 13, part of §1 and §2); none of these compiles anything."""
from __future__ import annotations

import pytest
from conftest import expect_exit_2

from jaxhybrid.app import config, tune
from jaxhybrid.errors import ConfigError
from jaxhybrid.tune import optimizer


_fails = expect_exit_2


def test_a_directory_as_config(tmp_path, capsys):
    _fails(capsys, ["reproduce", "--config", str(tmp_path), "--out", str(tmp_path / "r")], "is a directory")


def test_non_utf8_bytes_in_the_config(tmp_path, capsys):
    p = tmp_path / "latin1.toml"
    p.write_bytes('[scenario]\n# r\xe9glage\nf_d = 10.0\n'.encode("latin-1"))
    _fails(capsys, ["reproduce", "--config", str(p), "--out", str(tmp_path / "r")], str(p), "not UTF-8", "0xe9")


def test_an_unreadable_config(tmp_path, capsys, monkeypatch):
    p = tmp_path / "locked.toml"
    p.write_text("[scenario]\n")

    def denied(fh):
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(config.tomllib, "load", denied)  # root reads any file: simulate the refusal
    _fails(capsys, ["sweep", "--config", str(p), "--out", str(tmp_path / "s")], str(p), "cannot be read",
           "Permission denied")


@pytest.mark.parametrize("command", ["reproduce", "sweep", "tune", "bench"])
def test_out_naming_an_existing_file(tmp_path, capsys, command):
    f = tmp_path / "results.txt"
    f.write_text("keep me\n")
    _fails(capsys, [command, "--out", str(f)], "--out", "is a file")
    assert f.read_text() == "keep me\n"


def test_export_mjcf_to_a_directory(tmp_path, capsys):
    _fails(capsys, ["export-mjcf", str(tmp_path)], str(tmp_path), "is a directory")


def test_a_scalar_where_the_sweep_table_belongs(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text("sweep = 3\n")
    _fails(capsys, ["sweep", "--config", str(p), "--out", str(tmp_path / "s")], str(p), "[sweep] must be a table")


@pytest.mark.parametrize("typo, hint", [("sweeps", "[sweep]"), ("uncertainity", "[uncertainty]")])
def test_sweep_sections_get_a_did_you_mean(tmp_path, capsys, typo, hint):
    p = tmp_path / "s.toml"
    p.write_text(f"[{typo}]\n")
    err = _fails(capsys, ["sweep", "--config", str(p), "--out", str(tmp_path / "s")], f"did you mean {hint}?")
    assert ("sections: robot, surface, task, scenario, plant, gains, controller, integrator, metrics, sweep, "
            "uncertainty, tune" in err)


@pytest.mark.parametrize("command", ["reproduce", "sweep"])
def test_a_value_error_names_the_file(tmp_path, capsys, command):
    p = tmp_path / "bad.toml"
    p.write_text("[gains]\nK_p = -1.0\n")
    err = _fails(capsys, [command, "--config", str(p), "--out", str(tmp_path / "o")], "gains.K_p")
    assert f"configuration error: {p}: gains.K_p = -1.0: out of range" in err


def test_a_refused_tune_run_leaves_the_folder_as_it_was(tmp_path):
    """Another configuration's checkpoint: refused, and config.toml still holds that run's snapshot."""
    tn = tune.resolve({"integrator": {"duration": 0.3}, "tune": {"iterations": 2, "batch": 2, "heldout_draws": 0}})
    st = tune.setup_of(tn)
    opt, _ = optimizer.make_optimizer(tn.settings)
    tune.save_checkpoint(tmp_path / "checkpoint.npz", optimizer.start(st, opt), "another-run-fp")
    (tmp_path / "config.toml").write_text("# the run that is here\n")
    with pytest.raises(ConfigError, match="a checkpoint of another tuning configuration"):
        tune.run(tmp_path, tn, progress=False, evaluate=False, figures=False)
    assert (tmp_path / "config.toml").read_text() == "# the run that is here\n"


def test_devices_follow_the_cpus_this_process_may_use(tmp_path, monkeypatch):
    """Affinity (2 of 64 cores) and the cgroup quota (v2 cpu.max, v1 cfs), not the machine's count."""
    import os

    from jaxhybrid.loop import devices
    quota = devices.cgroup_cpu_quota
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3, 17})
    monkeypatch.setattr(devices, "cgroup_cpu_quota", lambda: None)
    assert devices.available_cpus() == 2
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)))
    monkeypatch.setattr(devices, "cgroup_cpu_quota", lambda: 1.5)
    assert devices.available_cpus() == 1
    (tmp_path / "job").mkdir()
    (tmp_path / "job" / "cpu.max").write_text("300000 100000\n")
    (tmp_path / "self").write_text("0::/job\n")
    assert quota(tmp_path, tmp_path / "self") == 3.0
    (tmp_path / "job" / "cpu.max").write_text("max 100000\n")
    assert quota(tmp_path, tmp_path / "self") is None
    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("250000\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert quota(v1, tmp_path / "none") == 2.5


def test_the_numeric_libraries_are_pinned_to_the_tested_range():
    """pyproject.toml bounds jax, jaxlib, mujoco and mujoco-mjx (and the libraries of the run
    folders' files: tqdm, tomli-w, the optional pyarrow) on both sides, and the installed
    versions (what the suite runs on) lie inside."""
    import tomllib
    from importlib.metadata import version
    from pathlib import Path

    from packaging.requirements import Requirement
    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]
    deps = project["dependencies"] + project["optional-dependencies"]["parquet"]
    reqs = {r.name: r for r in map(Requirement, deps)}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "tqdm", "tomli-w", "pyarrow"):
        ops = {s.operator for s in reqs[name].specifier}
        assert ops & {">=", ">"} and ops & {"<", "<="}, (name, str(reqs[name].specifier))
        assert reqs[name].specifier.contains(version(name)), (name, version(name), str(reqs[name].specifier))
