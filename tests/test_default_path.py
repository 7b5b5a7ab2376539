"""The default path exactly as users get it (issue 13, §4): ``jaxhybrid reproduce`` in a fresh
process, float32 with x64 off (this test process has x64 on once any float64 test ran, and a
float32 program traced with x64 on need not round alike), the codegen flag as the CLI sets it.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np


def _reproduce(cfg, out, env):
    r = subprocess.run([sys.executable, "-m", "jaxhybrid", "reproduce", "--config", str(cfg), "--duration", "8",
                        "--runs", "paper", "--no-figures", "--out", str(out)], env=env, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]


def test_reproduce_in_float32_as_users_get_it(tmp_path):
    """Also the persistent compilation cache, on as users get it (moved by the environment
    variable to a fresh folder): the first run fills it, the second compiles nothing new and
    gives the same numbers, bit for bit."""
    out = tmp_path / "run"
    cfg = tmp_path / "short.toml"
    cfg.write_text("[metrics]\nsteady_start = 6.0\n")  # 1.6 s after contact: the transient has settled
    cache = tmp_path / "xla-cache"
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    env["JAXHYBRID_COMPILE_CACHE"] = str(cache)
    _reproduce(cfg, out, env)
    entries = sorted(p.name for p in cache.iterdir())
    assert entries, "the first run wrote no compiled program to the cache"
    _reproduce(cfg, tmp_path / "again", env)
    assert sorted(p.name for p in cache.iterdir()) == entries  # every program came from the cache
    assert (tmp_path / "again" / "metrics.json").read_text() == (out / "metrics.json").read_text()
    a, b = np.load(out / "timeseries.npz"), np.load(tmp_path / "again" / "timeseries.npz")
    assert sorted(a.files) == sorted(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files)
    m = json.loads((out / "metrics.json").read_text())["paper"]
    assert m["status"] == "ok" and m["horizon_s"] == 8.0
    # In contact from ~4.4 s; over the last 2 s the errors are of the paper's order or smaller
    # (SPEC §6: peak |xi| ~2.5 mm, |f_n - f_d| ~1.0 N, |e_qv| ~2e-2), in float32 as in float64.
    assert 4.0 < m["t_contact_s"] < 5.0
    assert m["peak_xi_m"] <= 2.5e-3 and m["peak_eqv"] <= 2e-2
    ts = np.load(out / "timeseries.npz")
    assert ts["paper/f_n"].dtype == np.float32 and ts["paper/t"].shape[0] == 800
    cfg = (out / "config.toml").read_text()
    assert 'dtype = "float32"' in cfg


def test_compile_cache_folder_flag_then_environment_then_default(monkeypatch, tmp_path):
    from jaxhybrid.app import xla_flags
    monkeypatch.setenv("JAXHYBRID_CACHE_DIR", str(tmp_path / "home"))
    monkeypatch.delenv("JAXHYBRID_COMPILE_CACHE", raising=False)
    assert xla_flags.compile_cache_dir() == tmp_path / "home" / "xla"  # default: the user's cache folder
    monkeypatch.setenv("JAXHYBRID_COMPILE_CACHE", str(tmp_path / "env"))
    assert xla_flags.compile_cache_dir() == tmp_path / "env"
    assert xla_flags.compile_cache_dir(str(tmp_path / "flag")) == tmp_path / "flag"  # the flag wins
    for off in ("off", "OFF", "none", "0", "false", "no"):
        assert xla_flags.compile_cache_dir(off) is None
        monkeypatch.setenv("JAXHYBRID_COMPILE_CACHE", off)
        assert xla_flags.compile_cache_dir() is None
    assert xla_flags.compile_cache_dir(str(tmp_path / "flag")) == tmp_path / "flag"  # ... over an 'off'
    monkeypatch.delenv("JAXHYBRID_COMPILE_CACHE")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))  # JAX's own, where ours is unset
    assert xla_flags.compile_cache_dir() == tmp_path / "jax"
    monkeypatch.setenv("JAXHYBRID_COMPILE_CACHE", str(tmp_path / "env"))
    assert xla_flags.compile_cache_dir() == tmp_path / "env"


def test_compile_cache_on_a_file_is_a_one_line_error(tmp_path, capsys):
    from jaxhybrid.app.cli import main
    f = tmp_path / "a_file"
    f.write_text("x")
    assert main(["reproduce", "--compile-cache", str(f), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--compile-cache" in err[0] and "off" in err[0]
    assert not (tmp_path / "run").exists()  # refused before any work
