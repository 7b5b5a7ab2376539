"""``jaxhybrid reproduce``: the paper case and its three ablations, metrics, series, figures."""
from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np

from ..control.task import tangent_basis
from ..errors import ConfigError
from ..files import write_atomic, write_text
from ..loop import metrics, scenario
from ..control.law import BASELINES
from ..loop.rollout import simulate
from . import config as config_mod
from . import report, run_folder
from . import tables
from .tables import write_rows

# Each ablation is an override of the base config (the paper case, or the user's).
ABLATIONS = {
    "paper": {},
    "classical": {"controller": {"hybrid_law": "classical"}},
    "no_kinematic_adaptation": {"gains": {"Gamma_p": 0.0}},
    "no_force_adaptation": {"gains": {"gamma_f": 0.0}},
}
# The baselines (control.law, docs/laws.md) on the same case: --runs admittance pi_force.
BASELINE_RUNS = {name: {"controller": {"law": name}} for name in BASELINES}
# With a dynamic plant (the cascade, §5) the Slotine–Li adaptation can be switched off too.
DYNAMIC_ABLATIONS = {"no_dynamic_adaptation": {"gains": {"Gamma_d": 0.0}}}
ALL_RUNS = {**ABLATIONS, **DYNAMIC_ABLATIONS, **BASELINE_RUNS}

TABLE_COLUMNS = [("status", "status", "{}"), ("t_contact_s", "t_contact [s]", "{:.3f}"),
                 ("peak_xi_m", "peak xi [mm]", "{:.3f}", 1e3), ("rms_xi_m", "rms xi [mm]", "{:.3f}", 1e3),
                 ("peak_force_err_N", "peak df [N]", "{:.3f}"), ("rms_force_err_N", "rms df [N]", "{:.3f}"),
                 ("peak_eqv", "peak eqv", "{:.2e}"), ("rms_eqv", "rms eqv", "{:.2e}"),
                 ("settle_time_s", "settle [s]", "{:.2f}"), ("k_hat_s_final", "k_hat_s [N/m]", "{:.0f}"),
                 ("min_sigma_jhat", "min sigma(J_hat)", "{:.3f}"), ("peak_sigma", "peak |sigma|", "{:.2e}"),
                 ("peak_tau_Nm", "peak |tau| [Nm]", "{:.1f}")]


def run_case(cfg: dict):
    """Simulate one resolved config: (metrics dict, dict of numpy time series)."""
    lc, params, draw = scenario.build(cfg)
    summ, rec = simulate(lc, params, draw)
    jax.block_until_ready(summ)
    m = metrics.summary_to_dict(summ)
    m["robust_modification"] = robust_modification(cfg)
    m["ik"] = cfg["controller"]["ik"] if cfg["controller"]["ik"] == "inverse" else \
        f"dls(damping={cfg['controller']['dls_damping']:g})"
    m["plant"] = cfg["plant"]["kind"]
    m["horizon_s"] = cfg["integrator"]["duration"]
    m["dt_s"] = cfg["integrator"]["dt"]
    m["integrator"] = cfg["integrator"]["method"] if cfg["plant"]["kind"] == "kinematic" else \
        f"sampled+mj_step({cfg['plant']['integrator']})"
    if cfg["plant"]["kind"] != "kinematic":
        c = cfg["controller"]
        m["reference_accel"] = c["reference_accel"]
        m["torque_limit_Nm"] = c["torque_limit"] if np.any(np.asarray(c["torque_limit"]) > 0) else None
    series = {k: np.asarray(v) for k, v in rec._asdict().items()}
    return m, series


def robust_modification(cfg: dict) -> str:
    c = cfg["controller"]
    mods = ["projection"]
    if c["sigma_mod"] > 0:
        mods.append(f"sigma_mod({c['sigma_mod']:g})")
    if c["dead_zone"] > 0:
        mods.append(f"dead_zone({c['dead_zone']:g} N)")
    return "+".join(mods)


