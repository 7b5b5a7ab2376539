"""Runs in memory: ``jaxhybrid.load(DIR)`` and the result objects of ``jaxhybrid.reproduce``,
``jaxhybrid.sweep`` and ``jaxhybrid.tune`` (issue 35; :mod:`jaxhybrid.app.api`).

Every command writes its run folder (docs/design.md); :func:`load` reads one back, whatever its
kind (the folder's ``.jaxhybrid-run.json`` marker), as a :class:`RunResult`: its JSON record as a
dict (``.summary``) and each table the command wrote as a pandas DataFrame, by the table's file
name (``.draws`` of a sweep, ``.history`` of a tuning run, ``.metrics`` of ``reproduce``, ...),
with the column names of the CSV or Parquet file. A table written in both formats (a rerun with
``--format``) is read from the newer file. Nothing is computed and nothing is written.

pandas is a dependency for this (README, Dependencies): the tables researchers analyse are
DataFrames, and ``pd.DataFrame(load_sweep(DIR))`` could not hold the per-draw series arrays
(2-D); here the series stay in ``load_sweep``'s dict and the tables are flat.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import RunError
from ..files import write_text
from . import run_folder, tables

# kind -> (its JSON record, the tables it may write): what each command's folder holds.
CONTENTS = {
    "sweep": ("summary.json", ("draws", "envelopes", "margin")),
    "tune": ("tune.json", ("history", "evaluation")),
    "reproduce": ("metrics.json", ("metrics",)),
    "falsify": ("summary.json", ("worst", "history")),
    "bench": ("bench.json", ()),
    "compare": ("compare.json", ("comparison", "paired")),
}


class RunResult:
    """A finished run folder: ``kind`` (sweep, tune, reproduce, falsify, bench, compare), ``folder``,
    the JSON record ``summary`` (summary.json, tune.json, metrics.json, bench.json or compare.json as a dict or
    list), and ``tables`` {name: DataFrame}; each table is also an attribute (``result.draws``)."""

    def __init__(self, kind: str, folder: Path, summary, frames: dict):
        self.kind, self.folder, self.summary, self.tables = kind, folder, summary, frames

    def __getattr__(self, name):
        frames = self.__dict__.get("tables", {})
        if name in frames:
            return frames[name]
        raise AttributeError(f"{type(self).__name__} of a {self.__dict__.get('kind')} folder has no table {name!r}; "
                             f"it has: {', '.join(frames) or 'none'}")

    def __repr__(self) -> str:
        shapes = ", ".join(f"{k} {v.shape[0]}x{v.shape[1]}" for k, v in self.tables.items())
        where = "in memory" if self.folder is None else repr(str(self.folder))
        return f"{type(self).__name__}({self.kind}, {where}; {shapes or 'no tables'})"


def frame(cols):
    """A table as the DataFrame ``pandas.read_csv`` gives of its CSV file (:mod:`jaxhybrid.app.tables`):
    ``cols`` {column: values} or one dict per row; float32 as float64 (the CSV holds the float32
    value's float64 repr), None as NaN, a column of Python numbers as one numeric dtype."""
    import pandas as pd
    if isinstance(cols, list):
        cols = {k: [r[k] for r in cols] for k in cols[0]} if cols else {}
    out = {}
    for k, v in cols.items():
        if isinstance(v, np.ndarray) and v.dtype.kind in "biuf":
            kind = np.float64 if v.dtype.kind == "f" else bool if v.dtype.kind == "b" else np.int64
            out[k] = v.astype(kind)
            continue
        items = [x.item() if isinstance(x, np.generic) else x
                 for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
        real = [x for x in items if x is not None]
        if all(isinstance(x, bool) for x in real) and real and len(real) == len(items):
            out[k] = np.array(items, bool)
        elif all(isinstance(x, int) and not isinstance(x, bool) for x in real) and real and len(real) == len(items):
            out[k] = np.array(items, np.int64)
        elif all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in real):
            out[k] = np.array([np.nan if x is None else float(x) for x in items], np.float64)
        else:
            out[k] = pd.array([None if x is None else tables.cell(x) for x in items], dtype="str")
    return pd.DataFrame(out)


def _read(out: Path, name: str):
    """The table ``name`` of a folder as a DataFrame (the newer of its CSV and Parquet files), or None."""
    import pandas as pd
    files = [p for p in (out / f"{name}.{fmt}" for fmt in tables.FORMATS) if p.is_file()]
    if not files:
        return None
    newest = max(files, key=lambda p: p.stat().st_mtime_ns)
    return pd.read_parquet(newest) if newest.suffix == ".parquet" else pd.read_csv(newest)


class ReproduceResult(RunResult):
    """``jaxhybrid.reproduce``'s runs (or a reproduce folder, :func:`load`).

    - ``metrics``: DataFrame, one row per run (column ``run``), the columns of metrics.csv
      (SPEC §6 metrics in SI units: ``peak_xi_m`` [m], ``peak_force_err_N`` [N], ``t_contact_s``
      [s], ..., a vector metric as ``name_1``, ``name_2``, ...; ``status``);
    - ``summary``: {run: metrics dict} (metrics.json);
    - ``timeseries``: {run: {signal: array with a leading time axis}}, the fields of
      :class:`jaxhybrid.loop.base.Record` every record period (``t`` [s]; ``p``, ``p_d`` [m] in the
      base frame; ``xi`` [m]; ``f_n``, ``f_n_meas``, ``f_d`` [N]; ``theta`` [rad]; ``u`` [rad/s];
      ``tau`` [N m]; ...: timeseries.npz);
    - ``config``: the resolved base config; ``configs``: {run: its resolved config};
    - ``plot()``: Figs. 1-3 (and 4 for a dynamic plant) as open matplotlib Figures;
    - ``save(DIR)``: the run folder ``jaxhybrid reproduce --out DIR`` writes."""

    def __init__(self, base: dict, cfgs: dict, results: dict, series: dict, folder: Path | None = None):
        from .reproduce import metric_rows
        rows = [{"run": name, **row} for name, row in metric_rows(results).items()]
        super().__init__("reproduce", folder, results, {"metrics": frame(rows)})
        self.config, self.configs, self.timeseries = base, cfgs, series

    @classmethod
    def from_folder(cls, out: Path, summary: dict, frames: dict) -> "ReproduceResult":
        from . import config as config_mod
        base = config_mod.resolve(out / "config.toml")
        with np.load(out / "timeseries.npz") as z:
            series = {}
            for key in z.files:
                run, name = key.split("/", 1)
                series.setdefault(run, {})[name] = z[key]
        obj = cls(base, {name: None for name in summary}, summary, series, out)
        obj.tables.update(frames)  # the folder's own files
        return obj

    def plot(self) -> list:
        from .reproduce import paper_figures
        return paper_figures(self.config, self.summary, self.timeseries)

    def save(self, folder, figures: bool = True, video: bool = False, table_format: str = "csv") -> Path:
        """Write the run folder (claimed: a folder of another command, or in use, is refused)."""
        from . import reproduce as reproduce_mod
        from . import config as config_mod
        fmt = tables.table_format(table_format)
        out = Path(folder)
        cfgs = self.configs if all(c is not None for c in self.configs.values()) else \
            reproduce_mod.run_configs(self.config, list(self.summary))
        with run_folder.claim(out, "reproduce"):
            write_text(out / "config.toml", config_mod.to_toml(self.config))
            reproduce_mod.write_folder(out, self.config, cfgs, self.summary, self.timeseries, fmt, figures, video,
                                       log=None)
        return out


class SweepResult(RunResult):
    """``jaxhybrid.sweep``'s draws (or a sweep folder, :func:`load`).

    - ``draws``: DataFrame, one row per draw: ``draw``, ``status``, ``flags``, the metrics (SI
      units, as summary.json's), the cost integrals ``cost_*``, the margins ``margin_*``
      (negative exactly when the draw failed that way), and every drawn parameter by its
      [uncertainty] name (a vector one as ``name_0``, ``name_1``, ...): draws.csv;
    - ``envelopes``: the median and 5-95 % of each error series over the finite draws
      (``t_s``, ``xi_m_p50``, ...): envelopes.csv; ``margin``: margin.csv of a grid sweep;
    - ``summary``: summary.json's dict (failure probabilities with their bounds, quantiles per
      metric, status counts, the uncertainty model, the run, the provenance);
    - ``timeseries``: {"t_s": (T,) [s], "xi_m": (draws, T) |xi| [m], "force_err_N": (draws, T)
      |f_n - f_d| [N], "eqv": (draws, T) |e_qv| [-]} sampled every ``sweep.series_dt``;
    - ``results``: the per-draw arrays by the chunk files' keys (``m.*``, ``s.*``, ``p.*``);
    - ``plot()``: envelopes, histograms, sensitivity (and margin) as open Figures;
    - ``save(DIR)``: the run folder ``jaxhybrid sweep --out DIR`` writes."""

    def __init__(self, case, res: dict, summary: dict, cols: dict, env: dict, folder: Path | None = None,
                 store=None):
        frames = {"draws": frame(cols), "envelopes": frame(env)}
        if "margin" in summary:
            frames["margin"] = frame(summary["margin"])
        super().__init__("sweep", folder, summary, frames)
        self.case, self.results, self._store = case, res, store

    @property
    def timeseries(self) -> dict:
        series = {k[2:]: v for k, v in self.results.items() if k.startswith("s.")}
        n_t = next(iter(series.values())).shape[1]
        return {"t_s": np.arange(n_t) * self.case.settings["series_dt"], **series}

    @classmethod
    def from_folder(cls, out: Path, summary: dict, frames: dict) -> "SweepResult":
        from . import sweep as sweep_mod
        case = sweep_mod.resolve(out / "config.toml")
        res = sweep_mod.load(out, summary["draws"])
        obj = cls.__new__(cls)
        RunResult.__init__(obj, "sweep", out, summary, frames)
        obj.case, obj.results, obj._store = case, res, None
        return obj

    def plot(self) -> list:
        from . import sweep_figures
        from ..sweep.results import envelopes
        env = envelopes(self.results, self.case.settings["series_dt"])
        return sweep_figures.write_all(None, self.results, env, self.summary, self.case.model.names)

    def write_chunks(self, out: Path) -> None:
        """Pin the folder to this sweep and write the chunk files it lacks (the folder claimed
        meanwhile); a later ``jaxhybrid sweep`` run into it then finishes at once."""
        from . import sweep as sweep_mod
        if self._store is None:
            raise RunError(f"{self.folder}: a loaded sweep is saved where it is; copy the folder instead",
                           field="folder")
        with run_folder.claim(out, "sweep"):
            record = sweep_mod.pin(out, self.case)
            store = sweep_mod.chunk_store(out, record)
            missing = store.missing(self.case.settings["draws"])
            inside = lambda a, b: any(lo <= a and b <= hi for lo, hi in missing)
            for a, b, arrays in self._store.chunks():
                if inside(a, b):
                    store.write(a, b, arrays)

    def save(self, folder, figures: bool = True, table_format: str = "csv") -> Path:
        """Write the run folder: the chunks, then the sweep command's own finish (tables, summary,
        figures, report), with nothing left to compute."""
        from . import sweep as sweep_mod
        out = Path(folder)
        fmt = tables.table_format(table_format)
        self.write_chunks(out)
        sweep_mod.run(out, self.case, progress=False, figures=figures, table_format=fmt)
        return out


class TuneResult(RunResult):
    """``jaxhybrid.tune``'s tuning (or a tune folder, :func:`load`).

    - ``gains``: the tuned [gains] table (gains.toml; use it as ``gains=`` of the other runs);
    - ``history``: DataFrame, one row per iteration (history.csv: loss, mean_J, grad_norm,
      failures, learning_rate, seconds, every gain entry by its label);
    - ``evaluation``: DataFrame, the before/after rows on the held-out draws (evaluation.csv);
    - ``summary``: tune.json's dict; ``heldout``: {"before", "after": SweepResult};
    - ``plot()``: the loss curve (and the held-out before/after figure) as open Figures;
    - ``save(DIR)``: the run folder ``jaxhybrid tune --out DIR`` writes (resumable as it is)."""

    def __init__(self, case, result: dict, history: list, heldout: dict, folder: Path | None = None, state=None,
                 prov: dict | None = None, note: str = ""):
        frames = {"history": frame(history)}
        if "heldout" in result:
            from .tune import evaluation_rows
            rows = evaluation_rows(result["heldout"])
            frames["evaluation"] = frame([{"gains": k, **v} for k, v in rows.items()])
        super().__init__("tune", folder, result, frames)
        self.case, self.heldout, self._state, self._prov = case, heldout, state, prov

    @property
    def gains(self) -> dict:
        return self.summary["gains"]

    @classmethod
    def from_folder(cls, out: Path, summary: dict, frames: dict) -> "TuneResult":
        obj = cls.__new__(cls)
        RunResult.__init__(obj, "tune", out, summary, frames)
        from . import tune as tune_mod
        held = {name: load(out / "heldout" / name) for name in ("before", "after")
                if (out / "heldout" / name / "summary.json").is_file()}
        obj.case, obj.heldout, obj._state, obj._prov = tune_mod.resolve(out / "config.toml"), held, None, None
        return obj

    def plot(self) -> list:
        from . import tune_figures
        from .report import heldout_figure
        figs = [tune_figures.loss_curve(None, self.history.to_dict("records"), self.case.space.labels())]
        if "heldout" in self.summary and set(self.heldout) == {"before", "after"}:
            env = {name: {k: r.envelopes[k].to_numpy() for k in r.envelopes.columns} for name, r in
                   self.heldout.items()}
            figs.append(heldout_figure(None, self.summary["heldout"], env,
                                       {name: r.summary for name, r in self.heldout.items()}))
        return figs

    def save(self, folder, figures: bool = True, table_format: str = "csv") -> Path:
        """Write the run folder: the final checkpoint and the held-out sweeps' chunks, then the
        tune command's own finish (gains.toml, history, tune.json, the evaluation if it was
        computed, the figures, report.md), with nothing left to compute."""
        from . import tune as tune_mod
        fmt = tables.table_format(table_format)
        out = Path(folder)
        self.write_checkpoint(out)
        tune_mod.run(out, self.case, progress=False, evaluate="heldout" in self.summary, figures=figures,
                     table_format=fmt)
        return out

    def write_checkpoint(self, out: Path) -> None:
        """Pin the folder to this tuning run and write its final checkpoint and the held-out
        sweeps' chunks (the folder claimed meanwhile); a later ``jaxhybrid tune`` run into it
        then finishes at once."""
        from . import tune as tune_mod
        if self._state is None:
            raise RunError(f"{self.folder}: a loaded tuning run is saved where it is; copy the folder instead",
                           field="folder")
        fp = tune_mod.fingerprint(self.case)
        with run_folder.claim(out, "tune"):
            old = tune_mod.load_checkpoint(out / "checkpoint.npz", fp, self._state.theta, self._state.opt_state,
                                           self._prov, False, tune_mod.snapshot(self.case))
            if old is None:
                write_text(out / "config.toml", tune_mod.snapshot(self.case))
                tune_mod.save_checkpoint(out / "checkpoint.npz", self._state, fp, self._prov)
        for name, r in self.heldout.items():
            r.write_chunks(out / "heldout" / name)


class CompareResult(RunResult):
    """``jaxhybrid.compare``'s comparison of laws on the same draws (or a compare folder, :func:`load`).

    - ``comparison``: DataFrame, one row per law (column ``law``): draws, failures, the failure
      probability with its Wilson interval and exact upper bound, CVaR and mean of J, the
      p50/p95/p99 peak errors over the draws that did not fail, the median contact time
      (comparison.csv);
    - ``paired``: DataFrame, each law against the first, one row per statistic: the difference,
      its 95 % paired-bootstrap interval, the test and its p-value (paired.csv; absent with one law);
    - ``summary``: compare.json's dict (both tables as records, and the settings);
    - ``sweeps``: {law: :class:`SweepResult`}, each law's draws (with ``tuned``: the held-out ones);
    - ``tuning``: {law: :class:`TuneResult`} with ``tuned`` (each law's tuning), else {};
    - ``plot()``: compare_envelopes and compare_failure_map as open Figures;
    - ``save(DIR)``: the run folder ``jaxhybrid compare --out DIR`` writes."""

    def __init__(self, cmp, result: dict, sweeps: dict, tuning: dict, folder: Path | None = None):
        frames = {"comparison": frame([{"law": k, **v} for k, v in result["laws"].items()])}
        if result["paired"]:
            frames["paired"] = frame(result["paired"])
        super().__init__("compare", folder, result, frames)
        self.cmp, self.sweeps, self.tuning = cmp, sweeps, tuning

    @classmethod
    def from_folder(cls, out: Path, summary: dict, frames: dict) -> "CompareResult":
        laws = summary["laws_compared"]
        sweeps = {name: load(out / "laws" / name) for name in laws}
        tuning = {name: load(out / "tuned" / name) for name in laws} if summary["tuned"] else {}
        obj = cls.__new__(cls)
        RunResult.__init__(obj, "compare", out, summary, frames)
        obj.cmp, obj.sweeps, obj.tuning = None, sweeps, tuning
        return obj

    def plot(self) -> list:
        from .compare import compare_figure, failure_map
        from ..sweep.results import envelopes
        first = next(iter(self.sweeps.values())).case
        envs = {k: envelopes(r.results, r.case.settings["series_dt"]) for k, r in self.sweeps.items()}
        fmap = failure_map(None, {k: r.results for k, r in self.sweeps.items()}, first.model.names)
        return [compare_figure(None, envs, first)] + ([fmap] if fmap is not None else [])

    def save(self, folder, figures: bool = True, table_format: str = "csv") -> Path:
        """Write the run folder: each law's tuning checkpoint and sweep chunks, then the compare
        command's own finish (each law's folder, the tables, compare.json, the figures,
        report.md), with nothing left to compute."""
        from . import compare as compare_mod
        if self.cmp is None:
            raise RunError(f"{self.folder}: a loaded comparison is saved where it is; copy the folder instead",
                           field="folder")
        out = Path(folder)
        fmt = tables.table_format(table_format)
        with run_folder.claim(out, "compare"):  # its kind recorded before the laws' folders are written
            pass
        for name, t in self.tuning.items():
            t.write_checkpoint(out / "tuned" / name)
        for name, r in self.sweeps.items():
            r.write_chunks(out / "laws" / name)
        compare_mod.run(out, self.cmp, progress=False, figures=figures, table_format=fmt)
        return out


KINDS = {"reproduce": ReproduceResult, "sweep": SweepResult, "tune": TuneResult, "compare": CompareResult}


def load(folder) -> RunResult:
    """The run folder ``folder`` in memory (see the module docstring): a
    :class:`ReproduceResult`, :class:`SweepResult`, :class:`TuneResult` or :class:`CompareResult` for
    those commands' folders (a rare-event study's, falsify's and bench's: a :class:`RunResult`). A folder that
    holds no finished run (no marker, or no record yet: an interrupted run) is a RunError naming
    it."""
    out = Path(folder)
    kind = run_folder.folder_kind(out) if out.is_dir() else None
    if kind is None:
        raise RunError(f"{out}: not a jaxhybrid run folder (no {run_folder.MARKER})", field="folder")
    record, names = CONTENTS[kind]
    if not (out / record).is_file():
        raise RunError(f"{out}: a {kind} folder without {record}: the run has not finished (rerun the same "
                       f"command to finish it)", field="folder")
    summary = json.loads((out / record).read_text())
    frames = {name: f for name in names if (f := _read(out, name)) is not None}
    if kind in KINDS and not (kind == "sweep" and "rare" in summary):
        return KINDS[kind].from_folder(out, summary, frames)
    return RunResult(kind, out, summary, frames)
