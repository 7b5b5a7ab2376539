"""Tuning figures: the training loss and the gains over the iterations (``DIR/loss.png``), and the
held-out draws before and after tuning (``DIR/heldout_before_after.png``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from matplotlib.ticker import MaxNLocator

from .figures import plt, styled
from .sweep_figures import _saved
from ..sweep.results import SERIES


@styled
def loss_curve(out: Path, history: list, labels: list[str]) -> Path:
    it = np.array([r["iteration"] for r in history])
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(6.5, 5.5), sharex=True)
    ax.plot(it, [r["loss"] for r in history], marker="o", ms=3, label="aggregate (minimised)")
    ax.plot(it, [r["mean_J"] for r in history], ls="--", label="mean J")
    skipped = [i for i, r in zip(it, history) if r["skipped"]]
    if skipped:
        ax.plot(skipped, [history[i - 1]["loss"] for i in skipped], "rx", label="skipped step")
    ax.set_ylabel("training J")
    ax.set_yscale("log")
    ax.legend(loc="upper right")
    for i, lab in enumerate(labels):
        g = np.array([r[lab] for r in history], float)
        bx.plot(it, g / g[0], color=plt.cm.tab20(i % 20), label=lab)
    bx.set_ylabel("gain / initial gain")
    bx.set_yscale("log")
    bx.set_xlabel("iteration")
    bx.legend(loc="best", fontsize=7, ncol=2)
    return _saved(fig, out, "loss.png")


@styled
def heldout_before_after(out: Path, env: dict, failures: dict, draws: int, steady_start: float | None = None) -> Path:
    """``DIR/heldout_before_after.png``: the held-out sweeps' error envelopes (median and 5-95 %,
    the columns of envelopes.csv) before and after tuning, overlaid, and the failures per kind.
    ``env``: {"before"/"after": envelope columns} (either may be missing); ``failures``:
    {"before"/"after": {kind: count}}."""
    rows = len(SERIES) if env else 0
    fig, axes = plt.subplots(rows + 1, 1, figsize=(6.5, 1.9 * rows + 2.4), squeeze=False,
                             gridspec_kw={"height_ratios": [1.0] * rows + [1.1]})
    axes = axes[:, 0]
    styles = {"before": ("C0", "initial gains"), "after": ("C1", "tuned gains")}
    for ax, (key, label, scale) in zip(axes[:rows], SERIES):
        if ax is not axes[0]:
            ax.sharex(axes[0])
        for name, e in env.items():
            color, text = styles[name]
            ax.fill_between(e["t_s"], e[f"{key}_p5"] * scale, e[f"{key}_p95"] * scale, color=color, alpha=0.2,
                            lw=0, label=f"{text}: 5-95 %")
            ax.plot(e["t_s"], e[f"{key}_p50"] * scale, color=color, label=f"{text}: median")
        ax.set_ylabel(label)
        ax.set_yscale("log")
        if steady_start is not None:
            ax.axvline(steady_start, color="0.5", lw=0.8, ls=":")
    if rows:
        axes[0].legend(loc="upper right", fontsize=6.5, ncol=2)
        axes[rows - 1].set_xlabel("t [s]")
        for ax in axes[:rows - 1]:
            ax.tick_params(labelbottom=False)
        axes[0].set_title(f"held-out draws ({draws}): error envelopes")
    bx = axes[-1]
    kinds = list(dict.fromkeys(k for f in failures.values() for k in f))
    x = np.arange(len(kinds))
    for i, name in enumerate(("before", "after")):
        if name not in failures:
            continue
        color, text = styles[name]
        counts = [failures[name].get(k, 0) for k in kinds]
        bars = bx.bar(x + (i - 0.5) * 0.38, counts, 0.38, color=color, label=text)
        bx.bar_label(bars, fontsize=7)
    bx.set_xticks(x, [k.replace("_", " ") for k in kinds])
    bx.set_ylabel(f"failed draws (of {draws})")
    bx.set_ylim(0, max([1] + [v for f in failures.values() for v in f.values()]) * 1.2)
    bx.yaxis.set_major_locator(MaxNLocator(integer=True))
    bx.legend(loc="upper right")
    fig.tight_layout()
    return _saved(fig, out, "heldout_before_after.png")
