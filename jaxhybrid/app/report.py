"""``report.md``: a run folder's summary for a colleague (GitHub / VS Code markdown preview),
written by ``jaxhybrid reproduce``, ``sweep`` and ``tune``: what was run (the command and the
config's differences from the defaults), the headline table, the figures that exist, the status
counts, and the provenance (versions, machine, devices, XLA flags, git commit, date, wall time).

The formatting lives here once: :func:`differences` (the one config diff), :func:`md_table`
(the one markdown table). The callers pass what they hold (results, snapshots of their config
and of the defaults), so this module imports none of them.
"""
from __future__ import annotations

import csv
import datetime
import json
import math
import os
import re
import subprocess
import tomllib
from pathlib import Path

import numpy as np

from .. import provenance as provenance_mod
from ..files import write_text
from ..loop.metrics import STATUS_KINDS
from ..sweep.results import HEADLINE
from ..sweep.statistics import clopper_pearson_upper
from . import config as config_mod

REPORT = "report.md"
DASH = "–"  # a cell without a value


class _Absent:
    """The side of a difference where a setting does not exist."""

    def __repr__(self):
        return "(absent)"


ABSENT = _Absent()

# Distributions whose versions are reported beyond provenance.DISTRIBUTIONS (they change no number).
REPORTED_DISTRIBUTIONS = ("optax", "cma", "matplotlib")

# The figures each command draws, in reading order, with their captions; any other PNG in the
# folder is listed after them under its file name.
FIGURES = {
    "reproduce": [("fig1_errors.png", "Fig. 1: tangential position, force and orientation errors"),
                  ("fig2_controls.png", "Fig. 2: control signals"),
                  ("fig3_trajectory.png", "Fig. 3: trajectory and parameter estimates"),
                  ("fig4_cascade.png", "Fig. 4: the dynamic cascade")],
    "sweep": [("envelopes.png", "error envelopes over time (median and 5-95 % of the draws)"),
              ("histograms.png", "metric histograms over the draws"),
              ("sensitivity.png", "headline metrics against the drawn settings (failed draws in red)")],
    "rare": [("levels.png", "margin quantiles and the running estimate per level (subset) or iteration (ce)")],
    "falsify": [("falsify.png", "each start's margin per evaluation (thin) and the lowest so far (thick)")],
    "tune": [("loss.png", "training loss and gains over the iterations"),
             ("heldout_before_after.png", "held-out draws before and after tuning: error envelopes and "
                                          "failures per kind")],
}


# ----------------------------------------------------------------------------- formatting

def differences(current: dict, default: dict, prefix: str = "") -> list[tuple[str, object, object]]:
    """The settings where two nested tables differ, as ``(dotted name, value, default)`` in the
    order of ``current`` (then the names only ``default`` has); a side without the setting holds
    :data:`ABSENT`. Tables (dicts) are compared entry by entry, anything else as a whole value
    (lists, tuples and numpy arrays by their entries)."""
    out = []
    for k in list(current) + [k for k in default if k not in current]:
        name = f"{prefix}{k}"
        a, b = current.get(k, ABSENT), default.get(k, ABSENT)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, name + ".")
        elif _plain(a) != _plain(b):
            out.append((name, a, b))
    return out


def _plain(v):
    """A value with numpy arrays, numpy scalars and tuples as plain Python (for comparison)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def value(v, digits: int = 10) -> str:
    """A setting as written in TOML (floats to ``digits`` significant digits)."""
    v = _plain(v)
    if v is ABSENT:
        return "(absent)"
    if v is None:
        return "none"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return format(v, f".{digits}g")
    if isinstance(v, list):
        return "[" + ", ".join(value(x, digits) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {value(x, digits)}" for k, x in v.items()) + "}"
    return str(v)


def num(x, spec: str = ".4g") -> str:
    """A number for a table cell; None or NaN as a dash."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return DASH
    return format(x, spec)


NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?|nan|[-+]?inf")


