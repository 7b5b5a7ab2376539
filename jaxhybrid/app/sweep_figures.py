"""Sweep figures: error envelopes over time, metric histograms, metric-vs-parameter sensitivity."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import plt, save, styled
from ..sweep.results import HEADLINE, SERIES, finite_draws

LABELS = {"peak_xi_m": ("peak |xi| [mm]", 1e3), "rms_xi_m": ("rms |xi| [mm]", 1e3),
          "peak_force_err_N": ("peak |f_n - f_d| [N]", 1.0), "rms_force_err_N": ("rms |f_n - f_d| [N]", 1.0),
          "peak_eqv": ("peak |e_qv| [-]", 1.0), "rms_eqv": ("rms |e_qv| [-]", 1.0),
          "t_contact_s": ("contact time [s]", 1.0), "settle_time_s": ("settle time [s]", 1.0)}


def _saved(fig, out: Path | None, name: str):
    """The figure written as ``out/name`` (its Path), or kept open and returned (``out=None``)."""
    kept = save(fig, out, name)
    return kept if out is None else Path(kept)


@styled
def envelopes_figure(env: dict, steady_start: float | None = None, draws: int | None = None,
                     finite: int | None = None):
    """The envelopes figure: per error series, the median and the 5-95 % band over the finite
    draws against time (log scale), the steady window's start marked; titled with the draw
    counts (``finite`` of ``draws``)."""
    fig, axes = plt.subplots(3, 1, figsize=(6.5, 6.0), sharex=True)
    t = env["t_s"]
    for ax, (key, label, scale) in zip(axes, SERIES):
        ax.fill_between(t, env[f"{key}_p5"] * scale, env[f"{key}_p95"] * scale, alpha=0.3, lw=0,
                        label="5-95 % of the draws")
        ax.plot(t, env[f"{key}_p50"] * scale, label="median")
        ax.set_ylabel(label if "[" in label else f"{label} [-]")
        ax.set_yscale("log")
        if steady_start is not None:
            ax.axvline(steady_start, color="0.5", lw=0.8, ls=":", label="steady window starts")
    axes[0].legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    counts = "" if draws is None else (f", {draws} draws" if finite in (None, draws) else
                                       f", the {finite} finite of {draws} draws")
    fig.suptitle(f"Tracking errors over time{counts}", fontsize="medium")
    return fig


@styled
def fig_envelopes(out: Path, env: dict, steady_start: float | None = None, draws: int | None = None,
                  finite: int | None = None) -> Path:
    return _saved(envelopes_figure(env, steady_start, draws, finite), out, "envelopes.png")


@styled
def fig_histograms(out: Path, res: dict, ok: np.ndarray) -> Path:
    names = [k for k in LABELS if f"m.{k}" in res]
    cols = 4
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.3 * cols, 1.9 * rows), squeeze=False)
    for ax, k in zip(axes.ravel(), names):
        label, scale = LABELS[k]
        v = res[f"m.{k}"][ok] * scale
        v = v[np.isfinite(v)]
        if v.size:
            ax.hist(v, bins=40)
        ax.set_xlabel(label)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    for row in axes:
        row[0].set_ylabel("draws")
    n_ok = int(np.count_nonzero(ok))
    fig.suptitle(f"Metrics of the {n_ok} finite draws" + (f" of {len(ok)}" if n_ok != len(ok) else ""),
                 fontsize="medium")
    fig.tight_layout()
    return _saved(fig, out, "histograms.png")


def _param_columns(res: dict, names) -> list[tuple[str, np.ndarray]]:
    out = []
    for name in names:
        v = res[f"p.{name}"]
        flat = v.reshape(len(v), -1)
        for i in range(flat.shape[1]):
            out.append((name if flat.shape[1] == 1 else f"{name}[{i}]", flat[:, i]))
    return out


UNITS = {"delay": "control periods", "period": "s", "velocity_lag": "s", "force_filter_tau": "s", "force_bias": "N",
         "joint_damping": "N m s/rad", "joint_friction": "N m"}

# The units of the drawable settings a sensitivity axis shows (drawn relative or absolute: the value as run).
DRAWN_UNITS = {"links": "m", "stiffness": "N/m", "masses": "kg", "friction": "-", "links_hat_scale": "-",
               "masses_hat_scale": "-", "stiffness_hat_scale": "-", "gap": "m", "nominal_gap": "m", "radius": "m",
               "nominal_radius": "m", "axis_tilt_deg": "deg", "nominal_axis_tilt_deg": "deg", "axis_offset": "m",
               "f_d": "N", "force_noise_std": "N", "force_filter_tau": "s", "friction_v_eps": "m/s",
               "task_radius": "m", "task_omega": "rad/s", "joint_friction_speed": "rad/s",
               **UNITS}


@styled
def sensitivity_figure(res: dict, names, flags: np.ndarray):
    """The sensitivity figure (None without a drawn parameter): each headline peak against each
    drawn parameter, one dot per draw, the draws with a status flag in red; titled with the
    counts."""
    params = _param_columns(res, names)
    if not params:
        return None
    fail = flags != 0
    fig, axes = plt.subplots(len(HEADLINE), len(params), figsize=(2.2 * len(params), 1.9 * len(HEADLINE) + 0.4),
                             squeeze=False, sharex="col", sharey="row")
    for r, k in enumerate(HEADLINE):
        label, scale = LABELS[k]
        y = res[f"m.{k}"] * scale
        for c, (pname, x) in enumerate(params):
            ax = axes[r, c]
            ax.scatter(x[~fail], y[~fail], s=2, alpha=0.4, lw=0, label="ok")
            if fail.any():
                ax.scatter(x[fail], y[fail], s=4, color="C3", lw=0, label="a status flag")
            if c == 0:
                ax.set_ylabel(label)
            if r == len(HEADLINE) - 1:
                unit = DRAWN_UNITS.get(pname.split("[")[0])
                ax.set_xlabel(f"{pname} [{unit}]" if unit else pname)
    axes[0, 0].legend(loc="best", markerscale=3, fontsize="small")
    fig.suptitle(f"Peak errors against the drawn parameters: {len(flags)} draws, {int(fail.sum())} with a "
                 f"status flag", fontsize="medium")
    fig.tight_layout()
    return fig


@styled
def fig_sensitivity(out: Path, res: dict, names, flags: np.ndarray) -> Path | None:
    fig = sensitivity_figure(res, names, flags)
    return None if fig is None else _saved(fig, out, "sensitivity.png")



@styled
def fig_margin(out: Path, margin: dict) -> Path:
    """margin.png: the failure probability against the grid setting, with its 95 % Wilson
    interval (band) and one-sided 95 % Clopper–Pearson upper bound (dashed)."""
    name = next(iter(margin))
    x = np.asarray(margin[name], float)
    col = lambda k: np.asarray([np.nan if v is None else v for v in margin[k]], float)
    fig, ax = plt.subplots(figsize=(5.0, 3.2))
    ax.fill_between(x, col("ci95_low"), col("ci95_high"), alpha=0.3, lw=0, label="95 % interval (Wilson)")
    ax.plot(x, col("probability"), "o-", label="failure probability")
    ax.plot(x, col("upper95"), "--", color="C3", lw=1, label="95 % upper bound (Clopper-Pearson)")
    base = name.rsplit("_", 1)[0] if name not in UNITS else name
    unit = "x nominal" if name.endswith("_relative") else UNITS.get(base, "-")  # sweep_report.margin_table's names
    ax.set_xlabel(f"{name} [{unit}]")
    ax.set_ylabel("P(failure)")
    ax.set_ylim(-0.02, 1.02)
    n = margin["draws"]
    ax.set_title(f"{min(n)}-{max(n)} draws per value" if min(n) != max(n) else f"{n[0]} draws per value",
                 fontsize="small")
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    return _saved(fig, out, "margin.png")


def write_all(out: Path, res: dict, env: dict, summary: dict, names) -> list[Path]:
    flags = res["m.flags"].astype(np.int64)
    finite = finite_draws(res)
    paths = [fig_envelopes(out, env, summary.get("steady_start_s"), len(flags), int(np.count_nonzero(finite))),
             fig_histograms(out, res, finite),
             fig_sensitivity(out, res, names, flags)]
    if "margin" in summary:
        paths.append(fig_margin(out, summary["margin"]))
    return [p for p in paths if p is not None]


def levels_figure(path: Path, est, method: str, margin: str) -> Path:
    """levels.png of a rare-event study: per level (subset) or iteration (ce) the margin quantiles
    of its samples (median, 25-75 % and 5-95 % bands) and its threshold, with the running estimate
    of the failure probability (subset: the product of the levels' probabilities; ce: each
    iteration's importance-sampling estimate) on a log axis beside it."""
    lv = est.levels
    k = np.arange(len(lv))
    q = np.array([[np.nan if not np.isfinite(v) else v for v in x.quantiles] for x in lv], float)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(8.0, 3.2))
    ax.fill_between(k, q[:, 0], q[:, 4], alpha=0.2, lw=0, color="C0", label="5-95 %")
    ax.fill_between(k, q[:, 1], q[:, 3], alpha=0.35, lw=0, color="C0", label="25-75 %")
    ax.plot(k, q[:, 2], "o-", color="C0", label="median")
    ax.plot(k, [x.threshold for x in lv], "s--", color="C3", ms=4, label="threshold")
    ax.axhline(0.0, color="k", lw=0.8)
    stage = "level" if method == "subset" else "iteration"
    ax.set_xlabel(stage)
    ax.set_ylabel(f"margin_{margin}")
    ax.legend(fontsize="small", loc="best")
    p = np.cumprod([x.probability for x in lv]) if method == "subset" else np.array([x.probability for x in lv])
    bx.semilogy(k, np.where(p > 0, p, np.nan), "o-", color="C2")
    bx.set_xlabel(stage)
    bx.set_ylabel("P(failure) estimate" if method == "ce" else "P(margin < threshold)")
    lo, hi = est.interval
    if est.probability > 0:
        bx.axhspan(lo, hi, color="C2", alpha=0.15, lw=0)
    bx.set_title(f"{est.probability:.3g} ({100 * est.confidence:g} % interval {lo:.2g}-{hi:.2g}), "
                 f"{est.simulations} simulations", fontsize="small")
    fig.tight_layout()
    return Path(save(fig, path.parent, path.name))


