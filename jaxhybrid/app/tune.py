"""``jaxhybrid tune``: the command around the tuning library (:mod:`jaxhybrid.tune`): the
``[tune]`` and ``[tune.cost]`` tables, the gain box, the run folder (``config.toml``,
``checkpoint.npz`` every ``checkpoint_every`` iterations, ``history.csv``, ``gains.toml``,
``tune.json``), the progress lines, and the before/after evaluation on held-out draws with the
sweep. An interrupted run resumes where the checkpoint left it and follows the same trajectory.
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import resource
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import provenance
from ..control import law as control_law
from ..errors import ConfigError, RunError, did_you_mean
from ..files import write_atomic, write_text
from ..loop.metrics import cost_integrals
from ..loop.scenario import gain_vector, make_config
from ..sweep.block import Sweep
from ..sweep.results import finite_draws
from ..tune import cmaes, gain_space, objective
from ..tune.falsify import noise_key
from ..tune.optimizer import (Setup, TrainState, chosen_theta, make_optimizer, phase_bounds, phase_history,
                              phase_of, setup, start, total_iterations, train, training_draws, with_extra)
from . import config as config_mod
from . import run_folder, sweep, tables
from .config import SCHEMA, slotine_li_inertia, slotine_li_k_d_max
from .tune_schema import COST_SCHEMA, TUNE_SCHEMA, check_tables  # noqa: F401  (TUNE_SCHEMA: the CLI's)
from .tables import write_rows

DEFAULT_GAINS = ("K_p", "K_o", "Gamma_p", "gamma_f", "Lambda")

class Tune(NamedTuple):
    sweep: Sweep           # the experiment, the uncertainty model and the [sweep] settings (held-out runs)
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
        where = config_mod.source(ov)
        d = config_mod.load_toml(ov) if isinstance(ov, (str, Path)) else copy.deepcopy(ov)
        t, c = check_tables(where, d.pop("tune", None))
        tune_tab.update(t)
        cost_tab.update(c)
        rest.append(d)
    names = tune_tab.pop("gains", None)
    if names is not None and (not isinstance(names, list) or not all(isinstance(x, str) for x in names)):
        raise ConfigError(f"tune.gains = {names!r}: must be a list of gain names; allowed: "
                          f"{', '.join(gain_space.TUNABLE)} (or a law's, [gains.<law>])")
    settings = config_mod.check_table(where, "tune", tune_tab, TUNE_SCHEMA)
    weights = config_mod.check_table(where, "tune.cost", cost_tab, COST_SCHEMA)
    if not any(weights.values()):
        raise ConfigError(f"{where}[tune.cost]: every weight is 0, so J = 0 for all gains and there is nothing to "
                          f"tune; allowed: at least one of {', '.join(COST_SCHEMA)} > 0", field="tune.cost")
    sweep_case = sweep.resolve(*rest)
    dims = config_mod.robot_dims(config_mod.load_robot(sweep_case.cfg["robot"]))
    law = control_law.of(sweep_case.cfg["controller"]["law"])
    if law is None:
        space = gain_space.GainSpace(tuple(DEFAULT_GAINS if names is None else names), settings["per_axis"],
                                     dims["n_k"], dims["n"])
    else:  # a baseline's or a user's law: its [gains.<law>] (all of them by default)
        table = sweep_case.cfg["gains"][law.name]
        space = gain_space.GainSpace(tuple(table if names is None else names), settings["per_axis"], dims["n_k"],
                                     dims["n"], law.name, tuple((k, np.shape(v)) for k, v in table.items()))
    check(space, sweep_case.cfg)
    if settings["heldout_seed"] == settings["seed"]:
        raise ConfigError(f"tune.heldout_seed = {settings['heldout_seed']}: must differ from tune.seed "
                          f"(held-out draws are other draws)")
    if settings["warmup_iterations"] >= settings["iterations"] and settings["schedule"] == "warmup_cosine":
        raise ConfigError(f"tune.warmup_iterations = {settings['warmup_iterations']}: must be < tune.iterations "
                          f"= {settings['iterations']}")
    bounds(space, sweep_case.cfg, settings["max_ratio"])
    if settings["adversarial_rounds"] and settings["adversarial_points"] > sweep_case.falsify["starts"]:
        raise ConfigError(f"tune.adversarial_points = {settings['adversarial_points']}: a round adds the best point "
                          f"of each of falsify's starts; allowed: <= falsify.starts = {sweep_case.falsify['starts']}",
                          field="tune.adversarial_points")
    return Tune(sweep_case, settings, weights, space, tuple(o for o in overrides if o is not None))


def training_sweep(tune_case: Tune, draws: int) -> Sweep:
    return tune_case.sweep._replace(settings={**tune_case.sweep.settings, "seed": tune_case.settings["seed"],
                                              "draws": draws})


def check(space: gain_space.GainSpace, cfg: dict) -> None:
    """Every tuned gain exists for this plant and law, and is positive (log space): before any
    compilation."""
    plant, law = cfg["plant"]["kind"], cfg["controller"]["force_law"]
    allowed = gain_space.TUNABLE if space.law is None else cfg["gains"][space.law]
    if not space.names:
        raise ConfigError("tune.gains = []: name at least one gain; allowed: " + ", ".join(allowed))
    if space.law is not None:  # a law's gains: checked positive by validation ([gains.<law>])
        for k in space.names:
            if k not in allowed:
                raise ConfigError(f"tune.gains: {k!r} is not a gain of controller.law = "
                                  f"{cfg['controller']['law']!r}" + did_you_mean(k, allowed, "{!r}")
                                  + f"; allowed: {', '.join(allowed)} ([gains.{space.law}])", field="tune.gains")
        if len(set(space.names)) < len(space.names):
            raise ConfigError(f"tune.gains: {space.names!r} lists a gain twice")
        return
    seen = set()
    for k in space.names:
        if k not in gain_space.TUNABLE:
            raise ConfigError(f"tune.gains: unknown gain {k!r}" + did_you_mean(k, gain_space.TUNABLE, "{!r}")
                              + f"; allowed: {', '.join(gain_space.TUNABLE)}", field="tune.gains")
        if k in seen:
            raise ConfigError(f"tune.gains: {k!r} is listed twice")
        seen.add(k)
        if k in gain_space.CASCADE and plant == "kinematic":
            raise ConfigError(f"tune.gains: {k!r} is a gain of the dynamic cascade, but plant.kind = 'kinematic'; "
                              f"allowed with the kinematic plant: {', '.join(gain_space.KINEMATIC)}")
        if k == "K_f" and law != "fixed":
            raise ConfigError(f"tune.gains: 'K_f' is used only by the fixed force law (22), but "
                              f"controller.force_law = {law!r} (its gradient would be zero)")
        if k == "gamma_f" and law != "mrac":
            raise ConfigError(f"tune.gains: 'gamma_f' is used only by the MRAC force law, but "
                              f"controller.force_law = {law!r}")
        v = np.asarray(cfg["gains"][k], float)
        if k == "Gamma_p" and v.ndim == 2 and not np.allclose(v, np.diag(np.diag(v))):
            raise ConfigError(f"gains.Gamma_p = {cfg['gains'][k]!r}: tuning Gamma_p needs a diagonal start "
                              f"(a scalar, n_k entries, or a diagonal n_k x n_k); its diagonal is tuned")
        if np.any(gain_space.config_form(k, v) <= 0):
            raise ConfigError(f"gains.{k} = {cfg['gains'][k]!r}: a tuned gain must be > 0 (it is tuned in log "
                              f"space; 0 disables the term, and stays 0)")


def bounds(space: gain_space.GainSpace, cfg: dict, max_ratio: float) -> tuple[dict, dict]:
    """(theta_lo, theta_hi): the schema's range of each gain and the ratio box around the start,
    per entry. For the cascade, K_d also stays under the sampled Slotine–Li stability bound
    that config validation enforces (checked with the largest Lambda_d the box allows)."""
    lo, hi = {}, {}
    for k in space.names:
        f = SCHEMA["gains"][k] if space.law is None else config_mod.Field(None, "a law's gain", 0.0, None)
        g0 = _start(space, cfg, k)
        top = np.full_like(g0, np.inf if f.hi is None else f.hi * (1 - 1e-9))
        bottom = np.full_like(g0, 0.0 if f.lo is None else f.lo)
        bottom = np.where(bottom > 0, bottom * (1 + 1e-9), bottom)
        if k == "K_d":
            top = np.minimum(top, _k_d_limit(space, cfg, max_ratio))
        lo[k] = np.log(np.maximum(g0 / max_ratio, np.maximum(bottom, 1e-300)) / g0)
        hi[k] = np.log(np.minimum(g0 * max_ratio, top) / g0)
        if np.any(hi[k] < 0):
            raise ConfigError(f"gains.{k} = {gain_space.raw(space, cfg['gains'], k)!r}: already above the largest "
                              f"value tuning allows")
    return lo, hi


def _start(space, cfg, k) -> np.ndarray:
    """The start value in theta's shape: the per-axis entries, or the factor's reference (the
    largest entry, so the box bounds the largest)."""
    v = gain_space.value(space, cfg["gains"], k)
    if space.shape(k):
        return np.broadcast_to(v, space.shape(k)).astype(float).copy()
    return np.asarray(np.max(v), float)


def _k_d_limit(space, cfg, max_ratio):
    M_ii = slotine_li_inertia(cfg)
    L = gain_vector(cfg["gains"]["Lambda_d"], len(M_ii))
    if "Lambda_d" in space.names:
        L = L * max_ratio
    k_max = slotine_li_k_d_max(cfg["integrator"]["dt"], L, M_ii) * (1 - 1e-6)
    if space.shape("K_d"):
        return k_max
    K0 = gain_vector(cfg["gains"]["K_d"], len(M_ii))
    return np.min(k_max / K0) * np.max(K0)  # one factor: the tightest joint binds


def planned_work(tune_case: Tune, devices: int) -> dict:
    """What a tuning run will do (the dry run of ``jaxhybrid config --config``): the training and
    the held-out sweeps' plans, from shapes only."""
    s = tune_case.settings
    train = sweep.planned_work(training_sweep(tune_case, training_draws(s)), devices)
    work = {"iterations": total_iterations(s), "batch": s["batch"], "training_draws": train["draws"],
            "adversarial_rounds": s["adversarial_rounds"],
            "gains": list(tune_case.space.names),
            "forward_env_steps_per_iteration": s["batch"] * train["steps_per_draw"]}
    if s["heldout_draws"] > 0:
        held = sweep.planned_work(heldout_sweep(tune_case, None), devices)
        work.update({"heldout_draws": held["draws"], "heldout_block": held["block"],
                     "heldout_memory_per_device_mib": held["memory_per_device_mib"],
                     "heldout_estimated_s": 2 * held["estimated_s"]})  # before and after
    return work


