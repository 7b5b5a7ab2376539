"""A finished sweep's outputs: ``draws.csv`` (one row per draw), ``summary.json``,
``envelopes.csv`` and the figures, all from the chunk files (numpy + matplotlib only)."""
from __future__ import annotations

import csv
import io
import json
import platform
import time
from pathlib import Path

import numpy as np

from . import statistics
from .metrics import NON_FINITE, STATUS_KINDS, status_name
from .sweep import load_results, write_atomic

# Scalar metrics of the summary (SPEC §6), in table order; vectors get one column per component.
SUMMARY_METRICS = ("peak_xi_m", "rms_xi_m", "peak_force_err_N", "rms_force_err_N", "peak_eqv", "rms_eqv",
                   "t_contact_s", "settle_time_s", "k_hat_s_rel_err", "a_hat_rel_err", "min_sigma_jhat",
                   "lost_contact_s", "peak_sigma", "rms_sigma", "peak_tau_Nm", "saturated_s")
TABLE_EXTRA = ("settle_time_per_param_s", "a_hat_final", "k_hat_s_final", "cost_xi2", "cost_force_err2",
               "cost_eqv2", "cost_effort2", "cost_separation2", "cost_singular")
SETTLE_NAMES = ("l1", "l2", "l3", "k_s")
SERIES = (("xi_m", "|xi| [mm]", 1e3), ("force_err_N", "|f_n - f_d| [N]", 1.0), ("eqv", "|e_qv|", 1.0))
HEADLINE = ("peak_xi_m", "peak_force_err_N", "peak_eqv")


def _columns(res: dict, names) -> dict[str, np.ndarray]:
    cols = {}
    for k in names:
        v = res.get(f"m.{k}")
        if v is None:
            continue
        if v.ndim == 1:
            cols[k] = v
        else:
            sub = SETTLE_NAMES if k == "settle_time_per_param_s" else [str(i) for i in range(v.shape[1])]
            for i in range(v.shape[1]):
                cols[f"{k}_{sub[i]}"] = v[:, i]
    return cols


def table(res: dict) -> dict[str, np.ndarray]:
    """Column name -> per-draw array: draw, status, flags, the metrics, the drawn parameters."""
    flags = res["m.flags"].astype(np.int64)
    cols = {"draw": res["index"], "status": np.array([status_name(f) for f in flags]), "flags": flags}
    cols.update(_columns(res, SUMMARY_METRICS + TABLE_EXTRA))
    for k in sorted(x for x in res if x.startswith("p.")):
        v = res[k]
        name = k[2:]
        if v.ndim == 1:
            cols[name] = v
        else:
            flat = v.reshape(len(v), -1)
            for i in range(flat.shape[1]):
                cols[f"{name}_{i}"] = flat[:, i]
    return cols


def _fmt(x) -> str:
    if isinstance(x, (str, np.str_)):
        return str(x)
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return repr(float(x))  # round-trips exactly; nan reads back as NaN in pandas


def write_csv(path: Path, cols: dict) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for row in zip(*cols.values()):
        w.writerow([_fmt(x) for x in row])
    write_atomic(path, lambda fh: fh.write(buf.getvalue().encode()))


def summarize(res: dict) -> dict:
    """Per metric mean/p5/p50/p95/p99 over the draws that stayed finite (a non-finite draw is
    frozen at its last finite state, so its errors mean nothing), and the failure probabilities."""
    flags = res["m.flags"].astype(np.int64)
    finite = (flags & NON_FINITE) == 0
    cols = _columns(res, SUMMARY_METRICS)
    status = [status_name(f) for f in flags]
    return {"failure": statistics.failure_summary(flags),
            "metrics": {k: statistics.metric_summary(v[finite]) for k, v in cols.items()},
            "status_counts": {name: status.count(name)
                              for name in ("ok",) + tuple(n for _, n in STATUS_KINDS)}}


def envelopes(res: dict, dt: float) -> dict[str, np.ndarray]:
    """Median and 5-95 % envelope over the finite draws at each sample time."""
    finite = (res["m.flags"].astype(np.int64) & NON_FINITE) == 0
    n_t = res["s.xi_m"].shape[1]
    out = {"t_s": np.arange(n_t) * dt}
    for key, _, _ in SERIES:
        v = res[f"s.{key}"][finite]
        for q in (5, 50, 95):
            out[f"{key}_p{q}"] = (np.nanpercentile(v, q, axis=0) if len(v) else np.full(n_t, np.nan))
    return out


def finish(out: Path, sw, p, devices: int, process_count: int, wall_s: float, computed: int, compute_s: float,
           figures: bool = True, progress: bool = True) -> dict:
    n = sw.settings["draws"]
    t0 = time.perf_counter()
    res = load_results(out, n)
    write_csv(out / "draws.csv", table(res))
    env = envelopes(res, sw.settings["series_dt"])
    write_csv(out / "envelopes.csv", env)
    summary = summarize(res)
    cfg = sw.cfg
    summary = {
        "draws": n, "seed": sw.settings["seed"], "plant": cfg["plant"]["kind"],
        "dtype": cfg["integrator"]["dtype"], "horizon_s": cfg["integrator"]["duration"],
        "dt_s": cfg["integrator"]["dt"], "steady_start_s": cfg["metrics"]["steady_start"],
        "uncertainty": sw.model.to_dict(), **summary,
        "metric_draws": "the draws that stayed finite (status other than non_finite)",
        "run": {"block": p.block, "devices_per_process": devices, "processes": process_count,
                "draws_computed_now": computed, "compute_s": round(compute_s, 3),
                "draws_per_s": round(computed / compute_s, 3) if computed and compute_s > 0 else None,
                "wall_s": None, "machine": platform.processor() or platform.machine()},
    }
    if figures:
        from . import sweep_figures
        sweep_figures.write_all(out, res, env, summary, sw.model.names)
    summary["run"]["wall_s"] = round(wall_s + time.perf_counter() - t0, 3)
    write_atomic(out / "summary.json", lambda fh: fh.write(json.dumps(summary, indent=1).encode()))
    if progress:
        print(headline(summary, out))
    return summary


def headline(summary: dict, out) -> str:
    f = summary["failure"]["any"]
    lines = [f"wrote {out}/draws.csv, summary.json, envelopes.csv and figures "
             f"({summary['draws']} draws, {summary['run']['wall_s']:.1f} s)",
             f"failure probability {f['probability']:.4f} (95 % CI {f['ci95'][0]:.4f}-{f['ci95'][1]:.4f}, "
             f"{f['count']} of {summary['failure']['draws']})"]
    for k in HEADLINE:
        m = summary["metrics"].get(k)
        if m and m["p95"] is not None:
            lines.append(f"  {k}: p50 {m['p50']:.4g}  p95 {m['p95']:.4g}  p99 {m['p99']:.4g}")
    return "\n".join(lines)
