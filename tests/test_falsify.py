"""``jaxhybrid falsify`` (jaxhybrid.tune.falsify, jaxhybrid.app.falsify): the worst robot in the
uncertainty box. A case whose worst corner is known (checked on a grid: monotone), the forward-mode
gradient against central differences, worst_1.toml run by ``reproduce`` as is, the resume, and the
refusals before anything compiles. Default run: float32, as users get it; the float64 gradient
check over the paper's 4-component box is a slow test."""
from __future__ import annotations

import csv
import json
import shutil
import tomllib

import numpy as np
import pytest

from jaxhybrid.app import cli, config, sweep
from jaxhybrid.loop import metrics, scenario
from jaxhybrid.app import falsify as falsify_app
from jaxhybrid.sweep import block
from jaxhybrid.tune import falsify

# 1 s of the paper case (no contact yet): sigma_min(J_hat) grows with the controller's initial link
# estimates a_hat_k(0) = links_hat_scale * links, so over links_hat_scale in 0.8 * [0.8, 1.2] the
# singular margin is lowest at the lower corner (the grid below checks the monotony); with
# sigma_singular = 0.1103 the lower third of the box is singular.
ONE_D = {"integrator": {"duration": 1.0, "dtype": "float32"},
         "metrics": {"steady_start": 0.5, "sigma_singular": 0.1103},
         "uncertainty": {"links": {"dist": "fixed"}, "stiffness": {"dist": "fixed"},
                         "links_hat_scale": {"dist": "uniform", "mode": "relative", "low": 0.8, "high": 1.2}},
         "falsify": {"margin": "singular", "starts": 2, "screen": 4, "iterations": 6, "learning_rate": 0.1,
                     "cma_generations": 2}}