def falsify_figure(path: Path, history: list[dict], margin: str) -> Path:
    """falsify.png: each start's margin at every evaluation of its path (thin) and the best so far
    (thick), over the steps of the screen (0), the projected gradient and the CMA-ES fallback
    (shaded), with the failure line at 0."""
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    starts = sorted({r["start"] for r in history})
    cma_from = None
    for k in starts:
        rows = [r for r in history if r["start"] == k]
        x = np.arange(len(rows))
        clean = lambda v: np.array([np.nan if not np.isfinite(r[v]) else r[v] for r in rows], float)
        ax.plot(x, clean("margin"), lw=0.7, alpha=0.5, color=f"C{k % 10}")
        ax.plot(x, clean("best"), lw=1.8, color=f"C{k % 10}", label=f"start {k}")
        first_cma = next((i for i, r in enumerate(rows) if r["stage"] == "cma"), None)
        if first_cma is not None:
            cma_from = first_cma if cma_from is None else min(cma_from, first_cma)
    if cma_from is not None:
        ax.axvspan(cma_from - 0.5, ax.get_xlim()[1], color="0.9", lw=0, zorder=0, label="CMA-ES")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("evaluation (0: the screen's draw, then gradient steps)")
    ax.set_ylabel(f"margin_{margin}")
    ax.legend(fontsize="small", loc="best", ncol=2)
    fig.tight_layout()
    return Path(save(fig, path.parent, path.name))