# ----------------------------------------------------------------------------- run folder

def snapshot(tune_case: Tune) -> str:
    """The run folder's config.toml: the sweep's tables ([falsify] too with adversarial rounds),
    then [tune] and [tune.cost]."""
    tab = {"gains": list(tune_case.space.names), **tune_case.settings, "cost": tune_case.weights}
    return config_mod.to_toml({**sweep.snapshot_tables(tune_case.sweep, _falsify_table(tune_case)), "tune": tab})


def _falsify_table(tune_case: Tune) -> dict | None:
    """{"falsify": the [falsify] table} when the adversarial rounds run the search, else None."""
    return {"falsify": tune_case.sweep.falsify} if tune_case.settings["adversarial_rounds"] else None


# The [tune] settings a resume may change (the training does not depend on them).
NEUTRAL = ("checkpoint_every", "heldout_draws", "heldout_seed")
# What of the run folder's config.toml a resume may change: those, and [sweep] (the held-out
# sweeps' settings, pinned by their own folders).
FOLDER_NEUTRAL = ("sweep", *(f"tune.{k}" for k in NEUTRAL))


def fingerprint(tune_case: Tune) -> str:
    s = {k: v for k, v in tune_case.settings.items() if k not in NEUTRAL}
    parts = [tune_case.sweep.cfg, tune_case.sweep.model.to_dict(), s, tune_case.weights, tune_case.space.names,
             config_mod.robot_digest(tune_case.sweep.cfg)]
    if _falsify_table(tune_case):
        parts.append(_falsify_table(tune_case))
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_checkpoint(path: Path, ck: TrainState, fp: str, prov: dict | None = None, earlier: list = (),
                    phase_starts: dict | None = None) -> None:
    """``phase_starts``: the adversarial rounds' starts so far ({round: :func:`phase_start`})."""
    leaves = jax.tree_util.tree_leaves(ck.opt_state)
    arrays = {f"theta.{k}": np.asarray(v) for k, v in ck.theta.items()}
    arrays.update({f"opt.{i:04d}": np.asarray(x) for i, x in enumerate(leaves)})
    arrays["meta"] = np.frombuffer(json.dumps({"iteration": ck.iteration, "fingerprint": fp,
                                               "history": ck.history, "provenance": prov,
                                               "earlier_provenance": list(earlier),
                                               "phase_starts": phase_starts or {}}).encode(), np.uint8)
    write_atomic(path, lambda fh: np.savez(fh, **arrays))


