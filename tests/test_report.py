"""report.md's helpers (no simulation): the config diff, the markdown table, the figure list
and the git commit. The run folders' reports are checked by the reproduce, sweep and tune
tests, on their own short runs (tests/report_checks.py)."""
import re

import numpy as np
import pytest
from report_checks import tables

from jaxhybrid.app import config, report


def test_differences_of_a_hand_built_pair():
    default = {"gains": {"K_p": [1.0, 2.0, 3.0], "gamma_f": 0.5, "Lambda": np.array([1.0, 1.0])},
               "controller": {"hybrid_law": "paper", "ik": "inverse"},
               "uncertainty": {"links": {"dist": "uniform", "low": 0.8}, "estimates": "nominal"},
               "only_default": {"x": 1}}
    current = {"gains": {"K_p": (1.0, 2.0, 4.0), "gamma_f": 0.5, "Lambda": [1.0, 1.0]},  # a tuple, an array: by entries
               "controller": {"hybrid_law": "classical", "ik": "inverse", "new": True},
               "uncertainty": {"links": {"dist": "uniform", "low": 0.7}, "estimates": "nominal",
                               "friction": {"dist": "fixed"}}}
    d = report.differences(current, default)
    assert [name for name, _, _ in d] == ["gains.K_p", "controller.hybrid_law", "controller.new",
                                          "uncertainty.links.low", "uncertainty.friction", "only_default"]
    got = {name: (a, b) for name, a, b in d}
    assert got["gains.K_p"] == ((1.0, 2.0, 4.0), [1.0, 2.0, 3.0])
    assert got["controller.hybrid_law"] == ("classical", "paper")
    assert got["controller.new"] == (True, report.ABSENT) and got["only_default"] == (report.ABSENT, {"x": 1})
    assert got["uncertainty.friction"][1] is report.ABSENT
    assert report.differences(current, current) == []
    # As the report writes them.
    assert [report.value(v) for v in (got["gains.K_p"][0], "classical", True, report.ABSENT, 0.1 + 0.2, None)] == \
        ["[1, 2, 4]", '"classical"', "true", "(absent)", "0.3", "none"]
    # The real defaults against themselves, and one change of a resolved config.
    assert report.differences(config.resolve(), config.resolve()) == []
    changed = config.resolve({"integrator": {"duration": 8.0}, "metrics": {"steady_start": 6.0}})
    # settle and min_window follow the horizon where unset (1 s or a tenth of it; a quarter of the window)
    assert [n for n, _, _ in report.differences(changed, config.resolve())] == [
        "integrator.duration", "metrics.steady_start", "metrics.settle", "metrics.min_window"]


def test_md_table_and_config_section():
    md = report.md_table(["name", "a|b", "c"], [["x", None, 1.5], ["y|z", "2", 3]])
    (head, rows), = tables(md)
    assert head == ["name", "a|b", "c"] and rows == [["x", report.DASH, "1.5"], ["y|z", "2", "3"]]
    assert md.splitlines()[1] == "| --- | ---: | ---: |"
    sec = report.config_section([("gains.K_p", [1.0, 2.0], [3.0, 3.0])])
    (head, rows), = tables(sec)
    assert rows == [["`gains.K_p`", "`[1, 2]`", "`[3, 3]`"]] and "config.toml" in sec
    assert "throughout" in report.config_section([])


def test_figures_section_lists_only_existing_figures(tmp_path):
    assert report.figures_section(tmp_path, "sweep", True) == "No figures were written."
    assert "--no-figures" in report.figures_section(tmp_path, "sweep", False)
    (tmp_path / "histograms.png").write_bytes(b"")
    (tmp_path / "extra.png").write_bytes(b"")
    text = report.figures_section(tmp_path, "sweep", True)
    assert re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text) == ["histograms.png", "extra.png"]
    assert "earlier run" in report.figures_section(tmp_path, "sweep", False)


def test_git_commit_is_absent_outside_a_checkout_and_without_git(tmp_path, monkeypatch):
    assert report.git_commit(tmp_path) is None  # not a checkout
    here = report.git_commit()
    assert here is None or (re.fullmatch(r"[0-9a-f]{40}", here["commit"]) and isinstance(here["dirty"], bool))
    monkeypatch.setenv("PATH", str(tmp_path))  # no git at all
    assert report.git_commit() is None


def test_read_columns_reads_csv_or_parquet_and_the_heldout_figure_draws_either_way(tmp_path):
    from jaxhybrid.app import tune_figures
    from jaxhybrid.app.tables import write_columns
    env = {"t_s": np.array([0.0, 0.5, 1.0]), **{f"{k}_p{q}": np.array([1.0, 0.5, np.nan]) * q
                                                 for k in ("xi_m", "force_err_N", "eqv") for q in (5, 50, 95)}}
    write_columns(tmp_path / "envelopes.csv", env)
    got = report.read_columns(tmp_path / "envelopes")
    assert list(got) == list(env) and all(np.array_equal(got[k], env[k], equal_nan=True) for k in env)
    assert report.read_columns(tmp_path / "missing") is None
    pq = pytest.importorskip("pyarrow.parquet")
    import pyarrow
    (tmp_path / "p").mkdir()
    pq.write_table(pyarrow.table({k: list(v) for k, v in env.items()}), tmp_path / "p" / "envelopes.parquet")
    got = report.read_columns(tmp_path / "p" / "envelopes")
    assert all(np.array_equal(got[k], env[k], equal_nan=True) for k in env)
    fails = {"before": {"any": 3, "contact_lost": 2}, "after": {"any": 0, "contact_lost": 0}}
    for e in ({"before": env, "after": env}, {}):  # the envelopes, or the failure bars alone
        path = tune_figures.heldout_before_after(tmp_path, e, fails, 8, steady_start=0.5)
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
