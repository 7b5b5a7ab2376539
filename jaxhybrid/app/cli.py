"""The ``jaxhybrid`` command line."""
from __future__ import annotations

import argparse
import json
import sys

from ..errors import ConfigError, DisplayError, RunError


def _add_reproduce(sub):
    p = sub.add_parser("reproduce", help="run the paper case and its ablations, write metrics and figures",
                       description="Run the paper case (or the case a TOML config describes) and three "
                                   "ablations: classical hybrid law, Gamma_p = 0, gamma_f = 0. Writes "
                                   "metrics.json, metrics.csv, timeseries.npz, config.toml and Fig. 1-3 "
                                   "PNGs to --out.")
    p.add_argument("--out", default="runs/reproduce", help="run folder (default: runs/reproduce)")
    p.add_argument("--config", help="TOML file overriding any [scenario], [plant], [gains], [controller], "
                                    "[integrator] or [metrics] setting (see `jaxhybrid config`)")
    p.add_argument("--runs", nargs="+", default=None, metavar="RUN",
                   help="subset of: paper classical no_kinematic_adaptation no_force_adaptation "
                        "no_dynamic_adaptation (the last needs a dynamic plant; default: all that apply), and "
                        "the baselines admittance pi_force and impedance (a dynamic plant's; docs/laws.md; not "
                        "run by default)")
    p.add_argument("--plant", choices=["kinematic", "chain", "mjx"], default=None,
                   help="plant.kind: the kinematic scheme (eq. 5, default) or the dynamic cascade (§5) "
                        "on the pure-JAX chain or on MuJoCo MJX")
    p.add_argument("--duration", type=float, default=None,
                   help="integrator.duration [s] (a shorter horizon, e.g. for --plant mjx on a CPU; "
                        "metrics.json records horizon_s)")
    _add_gains(p)
    _add_outputs(p, "metrics")
    p.add_argument("--video", action="store_true",
                   help="also render the paper run to paper.mp4 with MuJoCo's offscreen renderer (as `jaxhybrid "
                        "animate`; ~25 s for 30 s of motion on 2 cores)")
    _add_cache(p)


def _add_video(sub):
    short = "render a reproduce run to MP4 (or GIF): the arm, the surface, the path, the force"
    p = sub.add_parser("animate", help=short,
                       description="Render a recorded run of a `jaxhybrid reproduce` folder with MuJoCo's offscreen "
                                   "renderer: the true arm and surface, the desired path (green), the path so far "
                                   "(orange), the measured contact force as an arrow (red), the time and the errors. "
                                   "MP4 through imageio-ffmpeg, GIF where ffmpeg is missing or --out ends in .gif. "
                                   "Without a display it renders with EGL (MUJOCO_GL=egl) or OSMesa.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder of `jaxhybrid reproduce`")
    p.add_argument("--run", default=None, metavar="NAME", help="which run (default: the first, paper)")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="the video file, .mp4 or .gif (default: RUN_DIR/NAME.mp4)")
    p.add_argument("--fps", type=float, default=30.0, help="frames per second (default 30)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed, times real time (default 1)")
    p.add_argument("--size", default="640x480", metavar="WxH", help="frame size in pixels (default 640x480)")
    p.add_argument("--still", type=float, default=None, metavar="SECONDS",
                   help="write one frame, at this time of the run, as a PNG instead of a video "
                        "(default --out: RUN_DIR/NAME_tSECONDS.png)")
    p = sub.add_parser("view", help="replay a reproduce run in MuJoCo's interactive viewer (needs a display)",
                       description="Replay a recorded run of a `jaxhybrid reproduce` folder in mujoco.viewer, with "
                                   "the paths and the force arrow, in real time (looping until the window closes).")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder of `jaxhybrid reproduce`")
    p.add_argument("--run", default=None, metavar="NAME", help="which run (default: the first, paper)")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed, times real time (default 1)")


def _add_outputs(p, tables: str, quiet: str | None = None) -> None:
    """--no-figures, --quiet (where the command has progress: its help ``quiet``) and --format (the
    ``tables`` the command writes), the same on every command that writes a run folder."""
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    if quiet is not None:
        p.add_argument("--quiet", action="store_true", help=quiet)
    p.add_argument("--format", default="csv", metavar="FORMAT",
                   help=f"the tables' format ({tables}): csv (the default) or parquet (needs pyarrow: "
                        "pip install 'jaxhybrid[parquet]')")