def checkpoint_phase_starts(path: Path) -> dict:
    """The adversarial rounds' starts a checkpoint (read by :func:`load_checkpoint` first) holds."""
    with np.load(path) as z:
        return json.loads(bytes(z["meta"]).decode()).get("phase_starts", {})


def load_checkpoint(path: Path, fp: str, theta0: dict, opt_state0, prov: dict | None = None,
                    ignore_provenance: bool = False,
                    snapshot_text: str | None = None) -> tuple[TrainState, list] | None:
    """(the checkpoint's TrainState, the earlier provenances), or None without a checkpoint.
    Another run's checkpoint is refused, naming the settings that differ between the folder's
    config.toml and ``snapshot_text`` (this run's :func:`snapshot`) where given; so is one
    written under other versions, flags, CPU or device count (:func:`jaxhybrid.provenance.check`),
    unless ``ignore_provenance``; a damaged one is a RunError naming it."""
    if not path.exists():
        return None
    try:
        with np.load(path) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta["fingerprint"] != fp:
                changed = (f"fingerprint {meta['fingerprint']}, this one {fp}" if snapshot_text is None else
                           sweep.changed_settings(path.parent / "config.toml", snapshot_text, FOLDER_NEUTRAL))
                raise RunError(f"{path}: a checkpoint of another tuning configuration ({changed}); use another "
                               f"--out", field="--out")
            earlier = meta.get("earlier_provenance", [])
            if prov is not None:
                earlier = provenance.check(meta.get("provenance"), prov, str(path), earlier, ignore_provenance)
            theta = {k: jnp.asarray(z[f"theta.{k}"], v.dtype) for k, v in theta0.items()}
            leaves, treedef = jax.tree_util.tree_flatten(opt_state0)
            # jax leaves (optax's state) back in their dtype; numpy leaves (CMA-ES's history) as stored
            restored = [np.asarray(z[f"opt.{i:04d}"]) if isinstance(x, np.ndarray) else
                        jnp.asarray(z[f"opt.{i:04d}"], getattr(x, "dtype", None)) for i, x in enumerate(leaves)]
    except RunError:
        raise
    except Exception as exc:  # a damaged or foreign file: zip, JSON, missing members
        raise RunError(f"{path}: an unreadable checkpoint ({type(exc).__name__}: {exc}); move it away to start "
                       f"over, or use another --out", field="--out") from None
    state = TrainState(meta["iteration"], theta, jax.tree_util.tree_unflatten(treedef, restored), meta["history"])
    return state, earlier


