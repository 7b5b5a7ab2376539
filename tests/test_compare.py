"""`jaxhybrid compare` (issue 37): laws on the same draws, paired. The tables are checked against
the laws' own draws tables (the pairing: the same draw indices and drawn values; the statistics
recomputed from draws.csv), a rerun resumes to the same result, and bad input is one line."""
import json

import numpy as np
import pandas as pd
import pytest

from jaxhybrid.app import cli, compare
from jaxhybrid.errors import ConfigError

USER_LAW = "experiments/laws/proportional_force.py:make_controller"  # its Law.name: proportional_force
LAWS = ("admittance", "pi_force", "proportional_force")
# 0.3 s, the surface 0.3 mm ahead: contact within ~15 ms for both baselines; two drawn numbers.
TOML = """
[integrator]
duration = 0.3
[scenario]
gap = 0.0003
[task]
start = "step"
[sweep]
draws = 6
[uncertainty.stiffness]
dist = "uniform"
low = 0.5
high = 2.0
[uncertainty.friction]
dist = "uniform"
low = 0.0
high = 0.3
"""


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    d = tmp_path_factory.mktemp("compare")
    (d / "case.toml").write_text(TOML)
    args = ["compare", "--config", str(d / "case.toml"), "--laws", "admittance", "pi_force", USER_LAW, "--out",
            str(d / "run"), "--quiet", "--no-figures"]
    assert cli.main(args) == 0
    return d, args


def test_every_law_ran_on_the_same_draws_and_the_tables_say_so(compared):
    d, _ = compared
    tabs = {law: pd.read_csv(d / "run" / "laws" / law / "draws.csv") for law in LAWS}
    drawn = [c for c in tabs["admittance"].columns if c.startswith(("stiffness", "friction"))]
    assert drawn
    for law in LAWS[1:]:  # a user's law from a file is swept like the built-in ones
        assert drawn == [c for c in tabs[law].columns if c.startswith(("stiffness", "friction"))]
        pd.testing.assert_frame_equal(tabs["admittance"][["draw", *drawn]], tabs[law][["draw", *drawn]])
    assert tabs["admittance"]["stiffness"].nunique() == 6  # six robots, not one repeated


def test_the_comparison_is_the_statistics_of_the_laws_draws_tables(compared):
    """comparison.csv and paired.csv from the draws tables, recomputed independently: the
    failure probability, the p95 peak force error over the ok draws, the paired difference of the
    failure probability and McNemar's discordant counts."""
    d, _ = compared
    rows = pd.read_csv(d / "run" / "comparison.csv").set_index("law")
    paired = pd.read_csv(d / "run" / "paired.csv")
    tabs = {law: pd.read_csv(d / "run" / "laws" / law / "draws.csv") for law in rows.index}
    fail = {law: (t["status"] != "ok").to_numpy() for law, t in tabs.items()}
    for law, t in tabs.items():
        assert rows.loc[law, "draws"] == 6
        assert rows.loc[law, "failure_probability"] == pytest.approx(fail[law].mean(), abs=1e-12)
        ok = t.loc[~fail[law], "peak_force_err_N"]
        if len(ok):
            assert rows.loc[law, "p95_peak_force_err_N"] == pytest.approx(np.percentile(ok, 95), rel=1e-6)
    p = paired[paired["law"] == "pi_force"].set_index("statistic").loc["failure_probability"]
    assert p["law"] == "pi_force" and p["against"] == "admittance"
    assert p["difference"] == pytest.approx(fail["pi_force"].mean() - fail["admittance"].mean(), abs=1e-12)
    only_a = int(np.sum(fail["admittance"] & ~fail["pi_force"]))
    only_b = int(np.sum(fail["pi_force"] & ~fail["admittance"]))
    assert p["detail"] == f"{only_a} failed only under admittance, {only_b} only under pi_force"
    result = json.loads((d / "run" / "compare.json").read_text())
    assert result["laws_compared"] == list(LAWS) and result["draws"] == 6
    assert (d / "run" / "report.md").read_text().startswith("# Comparison of admittance, pi_force, proportional_force")


def test_a_rerun_resumes_to_the_same_result(compared, capsys):
    d, args = compared
    before = (d / "run" / "compare.json").read_text()
    assert cli.main(args) == 0
    assert (d / "run" / "compare.json").read_text() == before
    assert "6 draws, the same for every law" in capsys.readouterr().out