def md_table(head: list, rows: list) -> str:
    """A markdown table: cells as str(), '|' escaped, None as a dash; a column of numbers (or
    [lo, hi] intervals, or dashes) right-aligned, the others left-aligned."""
    def cell(x):
        return DASH if x is None else str(x).replace("|", "\\|").replace("\n", " ")
    body = [[cell(x) for x in r] for r in rows]

    def numeric(c):
        cells = [r[c] for r in body if r[c] not in (DASH, "-")]
        return bool(cells) and all(NUMBER.fullmatch(p) for x in cells for p in x.strip("[]").split(", "))
    align = [" ---: " if c and numeric(c) else " --- " for c in range(len(head))]
    lines = ["| " + " | ".join(cell(h) for h in head) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


def table_link(out: Path, stem: str) -> str:
    """A link to the table ``stem`` the folder holds (``.csv`` or ``.parquet``, per ``--format``)."""
    for name in (f"{stem}.csv", f"{stem}.parquet"):
        if (Path(out) / name).is_file():
            return f"[{name}]({name})"
    return f"`{stem}.csv`"


def config_section(diffs: list, what: str = "the defaults (`jaxhybrid config` lists them)") -> str:
    """The config differences as a table (setting, value, default), or a line saying there are none."""
    if not diffs:
        return f"The configuration is {what} throughout."
    rows = [[f"`{name}`", f"`{value(a)}`", f"`{value(b)}`"] for name, a, b in diffs]
    return (f"Differences from {what}; the whole configuration is in [config.toml](config.toml).\n\n"
            + md_table(["setting", "value", "default"], rows))


def figures_section(out: Path, command: str, drawn: bool) -> str:
    """Inline images (relative links) of the figures that exist in ``out``."""
    known = FIGURES[command]
    names = [n for n, _ in known if (out / n).is_file()]
    names += sorted(p.name for p in out.glob("*.png") if p.name not in dict(known))
    captions = dict(known)
    parts = []
    if not drawn:
        parts.append("This run was made with `--no-figures`: it drew no figures."
                     + (" The ones below are from an earlier run of this folder." if names else ""))
    elif not names:
        parts.append("No figures were written.")
    parts += [f"![{captions.get(n, n)}]({n})\n\n*{captions.get(n, n)}* (`{n}`)" for n in names]
    return "\n\n".join(parts)


def video_section(out: Path) -> str:
    """Links to the videos in ``out`` (``reproduce --video``, ``animate``), or how to make one."""
    names = sorted(p.name for p in out.iterdir() if p.suffix in (".mp4", ".gif") and not p.name.startswith("."))
    if not names:
        return (f"No video in this folder: `jaxhybrid animate {out}` renders one (or run with `--video`); "
                f"`jaxhybrid view {out}` replays it where a display exists.")
    return "\n\n".join(f"![{n}]({n})" if n.endswith(".gif") else f"[{n}]({n}): the run rendered by MuJoCo "
                        "(the true arm and surface, the desired path in green, the path so far in orange, the "
                        "measured force in red)" for n in names)


# ----------------------------------------------------------------------------- provenance

def git_commit(where: str | Path | None = None) -> dict | None:
    """``{"commit": ..., "dirty": bool}`` of the git checkout holding the jaxhybrid package (or
    ``where``); None when it is not a checkout of it (an installed package, a copy) or git is
    missing, never an error. Dirty: the package folder has changes or new files."""
    pkg = Path(where) if where is not None else Path(__file__).resolve().parents[1]

    def git(*args):
        return subprocess.run(["git", "-C", str(pkg), *args], capture_output=True, text=True, timeout=10,
                              check=True, stdin=subprocess.DEVNULL).stdout.strip()
    try:
        git("ls-files", "--error-unmatch", "__init__.py")  # its own files tracked: not an enclosing repo's
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--", "."))
    except (OSError, ValueError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def _devices() -> str:
    import jax
    devs = jax.devices()
    kinds = sorted({f"{d.platform} ({d.device_kind})" for d in devs})
    return f"{len(devs)} × " + ", ".join(kinds)


def provenance_section(prov: dict | None, wall_s: float | None, extra: list | None = None) -> str:
    """Versions, machine, devices, XLA flags, git commit, date and wall time. ``prov``: the run's
    recorded provenance (:func:`jaxhybrid.provenance.provenance`; this process's when None);
    ``extra``: more (name, value) rows."""
    prov = prov or provenance_mod.provenance()
    num_, mach = prov.get("numeric", {}), prov.get("machine", {})
    rows = [[d, f"`{num_.get(d.replace('-', '_'))}`"] for d in provenance_mod.DISTRIBUTIONS]
    rows += [[d, f"`{provenance_mod.version(d)}`"] for d in REPORTED_DISTRIBUTIONS]
    git = git_commit()
    if git is not None:
        rows.append(["git commit", f"`{git['commit']}`" + (" (dirty: uncommitted changes)" if git["dirty"] else "")])
    rows += [["python", mach.get("python")], ["platform", mach.get("platform")], ["host", mach.get("hostname")],
             ["CPU", mach.get("cpu")], ["cores (usable / all)", f"{mach.get('usable_cores')} / {mach.get('cores')}"],
             ["CPU instruction set", f"`{num_.get('cpu_isa')}`"], ["devices", _devices()],
             ["XLA_FLAGS (that change numbers)", f"`{num_['XLA_FLAGS']}`" if num_.get("XLA_FLAGS") else "none"],
             ["XLA_FLAGS (environment)", f"`{os.environ['XLA_FLAGS']}`" if os.environ.get("XLA_FLAGS") else "none"],
             ["jax_enable_x64", num_.get("jax_enable_x64")],
             ["jax_threefry_partitionable", num_.get("jax_threefry_partitionable")]]
    rows += [list(r) for r in extra or []]
    rows += [["date", datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M:%S %Z")],
             ["wall time", DASH if wall_s is None else f"{wall_s:.1f} s"]]
    return md_table(["", "value"], rows)


def _write(out: Path, command: str, sections: list[tuple[str, str]], intro: str) -> Path:
    text = f"# jaxhybrid {command}: `{out.name}`\n\n{intro}\n"
    text += "".join(f"\n## {title}\n\n{body}\n" for title, body in sections)
    write_text(out / REPORT, text)
    return out / REPORT


def _status_rows(counts: dict) -> list:
    return [[f"`{k}`", v] for k, v in counts.items()]


# ----------------------------------------------------------------------------- the commands

def write_reproduce(out: Path, base: dict, cfgs: dict, results: dict, cells: tuple, figures: bool,
                    wall_s: float) -> Path:
    """``base``: the resolved config; ``cfgs``: each run's resolved config (the base plus its
    ablation); ``results``: each run's metrics (metrics.json); ``cells``: the metrics table as
    (header, rows) (:func:`jaxhybrid.app.reproduce.table_cells`)."""
    out = Path(out)
    runs = [[f"`{name}`", "; ".join(f"`{k} = {value(a)}`" for k, a, _ in differences(c, base)) or "the configuration"]
            for name, c in cfgs.items()]
    what = (config_section(differences(base, config_mod.resolve())) + "\n\nThe runs (each the configuration plus "
            "its ablation):\n\n" + md_table(["run", "changes"], runs))
    head, rows = cells
    statuses = {}
    for name, m in results.items():
        statuses.setdefault(m["status"], []).append(f"`{name}`")
    status = md_table(["status", "runs", "count"], [[f"`{s}`", ", ".join(n), len(n)] for s, n in statuses.items()])
    table = (md_table(head, rows) + "\n\nPer run; every metric (and its unit) is in [metrics.json](metrics.json) "
             f"and {table_link(out, 'metrics')}, the time series in `timeseries.npz`.")
    return _write(out, "reproduce", [
        ("What was run", what), ("Metrics", table), ("Status", status),
        ("Figures", figures_section(out, "reproduce", figures)),
        ("Video", video_section(out)),
        ("Provenance", provenance_section(None, wall_s))],
        f"The paper case and its ablations (`jaxhybrid reproduce`), {len(results)} run(s), plant "
        f"`{base['plant']['kind']}`, {base['integrator']['duration']:g} s at dt = {base['integrator']['dt']:g} s.")


def _failure_rows(failure: dict) -> list:
    rows = []
    for kind in ["any"] + [n for _, n in STATUS_KINDS]:
        f = failure.get(kind)
        if f is None:
            continue
        upper = f.get("upper95", clopper_pearson_upper(f["count"], failure["draws"]))
        rows.append([f"`{kind}`", f["count"], num(f["probability"]),
                     f"[{num(f['ci95'][0])}, {num(f['ci95'][1])}]", num(upper)])
    return rows


def _uncertainty_rows(model: dict) -> list:
    rows = [["`estimates`", DASH, DASH, f"`{model.get('estimates')}`"]]
    for name, body in model.items():
        if isinstance(body, dict):
            args = ", ".join(f"{k} = {value(v)}" for k, v in body.items() if k not in ("dist", "mode"))
            rows.append([f"`{name}`", body.get("dist"), body.get("mode"), f"`{args}`" if args else DASH])
    return rows


def write_sweep(out: Path, summary: dict, snapshot: str, default_snapshot: str, figures: bool) -> Path:
    """``summary``: what summary.json holds; ``snapshot``: the run's config.toml text, compared
    with ``default_snapshot`` (the same for the defaults)."""
    out = Path(out)
    run = summary["run"]
    diffs = differences(tomllib.loads(snapshot), tomllib.loads(default_snapshot))
    what = (config_section(diffs, "the defaults of the experiment, [sweep] and [uncertainty]")
            + "\n\nDrawn per draw (`relative`: a factor on the nominal setting):\n\n"
            + md_table(["setting", "dist", "mode", "arguments"], _uncertainty_rows(summary["uncertainty"])))
    metrics = md_table(["metric", "finite draws", "p50", "p95", "p99"],
                       [[f"`{k}`", m["n"], num(m["p50"]), num(m["p95"]), num(m["p99"])]
                        for k in HEADLINE if (m := summary["metrics"].get(k))])
    fail = md_table(["failure", "draws", "probability", "95 % CI (Wilson)", "95 % upper bound (Clopper–Pearson)"],
                    _failure_rows(summary["failure"]))
    headline = (f"Over the draws that stayed finite (SI units; every metric's mean, p5-p99 in "
                f"[summary.json](summary.json), every draw in {table_link(out, 'draws')}):\n\n{metrics}\n\n"
                f"Failures of {summary['failure']['draws']} draws (a draw counts under every kind it shows; `any`: "
                f"any kind):\n\n{fail}")
    resumed = run.get("draws_computed_now", summary["draws"]) < summary["draws"]
    run_rows = [["draws computed by this run", f"{run.get('draws_computed_now')} of {summary['draws']}"
                 + (" (resumed or already complete)" if resumed else "")],
                ["block", run.get("block")], ["executor", run.get("executor", "local")],
                ["devices per process", run.get("devices_per_process")],
                ["processes", run.get("processes")], ["compute time", f"{run.get('compute_s')} s"],
                ["draws / s", run.get("draws_per_s")]]
    prov = summary.get("provenance", {})
    extra = [["sweep fingerprint", f"`{prov.get('fingerprint')}`"],
             ["earlier provenances (resumed with --ignore-provenance)", len(prov.get("earlier", []))]]
    return _write(out, "sweep", [
        ("What was run", what), ("Headline", headline),
        ("Status", md_table(["status", "draws"], _status_rows(summary["status_counts"]))),
        ("Figures", figures_section(out, "sweep", figures)),
        ("Run", md_table(["", "value"], run_rows)),
        ("Provenance", provenance_section(prov, run.get("wall_s"), extra))],
        f"A Monte-Carlo sweep (`jaxhybrid sweep`): {summary['draws']} draws, seed {summary['seed']}, plant "
        f"`{summary['plant']}`, `{summary['dtype']}`, {summary['horizon_s']:g} s at dt = {summary['dt_s']:g} s.")


def write_rare(out: Path, summary: dict, snapshot: str, default_snapshot: str, figures: bool) -> Path:
    """report.md of a rare-event study (``jaxhybrid sweep --method subset | ce``): ``summary``
    what summary.json holds; the snapshots as :func:`write_sweep`'s."""
    out = Path(out)
    r, run = summary["rare"], summary["run"]
    diffs = differences(tomllib.loads(snapshot), tomllib.loads(default_snapshot))
    what = (config_section(diffs, "the defaults of the experiment, [sweep], [uncertainty] and [rare]")
            + f"\n\nThe space: {summary['dimension']} standard normal coordinates ("
            + ", ".join(f"`{c}`" for c in summary["coordinates"]) + "), each mapped to its drawn setting by "
            "its distribution's inverse CDF:\n\n"
            + md_table(["setting", "dist", "mode", "arguments"], _uncertainty_rows(summary["uncertainty"])))
    lo, hi = r["interval"]
    rows = [["failure counted", f"`margin_{summary['margin']} < 0`"], ["probability", num(r["probability"])],
            ["coefficient of variation", num(r["cov"], ".3f")],
            [f"{100 * r['confidence']:g} % interval (lognormal)", f"{num(lo)} – {num(hi)}"],
            ["upper bound (nothing failed)", num(r["upper_bound"])], ["simulations", r["simulations"]],
            ["plain Monte-Carlo draws for the same CoV", num(r["mc_draws_for_the_same_cov"], ".3g")],
            ["converged", r["converged"]], ["failing samples found", r["failures_found"]],
            ["sensor noise", summary["sensor_noise"]]]
    stage = "level" if summary["method"] == "subset" else "iteration"
    levels = md_table([stage, "threshold", "probability", "delta (Au & Beck)" if stage == "level" else "cov",
                       "acceptance", "median margin", "simulations"],
                      [[i, num(lv["threshold"]), num(lv["probability"]), num(lv["cov"], ".3f"),
                        num(lv["acceptance"], ".2f"), num(lv["quantiles"][2]), lv["simulations"]]
                       for i, lv in enumerate(r["levels"])])
    run_rows = [["batches", f"{run['batches']} ({run['batches_computed_now']} computed by this run)"],
                ["block", run["block"]], ["compute time", f"{run['compute_s']} s"]]
    prov = summary.get("provenance", {})
    name = {"subset": "subset simulation", "ce": "cross-entropy importance sampling"}[summary["method"]]
    return _write(out, "rare", [
        ("What was run", what), ("Estimate", md_table(["", "value"], rows)),
        (stage.capitalize() + "s", levels + f"\n\nEvery simulation is a row of {table_link(out, 'draws')}."),
        ("Figures", figures_section(out, "rare", figures)),
        ("Run", md_table(["", "value"], run_rows)),
        ("Provenance", provenance_section(prov, run.get("wall_s"), [["fingerprint", f"`{prov.get('fingerprint')}`"]]))],
        f"A rare-event study (`jaxhybrid sweep --method {summary['method']}`): the failure probability by {name}, "
        f"plant `{summary['plant']}`, `{summary['dtype']}`, {summary['horizon_s']:g} s at dt = {summary['dt_s']:g} s.")


def write_falsify(out: Path, summary: dict, snapshot: str, default_snapshot: str, figures: bool) -> Path:
    """report.md of ``jaxhybrid falsify``: ``summary`` what summary.json holds; the snapshots as
    :func:`write_sweep`'s."""
    out = Path(out)
    run, box = summary["run"], summary["box"]
    diffs = differences(tomllib.loads(snapshot), tomllib.loads(default_snapshot))
    what = (config_section(diffs, "the defaults of the experiment, [sweep], [uncertainty] and [falsify]")
            + "\n\nThe box searched (the drawn settings in their own units):\n\n"
            + md_table(["component", "low", "high"], [[f"`{c}`", num(a), num(b)]
                                                     for c, a, b in zip(box["components"], box["lo"], box["hi"])]))
    margin = f"margin_{summary['margin']}"
    worst = md_table(["rank", margin, "status", "found by", "config"] + [f"`{c}`" for c in box["components"]],
                     [[w["rank"], num(w["margin"]), f"`{w['status']}`", w["found_by"],
                       f"[{w['config']}]({w['config']})"] + [num(v) for v in _flat_values(w["values"])]
                      for w in summary["worst"]])
    first = summary["worst"][0]
    verdict = (f"The worst point found fails (`{first['status']}`, {margin} = {num(first['margin'])})."
               if first["failed"] else
               f"Nothing failed: the lowest {margin} found is {num(first['margin'])} (a lower bound on how close the "
               f"box comes to failing, as far as the search saw).")
    look = (f"`jaxhybrid reproduce --config {out / first['config']} --runs paper --out runs/{out.name}_worst_1` "
            f"runs it (figures, `--video`). Every point is a row of {table_link(out, 'worst')}; every evaluation "
            f"of {table_link(out, 'history')}.")
    run_rows = [["simulations", summary["simulations"]], ["of them with the gradient (forward mode)",
                                                          summary["gradient_evaluations"]],
                ["batches", f"{run['batches']} ({run['batches_computed_now']} computed by this run)"],
                ["block", run["block"]], ["compute time", f"{run['compute_s']} s"]]
    prov = summary.get("provenance", {})
    return _write(out, "falsify", [
        ("What was run", what), ("Worst points", verdict + "\n\n" + worst + "\n\n" + look),
        ("Figures", figures_section(out, "falsify", figures)),
        ("Run", md_table(["", "value"], run_rows)),
        ("Provenance", provenance_section(prov, run.get("wall_s"), [["fingerprint", f"`{prov.get('fingerprint')}`"]]))],
        f"The worst robot in the uncertainty box (`jaxhybrid falsify`): the lowest `{margin}` by projected gradient "
        f"descent from the worst of {summary['settings']['screen']} draws, with CMA-ES where the gradient is flat; "
        f"plant `{summary['plant']}`, `{summary['dtype']}`, {summary['horizon_s']:g} s at dt = {summary['dt_s']:g} s.")


def _flat_values(values: dict) -> list[float]:
    return [float(x) for v in values.values() for x in np.ravel(v)]


def rare_line(r: dict) -> str:
    """The held-out rare-event study in words: the estimate with its CoV and interval, or the upper
    bound where nothing failed, and the simulations it took."""
    name = {"subset": "subset simulation", "ce": "cross-entropy"}[r["method"]]
    conf = f"{100 * r['confidence']:g} %"
    if r["probability"]:
        lo, hi = r["interval"]
        return (f"{name}: P[margin_{r['margin']} < 0] = {r['probability']:.3g} (CoV {r['cov']:.2f}, {conf} interval "
                f"{lo:.3g}-{hi:.3g}; {r['simulations']} simulations)")
    bound = "" if r["upper_bound"] is None else f"; {conf} upper bound {r['upper_bound']:.3g}"
    return f"{name}: no failure found in {r['simulations']} simulations{bound}"


def _flat_gains(table: dict) -> dict:
    """A [gains] table's gains by name, a law's [gains.<law>] ones as "law.name"."""
    return {f"{k}.{kk}" if isinstance(v, dict) else k: vv for k, v in table.items()
            for kk, vv in (v.items() if isinstance(v, dict) else [(None, v)])}


def write_tune(out: Path, result: dict, snapshot: str, default_snapshot: str, figures: bool) -> Path:
    """``result``: what tune.json holds; ``snapshot`` / ``default_snapshot``: the run's
    config.toml text and the defaults' (compared). Draws ``heldout_before_after.png`` first
    (``figures``, and a held-out evaluation)."""
    out = Path(out)
    snap = tomllib.loads(snapshot)
    t = snap.get("tune", {})
    ev = result.get("heldout")
    if figures and ev is not None:
        _heldout_figure(out, ev)
    what = config_section(differences(snap, tomllib.loads(default_snapshot)),
                          "the defaults of the experiment, [sweep], [uncertainty], [tune] and [tune.cost]")
    initial = _flat_gains(result["initial_gains"])
    gains = md_table(["gain", "initial", "tuned"], [[f"`{k}`", f"`{value(initial.get(k), 5)}`", f"`{value(v, 5)}`"]
                                                    for k, v in _flat_gains(result["gains"]).items()])
    it = result["selected_iteration"]
    chosen = (f"iteration {it} of {result['iterations']} (the lowest training loss)" if it
              else f"the last step (iteration {result['iterations']})")
    loss = md_table(["training loss", "value"], [["first", num(result["initial_training_loss"], ".6g")],
                                                 ["best", num(result["best_training_loss"], ".6g")],
                                                 ["last", num(result["final_training_loss"], ".6g")]])
    sections = [("What was run", what),
                ("Tuned gains", f"Written to [gains.toml](gains.toml) (use with `--gains`; its values are exact, these "
                                f"rounded): {chosen}.\n\n{gains}"),
                ("Training", loss + f"\n\nEvery iteration in {table_link(out, 'history')}.")]
    if result.get("adversarial"):
        rows = [[r["round"], f"[{r['folder']}]({r['folder']}/report.md)",
                 f"iteration {r['from_iteration']}" if r["from_iteration"] else "the last step",
                 num(r["worst_margin"], ".6g"), f"{r['failed']} of {len(r['points'])}", r["simulations"]]
                for r in result["adversarial"]]
        lowest = f"lowest margin_{result['adversarial'][0]['margin']}"
        sections.append(("Adversarial rounds", (
            "Each round searched the box with the gains so far (`jaxhybrid falsify`) and added its worst points "
            "to every later training batch; the training losses above are the last round's (over its own "
            "batch).\n\n" + md_table(["round", "falsify", "gains of", lowest, "points failing", "simulations"],
                                       rows))))
    if ev is None:
        sections.append(("Held-out evaluation", "None (`tune.heldout_draws = 0`, or the evaluation was skipped)."))
    else:
        a = ev["cvar_alpha"]
        rows = [[name, num(r["cvar_J"], ".6g"), num(r["mean_J"], ".6g"), num(r["p95_J"], ".6g"),
                 num(r["failure_probability"]), f"[{num(r['failure_ci95'][0])}, {num(r['failure_ci95'][1])}]",
                 num(r["failure_upper95"]), r["failures"]] for name, r in ((n, ev[n]) for n in ("before", "after"))]
        table = md_table(["gains", f"CVaR_{a} J", "mean J", "p95 J", "failure probability", "95 % CI (Wilson)",
                          "95 % upper bound (Clopper–Pearson)", "failures"], rows)
        links = ", ".join(f"[{n}](heldout/{n}/report.md)" for n in ("before", "after")
                          if (out / "heldout" / n / REPORT).is_file())
        sections.append(("Held-out evaluation",
                         f"{ev['draws']} held-out draws (seed {ev['seed']}), with the initial gains (before) and the "
                         f"tuned ones (after); both in {table_link(out, 'evaluation')}.\n\n{table}\n\n"
                         f"CVaR change {num(100 * ev['cvar_J_change'], '+.1f')} %, failure probability change "
                         f"{num(ev['failure_probability_change'], '+.4g')}."
                         + (f" The held-out sweeps' own reports: {links}." if links else "")
                         + (f"\n\nThe tuned gains' failure probability by a rare-event study "
                            f"([heldout/rare/report.md](heldout/rare/report.md)): {rare_line(ev['rare'])}."
                            if "rare" in ev else "")))
        counts = [ev["before"]["status_counts"], ev["after"]["status_counts"]]
        names = list(dict.fromkeys(list(counts[0]) + list(counts[1])))
        sections.append(("Status", "Held-out draws per status:\n\n" + md_table(
            ["status", "before", "after"], [[f"`{k}`", counts[0].get(k, 0), counts[1].get(k, 0)] for k in names])))
    sections.append(("Figures", figures_section(out, "tune", figures)))
    run = result.get("run", {})
    prov = result.get("provenance")
    extra = [["tuning fingerprint", f"`{prov.get('fingerprint')}`"]] if prov and "fingerprint" in prov else []
    sections.append(("Provenance", provenance_section(prov, run.get("wall_s"), extra)))
    how = f"gradient steps ({t.get('optimizer')})" if t.get("method") == "gradient" else "CMA-ES"
    aggregate = f"CVaR_{t.get('cvar_alpha')}" if t.get("aggregate") == "cvar" else "mean"
    return _write(out, "tune", sections,
                  f"Gain tuning (`jaxhybrid tune`): {result['iterations']} iterations of {how} on "
                  f"{t.get('batch')} training draws each, minimising the {aggregate} of the cost J over the gains "
                  f"{', '.join(f'`{g}`' for g in t.get('gains', result['gains']))}.")


def read_columns(path: Path) -> dict[str, np.ndarray] | None:
    """A numeric table the run folder holds (``NAME.csv``, or ``NAME.parquet`` where tables are
    written so), as {column: float array}; None where there is neither (or it cannot be read)."""
    path = Path(path)
    try:
        if path.with_suffix(".csv").is_file():
            with open(path.with_suffix(".csv"), newline="") as fh:
                rows = list(csv.reader(fh))
            return {h: np.array([float(r[i]) if r[i] else np.nan for r in rows[1:]]) for i, h in enumerate(rows[0])}
        if path.with_suffix(".parquet").is_file():
            import pyarrow.parquet as pq  # the optional dependency that --format parquet needs
            cols = pq.read_table(path.with_suffix(".parquet")).to_pydict()
            return {k: np.array([np.nan if x is None else x for x in v], float) for k, v in cols.items()}
    except (OSError, ValueError, IndexError, ImportError):
        return None
    return None


def _heldout_figure(out: Path, ev: dict) -> None:
    """heldout_before_after.png from the held-out sweeps' envelopes and summary.json."""
    env, summaries = {}, {}
    for name in ("before", "after"):
        d = out / "heldout" / name
        e = read_columns(d / "envelopes")
        if e is not None:
            env[name] = e
        try:
            summaries[name] = json.loads((d / "summary.json").read_text())
        except (OSError, ValueError):
            summaries[name] = None
    heldout_figure(out, ev, env, summaries)


def heldout_figure(out: Path | None, ev: dict, env: dict, summaries: dict):
    """heldout_before_after.png (``out=None``: the open Figure) from the held-out sweeps' envelope
    columns and summaries ({"before"/"after": ...}; a summary None: the counts tune.json holds)."""
    from . import tune_figures
    fails, steady = {}, None
    for name in ("before", "after"):
        s = summaries.get(name)
        if s is not None:
            fails[name] = {k: s["failure"][k]["count"] for k in ["any"] + [n for _, n in STATUS_KINDS]
                           if k in s["failure"]}
            steady = s.get("steady_start_s", steady)
        else:  # the counts tune.json holds (per status)
            fails[name] = {k: v for k, v in ev[name]["status_counts"].items() if k != "ok"}
    return tune_figures.heldout_before_after(out, env, fails, ev["draws"], steady)