def setup_of(tune_case: Tune) -> Setup:
    """The library's Setup: the training draws checked in range before compiling, the box."""
    training_case = training_sweep(tune_case, training_draws(tune_case.settings))
    sweep.check(training_case, np.arange(training_case.settings["draws"]))
    lo, hi = bounds(tune_case.space, tune_case.sweep.cfg, tune_case.settings["max_ratio"])
    return setup(training_case, tune_case.space, tune_case.settings, tune_case.weights, lo, hi)


def run(out_dir, tune_case: Tune, progress: bool = True, stop_after: int | None = None,
        evaluate: bool = True, figures: bool = True, ignore_provenance: bool = False,
        table_format: str = "csv", progress_fn=None, ray=None) -> dict | None:
    """Tune (or resume tuning) into ``out_dir``; returns the result dict, or None when stopped
    early by ``stop_after`` iterations (for tests: what an interruption leaves).

    ``progress``: the per-iteration lines on stderr (and the held-out sweeps' bars).
    ``progress_fn(done, total, metrics)`` is called as well (say, by a notebook) after each
    iteration, once its checkpoint is written: ``done`` of ``total`` iterations (a resume goes
    on from the checkpoint's, and ``total`` counts the adversarial rounds' iterations),
    ``metrics`` = the iteration's row of history.csv (iteration, draws, loss, mean_J, grad_norm,
    clipped, skipped, dropped_draws, gradient_draws, failures, learning_rate, seconds, round, then
    every gain entry by its label). ``table_format``: "csv" or "parquet", the format of
    history, evaluation and the held-out sweeps' tables (``--format``).

    ``ray`` (:class:`~jaxhybrid.app.cluster.RaySettings`, ``--executor ray``): the held-out
    sweeps' blocks (and a held-out rare-event study's levels) and CMA-ES's candidate groups are
    tasks on a Ray cluster; the optimiser, the gradient steps (one sequential batch each) and the
    adversarial rounds' searches stay in this process, which writes every file."""
    fmt = tables.table_format(table_format)  # before any work
    t_start = time.perf_counter()
    out = Path(out_dir)
    fp = fingerprint(tune_case)
    s = tune_case.settings
    setup = setup_of(tune_case)
    if evaluate and s["heldout_draws"] > 0:  # the held-out sweep's checks, before hours of training
        before = out / "heldout" / "before"  # ("after" has the same draws and bounds, other gains)
        held, _ = sweep.preflight(before, heldout_sweep(tune_case, None))
        old = sweep.read_record(before)
        if old is not None and old["fingerprint"] != sweep.fingerprint(held):
            changed = sweep.changed_settings(before / "config.toml", sweep.snapshot(held),
                                             tuple(f"sweep.{k}" for k in sweep.RESULT_NEUTRAL))
            raise RunError(f"{before}: holds a held-out sweep of other settings ({changed}; e.g. another "
                           f"tune.heldout_seed); use another --out", field="--out")
        if s["heldout_method"] != "mc":  # the held-out rare-event study's checks too
            from . import rare
            rare.preflight(heldout_sweep(tune_case, None, s["heldout_method"]))
    if s["adversarial_rounds"]:  # and the adversarial rounds' search's
        from . import falsify
        falsify.preflight(adversarial_sweep(tune_case, None))
    with contextlib.ExitStack() as stack:
        cluster = None
        if ray is not None:  # connected before the folder is touched: an unreachable cluster changes nothing
            from . import cluster as cluster_mod
            cluster = Cluster(ray, stack.enter_context(cluster_mod.session(ray)))
        # Claimed once the run is known to be valid: a tune folder, locked until the run ends.
        stack.enter_context(run_folder.claim(out, "tune"))
        return _run_claimed(out, tune_case, fp, setup, t_start, progress, stop_after, evaluate, figures,
                            ignore_provenance, fmt, progress_fn, cluster)


def run_provenance(tune_case: Tune, setup: Setup, cluster=None) -> tuple[dict, int | None, object]:
    """(the run's provenance record, CMA-ES's population_block, its group runner): the gradient is
    sharded over the devices, so their count is part of the round-off; CMA-ES's generations are
    calls of population_block candidates (over the local devices, or the cluster's CPUs with a
    :class:`Cluster`, whose tasks are the runner; None: the local threads)."""
    s = tune_case.settings
    if s["method"] == "gradient":
        return provenance.provenance(devices=len(jax.devices())), None, None
    runner, workers = None, len(jax.devices())
    if cluster is not None:
        runner = population_groups(cluster, tune_case, provenance.digest(provenance.provenance(
            block=setup.plan.block)))
        from .cluster import cluster_cpus
        workers = cluster_cpus(cluster.ray)
    block = cmaes.population_block(s, cmaes.popsize(s, tune_case.space.size()), workers)
    return provenance.provenance(devices=len(jax.devices()), population_block=block), block, runner


class Cluster(NamedTuple):
    settings: object   # app.cluster.RaySettings
    ray: object        # the connected ray module