def test_compare_in_memory_is_the_run_folders_and_saves_to_it(compared, tmp_path):
    """jaxhybrid.compare without out= computes what the command wrote (the same compare.json,
    tables and per-law draws: the same programs on the same draws), in memory; .save(DIR) writes
    the command's folder (the same compare.json), and load(DIR) reads a compare folder back."""
    import jaxhybrid as jh
    d, _ = compared
    mem = jh.compare(str(d / "case.toml"), laws=["admittance", "pi_force", USER_LAW], progress=False)
    disk = jh.load(d / "run")
    assert isinstance(mem, jh.CompareResult) and isinstance(disk, jh.CompareResult) and mem.folder is None
    assert json.loads(json.dumps(mem.summary, default=compare._plain)) == disk.summary
    pd.testing.assert_frame_equal(mem.comparison, disk.comparison)
    pd.testing.assert_frame_equal(mem.paired, disk.paired)
    assert list(mem.sweeps) == list(disk.sweeps) == list(LAWS) and mem.tuning == disk.tuning == {}
    for law in LAWS:
        pd.testing.assert_frame_equal(mem.sweeps[law].draws, disk.sweeps[law].draws)
    assert [f.get_label() for f in mem.plot()] == ["compare_envelopes", "compare_failure_map"]
    mem.save(tmp_path / "saved", figures=False)
    assert (tmp_path / "saved" / "compare.json").read_text() == (d / "run" / "compare.json").read_text()
    assert (tmp_path / "saved" / "laws" / "pi_force" / "draws.csv").is_file()


@pytest.mark.parametrize("laws, text", [(["admittance", "admittance"], "listed twice"),
                                        (["admitance"], "did you mean 'admittance'"),
                                        ([], "name at least one law")])
def test_bad_laws_are_one_line(laws, text):
    with pytest.raises(ConfigError, match=text):
        compare.resolve({"integrator": {"duration": 0.3}}, laws=laws)


def test_the_cli_refuses_another_commands_folder(compared, capsys):
    d, _ = compared
    assert cli.main(["compare", "--config", str(d / "case.toml"), "--laws", "pi_force", "--out",
                     str(d / "run" / "laws" / "pi_force"), "--quiet"]) == 2
    assert "holds a `jaxhybrid sweep` run" in capsys.readouterr().err


@pytest.mark.slow  # two more gradient programs (~1 min each): its default-run siblings are the user law's
# tuning in test_laws (the same tune.run on a law's [gains.<law>]) and the untuned comparison above.
def test_tuned_comparison_tunes_each_law_on_the_same_training_draws(tmp_path):
    (tmp_path / "case.toml").write_text(TOML + "[tune]\niterations = 2\nbatch = 2\nheldout_draws = 4\n")
    assert cli.main(["compare", "--config", str(tmp_path / "case.toml"), "--laws", "admittance", "pi_force",
                     "--tuned", "--out", str(tmp_path / "run"), "--quiet", "--no-figures"]) == 0
    for law in ("admittance", "pi_force"):
        hist = pd.read_csv(tmp_path / "run" / "tuned" / law / "history.csv")
        assert len(hist) == 2
        held = pd.read_csv(tmp_path / "run" / "laws" / law / "draws.csv")
        assert len(held) == 4
    result = json.loads((tmp_path / "run" / "compare.json").read_text())
    assert result["tuned"] is True and result["draws"] == 4


def test_the_figures_show_each_law_on_the_same_axes(compared):
    """compare_envelopes: one median line per law on each error's axis, labelled; the failure map:
    one panel per law over the two drawn parameters, titled with the law's failures as its draws
    table counts them, every draw drawn once."""
    from jaxhybrid.app import sweep
    from jaxhybrid.sweep.results import envelopes
    d, _ = compared
    res = {law: sweep.load(d / "run" / "laws" / law) for law in LAWS}
    cmp = compare.resolve(str(d / "case.toml"), laws=["admittance", "pi_force", USER_LAW])
    case = cmp.cases["admittance"].sweep
    fig = compare.compare_figure(None, {k: envelopes(v, case.settings["series_dt"]) for k, v in res.items()}, case)
    for ax in fig.axes:
        assert [ln.get_label() for ln in ax.get_lines()] == [f"{k} (median, 5-95 % band)" for k in LAWS]
    assert "3 laws on the same 6 draws" in fig._suptitle.get_text()
    fmap = compare.failure_map(None, res, case.model.names)
    assert fmap.axes[0].get_xlabel().split(" [")[0].split("[")[0] in case.model.names
    for ax, law in zip(fmap.axes, LAWS):
        failed = int((pd.read_csv(d / "run" / "laws" / law / "draws.csv")["status"] != "ok").sum())
        assert ax.get_title() == f"{law}: {failed} of 6 failed"
        assert sum(len(c.get_offsets()) for c in ax.collections) == 6