def _write(path, tables):
    import tomli_w
    path.write_text(tomli_w.dumps(tables))
    return path


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def searched(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("falsify")
    cfg = _write(tmp / "one_d.toml", ONE_D)
    assert cli.main(["falsify", "--config", str(cfg), "--out", str(tmp / "run"), "--quiet"]) == 0
    sw = sweep.resolve(cfg)
    sw = sw._replace(settings={**sw.settings, "block": block.split_width(sw.falsify["screen"])})  # the command's plan
    return tmp, sw, block.plan(sw), json.loads((tmp / "run" / "summary.json").read_text())


def test_the_search_finds_the_known_worst_corner(searched):
    tmp, sw, plan, summary = searched
    b = falsify.box(sw, 3.0)
    assert b.layout == (("links_hat_scale", ()),)
    np.testing.assert_allclose([b.lo[0], b.hi[0]], [0.8 * 0.8, 0.8 * 1.2], rtol=1e-15)
    # the reference: the margin on a grid over the box, monotone increasing (one program call of 4 lanes)
    grid = np.linspace(0.0, 1.0, 4)[:, None]
    g = block.run_values(plan, b.values(grid), falsify.noise_key(sw))["margin_singular"]
    assert np.all(np.diff(g) > 0) and g[0] < 0 < g[-1]
    worst = summary["worst"][0]
    assert worst["failed"] and worst["status"] == "singular"
    assert worst["values"]["links_hat_scale"] == pytest.approx(b.lo[0], abs=1e-6 * (b.hi[0] - b.lo[0]))
    # the corner's margin, as the grid's program gives it, to float32 round-off of sigma ~ 0.11
    assert worst["margin"] == pytest.approx(g[0], abs=1e-5)
    rows = _rows(tmp / "run" / "worst.csv")
    assert [r["rank"] for r in rows] == ["1", "2"] and float(rows[0]["margin"]) <= float(rows[1]["margin"])
    hist = _rows(tmp / "run" / "history.csv")
    cma = [r for r in hist if r["stage"] == "cma"]
    stalled = len({r["start"] for r in cma})
    assert len(hist) == 2 * (1 + 6) + len(cma) and len(cma) == 2 * stalled  # 2 CMA-ES generations each
    assert summary["simulations"] == 4 + 2 * 6 + len(cma) * falsify.cma_popsize(1)
    assert summary["gradient_evaluations"] == 2 * 6


def test_the_gradient_matches_central_differences(searched):
    """dg/ds by forward mode against (g(s + h) - g(s - h)) / 2h in float32, at h and h/2: the
    difference of the two differences bounds their truncation error (Richardson), and float32
    round-off of g (~1e-7 of sigma ~ 0.11, relative 1e-6) over 2h bounds their noise."""
    tmp, sw, plan, summary = searched
    b = falsify.box(sw, 3.0)
    s = np.array([[0.5], [0.7]])
    g, flags, G = falsify.gradients(plan, b, "margin_singular", s, falsify.noise_key(sw))
    h = 0.05
    pts = np.array([[0.5 + h], [0.5 - h], [0.5 + h / 2], [0.5 - h / 2]])
    gp = block.run_values(plan, b.values(pts), falsify.noise_key(sw))["margin_singular"]
    fd_h, fd_h2 = (gp[0] - gp[1]) / (2 * h), (gp[2] - gp[3]) / h
    noise = 2 * 1e-6 / h
    assert abs(G[0, 0] - fd_h2) <= abs(fd_h - fd_h2) / 3 + noise + 1e-3 * abs(fd_h2)
    assert G[0, 0] > 0 and np.all(np.isfinite(G))


def test_worst_1_toml_is_a_config_reproduce_runs_and_it_fails(searched):
    tmp, sw, plan, summary = searched
    path = tmp / "run" / "worst_1.toml"
    cfg = tomllib.loads(path.read_text())
    assert "uncertainty" not in cfg and "falsify" not in cfg and "sweep" not in cfg
    # estimates = "nominal": the drawn setting is the hat scale itself, so it is the config's
    assert cfg["scenario"]["links_hat_scale"] == pytest.approx(summary["worst"][0]["values"]["links_hat_scale"])
    out = tmp / "repro"
    assert cli.main(["reproduce", "--config", str(path), "--runs", "paper", "--out", str(out), "--no-figures"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    m = m.get("paper", m)
    assert m["margin_singular"] < 0 and m["min_sigma_jhat"] < 0.1103
    assert m["margin_singular"] == pytest.approx(summary["worst"][0]["margin"], abs=1e-5)


def test_a_rerun_replays_the_folder_and_a_cut_one_resumes_identically(searched):
    tmp, sw, plan, summary = searched
    run = tmp / "run"
    files = sorted((run / "evaluations").glob("*.npz"))
    cut = tmp / "cut"
    shutil.copytree(run, cut)
    for f in sorted((cut / "evaluations").glob("*.npz"))[len(files) // 2:]:
        f.unlink()
    cfg = tmp / "one_d.toml"
    assert cli.main(["falsify", "--config", str(cfg), "--out", str(cut), "--quiet", "--no-figures"]) == 0
    again = json.loads((cut / "summary.json").read_text())
    assert again["worst"] == summary["worst"] and again["simulations"] == summary["simulations"]
    assert again["run"]["batches_computed_now"] == len(files) - len(files) // 2
    assert (cut / "history.csv").read_text() == (run / "history.csv").read_text()
    # another search in the same folder is refused, naming the setting
    assert cli.main(["falsify", "--config", str(cfg), "--out", str(cut), "--quiet", "--iterations", "7"]) == 2


def test_worst_config_keeps_the_nominal_estimates_of_drawn_links():
    """estimates = "nominal": a_hat_k(0) = scale * the nominal links, so a point's config, whose
    links are the drawn ones, carries per-entry hat scales that give the same estimates."""
    sw = sweep.resolve({"falsify": {"starts": 1}})
    nominal = np.asarray(sw.cfg["scenario"]["links"], float)
    drawn = {"links": nominal * np.array([0.8, 1.1, 1.2]), "stiffness": np.float64(7000.0)}
    cfg = falsify_app.worst_config(sw, drawn)
    np.testing.assert_allclose(np.asarray(cfg["scenario"]["links_hat_scale"]) * drawn["links"],
                               sw.cfg["scenario"]["links_hat_scale"] * nominal, rtol=1e-15)
    assert cfg["scenario"]["stiffness_hat_scale"] * 7000.0 == pytest.approx(
        sw.cfg["scenario"]["stiffness_hat_scale"] * sw.cfg["scenario"]["stiffness"], rel=1e-15)
    assert sw.cfg["scenario"]["links"] == nominal.tolist()  # the sweep's own config is untouched
    # the tables are a config that validates (a per-entry links_hat_scale), as reproduce reads it
    resolved = config.resolve({k: v for k, v in cfg.items()})
    np.testing.assert_allclose(resolved["scenario"]["links_hat_scale"], cfg["scenario"]["links_hat_scale"], rtol=0)
    lc, params, draw = scenario.build(resolved)
    np.testing.assert_allclose(np.asarray(draw.est0.a_hat), sw.cfg["scenario"]["links_hat_scale"] * nominal,
                               rtol=1e-6)  # float32 of the product


@pytest.mark.parametrize("tables, field", [
    ({"falsify": {"margin": "singularity"}}, "falsify.margin"),
    ({"falsify": {"starts": 8, "screen": 4}}, "falsify.starts"),
    ({"falsify": {"learning_rate": 0.0}}, "falsify.learning_rate"),
    ({"uncertainty": {"stiffness": {"dist": "normal", "mode": "relative", "mean": 1.0, "std": 0.5}}},
     "uncertainty.stiffness"),
    ({"uncertainty": {"delay": {"dist": "grid", "mode": "absolute", "values": [0, 1]}}}, "uncertainty.delay"),
])
def test_a_bad_search_is_refused_before_anything_compiles(tmp_path, capsys, tables, field):
    cfg = _write(tmp_path / "bad.toml", tables)
    assert cli.main(["falsify", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err
    assert not (tmp_path / "o" / "evaluations").exists()


def test_the_box_of_unbounded_and_bounded_distributions():
    sw = sweep.resolve({"uncertainty": {
        "links": {"dist": "normal", "mode": "relative", "mean": 1.0, "std": 0.05},
        "stiffness": {"dist": "lognormal", "mode": "absolute", "median": 5000.0, "sigma": 0.2},
        "gap": {"dist": "truncnormal", "mode": "absolute", "mean": 0.02, "std": 0.01, "low": 0.0, "high": 0.04}}})
    b = falsify.box(sw, 2.0)
    links = np.asarray(sw.cfg["scenario"]["links"], float)
    assert [name for name, _ in b.layout] == ["links", "stiffness", "gap"]
    np.testing.assert_allclose(b.lo, np.r_[links * 0.9, 5000.0 * np.exp(-0.4), 0.0], rtol=1e-15)
    np.testing.assert_allclose(b.hi, np.r_[links * 1.1, 5000.0 * np.exp(0.4), 0.04], rtol=1e-15)
    S = np.random.default_rng(0).uniform(size=(5, b.dimension))
    np.testing.assert_allclose(b.coordinates(b.values(S)), S, rtol=1e-12, atol=1e-15)
    assert b.column_names() == ["links_0", "links_1", "links_2", "stiffness", "gap"]


def test_a_flat_margin_ends_the_gradient_phase_and_cma_es_searches(searched):
    """margin no_contact over 1 s, before any contact: the approach's peak force over the threshold
    minus 1 is -1 wherever the tool is in the air, so every gradient is zero; the gradient phase ends
    after its first iteration and every start runs its CMA-ES generations (the same compiled programs:
    the gradient program computes every kind's margin)."""
    tmp, sw, plan, summary = searched
    flat = sw._replace(falsify={**sw.falsify, "margin": "no_contact"})
    result = falsify.falsify(flat, plan, falsify_app.settings_of(flat))
    stages = [r["stage"] for r in result.history]
    assert stages.count("gradient") == 2 and stages.count("cma") == 2 * 2  # 2 starts, 1 iteration; 2 generations
    assert all(r["grad_norm"] == 0.0 for r in result.history if r["stage"] == "gradient")
    assert result.simulations == 4 + 2 + 2 * 2 * falsify.cma_popsize(1)
    assert all(p.margin == -1.0 and metrics.status_name(p.flags) != "ok" for p in result.points)


def test_a_flat_margin_falls_back_to_cma_es():
    """The gradient of a margin that is flat (zero) sends every start to CMA-ES; the rule itself."""
    g = np.array([0.3, 0.2, -np.inf, np.nan])
    G = np.array([[0.0], [0.1], [np.nan], [0.2]])
    assert falsify._usable(g, G).tolist() == [False, True, False, False]
    assert falsify._cma_fitness([np.nan, -np.inf, 0.5]) == [1e300, -1e300, 0.5]


@pytest.mark.slow
def test_the_gradient_matches_central_differences_in_float64_over_the_paper_box():
    """The paper's 4-component box (links +-20 %, stiffness +-50 %), 1 s, float64: forward mode
    against central differences at h = 1e-5 (truncation ~h^2 g''' and round-off ~1e-16 / h:
    both far below the tolerance 1e-6 relative to the largest component)."""
    sw = sweep.resolve({**ONE_D, "uncertainty": {}, "integrator": {"duration": 1.0, "dtype": "float64"},
                        "sweep": {"block": 8}})
    plan = block.plan(sw)
    b = falsify.box(sw, 3.0)
    s = np.array([0.3, 0.6, 0.45, 0.5])
    g, _, G = falsify.gradients(plan, b, "margin_singular", s[None], falsify.noise_key(sw))
    h = 1e-5
    pts = np.concatenate([s + h * np.eye(4), s - h * np.eye(4)])
    gp = block.run_values(plan, b.values(pts), falsify.noise_key(sw))["margin_singular"]
    fd = (gp[:4] - gp[4:]) / (2 * h)
    np.testing.assert_allclose(G[0], fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)))
    assert np.max(np.abs(fd)) > 1e-3
