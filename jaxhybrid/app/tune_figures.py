"""Tuning figure: the training loss and the gains over the iterations (``DIR/loss.png``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import plt, save, styled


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
    return Path(save(fig, out, "loss.png"))
