"""A finished sweep's results as tables and statistics (numpy only): one row per draw, the
summary (quantiles per metric, failure probabilities) and the error envelopes over time."""
from __future__ import annotations

import numpy as np

from ..loop.metrics import MARGIN_KINDS, NON_FINITE, STATUS_KINDS, status_name
from . import statistics

# The failure margins (loop.metrics.failure_margins): negative exactly when the draw failed that way.
MARGIN_COLUMNS = tuple(f"margin_{k}" for k in MARGIN_KINDS)
# Scalar metrics of the summary (SPEC §6), in table order; vectors get one column per component.
SUMMARY_METRICS = ("peak_xi_m", "rms_xi_m", "peak_force_err_N", "rms_force_err_N", "peak_eqv", "rms_eqv",
                   "t_contact_s", "settle_time_s", "k_hat_s_rel_err", "a_hat_rel_err", "min_sigma_jhat",
                   "lost_contact_s", "peak_sigma", "rms_sigma", "peak_tau_Nm", "saturated_s", "steady_window_s")
TABLE_EXTRA = ("settle_time_per_param_s", "a_hat_final", "k_hat_s_final", "cost_xi2", "cost_force_err2",
               "cost_eqv2", "cost_effort2", "cost_separation2", "cost_singular", "peak_separation_m") + MARGIN_COLUMNS


def settle_names(n: int) -> list[str]:
    """Names of the per-parameter settle times: l1..l{n_k} (the kinematic parameters; the paper's
    link lengths) and k_s."""
    return [f"l{i + 1}" for i in range(n - 1)] + ["k_s"]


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
            sub = settle_names(v.shape[1]) if k == "settle_time_per_param_s" else [str(i) for i in range(v.shape[1])]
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


def finite_draws(res: dict) -> np.ndarray:
    """Per draw of the per-draw results ``res``: whether it stayed finite (no ``non_finite`` flag)."""
    return (np.asarray(res["m.flags"]).astype(np.int64) & NON_FINITE) == 0


def summarize(res: dict) -> dict:
    """Per metric mean/p5/p50/p95/p99 over the draws that stayed finite (a non-finite draw is
    held where its guard stopped it, so its errors mean nothing), and the failure probabilities."""
    flags = res["m.flags"].astype(np.int64)
    finite = finite_draws(res)
    cols = _columns(res, SUMMARY_METRICS)
    status = [status_name(f) for f in flags]
    return {"failure": statistics.failure_summary(flags),
            "metrics": {k: statistics.metric_summary(v[finite]) for k, v in cols.items()},
            "status_counts": {name: status.count(name)
                              for name in ("ok",) + tuple(n for _, n in STATUS_KINDS)}}


def envelopes(res: dict, dt: float) -> dict[str, np.ndarray]:
    """Median and 5-95 % envelope over the finite draws at each sample time."""
    finite = finite_draws(res)
    n_t = res["s.xi_m"].shape[1]
    out = {"t_s": np.arange(n_t) * dt}
    for key, _, _ in SERIES:
        v = res[f"s.{key}"][finite]
        for q in (5, 50, 95):
            out[f"{key}_p{q}"] = (np.nanpercentile(v, q, axis=0) if len(v) else np.full(n_t, np.nan))
    return out