def _setup_and_block(tune_case: Tune):
    setup = setup_of(tune_case)
    return setup, setup.plan.block


def population_task(tune_case: Tune, robot_digest: str, job, compile_cache: str | None):
    """One group of a CMA-ES generation's candidates in a Ray worker (``tune --executor ray``):
    ``((group, J, flags), provenance digest, node name)``, by
    :func:`jaxhybrid.tune.cmaes.group_values`, the function the local threads run, on the setup
    built once per worker process (:func:`jaxhybrid.app.cluster.prepared`) with the job's extra
    draws."""
    import socket
    from .cluster import prepared
    setup, digest = prepared(tune_case, tune_case.sweep.cfg, robot_digest, compile_cache, _setup_and_block)
    return cmaes.group_values(setup._replace(extra=job.extra), job), digest, socket.gethostname()


def population_groups(cluster: Cluster, tune_case: Tune, digest: str):
    """The runner of :func:`jaxhybrid.tune.cmaes.population_losses` on Ray: each group a task."""
    from .cluster import RayTasks
    return lambda jobs: RayTasks(cluster.ray, cluster.settings, population_task, tune_case, tune_case.sweep.cfg,
                                 digest, jobs, what=lambda job: f"candidates group {job.group}")


def _run_claimed(out, tune_case, fp, setup, t_start, progress, stop_after, evaluate, figures, ignore_provenance, fmt,
                 progress_fn, cluster=None):
    s = tune_case.settings
    gradient = s["method"] == "gradient"
    opt, sched = make_optimizer(s)
    state = start(setup, opt) if gradient else cmaes.start(setup)
    prov, block, runner = run_provenance(tune_case, setup, cluster)
    ck = load_checkpoint(out / "checkpoint.npz", fp, state.theta, state.opt_state, prov,
                         ignore_provenance, snapshot(tune_case))  # refuses another run's folder
    write_text(out / "config.toml", snapshot(tune_case))  # only once the folder is known to be this run's
    earlier = []
    total = total_iterations(s)
    starts = {}  # the adversarial rounds' starts (round -> phase_start), kept in the checkpoint
    if ck is not None:
        state, earlier = ck
        starts = checkpoint_phase_starts(out / "checkpoint.npz")
        _log(progress, f"tune {out.name}: resuming at iteration {state.iteration} of {total} from checkpoint.npz")
    else:
        how = s["optimizer"] if gradient else f"CMA-ES, {cmaes.popsize(s, tune_case.space.size())} candidates"
        rounds = (f", then {s['adversarial_rounds']} adversarial round(s) of {s['iterations']}"
                  if s["adversarial_rounds"] else "")
        _log(progress, f"tune {out.name}: {s['iterations']} iterations{rounds}, {s['batch']} draws each, "
                       f"{s['aggregate']}" + (f" {s['cvar_alpha']}" if s["aggregate"] == "cvar" else "")
                       + f", {how}, gains {', '.join(tune_case.space.names)} (the first compiles: minutes)")
    tail = cvar_tail(s)
    if tail is not None and tail < CVAR_TAIL_MIN:
        _log(progress, f"warning: CVaR_{s['cvar_alpha']} over {s['batch']} draws rests on {tail:.3g} tail draws "
                       f"(under {CVAR_TAIL_MIN}): the aggregate is noisy; raise tune.batch to at least "
                       f"{int(np.ceil(CVAR_TAIL_MIN / (1.0 - s['cvar_alpha']) - 1e-9))}")
    labels = tune_case.space.labels()

    def on_iteration(state: TrainState) -> bool:
        _log(progress, _line(state.history[-1], total, labels))
        done = state.iteration
        if done % s["checkpoint_every"] == 0 or done % s["iterations"] == 0:  # and at each phase's end
            save_checkpoint(out / "checkpoint.npz", state, fp, prov, earlier, starts)
            write_history(out / "history", state.history, fmt)
        if progress_fn is not None:
            progress_fn(done, total, dict(state.history[-1]))
        return stop_after is None or done < stop_after or done >= total

    start_gains = tune_case.sweep.cfg["gains"]
    rounds = []  # the adversarial rounds so far (tune.json's "adversarial")
    while state.iteration < total:
        phase = phase_of(s, state.iteration)
        first, end = phase_bounds(s, phase)
        x0 = None
        if phase > 0:  # the worst points of rounds 1 .. phase join every batch
            if str(phase) not in starts:  # the phase begins now: from the last one's selected gains
                starts[str(phase)] = phase_start(tune_case, state.history, phase, state.theta)
            rounds = adversarial_rounds(out, tune_case, starts, phase, rounds, progress, figures,
                                        ignore_provenance, fmt)
            setup = with_extra(setup, *adversarial_draws(rounds))
            theta0 = gain_space.from_entries(tune_case.space, gain_space.entries(tune_case.space,
                                                                                 starts[str(phase)]["gains"]),
                                             start_gains, setup.plan.dtype)
            x0 = gain_space.flatten(tune_case.space, theta0)
            if state.iteration == first:  # a fresh optimiser
                fresh = opt.init(theta0) if gradient else cmaes.start(setup).opt_state
                state = TrainState(first, theta0, fresh, state.history)
        if gradient:
            state = train(setup, state, opt, sched, start_gains, on_iteration)
        else:
            state = cmaes.train(setup, state, start_gains, on_iteration, x0=x0, runner=runner, block=block)
        if state.iteration < end:
            return None
    if len(rounds) < s["adversarial_rounds"]:  # a finished run again: its rounds from their folders
        rounds = adversarial_rounds(out, tune_case, starts, s["adversarial_rounds"], rounds, progress, figures,
                                    ignore_provenance, fmt)
    return finish(out, tune_case, setup, state.theta, state.history, t_start, progress=progress, evaluate=evaluate,
                  figures=figures, provenance_record={**prov, "fingerprint": fp, "earlier": earlier},
                  ignore_provenance=ignore_provenance, fmt=fmt, rounds=rounds,
                  ray=cluster.settings if cluster is not None else None)