def _size(text: str) -> tuple[int, int]:
    """--size WxH as (width, height); anything else names the flag."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size {text!r}: give the frame size as WIDTHxHEIGHT, e.g. 640x480",
                          field="--size") from None
    return w, h


def _add_bench(sub):
    p = sub.add_parser("bench", help="measure closed-loop env-steps/s, write bench.json",
                       description="Time the closed loop (RK4) after warm-up: median of repeats, "
                                   "compile time apart, machine recorded.")
    p.add_argument("--out", default="runs/bench", help="output folder (default: runs/bench)")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024], help="batch sizes")
    p.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"])
    p.add_argument("--repeats", type=int, default=3, help="timed repeats per point (>= 3)")
    p.add_argument("--seconds", type=float, default=1.0, help="target wall time of one repeat")
    p.add_argument("--robot", default=None, metavar="NAME",
                   help="robot.model of the kinematic, plant and cascade schemes: paper (default), ur5e, panda "
                        "or an MJCF file")
    p.add_argument("--schemes", nargs="+", default=None, metavar="SCHEME",
                   help="subset of: kinematic plant-chain cascade-chain plant-mjx cascade-mjx sweep-block tune-grad "
                        "tune-grad-chain tune-step tune-cmaes queue (default: all)")
    p.add_argument("--roofline", action="store_true",
                   help="also measure this machine's roofs (multiply-add GFLOP/s; L2, L3 and memory GB/s) per dtype, "
                        "each kinematic, plant and cascade scheme's XLA cost per env-step, and write roofline.png")
    p.add_argument("--profile", action="store_true",
                   help="also trace each kinematic, plant and cascade scheme's step program (jax.profiler) and "
                        "write its kernels by time to kernels.csv")
    p.add_argument("--guard", default="period",
                   help="period or step: integrator.guard of the loop, sweep-block and tune-cmaes schemes: the "
                        "non-finite guard once per record period (default) or every step")


def _add_sweep(sub):
    p = sub.add_parser("sweep", help="Monte-Carlo robustness sweep: per-draw table, summary, figures",
                       description="Draw N robots and initial estimates from the config's [uncertainty] "
                                   "model (default: the paper's levels, links +-20 %%, stiffness +-50 %%), "
                                   "simulate them in vmapped, jitted blocks on every device, and write "
                                   "DIR/draws.csv, DIR/summary.json, DIR/envelopes.csv and figures. "
                                   "Interrupted (even kill -9), the same command resumes; the result is "
                                   "bit-identical to an uninterrupted run.")
    p.add_argument("--config", help="TOML: [sweep], [uncertainty.NAME] and any experiment section "
                                    "(see `jaxhybrid config` and docs/sweeps.md)")
    p.add_argument("--draws", type=int, default=None, help="sweep.draws (default 4096)")
    p.add_argument("--out", default="runs/sweep", help="run folder (default: runs/sweep)")
    p.add_argument("--seed", type=int, default=None, help="sweep.seed")
    p.add_argument("--chunk", type=int, default=None, help="sweep.chunk: draws per checkpoint file")
    p.add_argument("--block", type=int, default=None, help="sweep.block: draws per device per compiled call")
    p.add_argument("--memory-budget", type=float, default=None, metavar="MIB",
                   help="sweep.memory_budget_mb: device memory for the blocks in flight, per device")
    _add_gains(p)
    p.add_argument("--grid", metavar="NAME=V1,V2,...",
                   help="a stability-margin sweep over one drawable setting (e.g. delay=0,1,2,4,8): draw i runs "
                        "value i %% (number of values), the other settings drawn from [uncertainty] as for draw "
                        "i // (number of values); writes DIR/margin.csv and DIR/margin.png (the same as "
                        "[uncertainty.NAME] dist = 'grid', mode = 'absolute', values = [...])")
    p.add_argument("--method", default=None, choices=("mc", "subset", "ce"),
                   help="rare.method: mc, the plain Monte-Carlo sweep (default); subset, subset simulation; ce, "
                        "cross-entropy importance sampling: a failure probability far below 1/draws with its "
                        "CoV and interval (the [rare] table; docs/rare.md)")
    _add_margin(p, "rare.margin: the failure a rare-event study counts")
    _add_outputs(p, "draws, envelopes, margin", quiet="no progress bar")
    _add_cache(p)
    _add_ignore_provenance(p, "sweep.json", "CPU instruction set")
    q = p.add_argument_group("work queue (any number of independent workers on one run folder; docs/sweeps.md)")
    q.add_argument("--worker", action="store_true",
                   help="join the folder's work queue: claim chunks until none is missing, alongside any other "
                        "workers of the same command on any machine that sees the folder; a worker that dies "
                        "leaves its chunks to the others once its lease ends; whichever worker finds every chunk "
                        "present writes the table and the report, once")
    q.add_argument("--shard", default=None, metavar="K/N",
                   help="with --worker: task K of N of a job array (e.g. K=$SLURM_ARRAY_TASK_ID): try the chunks "
                        "k mod N = K first, then help with the rest (implies --worker)")
    q.add_argument("--lease", type=float, default=None, metavar="S",
                   help="with --worker: seconds a claim holds without renewal (default 120; renewed every third)")
    _add_cluster(p, "each block of draws (each level's, with --method subset|ce) is a task")
    # jaxhybrid 0.2's jax.distributed processes: the work queue replaced them; said so if given
    for flag in REMOVED_SWEEP_FLAGS:
        p.add_argument(flag, default=None, help=argparse.SUPPRESS)


def _add_cluster(p, what: str) -> None:
    r = p.add_argument_group("cluster (a task engine; docs/sweeps.md)")
    r.add_argument("--executor", default="local", choices=("local", "ray"),
                   help=f"local: this process's devices (default); ray: {what} on a Ray cluster (retried "
                        f"elsewhere when its worker dies; this command writes the folder; needs "
                        f"pip install 'jaxhybrid[ray]')")
    r.add_argument("--address", default=None, metavar="ADDR",
                   help="with --executor ray: the cluster (auto: the one `ray start` runs on this machine; "
                        "HOST:6379; ray://HOST:10001); default $RAY_ADDRESS, else a local Ray instance")
    r.add_argument("--retries", type=int, default=None, metavar="N",
                   help="with --executor ray: reruns of a task whose worker process or node died (default 3)")


FALSIFY_HELP = ("Minimise a draw's failure margin (negative = failed) over the box of the config's [uncertainty] "
                "distributions: projected gradient descent (optax Adam, forward-mode gradient through the whole "
                "rollout) from the worst draws of a small screen, with CMA-ES where the gradient is zero or not "
                "finite. Writes DIR/worst.csv, history.csv, worst_1.toml .. worst_K.toml (each a config that "
                "`jaxhybrid reproduce` runs as is), summary.json and report.md. Interrupted, the same command "
                "resumes to the identical result (docs/rare.md).")


def _add_falsify(sub):
    p = sub.add_parser("falsify", description=FALSIFY_HELP, help="find the worst robot in the uncertainty box by "
                       "gradient descent through the rollout; write worst_1.toml for reproduce")
    p.add_argument("--config", help="TOML: a sweep config ([uncertainty.NAME], [sweep], any experiment section) "
                                    "with an optional [falsify] table (see `jaxhybrid config`)")
    p.add_argument("--out", default="runs/falsify", help="run folder (default: runs/falsify)")
    _add_gains(p)
    _add_margin(p, "falsify.margin: the failure to find")
    p.add_argument("--starts", type=int, default=None, help="falsify.starts: searches, from the screen's worst draws")
    p.add_argument("--screen", type=int, default=None, help="falsify.screen: the sweep's draws that pick the starts")
    p.add_argument("--iterations", type=int, default=None, help="falsify.iterations: gradient steps per start")
    _add_outputs(p, "worst, history", quiet="no progress lines")
    _add_cache(p)
    _add_ignore_provenance(p, "falsify.json", "CPU instruction set")


def _falsify(args) -> int:
    from . import config as config_mod
    from . import falsify, sweep
    over = _given(margin=args.margin, starts=args.starts, screen=args.screen, iterations=args.iterations)
    gains = config_mod.load_gains(args.gains) if args.gains else None
    sweep_case = sweep.resolve(args.config, gains, {"falsify": over} if over else None)
    falsify.run(args.out, sweep_case, progress=not args.quiet, figures=not args.no_figures,
                table_format=args.format, ignore_provenance=args.ignore_provenance)
    return 0


def _add_gains(p):
    p.add_argument("--gains", metavar="FILE", help="a [gains] TOML (e.g. DIR/gains.toml of `jaxhybrid tune`) "
                                                 "applied over --config")


def _add_margin(p, what: str):
    # the kinds of jaxhybrid.loop.metrics.MARGIN_KINDS (named here: the parser imports no JAX; tests/test_cli.py
    # checks the two agree); the config's check names them too
    p.add_argument("--margin", default=None, metavar="KIND",
                   help=f"{what} (any, or one kind: {', '.join(MARGIN_NAMES)})")


MARGIN_NAMES = ("non_finite", "singular", "joint_limit", "contact_lost", "no_contact", "too_short", "saturated")


def _add_cache(p):
    p.add_argument("--compile-cache", default=None, metavar="DIR|off",
                   help="JAX's persistent compilation cache: a repeat run loads its compiled programs from here "
                        "(default: $JAXHYBRID_COMPILE_CACHE, else the user's cache folder, ~/.cache/jaxhybrid/xla; "
                        "'off' disables it)")


def _given(**flags) -> dict:
    """The command-line overrides that were given (a flag left out keeps the config's value)."""
    return {k: v for k, v in flags.items() if v is not None}


def _add_tune(sub):
    p = sub.add_parser("tune", help="tune gains by gradient descent (or CMA-ES) over uncertain robots; write "
                                    "gains.toml",
                       description="Tune the [tune] gains with optax on the gradient of the cost J through "
                                   "the whole rollout (or with CMA-ES on J alone: --method cmaes), over a training "
                                   "batch of draws from [uncertainty] "
                                   "(mean or CVaR of J), then evaluate the initial and the tuned gains on "
                                   "held-out draws with the sweep. Writes DIR/gains.toml (for --gains), "
                                   "history.csv, loss.png, tune.json, evaluation.csv and heldout/. "
                                   "Interrupted, the same command resumes from DIR/checkpoint.npz on the "
                                   "same trajectory.")
    p.add_argument("--config", help="TOML: [tune], [tune.cost], [uncertainty.NAME], [sweep] and any experiment "
                                    "section (see docs/tuning.md)")
    p.add_argument("--out", default="runs/tune", help="run folder (default: runs/tune)")
    p.add_argument("--iterations", type=int, default=None, help="tune.iterations")
    p.add_argument("--batch", type=int, default=None, help="tune.batch: training draws per iteration")
    p.add_argument("--heldout-draws", type=int, default=None, help="tune.heldout_draws (0: no evaluation)")
    p.add_argument("--heldout-method", default=None, choices=("mc", "subset", "ce"),
                   help="tune.heldout_method: subset or ce adds a rare-event study of the tuned gains' failure "
                        "probability to the held-out evaluation (the [rare] settings; docs/rare.md)")
    p.add_argument("--method", default=None,
                   help="tune.method: gradient (optax on the gradient, the default) or cmaes (CMA-ES, the "
                        "gradient-free baseline over the same log-gains, box and objective)")
    p.add_argument("--adversarial-rounds", type=int, default=None,
                   help="tune.adversarial_rounds: after training, this many rounds of falsify (the [falsify] "
                        "table), adding its tune.adversarial_points worst points to every batch, and training "
                        "tune.iterations more (DIR/adversarial/round_R; docs/tuning.md)")
    _add_outputs(p, "history, evaluation and the held-out sweeps'", quiet="no progress lines")
    _add_cache(p)
    _add_ignore_provenance(p, "checkpoint.npz and tune.json", "CPU instruction set or device count")
    _add_cluster(p, "the held-out sweeps' blocks and CMA-ES's candidate groups are tasks (the gradient steps stay "
                    "here)")


def _add_compare(sub):
    from .compare import DEFAULT_LAWS
    p = sub.add_parser("compare", help="control laws on the same uncertain robots: paired tables and figures",
                       description="Run each law of --laws on the same draws of [uncertainty] (a sweep per law; "
                                   "with --tuned each law first tuned on the same training draws, then evaluated "
                                   "on the same held-out draws) and compare them: failure probability with its "
                                   "bounds, CVaR of the cost J, peak errors p50/p95/p99, time to contact, and the "
                                   "paired differences against the first law with their bootstrap intervals and "
                                   "exact sign / McNemar tests. Writes DIR/comparison.csv, paired.csv, "
                                   "compare.json, report.md, compare_envelopes.png and laws/<law>/ (docs/laws.md).")
    p.add_argument("--config", help="TOML: the experiment, [uncertainty.NAME], [sweep], [tune], [tune.cost], "
                                    "[compare] (laws; [compare.tune.<law>]: that law's [tune] settings)")
    p.add_argument("--laws", nargs="+", default=None, metavar="LAW",
                   help="controller.law values, the first the reference: paper classical admittance pi_force "
                        "impedance or FILE.py:FUNCTION (default: the config's [compare] laws, else "
                        + " ".join(DEFAULT_LAWS) + ")")
    p.add_argument("--out", default="runs/compare", help="run folder (default: runs/compare)")
    p.add_argument("--draws", type=int, default=None, help="the compared draws (sweep.draws; with --tuned "
                                                            "tune.heldout_draws)")
    p.add_argument("--tuned", action="store_true", help="tune each law first (its own gains; [tune])")
    _add_outputs(p, "comparison, paired and the sweeps'", quiet="no progress bars")
    _add_cache(p)


def _compare(args) -> int:
    from . import compare
    cmp = compare.resolve(args.config, laws=args.laws, tuned=args.tuned, draws=args.draws)
    result = compare.run(args.out, cmp, progress=not args.quiet, figures=not args.no_figures,
                         table_format=args.format)
    print(compare.format_table(result))
    print(f"wrote {args.out}/ (comparison, paired, compare.json, report.md, laws/)")
    return 0


def _add_ignore_provenance(p, where, what):
    p.add_argument("--ignore-provenance", action="store_true",
                   help="resume a run folder although it was started with other library versions, XLA_FLAGS, "
                        f"x64 mode, {what} (refused by default: the numbers may differ in round-off; {where} "
                        f"records both)")


def _tune(args) -> int:
    from . import tune
    over = _given(iterations=args.iterations, batch=args.batch, heldout_draws=args.heldout_draws, method=args.method,
                  heldout_method=args.heldout_method, adversarial_rounds=args.adversarial_rounds)
    tune_case = tune.resolve(args.config, {"tune": over} if over else None)
    tune.run(args.out, tune_case, progress=not args.quiet, figures=not args.no_figures,
             ignore_provenance=args.ignore_provenance, table_format=args.format, ray=args.ray_settings)
    return 0


# Flags of jaxhybrid 0.2 that are gone, with what replaced them (exit 2 with this, not "unrecognized").
REMOVED_SWEEP_FLAGS = ("--coordinator", "--num-processes", "--process-id")
REMOVED_SWEEP_HINT = ("removed in jaxhybrid 0.3 with the jax.distributed processes: the work queue replaces them; "
                      "run `jaxhybrid sweep ... --shard K/P` as process K of P (any order, late or twice; "
                      "docs/sweeps.md)")


def _removed_flags(args) -> None:
    for flag in REMOVED_SWEEP_FLAGS:
        if getattr(args, flag.lstrip("-").replace("-", "_"), None) is not None:
            raise ConfigError(f"{flag}: {REMOVED_SWEEP_HINT}", field=flag)


def _sweep(args) -> int:
    from . import config as config_mod
    from . import sweep
    over = _given(draws=args.draws, seed=args.seed, chunk=args.chunk, block=args.block,
                  memory_budget_mb=args.memory_budget)
    gains = config_mod.load_gains(args.gains) if args.gains else None
    grid = sweep.grid_table(args.grid) if args.grid else None
    rare = _given(method=args.method, margin=args.margin)
    sweep_case = sweep.resolve(args.config, gains, {"sweep": over} if over else None, grid,
                               {"rare": rare} if rare else None)
    sweep.run(args.out, sweep_case, progress=not args.quiet, figures=not args.no_figures,
              ignore_provenance=args.ignore_provenance, table_format=args.format, worker=_worker(args),
              ray=args.ray_settings)
    return 0


def _ray(args):
    """The --executor ray, --address and --retries flags as an app.cluster.RaySettings (None: local)."""
    from .cluster import RaySettings, import_ray
    if args.executor != "ray":
        for flag, value in (("--address", args.address), ("--retries", args.retries)):
            if value is not None:
                raise ConfigError(f"{flag}: goes with --executor ray", field=flag)
        return None
    if args.retries is not None and not 0 <= args.retries <= 100:
        raise ConfigError(f"--retries {args.retries}: must be in [0, 100]", field="--retries")
    if getattr(args, "worker", False) or getattr(args, "shard", None) is not None \
            or getattr(args, "lease", None) is not None:
        raise ConfigError("--executor ray and --worker: one or the other (Ray schedules the blocks itself)",
                          field="--executor")
    import_ray()  # not installed: say so now, before any work
    return RaySettings(address=args.address, compile_cache=args.compile_cache,
                       **({"retries": args.retries} if args.retries is not None else {}))


def _worker(args):
    """The --worker, --shard K/N and --lease flags as an app.sweep.Worker (None: no queue)."""
    from .sweep import Worker
    if not (args.worker or args.shard is not None or args.lease is not None):
        return None
    if args.lease is not None and not args.lease > 0:
        raise ConfigError(f"--lease {args.lease:g}: must be > 0 seconds", field="--lease")
    shard = (0, 1)
    if args.shard is not None:
        try:
            k, n = (int(x) for x in args.shard.split("/"))
        except ValueError:
            raise ConfigError(f"--shard {args.shard!r}: must be K/N, two integers (e.g. 3/8)",
                              field="--shard") from None
        if not (n >= 1 and 0 <= k < n):
            raise ConfigError(f"--shard {args.shard}: K must be in [0, N) and N >= 1", field="--shard")
        shard = (k, n)
    return Worker(shard=shard, **({"lease_s": args.lease} if args.lease is not None else {}))


def main(argv=None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    return _main(args)


def parser() -> argparse.ArgumentParser:
    """The whole command line (every subcommand and flag; the docs site's CLI page is its help)."""
    ap = argparse.ArgumentParser(prog="jaxhybrid", description="Adaptive hybrid pose/force control "
                                 "(Leite, Cruz, Lizarralde) as a batched, differentiable JAX simulator.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_reproduce(sub)
    _add_bench(sub)
    _add_sweep(sub)
    _add_tune(sub)
    _add_compare(sub)
    _add_falsify(sub)
    _add_video(sub)
    p = sub.add_parser("export-mjcf", help="write the arm's MJCF (true parameters) with the surface, for MuJoCo's "
                                           "viewer",
                       description="Write the robot's MJCF (the paper's arm: generated from the DH table) with "
                                   "the config's true kinematic parameters and the true surface (a cylinder, sphere or "
                                   "plane geom named 'surface').")
    p.add_argument("path", help="output .xml path")
    p.add_argument("--config", help="TOML config (for the robot, its true parameters and the surface)")
    p = sub.add_parser("status", help="what a sweep's run folder holds: draws done, chunks claimed by which "
                                      "worker, leases ended, time left",
                       description="Read a sweep's run folder without touching the run (no lock, no write): "
                                   "the draws on disk, the work queue's claims (which worker holds which chunk, "
                                   "for how long), the leases that ended (the next worker takes them over), "
                                   "whether the run was finished, and the time left from the chunk files' times.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a sweep's run folder")
    p.add_argument("--json", action="store_true", help="print the state as JSON")
    p = sub.add_parser("config", help="print every setting with its default and allowed range",
                       description="Print all settings, or with --config the resolved configuration. A "
                                   "sweep or tune file (one with [sweep], [uncertainty] or [tune]) is a dry "
                                   "run: its resolved config and the planned work (draws, blocks, memory, "
                                   "estimated time), nothing compiled.")
    p.add_argument("--config", help="resolve and print this TOML config (validates it; a dry run for sweep and "
                                    "tune files)")
    return ap


def _main(args) -> int:
    from .xla_flags import setup_devices, use_compile_cache
    try:
        if args.command == "sweep":
            _removed_flags(args)
        if args.command in ("sweep", "tune"):
            args.ray_settings = _ray(args)  # the cluster flags, before any work
        setup_devices()  # one JAX CPU device per usable core, before any computation
        if hasattr(args, "compile_cache"):  # bench times compiles: it never reads the cache
            use_compile_cache(args.compile_cache)
        return _dispatch(args)
    except ConfigError as e:
        kind = ("run folder error" if isinstance(e, RunError) else "display error" if isinstance(e, DisplayError)
                else "configuration error")
        print(f"jaxhybrid {args.command}: {kind}: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # stdout's reader left (`| head`): not a file-system error (entry() ends quietly)
        raise
    except OSError as e:  # the disk is full, the folder became read-only, ...: what is written is kept
        print(f"jaxhybrid {args.command}: {write_error(e, getattr(args, 'out', None))}", file=sys.stderr)
        return 2


def write_error(exc: OSError, out) -> str:
    """The one line of a file-system error during a run (exit code 2, as for a bad setting): what
    failed, where, and that a rerun resumes (every file is written atomically: nothing half-written
    is left, and a sweep or a tuning run keeps its finished chunks and checkpoints)."""
    import errno
    where = str(exc.filename or out or "the run folder")
    where = where if len(where) <= 200 else where[:200] + "..."
    what = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded", errno.EROFS: "cannot write",
            errno.EACCES: "cannot write", errno.EPERM: "cannot write"}.get(exc.errno, "file system error")
    return (f"{what}: {where}: {exc.strerror or exc}; what was finished is kept: fix that and rerun the same "
            f"command (a sweep or a tuning run resumes)")


def entry() -> None:
    """The console script: :func:`main`, then the process ends with its exit code. A run stopped by
    an error (a full disk, Ctrl-C) may leave device threads inside XLA; a normal interpreter exit
    would then abort in C++ (rc 134) while tearing them down, so the process exits at once instead,
    its output flushed (every file it wrote is already complete: atomic writes)."""
    import os
    import threading
    try:
        rc = main()
    except KeyboardInterrupt:
        print("jaxhybrid: interrupted; what was finished is kept: rerun the same command to resume",
              file=sys.stderr)
        rc = 130
    except BrokenPipeError:  # `jaxhybrid config | head`: the reader left; nothing more to say
        _quiet_stdout()
        rc = 0
    if threading.active_count() > 1:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush into a closed pipe raises
    nothing (the Python documentation's recipe for SIGPIPE)."""
    import os
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


def _check_paths(args) -> None:
    """Where a command writes must be a folder (``--out``) or a file (export-mjcf's path): say so
    before any work, never as a traceback from mkdir or open."""
    from pathlib import Path
    from .run_folder import KINDS as RUN_KINDS, check_path, precheck
    out = getattr(args, "out", None)
    if args.command == "animate":  # its --out is the video file
        if out is not None and Path(out).is_dir():
            raise ConfigError(f"--out {out}: is a directory; give the video's file name (.mp4, .gif; .png "
                              f"with --still)", field="--out")
        return
    if out is not None and args.command in RUN_KINDS:  # the path, the folder's kind, its lock, writable
        worker = args.command == "sweep" and (args.worker or args.shard is not None or args.lease is not None)
        precheck(out, args.command, shared=worker)  # queue workers share the folder
    elif out is not None:
        check_path(out)  # empty, a file, a dangling symlink, a loop, under a file
    if args.command == "export-mjcf" and Path(args.path).is_dir():
        raise ConfigError(f"{args.path}: is a directory; give the .xml file to write", field="path")


def schemas() -> tuple[dict, dict]:
    """(the experiment's sections, the sweep's, the tuner's and the comparison's: [sweep], [rare],
    [falsify], [tune], [tune.cost], [compare]), each {section: {name: Field}}: every setting a config
    file may hold (``jaxhybrid config`` and the docs site's configuration page print these)."""
    from . import config as cm
    from . import sweep, tune
    from .compare_schema import COMPARE_SCHEMA
    return cm.SCHEMA, {"sweep": sweep.SWEEP_SCHEMA, "rare": sweep.RARE_SCHEMA, "falsify": sweep.FALSIFY_SCHEMA,
                       "tune": tune.TUNE_SCHEMA, "tune.cost": tune.COST_SCHEMA, "compare": COMPARE_SCHEMA}


def _config(args) -> int:
    """``jaxhybrid config``: every setting, or the resolved --config; for a sweep or tune file a
    dry run with the planned work."""
    from . import config as cm
    from . import sweep, tune
    if not args.config:
        experiment, others = schemas()
        print(cm.describe(experiment))
        print(cm.describe(others))
        print("# [uncertainty.NAME]: the drawn settings, see docs/sweeps.md; [tune] gains = [...]: "
              "the tuned gains, see docs/tuning.md; [compare.tune.<law>]: that law's [tune] settings, see "
              "docs/laws.md")
        return 0
    import jax
    doc = cm.load_toml(args.config)
    if "tune" in doc:
        tune_case = tune.resolve(args.config)
        print(tune.snapshot(tune_case))
        print(sweep.format_work(tune.planned_work(tune_case, len(jax.devices())), "planned tuning work"))
    elif "sweep" in doc or "uncertainty" in doc or "rare" in doc or "falsify" in doc:
        sweep_case = sweep.resolve(args.config)
        print(sweep.snapshot(sweep_case))
        if sweep.rare_method(sweep_case) != "mc":
            print(f"# a rare-event study ({sweep.rare_method(sweep_case)}): its simulations depend on the levels it "
                  f"needs (docs/rare.md)")
        else:
            print(sweep.format_work(sweep.planned_work(sweep_case, len(jax.devices()))))
    else:
        cfg = cm.resolve(args.config)
        print(cm.to_toml(cfg))
        print(describe_robot(cm.load_robot(cfg["robot"])))
    return 0


def describe_robot(loaded) -> str:
    """Comment lines naming the robot's joints and the entries of a_k (scenario.links)."""
    r = loaded.robot
    base, other, seen_joint = [], [], False
    for lk in r.links + (r.tool,):
        for c, i, v in zip("xyz", lk.offset_index, lk.offset_const):
            if i < 0 and v != 0.0:
                (other if seen_joint else base).append(f"{lk.name}.{c} = {v:g}")
        seen_joint = seen_joint or lk.joint is not None
    mount = "" if loaded.mount is None else f" (on body {loaded.mount.body} at {list(loaded.mount.offset)})"
    lines = [f"# robot {r.name}: {r.n} joints ({', '.join(r.joints)}); base frame: "
             f"{loaded.base_name or 'the world'}; tool site: {r.tool.name}{mount}",
             f"# kinematic parameters a_k (scenario.links, in order): {', '.join(r.parameters)} (the adapted ones)"]
    if base:
        lines.append(f"# fixed, the base's (before the first joint: they move the arm rigidly, Y_p has no column "
                     f"for them): {', '.join(base)}")
    if other:
        lines.append(f"# fixed (not in robot.parameters): {', '.join(other)}")
    return "\n".join(lines)


def _dispatch(args) -> int:
    _check_paths(args)
    if args.command == "reproduce":
        from .reproduce import reproduce
        over = {}
        if args.plant is not None:
            over["plant"] = {"kind": args.plant}
        if args.duration is not None:
            over["integrator"] = {"duration": args.duration}
        reproduce(args.out, args.config, overrides=over or None, runs=args.runs, figures=not args.no_figures,
                  gains_file=args.gains, table_format=args.format, video=args.video)
        return 0
    if args.command == "bench":
        from .bench import bench
        bench(args.out, batches=args.batches, dtypes=args.dtypes, repeats=args.repeats, seconds=args.seconds,
              schemes=args.schemes, robot=args.robot, roofline=args.roofline, profile=args.profile,
              guard=args.guard)
        return 0
    if args.command == "sweep":
        return _sweep(args)
    if args.command == "tune":
        return _tune(args)
    if args.command == "compare":
        return _compare(args)
    if args.command == "falsify":
        return _falsify(args)
    if args.command == "status":
        from . import status
        state = status.read(args.run_dir)
        print(json.dumps(state, indent=1) if args.json else status.format_status(state))
        return 0
    if args.command == "animate":
        from .video import animate
        path = animate(args.run_dir, args.run, args.out, _size(args.size), args.fps, args.speed, args.still)
        print(f"wrote {path}")
        return 0
    if args.command == "view":
        from .video import view
        view(args.run_dir, args.run, args.speed)
        return 0
    if args.command == "export-mjcf":
        from pathlib import Path
        from . import config as cm
        from ..files import write_text
        from .scene import true_scene
        path = Path(args.path)
        text = true_scene(cm.resolve(args.config)).mjcf
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, text)
        print(f"wrote {path} (open it with: python -m mujoco.viewer --mjcf={path})")
        return 0
    if args.command == "config":
        return _config(args)
    raise AssertionError(args.command)


if __name__ == "__main__":
    entry()
