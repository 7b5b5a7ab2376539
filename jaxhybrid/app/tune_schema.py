"""The ``[tune]`` and ``[tune.cost]`` tables: their schemas and the per-file check, shared by
``jaxhybrid tune`` and ``jaxhybrid sweep`` (which checks a tuning file's [tune] too, so that a
typo there is never silently ignored)."""
from __future__ import annotations

import copy

from ..errors import ConfigError
from ..tune import objective
from ..tune.optimizer import METHODS, OPTIMIZERS, SCHEDULES
from . import config as config_mod
from .config import Field

TUNE_SCHEMA = {
    "per_axis": Field(True, "tune each entry of a diagonal gain (K_p, K_o, Gamma_p, K_d, Lambda_d), or one "
                      "factor per gain", kind="bool"),
    "max_ratio": Field(10.0, "a tuned gain stays within [g0 / max_ratio, g0 * max_ratio] of its start (and "
                       "inside the [gains] range)", 1.0, 1e6, lo_open=True),
    "iterations": Field(30, "optimiser steps", 1, 10**6, kind="int"),
    "batch": Field(32, "training draws per iteration", 1, 65536, kind="int"),
    "resample": Field(False, "draw a fresh training batch every iteration (draws it*batch ...), or keep "
                      "draws 0..batch-1", kind="bool"),
    "seed": Field(0, "seed of the training draws", 0, 2**31 - 1, kind="int"),
    "heldout_seed": Field(1, "seed of the held-out draws (must differ from tune.seed)", 0, 2**31 - 1, kind="int"),
    "heldout_draws": Field(1024, "held-out draws of the before/after evaluation (0: skip it)", 0, 10**7, kind="int"),
    "heldout_method": Field("mc", "the held-out evaluation's failure probability of the tuned gains: mc, the "
                            "before/after sweeps' counts alone; subset or ce, also a rare-event study of the tuned "
                            "gains with the config's [rare] settings (heldout/rare/, docs/rare.md)",
                            choices=("mc", "subset", "ce"), kind="str"),
    "aggregate": Field("cvar", "what is minimised over the batch: the mean of J or its CVaR_alpha",
                       choices=objective.AGGREGATES),
    "cvar_alpha": Field(0.9, "alpha of CVaR_alpha (the mean of the worst 1 - alpha of the draws); also the "
                        "evaluation's CVaR", 0.0, 1.0, hi_open=True),
    "method": Field("gradient", "gradient: optax on the gradient of the aggregate; cmaes: CMA-ES (the cma "
                    "package) on the aggregate alone, popsize forward batches per iteration", choices=METHODS),
    "popsize": Field(0, "cmaes: candidates per iteration (0: 4 + floor(3 ln P), P the tuned entries)", 0, 10**4,
                     kind="int"),
    "population_block": Field(0, "cmaes: candidates per vmapped call (candidates x batch draws in one program, "
                              "on one device or one cluster task); 0: the population split evenly over this "
                              "process's devices (over the cluster's CPUs with --executor ray). The numbers "
                              "depend on it at round-off: give it to reproduce a run on another machine",
                              0, 10**4, kind="int"),
    "sigma0": Field(0.1, "cmaes: initial step size in log-gain (0.1: ~10 % per gain)", 0.0, 10.0, lo_open=True),
    "optimizer": Field("adam", "optax optimiser", choices=OPTIMIZERS),
    "learning_rate": Field(0.05, "peak step size in log-gain (0.05: ~5 % per step)", 0.0, 10.0, lo_open=True),
    "momentum": Field(0.0, "momentum of sgd", 0.0, 1.0, hi_open=True),
    "schedule": Field("constant", "learning-rate schedule over the iterations", choices=SCHEDULES),
    "final_lr_factor": Field(0.1, "cosine / exponential / warmup_cosine: final rate = factor x learning_rate",
                             0.0, 1.0),
    "warmup_iterations": Field(0, "warmup_cosine: linear warm-up iterations", 0, 10**6, kind="int"),
    "clip_norm": Field(1.0, "clip the aggregate gradient to this global norm (0: no clipping)", 0.0, 1e12),
    "checkpoint_every": Field(5, "write DIR/checkpoint.npz every this many iterations", 1, 10**6, kind="int"),
    "segment_records": Field(1, "gradient memory: 1 checkpoints every record period of the scan; k > 1 also "
                             "groups k periods per segment (less memory, one more recompute); 0 no "
                             "checkpoint of the periods (every step's input kept)", 0, 10**6, kind="int"),
    "gradient_memory_gb": Field(2.0, "memory a gradient call may keep for its backward pass: when every step's "
                                "kept input of its draws fits, the record periods are not checkpointed (and "
                                "the kinematic scheme's RK4 step, which has its own adjoint, is not "
                                "recomputed); else segment_records applies (0: always checkpoint)", 0.0, 1e6),
    "adversarial_rounds": Field(0, "adversarial rounds after the first training: each runs falsify (the [falsify] "
                                "table) with the gains so far on the training distribution, adds its "
                                "adversarial_points worst points to every training batch, and trains iterations "
                                "more from those gains (docs/tuning.md, Adversarial rounds)", 0, 100, kind="int"),
    "adversarial_points": Field(4, "the worst points each adversarial round adds (the lowest margins falsify "
                                "found; at most falsify.starts)", 1, 10**4, kind="int"),
    "select": Field("best", "the gains written: the iterate with the lowest training loss (of the last "
                    "adversarial round's iterations), or the last",
                    choices=("best", "last")),
}

COST_SCHEMA = {
    "xi": Field(1e6, "weight of int |xi|^2 [1/m^2] (1e6: 1 mm weighs as 1 N)", 0.0, None),
    "force": Field(1.0, "weight of int (f_n - f_d)^2 [1/N^2]", 0.0, None),
    "eqv": Field(1e4, "weight of int |e_qv|^2 (1e4: 0.01, ~1.1 deg of attitude error, weighs as 1 N; the "
                 "attitude transient at the contact switch, |e_qv| ~ 0.07, dominates this term)", 0.0, None),
    "effort": Field(0.1, "weight of int |u|^2 [s^2/rad^2]", 0.0, None),
    "separation": Field(1e8, "weight of int max(0, -d)^2 after contact [1/m^2] (1e8: a 1-mm separation weighs "
                        "as f_d = 10 N at k_s = 1e4 N/m)", 0.0, None),
    "singular": Field(1.0, "weight of int max(0, 1 - sigma_min(J_hat) / metrics.sigma_margin)^2", 0.0, None),
}


def check_tables(where: str, t) -> tuple[dict, dict]:
    """One file's [tune] and [tune.cost] tables, each setting checked (an error names the file):
    (the [tune] entries, the [tune.cost] entries)."""
    t = copy.deepcopy(t) if t is not None else {}
    if not isinstance(t, dict):
        raise ConfigError(f"{where}[tune] must be a table, got tune = {config_mod.echo(t)}", field="tune")
    c = t.pop("cost", {})  # not `or {}`: cost = 0 or false is an error, not an empty table
    if not isinstance(c, dict):
        raise ConfigError(f"{where}[tune.cost] must be a table, got tune.cost = {config_mod.echo(c)}",
                          field="tune.cost")
    config_mod.check_table(where, "tune", {k: v for k, v in t.items() if k != "gains"}, TUNE_SCHEMA)
    config_mod.check_table(where, "tune.cost", c, COST_SCHEMA)
    return t, c