CVAR_TAIL_MIN = 30  # fewer tail draws than this: the run warns (issue 15)


def cvar_tail(s: dict) -> float | None:
    """The number of draws CVaR_alpha averages over one training batch, (1 - alpha) batch; None
    for the mean."""
    return (1.0 - s["cvar_alpha"]) * s["batch"] if s["aggregate"] == "cvar" else None


def _log(enabled, text):
    if enabled:
        print(text, file=sys.stderr, flush=True)


def _line(row, n, labels) -> str:
    g = "  ".join(f"{k}={row[k]:.4g}" for k in labels)
    flags = "".join((" clipped" if row["clipped"] else "", " SKIPPED (non-finite)" if row["skipped"] else "",
                     f" dropped {row['dropped_draws']}" if row["dropped_draws"] else ""))
    step = (f"|g| {row['grad_norm']:.3g}" if np.isfinite(row["grad_norm"]) else
            f"sigma {row['learning_rate']:.3g}, {row.get('evaluations', 0)} candidates")
    return (f"[{row['iteration']}/{n}] loss {row['loss']:.5g}  mean J {row['mean_J']:.5g}  "
            f"{step}{flags}  ({row['seconds']:.1f} s)  {g}")


def write_history(path: Path, history: list, fmt: str = "csv") -> None:
    write_rows(path, history, fmt=fmt)


def gains_toml(table: dict, note: str) -> str:
    body = config_mod.to_toml({"gains": table})
    return f"# {note}\n" + body


def finish(out: Path, tune_case: Tune, setup: Setup, theta: dict, history: list, t_start: float, progress=True,
           evaluate=True, figures=True, provenance_record: dict | None = None, ignore_provenance: bool = False,
           fmt: str = "csv", rounds: list = (), ray=None) -> dict:
    result, note = selected(tune_case, theta, history, rounds)
    table = result["gains"]
    write_text(out / "gains.toml", gains_toml(table, note))
    write_history(out / "history", history, fmt)
    if figures:
        from . import tune_figures
        tune_figures.loss_curve(out, history, tune_case.space.labels())
    if evaluate and tune_case.settings["heldout_draws"] > 0:
        result["heldout"] = evaluate_heldout(out, tune_case, table, progress=progress, figures=figures,
                                             ignore_provenance=ignore_provenance, fmt=fmt, ray=ray)
    result["run"] = {"wall_s": round(time.perf_counter() - t_start, 3), "executor": "ray" if ray else "local",
                     "median_iteration_s": float(np.median([r["seconds"] for r in history])),
                     "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
                     "devices": len(jax.devices())}
    result["provenance"] = provenance_record or provenance.provenance(devices=len(jax.devices()))
    write_text(out / "tune.json", json.dumps(result, indent=1))
    from .report import write_tune  # report.md (and heldout_before_after.png with figures)
    write_tune(out, result, snapshot(tune_case), snapshot(resolve()), figures)
    _log(progress, f"wrote {out}/gains.toml, history.{fmt}, tune.json" + (", loss.png" if figures else ""))
    if "heldout" in result:
        _log(progress, format_evaluation(result["heldout"]))
    return result


def selected(tune_case: Tune, theta: dict, history: list, rounds: list = ()) -> tuple[dict, str]:
    """(the start of tune.json: the selected gains by ``tune.select`` and the training losses; the
    note gains.toml opens with) of a finished training. Writes nothing."""
    s = tune_case.settings
    last = phase_history(s, history, s["adversarial_rounds"])
    th, it = chosen_theta(tune_case.space, s["select"], last, theta, tune_case.sweep.cfg["gains"])
    table = gain_space.to_config(tune_case.space, th, tune_case.sweep.cfg["gains"])
    which = ("the gains after the last step" if it == 0 else
             f"the gains of iteration {it} of {len(history)}, the lowest training loss")
    result = {"gains": table, "initial_gains": gain_space.table_of(tune_case.space, {
                  k: gain_space.raw(tune_case.space, tune_case.sweep.cfg["gains"], k) for k in tune_case.space.names}),
              "selected_iteration": it, "iterations": len(history),
              "final_training_loss": history[-1]["loss"], "best_training_loss": min(r["loss"] for r in last),
              "initial_training_loss": history[0]["loss"]}
    if rounds:
        result["adversarial"] = [{k: v for k, v in r.items() if k != "draws"} for r in rounds]
    return result, f"jaxhybrid tune: tuned gains ({which}); use with --gains"