def test_the_example_study_config_resolves_for_every_law_untuned_and_tuned():
    """experiments/compare_paper.toml: each law tunes its own gains (the paper's five, a baseline's
    [gains.<law>]); untuned they share the [sweep] draws, tuned the held-out ones."""
    for tuned in (False, True):
        cmp = compare.resolve("experiments/compare_paper.toml", tuned=tuned)
        assert cmp.laws == compare.DEFAULT_LAWS
        assert cmp.cases["paper"].space.names == ("K_p", "K_o", "Gamma_p", "gamma_f", "Lambda")
        assert cmp.cases["admittance"].space.law == "admittance"
        assert cmp.cases["pi_force"].space.names == ("K_p", "K_o", "K_fp", "K_fi")
        seeds = {compare.evaluation_sweep(cmp, k).settings["seed"] for k in cmp.laws}
        assert seeds == {1 if tuned else 0}
        assert cmp.cases["pi_force"].settings["method"] == "cmaes"  # [compare.tune.pi_force]
        assert cmp.cases["paper"].settings["method"] == "gradient"
    ur5e = compare.resolve("experiments/compare_ur5e.toml", tuned=True)
    assert ur5e.cases["paper"].sweep.cfg["robot"]["model"] == "ur5e" and ur5e.laws == compare.DEFAULT_LAWS
    casc = compare.resolve("experiments/compare_ur5e_cascade.toml", tuned=True)
    assert casc.laws == ("paper", "admittance", "pi_force", "impedance")  # its [compare] laws
    assert {c.sweep.cfg["plant"]["kind"] for c in casc.cases.values()} == {"chain"}
    assert casc.cases["impedance"].space.names == ("K_t", "D_t", "D_n", "K_r", "D_r")


def test_the_compare_table_picks_the_laws_and_how_each_is_tuned(tmp_path):
    """[compare] laws is the default of --laws (an explicit list wins); [compare.tune.<law>] sets
    that law's tuning over [tune] and no other law's, and a sweep of the same file checks the table."""
    f = tmp_path / "c.toml"
    f.write_text('[compare]\nlaws = ["pi_force", "paper"]\n[compare.tune.pi_force]\nmethod = "cmaes"\n'
                 'iterations = 3\n[tune]\niterations = 7\n')
    cmp = compare.resolve(str(f), tuned=True)
    assert cmp.laws == ("pi_force", "paper")
    assert cmp.cases["pi_force"].settings["method"] == "cmaes" and cmp.cases["pi_force"].settings["iterations"] == 3
    assert cmp.cases["paper"].settings["method"] == "gradient" and cmp.cases["paper"].settings["iterations"] == 7
    assert compare.resolve(str(f), laws=["admittance", "pi_force"]).laws == ("admittance", "pi_force")
    assert compare.resolve(str(f), laws=["paper"], tuned=True).cases["paper"].settings["method"] == "gradient"
    from jaxhybrid.app import sweep
    assert sweep.resolve(str(f)).settings["draws"] > 0  # a comparison file is also a sweep file


@pytest.mark.parametrize("text, match", [
    ('[compare]\nlaw = ["paper"]\n', r"c.toml: unknown setting compare.law \(did you mean compare.laws\?\)"),
    ('[compare]\nlaws = "paper"\n', r"c.toml: compare.laws = 'paper': not a non-empty list of names"),
    ('[compare.tune.pi_force]\nmethd = "cmaes"\n', r"unknown setting compare.tune.pi_force.methd \(did you mean "
                                               r"compare.tune.pi_force.method\?\)"),
    ('[compare.tune.pi_force]\nmethod = "cma"\n', r"compare.tune.pi_force.method = 'cma': unknown option"),
    ('[compare.tune.pi_force]\nheldout_seed = 5\n', r"sets heldout_seed: the same for every law"),
    ('[compare.tune.pi_forc]\nmethod = "cmaes"\n',
     r"c.toml: \[compare.tune.pi_forc\]: 'pi_forc' is neither a compared law \(paper, pi_force\) nor a built-in one "
     r"\(did you mean pi_force\?\)"),
    ('[compare.tune]\nmethod = "cmaes"\n', r"\[compare.tune\] must hold one table per law"),
])
def test_a_bad_compare_table_is_one_line_naming_the_file(tmp_path, text, match):
    (tmp_path / "c.toml").write_text(text)
    with pytest.raises(ConfigError, match=match):
        compare.resolve(str(tmp_path / "c.toml"), laws=["paper", "pi_force"], tuned=True)
