"""``jaxhybrid tune``: gradient-based gain tuning with optax over a distribution of uncertain
robots (issue 5).

Each iteration runs the closed loop on a training batch of draws from the config's
[uncertainty] model (the sweep's draws, seed ``tune.seed``), takes the per-draw gradients of J
through the whole rollout (jaxhybrid.objective), aggregates them (mean or CVaR_alpha), and
applies one optax step to the log-gains (jaxhybrid.gain_space). A checkpoint every
``checkpoint_every`` iterations holds the gains, the optimiser state and the history, so an
interrupted run resumes where the checkpoint left it and follows the same trajectory. At the
end the chosen gains go to ``DIR/gains.toml`` (a [gains] table that ``reproduce`` and
``sweep`` take with ``--gains``) and both the initial and the tuned gains are evaluated on
held-out draws (seed ``tune.heldout_seed``) with the sweep.
"""
from __future__ import annotations

import copy
import csv
import dataclasses
import hashlib
import io
import json
import resource
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import config as config_mod
from . import devices, gain_space, objective, sweep
from .config import ConfigError, Field
from .metrics import cost_integrals

OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "adabelief")
SCHEDULES = ("constant", "cosine", "exponential", "warmup_cosine")
DEFAULT_GAINS = ("K_p", "K_o", "Gamma_p", "gamma_f", "Lambda")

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
    "aggregate": Field("cvar", "what is minimised over the batch: the mean of J or its CVaR_alpha",
                       choices=objective.AGGREGATES),
    "cvar_alpha": Field(0.9, "alpha of CVaR_alpha (the mean of the worst 1 - alpha of the draws); also the "
                        "evaluation's CVaR", 0.0, 1.0, hi_open=True),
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
                             "checkpointing (every step's residuals kept)", 0, 10**6, kind="int"),
    "select": Field("best", "the gains written: the iterate with the lowest training loss, or the last",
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


class Tune(NamedTuple):
    sweep: sweep.Sweep     # the experiment, the uncertainty model and the [sweep] settings (held-out runs)
    settings: dict         # the resolved [tune] table
    weights: dict          # the resolved [tune.cost] table
    space: gain_space.GainSpace
    overrides: tuple       # what was resolved (re-resolved with the tuned gains for the evaluation)


def resolve(*overrides) -> Tune:
    """Defaults, then each override (a dict or a TOML path with experiment sections, [sweep],
    [uncertainty], [tune] and [tune.cost]); every field checked before anything compiles."""
    tune_tab, cost_tab, rest, where = {}, {}, [], ""
    for ov in overrides:
        if ov is None:
            continue
        where = f"{ov}: " if isinstance(ov, (str, Path)) else ""
        d = config_mod.load_toml(ov) if isinstance(ov, (str, Path)) else copy.deepcopy(ov)
        t = d.pop("tune", None) or {}
        if not isinstance(t, dict):
            raise ConfigError(f"{where}[tune] must be a table")
        c = t.pop("cost", None) or {}
        if not isinstance(c, dict):
            raise ConfigError(f"{where}[tune.cost] must be a table")
        tune_tab.update(t)
        cost_tab.update(c)
        rest.append(d)
    names = tune_tab.pop("gains", list(DEFAULT_GAINS))
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
        raise ConfigError(f"tune.gains = {names!r}: must be a list of gain names; allowed: "
                          f"{', '.join(gain_space.TUNABLE)}")
    settings = config_mod.check_table(where, "tune", tune_tab, TUNE_SCHEMA)
    weights = config_mod.check_table(where, "tune.cost", cost_tab, COST_SCHEMA)
    sw = sweep.resolve(*rest)
    space = gain_space.GainSpace(tuple(names), settings["per_axis"])
    gain_space.check(space, sw.cfg)
    if settings["heldout_seed"] == settings["seed"]:
        raise ConfigError(f"tune.heldout_seed = {settings['heldout_seed']}: must differ from tune.seed "
                          f"(held-out draws are other draws)")
    if settings["warmup_iterations"] >= settings["iterations"] and settings["schedule"] == "warmup_cosine":
        raise ConfigError(f"tune.warmup_iterations = {settings['warmup_iterations']}: must be < tune.iterations "
                          f"= {settings['iterations']}")
    gain_space.bounds(space, sw.cfg, settings["max_ratio"])
    return Tune(sw, settings, weights, space, tuple(o for o in overrides if o is not None))


def training_sweep(tn: Tune, draws: int) -> sweep.Sweep:
    return tn.sweep._replace(settings={**tn.sweep.settings, "seed": tn.settings["seed"], "draws": draws})


def batch_indices(tn: Tune, iteration: int) -> np.ndarray:
    b = tn.settings["batch"]
    start = iteration * b if tn.settings["resample"] else 0
    return np.arange(start, start + b)


def make_optimizer(s: dict):
    import optax
    n, lr = s["iterations"], s["learning_rate"]
    if s["schedule"] == "constant":
        sched = optax.constant_schedule(lr)
    elif s["schedule"] == "cosine":
        sched = optax.cosine_decay_schedule(lr, n, alpha=s["final_lr_factor"])
    elif s["schedule"] == "exponential":
        sched = optax.exponential_decay(lr, transition_steps=n, decay_rate=max(s["final_lr_factor"], 1e-12))
    else:
        sched = optax.warmup_cosine_decay_schedule(0.0, lr, s["warmup_iterations"], n,
                                                   end_value=lr * s["final_lr_factor"])
    opt = {"adam": lambda: optax.adam(sched), "adamw": lambda: optax.adamw(sched),
           "sgd": lambda: optax.sgd(sched, momentum=s["momentum"] or None),
           "rmsprop": lambda: optax.rmsprop(sched), "adabelief": lambda: optax.adabelief(sched)}[s["optimizer"]]()
    parts = [optax.clip_by_global_norm(s["clip_norm"])] if s["clip_norm"] > 0 else []
    return optax.chain(*parts, opt), sched


def cost_weights(tn: Tune, dtype) -> objective.CostWeights:
    return objective.CostWeights(**{k: jnp.asarray(v, dtype) for k, v in tn.weights.items()})


# ----------------------------------------------------------------------------- run folder

def snapshot(tn: Tune) -> str:
    text = sweep.snapshot(tn.sweep)
    tab = {"gains": list(tn.space.names), **tn.settings}
    text += "[tune]\n" + "".join(f"{k} = {sweep._toml(v)}\n" for k, v in tab.items()) + "\n"
    text += "[tune.cost]\n" + "".join(f"{k} = {sweep._toml(v)}\n" for k, v in tn.weights.items()) + "\n"
    return text


def fingerprint(tn: Tune) -> str:
    neutral = ("checkpoint_every", "heldout_draws", "heldout_seed")
    s = {k: v for k, v in tn.settings.items() if k not in neutral}
    text = json.dumps([tn.sweep.cfg, tn.sweep.model.to_dict(), s, tn.weights, tn.space.names], sort_keys=True,
                      default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class Checkpoint(NamedTuple):
    iteration: int     # iterations done
    theta: dict
    opt_state: object
    history: list      # one dict per iteration done


def save_checkpoint(path: Path, ck: Checkpoint, fp: str) -> None:
    leaves = jax.tree_util.tree_leaves(ck.opt_state)
    arrays = {f"theta.{k}": np.asarray(v) for k, v in ck.theta.items()}
    arrays.update({f"opt.{i:04d}": np.asarray(x) for i, x in enumerate(leaves)})
    arrays["meta"] = np.frombuffer(json.dumps({"iteration": ck.iteration, "fingerprint": fp,
                                               "history": ck.history}).encode(), np.uint8)
    sweep.write_atomic(path, lambda fh: np.savez(fh, **arrays))


def load_checkpoint(path: Path, fp: str, theta0: dict, opt_state0) -> Checkpoint | None:
    if not path.exists():
        return None
    with np.load(path) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        if meta["fingerprint"] != fp:
            raise ConfigError(f"{path}: a checkpoint of another tuning configuration (fingerprint "
                              f"{meta['fingerprint']}, this one {fp}); use another --out")
        theta = {k: jnp.asarray(z[f"theta.{k}"], v.dtype) for k, v in theta0.items()}
        leaves, treedef = jax.tree_util.tree_flatten(opt_state0)
        restored = [jnp.asarray(z[f"opt.{i:04d}"], getattr(x, "dtype", None)) for i, x in enumerate(leaves)]
    return Checkpoint(meta["iteration"], theta, jax.tree_util.tree_unflatten(treedef, restored), meta["history"])


# ----------------------------------------------------------------------------- the loop

class Setup(NamedTuple):
    plan: sweep.Plan
    train: sweep.Sweep
    weights: objective.CostWeights
    lo: dict
    hi: dict


def setup(tn: Tune) -> Setup:
    s = tn.settings
    last = (s["iterations"] if s["resample"] else 1) * s["batch"]
    train = training_sweep(tn, last)
    sweep.check(train, np.arange(last))  # every training draw in range, before compiling
    p = sweep.plan(train)
    p = p._replace(config=dataclasses.replace(p.config, differentiable=True))
    lo, hi = gain_space.bounds(tn.space, tn.sweep.cfg, s["max_ratio"])
    lo = {k: jnp.asarray(v, p.dtype) for k, v in lo.items()}
    hi = {k: jnp.asarray(v, p.dtype) for k, v in hi.items()}
    return Setup(p, train, cost_weights(tn, p.dtype), lo, hi)


def batch_gradient(tn: Tune, st: Setup, theta: dict, indices) -> objective.BatchGradient:
    """J, flags and the aggregate's gradient (flat theta order) on the draws ``indices``."""
    p = st.plan
    nums, keys, _ = sweep.numbers_for(st.train, p, indices)
    (nums, keys), padded = devices.shard_batch((nums, keys), len(indices))
    J, flags, g = objective.batch_value_and_grad(p.config, tn.settings["segment_records"], tn.space, st.weights,
                                                 theta, p.params, p.basis, nums, keys)
    n = len(indices)
    G = np.concatenate([np.asarray(g[k], float).reshape(padded, -1)[:n] for k in tn.space.names], axis=1)
    return objective.combine(np.asarray(J)[:n], np.asarray(flags)[:n], G, tn.settings["aggregate"],
                             tn.settings["cvar_alpha"])


def unflatten(space: gain_space.GainSpace, flat: np.ndarray, like: dict) -> dict:
    out, at = {}, 0
    for k in space.names:
        n = int(np.prod(space.shape(k)))
        out[k] = jnp.asarray(np.reshape(flat[at:at + n], space.shape(k)), like[k].dtype)
        at += n
    return out


def step(opt, theta: dict, opt_state, grad: dict, lo: dict, hi: dict):
    """One optax step on the log-gains, then the box (a projection: the gains stay valid)."""
    import optax
    updates, opt_state = opt.update(grad, opt_state, theta)
    theta = optax.apply_updates(theta, updates)
    return {k: jnp.clip(v, lo[k], hi[k]) for k, v in theta.items()}, opt_state


def run(out_dir, tn: Tune, progress: bool = True, stop_after: int | None = None,
        evaluate: bool = True, figures: bool = True) -> dict | None:
    """Tune (or resume tuning) into ``out_dir``; returns the result dict, or None when stopped
    early by ``stop_after`` iterations (for tests: what an interruption leaves)."""
    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fp = fingerprint(tn)
    s = tn.settings
    st = setup(tn)
    sweep.write_atomic(out / "config.toml", lambda fh: fh.write(snapshot(tn).encode()))
    opt, sched = make_optimizer(s)
    theta = gain_space.initial(tn.space, st.plan.dtype)
    opt_state = opt.init(theta)
    ck = load_checkpoint(out / "checkpoint.npz", fp, theta, opt_state)
    history = []
    start = 0
    if ck is not None:
        start, theta, opt_state, history = ck.iteration, ck.theta, ck.opt_state, ck.history
        _log(progress, f"tune {out.name}: resuming at iteration {start} of {s['iterations']} from checkpoint.npz")
    else:
        _log(progress, f"tune {out.name}: {s['iterations']} iterations, {s['batch']} draws each, "
                       f"{s['aggregate']}" + (f" {s['cvar_alpha']}" if s["aggregate"] == "cvar" else "")
                       + f", {s['optimizer']}, gains {', '.join(tn.space.names)} (the first compiles: minutes)")
    labels = tn.space.labels()
    for it in range(start, s["iterations"]):
        t0 = time.perf_counter()
        bg = batch_gradient(tn, st, theta, batch_indices(tn, it))
        gnorm = float(np.linalg.norm(bg.grad))
        usable = np.isfinite(bg.loss) and np.all(np.isfinite(bg.grad)) and bg.dropped < len(bg.J)
        gains_now = gain_space.to_config(tn.space, theta, tn.sweep.cfg)
        row = {"iteration": it + 1, "loss": bg.loss, "mean_J": float(np.nanmean(np.where(np.isfinite(bg.J), bg.J, np.nan)))
               if np.any(np.isfinite(bg.J)) else float("nan"), "grad_norm": gnorm,
               "clipped": bool(s["clip_norm"] > 0 and gnorm > s["clip_norm"]), "skipped": not usable,
               "dropped_draws": bg.dropped, "failures": int(np.count_nonzero(bg.flags)),
               "learning_rate": float(sched(it)), "seconds": 0.0,
               **dict(zip(labels, gain_space.flatten(tn.space, gains_now).tolist()))}
        if usable:
            theta, opt_state = step(opt, theta, opt_state, unflatten(tn.space, bg.grad, theta), st.lo, st.hi)
        row["seconds"] = round(time.perf_counter() - t0, 3)
        history.append(row)
        _log(progress, _line(row, s["iterations"], labels))
        done = it + 1
        if done % s["checkpoint_every"] == 0 or done == s["iterations"]:
            save_checkpoint(out / "checkpoint.npz", Checkpoint(done, theta, opt_state, history), fp)
            write_history(out / "history.csv", history)
        if stop_after is not None and done >= stop_after and done < s["iterations"]:
            return None
    return finish(out, tn, st, theta, history, t_start, progress=progress, evaluate=evaluate, figures=figures)


def _log(enabled, text):
    if enabled:
        print(text, file=sys.stderr, flush=True)


def _line(row, n, labels) -> str:
    g = "  ".join(f"{k}={row[k]:.4g}" for k in labels)
    flags = "".join((" clipped" if row["clipped"] else "", " SKIPPED (non-finite)" if row["skipped"] else "",
                     f" dropped {row['dropped_draws']}" if row["dropped_draws"] else ""))
    return (f"[{row['iteration']}/{n}] loss {row['loss']:.5g}  mean J {row['mean_J']:.5g}  "
            f"|g| {row['grad_norm']:.3g}{flags}  ({row['seconds']:.1f} s)  {g}")


def write_history(path: Path, history: list) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(history[0]), lineterminator="\n")
    w.writeheader()
    for r in history:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    sweep.write_atomic(path, lambda fh: fh.write(buf.getvalue().encode()))


def chosen_theta(tn: Tune, history: list, theta_last: dict) -> tuple[dict, int]:
    """The gains to write: the last iterate, or the iterate with the lowest training loss (the
    history holds each iterate's gains next to the loss measured at them). Returns (theta, its
    history iteration, 1-based; 0 for the gains after the last step, never evaluated)."""
    if tn.settings["select"] == "last":
        return theta_last, 0
    losses = np.array([r["loss"] if np.isfinite(r["loss"]) else np.inf for r in history])
    best = int(np.argmin(losses))
    labels = tn.space.labels()
    flat = np.array([history[best][lab] for lab in labels], float)
    zero = {k: np.zeros(tn.space.shape(k)) for k in tn.space.names}
    start = gain_space.flatten(tn.space, gain_space.to_config(tn.space, zero, tn.sweep.cfg))
    return unflatten(tn.space, np.log(flat / start), theta_last), best + 1


def gains_toml(table: dict, note: str) -> str:
    body = config_mod.to_toml({"gains": table})
    return f"# {note}\n" + body


def finish(out: Path, tn: Tune, st: Setup, theta: dict, history: list, t_start: float, progress=True,
           evaluate=True, figures=True) -> dict:
    th, it = chosen_theta(tn, history, theta)
    table = gain_space.to_config(tn.space, th, tn.sweep.cfg)
    which = ("the gains after the last step" if it == 0 else
             f"the gains of iteration {it} of {len(history)}, the lowest training loss")
    sweep.write_atomic(out / "gains.toml", lambda fh: fh.write(
        gains_toml(table, f"jaxhybrid tune: tuned gains ({which}); use with --gains").encode()))
    write_history(out / "history.csv", history)
    if figures:
        from . import tune_figures
        tune_figures.loss_curve(out, history, tn.space.labels())
    result = {"gains": table, "initial_gains": {k: tn.sweep.cfg["gains"][k] for k in tn.space.names},
              "selected_iteration": it, "iterations": len(history),
              "final_training_loss": history[-1]["loss"], "best_training_loss": min(r["loss"] for r in history),
              "initial_training_loss": history[0]["loss"]}
    if evaluate and tn.settings["heldout_draws"] > 0:
        result["heldout"] = evaluate_heldout(out, tn, table, progress=progress, figures=figures)
    result["run"] = {"wall_s": round(time.perf_counter() - t_start, 3),
                     "median_iteration_s": float(np.median([r["seconds"] for r in history])),
                     "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
                     "devices": len(jax.devices())}
    sweep.write_atomic(out / "tune.json", lambda fh: fh.write(json.dumps(result, indent=1).encode()))
    _log(progress, f"wrote {out}/gains.toml, history.csv, tune.json" + (", loss.png" if figures else ""))
    if "heldout" in result:
        _log(progress, format_evaluation(result["heldout"]))
    return result


# ----------------------------------------------------------------------------- held-out evaluation

def heldout_sweep(tn: Tune, gains: dict | None) -> sweep.Sweep:
    """The sweep of the held-out draws with the initial gains (None) or the given [gains]."""
    extra = [{"gains": gains}] if gains else []
    sw = sweep.resolve(*[_strip_tune(o) for o in tn.overrides], *extra)
    return sw._replace(settings={**sw.settings, "seed": tn.settings["heldout_seed"],
                                 "draws": tn.settings["heldout_draws"]})


def _strip_tune(ov):
    d = config_mod.load_toml(ov) if isinstance(ov, (str, Path)) else copy.deepcopy(ov)
    d.pop("tune", None)
    return d


def draw_costs(tn: Tune, res: dict) -> np.ndarray:
    c = cost_integrals({k[2:]: v for k, v in res.items() if k.startswith("m.cost_")})
    w = objective.CostWeights(**tn.weights)
    i = tn.sweep.cfg["integrator"]
    n_steps = int(round(i["duration"] / i["dt"])) // i["record_every"] * i["record_every"]
    return np.asarray(objective.draw_cost(w, jax.tree_util.tree_map(lambda x: np.asarray(x, float), c),
                                          n_steps * i["dt"]))


def evaluate_heldout(out: Path, tn: Tune, table: dict, progress=True, figures=True) -> dict:
    """Run the held-out sweep with the initial and the tuned gains; J, its CVaR and the sweep's
    failure statistics for both."""
    rows = {}
    alpha = tn.settings["cvar_alpha"]
    for name, gains in (("before", None), ("after", table)):
        sw = heldout_sweep(tn, gains)
        summ = sweep.run(out / "heldout" / name, sw, progress=progress, figures=figures)
        res = sweep.load_results(out / "heldout" / name, sw.settings["draws"])
        J = draw_costs(tn, res)
        fin = np.isfinite(J)
        rows[name] = {"cvar_J": objective.aggregate(J, "cvar", alpha), "mean_J": float(np.mean(J[fin])),
                      "p50_J": float(np.percentile(J[fin], 50)), "p95_J": float(np.percentile(J[fin], 95)),
                      "non_finite_J": int((~fin).sum()),
                      "failure_probability": summ["failure"]["any"]["probability"],
                      "failure_ci95": summ["failure"]["any"]["ci95"],
                      "failures": summ["failure"]["any"]["count"],
                      "status_counts": summ["status_counts"],
                      "p95_peak_xi_m": summ["metrics"]["peak_xi_m"]["p95"],
                      "p95_peak_force_err_N": summ["metrics"]["peak_force_err_N"]["p95"],
                      "p95_peak_eqv": summ["metrics"]["peak_eqv"]["p95"]}
    b, a = rows["before"], rows["after"]
    ev = {"draws": tn.settings["heldout_draws"], "seed": tn.settings["heldout_seed"], "cvar_alpha": alpha,
          **rows, "cvar_J_change": a["cvar_J"] / b["cvar_J"] - 1.0 if b["cvar_J"] else float("nan"),
          "failure_probability_change": a["failure_probability"] - b["failure_probability"]}
    cols = [k for k, v in b.items() if not isinstance(v, (dict, list))]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["gains"] + cols)
    for name in ("before", "after"):
        w.writerow([name] + [repr(rows[name][k]) if isinstance(rows[name][k], float) else rows[name][k]
                             for k in cols])
    sweep.write_atomic(out / "evaluation.csv", lambda fh: fh.write(buf.getvalue().encode()))
    return ev


def format_evaluation(ev: dict) -> str:
    a = ev["cvar_alpha"]
    lines = [f"held-out evaluation, {ev['draws']} draws (seed {ev['seed']}):",
             f"  {'':8s} {'CVaR_' + str(a) + ' J':>12s} {'mean J':>10s} {'failure p':>10s} {'95 % CI':>17s}"]
    for name in ("before", "after"):
        r = ev[name]
        lines.append(f"  {name:8s} {r['cvar_J']:12.5g} {r['mean_J']:10.5g} {r['failure_probability']:10.4f} "
                     f"  [{r['failure_ci95'][0]:.4f}, {r['failure_ci95'][1]:.4f}]")
    lines.append(f"  CVaR change {100 * ev['cvar_J_change']:+.1f} %, failure probability change "
                 f"{ev['failure_probability_change']:+.4f}")
    return "\n".join(lines)