# ----------------------------------------------------------------------------- adversarial rounds

def adversarial_sweep(tune_case: Tune, gains: dict | None) -> Sweep:
    """What an adversarial round's falsify searches: the training distribution (tune.seed: the
    screen is training draws 0 .. falsify.screen - 1) with the given [gains] (None: the config's)."""
    sweep_case = _sweep_with(tune_case, gains)
    return sweep_case._replace(settings={**sweep_case.settings, "seed": tune_case.settings["seed"]})


def phase_start(tune_case: Tune, history: list, phase: int, theta_last: dict) -> dict:
    """Where adversarial round ``phase`` starts: {"gains": the [gains] of phase - 1's selected
    iterate (tune.select), "iteration": its iteration (0: the gains after that phase's last step,
    ``theta_last``)}."""
    s = tune_case.settings
    theta, it = chosen_theta(tune_case.space, s["select"], phase_history(s, history, phase - 1), theta_last,
                             tune_case.sweep.cfg["gains"])
    return {"gains": gain_space.to_config(tune_case.space, theta, tune_case.sweep.cfg["gains"]), "iteration": it}


def adversarial_rounds(out: Path, tune_case: Tune, starts: dict, phase: int, done: list, progress=True,
                       figures=True, ignore_provenance=False, fmt="csv") -> list:
    """Rounds 1 .. ``phase``, each a falsify run in ``out/adversarial/round_R`` with the gains
    ``starts[R]`` (:func:`phase_start`) on :func:`adversarial_sweep`; a round already run in this
    process (``done``) is kept, another is run or replayed from its folder. Returns per round
    {round, folder, gains, from_iteration, worst_margin, failed, simulations, points, draws}:
    ``points`` the tune.adversarial_points lowest margins found (margin, status, values),
    ``draws`` their drawn values and the noise key (:func:`adversarial_draws`)."""
    from . import falsify
    k = tune_case.settings["adversarial_points"]
    rounds = list(done)
    for r in range(len(rounds) + 1, phase + 1):
        start = starts[str(r)]
        folder = out / "adversarial" / f"round_{r}"
        at = (f"iteration {start['iteration']}" if start["iteration"] else f"the end of phase {r - 1}")
        _log(progress, f"adversarial round {r} of {tune_case.settings['adversarial_rounds']}: falsify with the "
                       f"gains of {at}, into {folder}")
        sweep_case = adversarial_sweep(tune_case, start["gains"])
        summary = falsify.run(folder, sweep_case, progress=progress, figures=figures, table_format=fmt,
                              ignore_provenance=ignore_provenance)
        worst = summary["worst"][:k]
        rounds.append({"round": r, "folder": str(folder.relative_to(out)), "gains": start["gains"],
                       "from_iteration": start["iteration"], "margin": summary["margin"],
                       "worst_margin": worst[0]["margin"], "failed": sum(w["failed"] for w in worst),
                       "simulations": summary["simulations"],
                       "points": [{key: w[key] for key in ("margin", "status", "values")} for w in worst],
                       "draws": ({name: np.asarray([w["values"][name] for w in worst], float)
                                  for name in worst[0]["values"]},
                                 np.asarray(noise_key(sweep_case), np.uint32))})
    return rounds


def adversarial_draws(rounds: list) -> tuple[dict, np.ndarray]:
    """The extra training draws of the rounds: (drawn values {name: (m, *shape)}, noise keys (m, 2)),
    every round's points in round order."""
    values = {name: np.concatenate([r["draws"][0][name] for r in rounds]) for name in rounds[0]["draws"][0]}
    keys = np.concatenate([np.tile(r["draws"][1], (len(r["points"]), 1)) for r in rounds])
    return values, keys


# ----------------------------------------------------------------------------- held-out evaluation

def heldout_sweep(tune_case: Tune, gains: dict | None, method: str = "mc") -> Sweep:
    """The sweep of the held-out draws with the initial gains (None) or the given [gains]: a plain
    sweep (``method`` mc, whatever the config's [rare] method), or a rare-event study of them."""
    sweep_case = _sweep_with(tune_case, gains)
    return sweep_case._replace(settings={**sweep_case.settings, "seed": tune_case.settings["heldout_seed"],
                                         "draws": tune_case.settings["heldout_draws"]},
                               rare={**sweep_case.rare, "method": method})


def _sweep_with(tune_case: Tune, gains: dict | None) -> Sweep:
    """The experiment's sweep, resolved again with the given [gains] (None: the config's)."""
    extra = [{"gains": gains}] if gains else []
    return sweep.resolve(*[_strip_tune(o) for o in tune_case.overrides], *extra)


def _strip_tune(ov):
    d = config_mod.load_toml(ov) if isinstance(ov, (str, Path)) else copy.deepcopy(ov)
    d.pop("tune", None)
    return d


def draw_costs(tune_case: Tune, res: dict) -> np.ndarray:
    """J per held-out draw from the sweep's cost_* columns (the tuner's cost, its horizon T); NaN
    for a draw that went non-finite: its integrals stop where the guard held it (the start of that
    record period, loop.base.period_guard), so they are not its cost, and J's aggregates leave it out
    as the metric statistics do (its failure is counted with the others)."""
    c = cost_integrals({k[2:]: v for k, v in res.items() if k.startswith("m.cost_")})
    w = objective.CostWeights(**tune_case.weights)
    J = np.asarray(objective.draw_cost(w, jax.tree_util.tree_map(lambda x: np.asarray(x, float), c),
                                       make_config(tune_case.sweep.cfg).horizon), float)
    return np.where(finite_draws(res), J, np.nan)


