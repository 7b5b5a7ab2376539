"""``jaxhybrid compare`` (issue 37): control laws on the same uncertain robots, paired.

Every law runs the same sweep: the config's [uncertainty] model and [sweep] seed give each draw
its robot, surface and noise whatever the law, so draw i of one law meets the robot of draw i of
another (the drawn columns of every law's draws table are compared before the statistics, a
mismatch is an error). With ``tuned`` each law is first tuned (``jaxhybrid tune``, its own gains:
the paper's ``tune.gains``, a baseline's or a user's ``[gains.<law>]``) on the same training
draws (``tune.seed``), then evaluated on the same held-out draws (``tune.heldout_seed``).

The run folder: ``laws/<law>/`` (each law's sweep run folder, resumable), ``tuned/<law>/`` (each
law's tuning run, ``tuned``), ``comparison.csv`` (one row per law), ``paired.csv`` (each law
against the first, per statistic), ``compare.json`` (both, and the settings), ``report.md`` and
``compare_envelopes.png`` and ``compare_failure_map.png``.

Statistics: failure probability with its Wilson interval and exact upper bound; CVaR_alpha and the
mean of the tuning cost J of each draw (``[tune.cost]``'s weights); p50/p95/p99 of the peak
errors over the draws that did not fail; the median contact time. Paired against the first law:
the differences of those statistics with 95 % percentile intervals of the paired bootstrap (the
draws resampled as pairs, 2000 times, seed 0), the exact sign test of the per-draw peak errors
and J, and the exact McNemar test of the failures.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..control import law as control_law
from ..errors import ConfigError, RunError, did_you_mean
from ..files import write_text
from ..sweep import statistics
from ..sweep.results import envelopes
from ..tune import objective
from . import compare_schema, run_folder, sweep, tables, tune
from .compare_schema import DEFAULT_LAWS

PEAKS = ("peak_xi_m", "peak_force_err_N", "peak_eqv")
QUANTILES = (50, 95, 99)


class Compare(NamedTuple):
    laws: tuple             # the laws' names, the first the reference (a law from a file: its Law.name)
    cases: dict             # name -> its tune.Tune (the comparison's sweep with that law; tuning settings)
    tuned: bool


def name_of(spec: str) -> str:
    """A law's name in the tables and folders: the controller.law value, or a file's Law.name."""
    return control_law.of(spec).name if control_law.is_file_spec(spec) else spec


def resolve(*overrides, laws=None, tuned: bool = False, draws: int | None = None) -> Compare:
    """The comparison of ``laws`` on the config (a dict or TOML path: the experiment, [sweep],
    [uncertainty], [tune], [tune.cost], [compare]); ``laws`` None: [compare] laws, else
    DEFAULT_LAWS; ``draws``: the compared draws (the sweep's, or with ``tuned`` the held-out
    ones). Every law and setting checked before anything compiles."""
    file_laws, per_law, origin = compare_tables(overrides)
    specs = tuple(laws if laws is not None else file_laws if file_laws is not None else DEFAULT_LAWS)
    if not specs:
        raise ConfigError("--laws: name at least one law", field="--laws")
    names = tuple(name_of(x) for x in specs)  # a one-line error for an unknown name or a bad file
    if len(set(names)) < len(names):
        raise ConfigError(f"--laws {' '.join(specs)}: a law is listed twice", field="--laws")
    if draws is not None and (not isinstance(draws, int) or draws < 1):
        raise ConfigError(f"--draws {draws!r}: allowed: an integer >= 1", field="--draws")
    for law in per_law:  # a built-in law's table applies when that law is compared (a file may serve several runs)
        if law not in names and law not in control_law.NAMES:
            raise ConfigError(f"{origin[law]}[compare.tune.{law}]: {law!r} is neither a compared law "
                              f"({', '.join(names)}) nor a built-in one"
                              + did_you_mean(law, (*names, *control_law.NAMES))
                              + "; a law's table is named by its name in the tables", field=f"compare.tune.{law}")
    cases = {}
    for name, spec in zip(names, specs):
        extra = {"controller": {"law": spec}}
        if draws is not None:
            extra = {**extra, ("tune" if tuned else "sweep"): {("heldout_draws" if tuned else "draws"): draws}}
        own = {"tune": per_law[name]} if name in per_law else None  # how this law is tuned, over [tune]
        cases[name] = tune.resolve(*[_without_tuned_gains(o) for o in overrides], own, extra)
    if tuned and cases[names[0]].settings["heldout_draws"] < 1:
        raise ConfigError("tune.heldout_draws = 0: a tuned comparison evaluates the laws on the held-out draws; "
                          "allowed: >= 1 (or --draws N)", field="tune.heldout_draws")
    return Compare(names, cases, bool(tuned))


def compare_tables(overrides) -> tuple[list | None, dict, dict]:
    """The [compare] tables of the overrides, in order (a later file's laws replace an earlier's; its
    [compare.tune.<law>] settings go over the earlier's): (laws or None, {law: [tune] settings},
    {law: the file that set its table last, as error messages prefix it})."""
    laws, per_law, origin = None, {}, {}
    for ov in overrides:
        d = tune.config_mod.load_toml(ov) if isinstance(ov, (str, Path)) else ov
        if isinstance(d, dict) and "compare" in d:
            where = tune.config_mod.source(ov)
            file_laws, file_per_law = compare_schema.check_table(where, d["compare"])
            laws = file_laws if file_laws is not None else laws
            for law, t in file_per_law.items():
                per_law[law], origin[law] = {**per_law.get(law, {}), **t}, where
    return laws, per_law, origin


def _without_tuned_gains(ov):
    """An override without [tune] gains: each law tunes its own gains (their names differ by law)."""
    d = tune.config_mod.load_toml(ov) if isinstance(ov, (str, Path)) else ov
    if not (isinstance(d, dict) and isinstance(d.get("tune"), dict) and "gains" in d["tune"]):
        return ov  # as given (a file's errors keep naming the file)
    out = copy.copy(d)  # a TomlDocument stays one (its path)
    out["tune"] = {k: v for k, v in d["tune"].items() if k != "gains"}
    return out


def evaluation_sweep(cmp: Compare, name: str, gains: dict | None = None):
    """The sweep law ``name`` is evaluated on: the config's (untuned), or tune's held-out draws
    with the tuned ``gains``."""
    case = cmp.cases[name]
    return tune.heldout_sweep(case, gains) if cmp.tuned else case.sweep


def run(out_dir, cmp: Compare, progress: bool = True, figures: bool = True, table_format: str = "csv",
        progress_fn=None) -> dict:
    """Run (or resume) the comparison into ``out_dir``: each law's tuning (``tuned``) and sweep in
    its sub-folder, then the tables, compare.json and report.md. Returns compare.json's dict.
    ``progress_fn``: the tunings' and sweeps' ``progress_fn`` (each law's in turn)."""
    fmt = tables.table_format(table_format)
    out = Path(out_dir)
    with run_folder.claim(out, "compare"):
        res, cases = {}, {}
        for name in cmp.laws:
            gains = None
            if cmp.tuned:
                tuned = tune.run(out / "tuned" / name, cmp.cases[name], progress=progress, evaluate=False,
                                 figures=figures, table_format=fmt, progress_fn=progress_fn)
                gains = tuned["gains"]
            cases[name] = evaluation_sweep(cmp, name, gains)
            n = cases[name].settings["draws"]
            sweep.run(out / "laws" / name, cases[name], progress=progress, figures=figures, table_format=fmt,
                      progress_fn=progress_fn)
            res[name] = sweep.load(out / "laws" / name, n)
        result = compare(cmp, res, cases)
        tables.write_rows(out / "comparison", result["laws"], index="law", fmt=fmt)
        if result["paired"]:
            tables.write_rows(out / "paired", result["paired"], fmt=fmt)
        write_text(out / "compare.json", json.dumps(result, indent=2, allow_nan=False, default=_plain) + "\n")
        if figures:
            compare_figure(out, {k: envelopes(v, cases[k].settings["series_dt"]) for k, v in res.items()},
                           cases[cmp.laws[0]])
            failure_map(out, res, cases[cmp.laws[0]].model.names)
        write_text(out / "report.md", report(result))
    return result


def _plain(x):
    return None if isinstance(x, float) and not np.isfinite(x) else float(x)


def drawn_columns(res: dict) -> list[str]:
    """The per-draw columns that describe the draw, not the run: its index and drawn parameters."""
    return ["index"] + sorted(k for k in res if k.startswith("p."))


def check_paired(res: dict) -> None:
    """Every law's draws are the same draws: the same indices and drawn values (else a RunError)."""
    first, *rest = res
    cols = drawn_columns(res[first])
    for name in rest:
        if drawn_columns(res[name]) != cols:
            raise RunError(f"laws {first} and {name} drew different parameters ({cols} against "
                           f"{drawn_columns(res[name])}): not a paired comparison", field="--laws")
        for c in cols:
            if not np.array_equal(np.asarray(res[first][c]), np.asarray(res[name][c]), equal_nan=True):
                raise RunError(f"laws {first} and {name} differ in the drawn {c}: not the same draws", field="--laws")


def compare(cmp: Compare, res: dict, cases: dict) -> dict:
    """compare.json's dict from each law's per-draw results ``res`` (sweep.load) and sweeps."""
    check_paired(res)
    alpha = cmp.cases[cmp.laws[0]].settings["cvar_alpha"]
    costs = {name: tune.draw_costs(cmp.cases[name], res[name]) for name in cmp.laws}
    per = {}
    for name in cmp.laws:
        r = res[name]
        fail = r["m.flags"].astype(np.int64) != 0
        J = costs[name]
        fs = statistics.failure_summary(r["m.flags"])["any"]
        row = {"draws": int(fail.size), "failures": fs["count"], "failure_probability": fs["probability"],
               "failure_ci95_low": fs["ci95"][0], "failure_ci95_high": fs["ci95"][1], "failure_upper95": fs["upper95"],
               f"cvar{alpha:g}_J": objective.aggregate(J, "cvar", alpha), "mean_J": float(np.nanmean(J)),
               "median_t_contact_s": _quantile(r["m.t_contact_s"], 50)}
        for m in PEAKS:
            for q in QUANTILES:
                row[f"p{q}_{m}"] = _quantile(np.where(fail, np.nan, r[f"m.{m}"]), q)
        per[name] = row
    ref = cmp.laws[0]
    paired = []
    for name in cmp.laws[1:]:
        a, b = res[ref], res[name]
        fa, fb = a["m.flags"] != 0, b["m.flags"] != 0
        Ja, Jb = costs[ref], costs[name]
        mc = statistics.mcnemar(fa, fb)
        stats = {"failure_probability": (fa.astype(float), fb.astype(float), np.mean, None),
                 f"cvar{alpha:g}_J": (Ja, Jb, lambda x: objective.aggregate(x, "cvar", alpha), (Ja, Jb)),
                 "mean_J": (Ja, Jb, np.mean, (Ja, Jb))}
        for m in PEAKS:  # the draws that failed under neither law
            both = ~(fa | fb)
            x, y = np.where(both, a[f"m.{m}"], np.nan), np.where(both, b[f"m.{m}"], np.nan)
            stats[f"median_{m}"] = (x, y, np.median, (x, y))
        for stat, (x, y, fn, signed) in stats.items():
            d = statistics.paired_bootstrap(x, y, fn)
            row = {"law": name, "against": ref, "statistic": stat, "pairs": d["n"], "difference": d["difference"],
                   "ci95_low": d["ci"][0], "ci95_high": d["ci"][1]}
            if signed is None:
                row.update({"test": "McNemar (exact)", "p_value": mc["p_value"],
                            "detail": f"{mc['only_a']} failed only under {ref}, {mc['only_b']} only under {name}"})
            else:
                s = statistics.sign_test(*signed)
                row.update({"test": "sign test (exact)", "p_value": s["p_value"],
                            "detail": f"{s['b_greater']} of {s['pairs']} differing draws higher under {name}"})
            paired.append(row)
    first = cases[ref]
    return {"laws_compared": list(cmp.laws), "reference": ref, "tuned": cmp.tuned,
            "draws": int(res[ref]["m.flags"].size), "seed": first.settings["seed"], "cvar_alpha": alpha,
            "bootstrap": {"resamples": statistics.BOOTSTRAP, "seed": 0, "interval": "percentile, 95 %"},
            "laws": per, "paired": paired}


def _quantile(x, q) -> float | None:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else None


def report(result: dict) -> str:
    """report.md: what was compared, the per-law table and the paired differences."""
    from .report import md_table, num
    a = result["cvar_alpha"]
    cols = [("failures", "failures", "d"), ("failure_probability", "P(failure)", ".3g"),
            ("failure_upper95", "95 % upper", ".3g"), (f"cvar{a:g}_J", f"CVaR_{a:g} J", ".4g"),
            ("mean_J", "mean J", ".4g"), ("p95_peak_xi_m", "p95 peak xi [m]", ".3g"),
            ("p95_peak_force_err_N", "p95 peak df [N]", ".3g"), ("p99_peak_force_err_N", "p99 peak df [N]", ".3g"),
            ("median_t_contact_s", "median t_contact [s]", ".3g")]
    laws = md_table(["law"] + [c[1] for c in cols],
                    [[f"`{k}`"] + [num(v.get(c[0]), c[2]) for c in cols] for k, v in result["laws"].items()])
    paired = md_table(["law", "statistic", "difference", "95 % CI", "test", "p", "pairs"],
                      [[f"`{r['law']}`", r["statistic"], num(r["difference"], ".3g"),
                        f"[{num(r['ci95_low'], '.3g')}, {num(r['ci95_high'], '.3g')}]", r["test"],
                        num(r["p_value"], ".3g"), str(r["pairs"])] for r in result["paired"]])
    how = "each tuned on the same training draws, then " if result["tuned"] else ""
    return "\n".join([
        f"# Comparison of {', '.join(result['laws_compared'])}", "",
        f"The laws, {how}run on the same {result['draws']} draws (seed {result['seed']}): draw i is the same "
        "robot, surface and sensor noise for every law (checked).", "", "## Per law", "", laws, "",
        f"## Paired, against `{result['reference']}`", "",
        "difference = the law's statistic minus the reference's; 95 % percentile interval of the paired bootstrap "
        f"({result['bootstrap']['resamples']} resamples, seed 0); the peak errors over the draws that failed under "
        "neither law.", "", paired if result["paired"] else "(one law: nothing to pair)", ""])


def format_table(result: dict) -> str:
    """The per-law table as the command prints it (a fixed-width text table)."""
    a = result["cvar_alpha"]
    cols = [("failure_probability", "P(fail)", ".3g"), ("failure_upper95", "95% upper", ".3g"),
            (f"cvar{a:g}_J", f"CVaR_{a:g} J", ".4g"), ("p95_peak_xi_m", "p95 xi [m]", ".3g"),
            ("p95_peak_force_err_N", "p95 df [N]", ".3g"), ("median_t_contact_s", "t_contact [s]", ".3g")]
    head = ["law"] + [c[1] for c in cols]
    rows = [[k] + ["-" if v.get(c[0]) is None else format(v[c[0]], c[2]) for c in cols]
            for k, v in result["laws"].items()]
    w = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    fmt = lambda r: "  ".join(x.ljust(w[i]) if i == 0 else x.rjust(w[i]) for i, x in enumerate(r))
    return "\n".join([f"{result['draws']} draws, the same for every law:", fmt(head)] + [fmt(r) for r in rows])


def compare_figure(out: Path, envs: dict, case):
    """compare_envelopes.png: per error series, each law's median over its draws and its 5-95 %
    band against time, on one axis per series."""
    from ..sweep.results import SERIES
    from .figures import plt, save, styled

    @styled
    def draw():
        fig, axes = plt.subplots(3, 1, figsize=(6.5, 6.5), sharex=True)
        for i, (name, env) in enumerate(envs.items()):
            color = f"C{i}"
            for ax, (key, label, scale) in zip(axes, SERIES):
                ax.fill_between(env["t_s"], env[f"{key}_p5"] * scale, env[f"{key}_p95"] * scale, color=color,
                                alpha=0.15, lw=0)
                ax.plot(env["t_s"], env[f"{key}_p50"] * scale, color=color, label=f"{name} (median, 5-95 % band)")
                ax.set_ylabel(label if "[" in label else f"{label} [-]")
                ax.set_yscale("log")
        axes[0].legend(loc="upper right", fontsize="small")
        axes[-1].set_xlabel("t [s]")
        fig.suptitle(f"Tracking errors of {len(envs)} laws on the same {case.settings['draws']} draws",
                     fontsize="medium")
        return save(fig, out, "compare_envelopes.png")
    return draw()


def sensitive_parameters(res: dict, names, k: int = 2) -> list[tuple[str, str]]:
    """The ``k`` drawn parameters (an entry of a vector one counts as one) whose values go most with
    failure, over every law's draws: the largest |correlation| between the parameter and the
    failure indicator (pooled: the draws are the same robots for every law). (label, column of res)
    pairs; fewer where fewer were drawn, or none varied."""
    from .sweep_figures import _param_columns
    fails = np.concatenate([r["m.flags"] != 0 for r in res.values()]).astype(float)
    first = next(iter(res.values()))
    scores = []
    for label, x in _param_columns(first, names):
        xs = np.tile(x, len(res))
        ok = np.std(xs) > 0 and np.std(fails) > 0
        scores.append((abs(np.corrcoef(xs, fails)[0, 1]) if ok else 0.0, label, x))
    scores.sort(key=lambda r: -r[0])
    return [(label, x) for _, label, x in scores[:k] if np.std(x) > 0]


def failure_map(out: Path | None, res: dict, names):
    """compare_failure_map.png: per law, its draws over the two drawn parameters that go most with
    failure (:func:`sensitive_parameters`), ok draws grey, failed ones red; None where fewer than
    two parameters vary."""
    from .figures import plt, save, styled
    from .sweep_figures import DRAWN_UNITS
    params = sensitive_parameters(res, names)
    if len(params) < 2:
        return None
    (nx, x), (ny, y) = params
    unit = lambda n: f"{n} [{DRAWN_UNITS[n.split('[')[0]]}]" if n.split("[")[0] in DRAWN_UNITS else n

    @styled
    def draw():
        fig, axes = plt.subplots(1, len(res), figsize=(3.0 * len(res) + 0.4, 3.2), squeeze=False, sharex=True,
                                 sharey=True)
        for ax, (name, r) in zip(axes[0], res.items()):
            fail = r["m.flags"] != 0
            ax.scatter(x[~fail], y[~fail], s=6, color="0.6", lw=0, label="ok")
            ax.scatter(x[fail], y[fail], s=8, color="C3", lw=0, label="failed")
            ax.set_title(f"{name}: {int(fail.sum())} of {fail.size} failed", fontsize="small")
            ax.set_xlabel(unit(nx))
        axes[0, 0].set_ylabel(unit(ny))
        axes[0, 0].legend(loc="best", fontsize="small", markerscale=2)
        fig.suptitle("Failures over the two drawn parameters that go most with them (the same draws for every law)",
                     fontsize="medium")
        fig.tight_layout()
        return save(fig, out, "compare_failure_map.png")
    return draw()
