"""The default path exactly as users get it (issue 13, §4): ``jaxhybrid reproduce`` in a fresh
process, float32 with x64 off (a float32 program traced with x64 on need not round alike), the
codegen flag as the CLI sets it.

Its numbers are held to the float64 run of the same case (``F64``) within the float32 rounding
floor of the case (tests/test_closed_loop.py derives it from the ulp of theta and the loops'
rates), not to a bound picked above what the code gave (issue 30).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from test_closed_loop import DT, EPS32, METRIC_KEYS, SIG_EQV, SIG_XI, _sig_force

# The same case (defaults, 8 s, window [6, 8] s) in float64: `jaxhybrid reproduce --config F
# --duration 8 --runs paper` with F = "[metrics] steady_start = 6.0 [integrator] dtype =
# "float64"" (test_float64_reference_is_the_float64_run below, -m slow, reruns it). float64
# round-off, even grown by the MRAC ringing's gain (~1.5e6, test_closed_loop), is ~3e-10 of these.
F64 = {"peak_xi_m": 1.1581882993542943e-03, "rms_xi_m": 7.612147002559355e-04,
       "peak_force_err_N": 0.5162283943729773, "rms_force_err_N": 0.2692676366498788,
       "peak_eqv": 6.940387953133883e-05, "rms_eqv": 6.1429488067779e-05,
       "t_contact_s": 4.449, "k_hat_s_final": 3129.10343307738}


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
    # float32 against float64 within the float32 rounding floor (test_closed_loop's SIG_*, the
    # stationary std that the per-step rounding of theta holds in each loop): a peak moves by
    # <= 4 std, an RMS by <= 1 std. That is 8e-7 m on peak |xi| (7e-4 of it), 1.4e-2 N on the
    # force peak (3 % of it), 3.4e-6 on peak |e_qv| (5 % of it), where the README's ablations move
    # peak |xi| by 5 % to 130 % and the force peak by 40 % to 100 %. Measured here (x64 off, this
    # codegen): 2.6e-8 m, 3.7e-4 N, 2.3e-7; RMS 7e-10 m, 1.6e-4 N, 8e-9: 10 to 300 times inside
    # the floor, which leaves room for other CPUs' float32 rounding.
    sig_f = _sig_force(F64["k_hat_s_final"])
    atol = {"peak_xi_m": 4 * SIG_XI, "rms_xi_m": SIG_XI, "peak_force_err_N": 4 * sig_f,
            "rms_force_err_N": sig_f, "peak_eqv": 4 * SIG_EQV, "rms_eqv": SIG_EQV}
    for k in METRIC_KEYS:
        assert abs(m[k] - F64[k]) <= atol[k], (k, m[k], F64[k], atol[k])
    # the switch is taken at a step start: the same step or the next one (plus float32's t ~ 8 s)
    assert abs(m["t_contact_s"] - F64["t_contact_s"]) <= DT + 8.0 * EPS32
    ts = np.load(out / "timeseries.npz")
    assert ts["paper/f_n"].dtype == np.float32 and ts["paper/t"].shape[0] == 800
    cfg = (out / "config.toml").read_text()
    assert 'dtype = "float32"' in cfg


@pytest.mark.slow  # one more reproduce (float64): ~30 s
def test_float64_reference_is_the_float64_run(tmp_path):
    """F64 above is what the float64 run of the case gives (to 1e-6: far below the float32
    floors the default-path test allows, far above float64 round-off)."""
    cfg = tmp_path / "f64.toml"
    cfg.write_text('[metrics]\nsteady_start = 6.0\n[integrator]\ndtype = "float64"\n')
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    env["JAXHYBRID_COMPILE_CACHE"] = "off"
    _reproduce(cfg, tmp_path / "run", env)
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())["paper"]
    for k, v in F64.items():
        np.testing.assert_allclose(m[k], v, rtol=1e-6, err_msg=k)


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