def evaluate_heldout(out: Path, tune_case: Tune, table: dict, progress=True, figures=True,
                     ignore_provenance: bool = False, fmt: str = "csv", ray=None) -> dict:
    """Run the held-out sweep with the initial and the tuned gains; J, its CVaR and the sweep's
    failure statistics for both (``ray``: their blocks as tasks on a cluster)."""
    rows = {}
    for name, gains in (("before", None), ("after", table)):
        sweep_case = heldout_sweep(tune_case, gains)
        summ = sweep.run(out / "heldout" / name, sweep_case, progress=progress, figures=figures,
                         ignore_provenance=ignore_provenance, table_format=fmt, ray=ray)
        rows[name] = heldout_row(tune_case, summ, sweep.load(out / "heldout" / name, sweep_case.settings["draws"]))
    ev = evaluation(tune_case, rows)
    method = tune_case.settings["heldout_method"]
    if method != "mc":  # the tuned gains' failure probability far below 1 / heldout_draws
        rs = sweep.run(out / "heldout" / "rare", heldout_sweep(tune_case, table, method), progress=progress,
                       figures=figures, ignore_provenance=ignore_provenance, table_format=fmt, ray=ray)
        ev["rare"] = {"method": method, "margin": rs["margin"],
                      **{k: rs["rare"][k] for k in ("probability", "cov", "interval", "confidence", "upper_bound",
                                                     "simulations", "converged", "failures_found")}}
    write_rows(out / "evaluation", evaluation_rows(rows), index="gains", fmt=fmt)
    return ev


def heldout_row(tune_case: Tune, summ: dict, res: dict) -> dict:
    """One row of the before/after evaluation: J's CVaR, mean and quantiles over a held-out
    sweep's draws (``res``, the per-draw results; ``summ``, its summary) and its failure
    statistics."""
    J = draw_costs(tune_case, res)
    fin = np.isfinite(J)
    return {"cvar_J": objective.aggregate(J, "cvar", tune_case.settings["cvar_alpha"]),
            "mean_J": float(np.mean(J[fin])),
            "p50_J": float(np.percentile(J[fin], 50)), "p95_J": float(np.percentile(J[fin], 95)),
            "non_finite_J": int((~fin).sum()),
            "failure_probability": summ["failure"]["any"]["probability"],
            "failure_ci95": summ["failure"]["any"]["ci95"],
            "failure_upper95": summ["failure"]["any"]["upper95"],
            "failures": summ["failure"]["any"]["count"],
            "status_counts": summ["status_counts"],
            "p95_peak_xi_m": summ["metrics"]["peak_xi_m"]["p95"],
            "p95_peak_force_err_N": summ["metrics"]["peak_force_err_N"]["p95"],
            "p95_peak_eqv": summ["metrics"]["peak_eqv"]["p95"]}


def evaluation(tune_case: Tune, rows: dict) -> dict:
    """tune.json's ``heldout`` from the before and after rows (:func:`heldout_row`)."""
    b, a = rows["before"], rows["after"]
    return {"draws": tune_case.settings["heldout_draws"], "seed": tune_case.settings["heldout_seed"],
            "cvar_alpha": tune_case.settings["cvar_alpha"], **rows,
            "cvar_J_change": a["cvar_J"] / b["cvar_J"] - 1.0 if b["cvar_J"] else float("nan"),
            "failure_probability_change": a["failure_probability"] - b["failure_probability"]}


def evaluation_rows(rows: dict) -> dict:
    """evaluation.csv's rows {before, after: the scalar columns of :func:`heldout_row`}."""
    cols = [k for k, v in rows["before"].items() if not isinstance(v, (dict, list))]
    return {name: {k: rows[name][k] for k in cols} for name in ("before", "after")}


def format_evaluation(ev: dict) -> str:
    a = ev["cvar_alpha"]
    lines = [f"held-out evaluation, {ev['draws']} draws (seed {ev['seed']}):",
             f"  {'':8s} {'CVaR_' + str(a) + ' J':>12s} {'mean J':>10s} {'failure p':>10s} {'95 % CI (Wilson)':>19s} "
             f"{'95 % upper (C-P)':>17s}"]
    for name in ("before", "after"):
        r = ev[name]
        lines.append(f"  {name:8s} {r['cvar_J']:12.5g} {r['mean_J']:10.5g} {r['failure_probability']:10.4f} "
                     f"  [{r['failure_ci95'][0]:.4f}, {r['failure_ci95'][1]:.4f}]  {r['failure_upper95']:15.4f}")
    lines.append(f"  CVaR change {100 * ev['cvar_J_change']:+.1f} %, failure probability change "
                 f"{ev['failure_probability_change']:+.4f}")
    if "rare" in ev:
        from .report import rare_line
        lines.append(f"  the tuned gains by {rare_line(ev['rare'])}")
    return "\n".join(lines)