def table_cells(results: dict) -> tuple[list[str], list[list[str]]]:
    """The per-run metrics table (:data:`TABLE_COLUMNS`) as (header, rows of formatted cells):
    the console's table and report.md's."""
    head = ["run"] + [c[1] for c in TABLE_COLUMNS]
    rows = []
    for name, m in results.items():
        row = [name]
        for col in TABLE_COLUMNS:
            v = m.get(col[0])
            if v is None:
                row.append("-")
                continue
            v = v * col[3] if len(col) > 3 else v
            row.append(col[2].format(v))
        rows.append(row)
    return head, rows


def format_table(results: dict) -> str:
    head, rows = table_cells(results)
    w = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    fmt = lambda r: "  ".join(x.rjust(w[i]) if i else x.ljust(w[i]) for i, x in enumerate(r))
    return "\n".join([fmt(head), fmt(["-" * x for x in w])] + [fmt(r) for r in rows])


def default_runs(plant: str) -> list[str]:
    return list(ABLATIONS) + ([] if plant == "kinematic" else list(DYNAMIC_ABLATIONS))


def check_runs(runs) -> None:
    """The --runs names (None: the defaults) must be runs of :data:`ALL_RUNS`."""
    bad = [r for r in (runs or []) if r not in ALL_RUNS]
    if bad:
        raise ConfigError(f"--runs {bad[0]!r}: unknown run; allowed: {', '.join(ALL_RUNS)}", field="--runs")


def run_configs(base: dict, runs=None) -> dict:
    """{run name: its resolved config}: each run of ``runs`` (None: :func:`default_runs`) as its
    ablation's override of the resolved ``base``; checked before any compilation."""
    check_runs(runs)
    runs = default_runs(base["plant"]["kind"]) if runs is None else list(runs)
    if base["plant"]["kind"] == "kinematic" and any(r in DYNAMIC_ABLATIONS for r in runs):
        raise ConfigError("run 'no_dynamic_adaptation' needs a dynamic plant (--plant chain or mjx)", field="--runs")
    return {name: config_mod.resolve(base, ALL_RUNS[name]) for name in runs}


def reproduce(out_dir: str | Path = "runs/reproduce", config_file: str | Path | None = None,
              overrides: dict | None = None, runs=None, figures: bool = True,
              log=print, gains_file: str | Path | None = None, table_format: str = "csv",
              video: bool = False) -> dict:
    """Run the paper case (or the config file's case) and the ablations; write the run folder.

    ``runs=None``: the four ablations of the kinematic scheme, plus ``no_dynamic_adaptation``
    when ``plant.kind`` is a dynamic plant. ``gains_file``: a [gains] table (e.g. ``jaxhybrid
    tune``'s gains.toml) applied over the config file. ``table_format``: "csv" or "parquet",
    the format of the metrics table (``--format``). ``video``: also render the paper run (the
    first run where ``paper`` is not among them) to ``RUN.mp4`` (``jaxhybrid animate``)."""
    check_runs(runs)  # before any work
    fmt = tables.table_format(table_format)
    if video:
        from . import render
        render.check_can_render()  # a machine that cannot render says so before any compilation
    gains = config_mod.load_gains(gains_file) if gains_file else None
    base = config_mod.resolve(config_file, gains, overrides)  # validation before any compilation
    cfgs = run_configs(base, runs)
    out = Path(out_dir)
    with run_folder.claim(out, "reproduce"):  # a reproduce folder, locked until the run ends
        return _reproduce_claimed(out, base, cfgs, fmt, figures, video, log)


def _reproduce_claimed(out: Path, base: dict, cfgs: dict, fmt: str, figures: bool, video: bool, log) -> dict:
    write_text(out / "config.toml", config_mod.to_toml(base))
    t_all = time.perf_counter()
    results, series = compute(cfgs, log)
    write_folder(out, base, cfgs, results, series, fmt, figures, video, log, t_all)
    return results


