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


def test_reproduce_in_float32_as_users_get_it(tmp_path):
    out = tmp_path / "run"
    cfg = tmp_path / "short.toml"
    cfg.write_text("[metrics]\nsteady_start = 6.0\n")  # 1.6 s after contact: the transient has settled
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    r = subprocess.run([sys.executable, "-m", "jaxhybrid", "reproduce", "--config", str(cfg), "--duration", "8",
                        "--runs", "paper", "--no-figures", "--out", str(out)], env=env, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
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