def compute(cfgs: dict, log=None) -> tuple[dict, dict]:
    """Simulate every run of ``cfgs`` {name: resolved config}: ({name: metrics dict}, {name: its
    time series}) (:func:`run_case`); ``log``: a line per run (None: silent). Writes nothing."""
    results, series = {}, {}
    for i, (name, cfg) in enumerate(cfgs.items()):
        t0 = time.perf_counter()
        results[name], series[name] = run_case(cfg)
        if log is not None:
            log(f"[{i + 1}/{len(cfgs)}] {name}: {results[name]['status']} ({time.perf_counter() - t0:.1f} s)")
    return results, series


def write_folder(out: Path, base: dict, cfgs: dict, results: dict, series: dict, fmt: str = "csv",
                 figures: bool = True, video: bool = False, log=print, t_all: float | None = None) -> None:
    """Write a reproduce run folder from computed runs (the command's and ``ReproduceResult.save``'s
    one writer; config.toml is the caller's, written first): metrics.json, the metrics table,
    timeseries.npz, the figures (and the video), report.md. The caller holds the folder's claim."""
    t_all = time.perf_counter() if t_all is None else t_all
    log = log or (lambda line: None)
    write_text(out / "metrics.json", json.dumps(results, indent=2))
    write_rows(out / "metrics", metric_rows(results), index="run", fmt=fmt)
    write_atomic(out / "timeseries.npz", lambda fh: np.savez_compressed(
        fh, **{f"{run}/{k}": v for run, s in series.items() for k, v in s.items()}))
    if figures:
        paper_figures(base, results, series, out)
    if video:
        from . import video as video_mod
        shown = "paper" if "paper" in results else next(iter(results))
        t_video = time.perf_counter()
        path = video_mod.animate(out, shown)
        log(f"wrote {path} ({time.perf_counter() - t_video:.1f} s)")
    report.write_reproduce(out, base, cfgs, results, table_cells(results), figures, time.perf_counter() - t_all)
    log(format_table(results))
    log(f"wrote {out}/ (metrics.json, metrics.{fmt}, timeseries.npz, config.toml, figures, report.md) "
        f"in {time.perf_counter() - t_all:.1f} s")


def metric_rows(results: dict) -> dict:
    """{run: its metrics as flat table columns} (the metrics table's rows, :func:`flat_columns`)."""
    return {name: flat_columns(m) for name, m in results.items()}


def paper_figures(base: dict, results: dict, series: dict, out: Path | None = None) -> list:
    """Figs. 1-3 (and 4 for a dynamic plant) of the runs: written into ``out`` (their paths), or,
    with ``out=None``, returned as open matplotlib Figures (a notebook's ``result.plot()``)."""
    from . import figures as fig
    sc = base["scenario"]
    lc, _, draw = scenario.build(base)
    surf = jax.tree_util.tree_map(np.asarray, draw.truth.contact.surface)
    loaded = scenario.robot_of(base)  # a parameter's label in the model file (the paper's l_j), else its name
    names = [rf"$\hat {lab}$" if lab else p for p, lab in zip(loaded.robot.parameters, loaded.labels)]
    return fig.write_paper_figures(series, out, f_d=sc["f_d"], links_true=np.asarray(sc["links"]),
                                   k_s_true=sc["stiffness"], cylinder=surf,
                                   t_contact=results[next(iter(results))].get("t_contact_s"),
                                   basis=tangent_basis(lc.controller.approach), parameter_names=names)


def flat_columns(m: dict) -> dict:
    """One run's metrics as table columns: a vector metric becomes name_1, name_2, ... (pandas-ready)."""
    out = {}
    for k, v in m.items():
        if isinstance(v, list):
            out.update({f"{k}_{i + 1}": x for i, x in enumerate(v)})
        else:
            out[k] = v
    return out
