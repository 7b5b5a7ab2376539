"""``jaxhybrid sweep --method subset | ce`` (jaxhybrid.app.rare, jaxhybrid.sweep.rare_study): a
study through the simulator, its run folder, a resume after an interrupt (identical to an
uninterrupted run), and the refusals before anything compiles."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from jaxhybrid.app import rare as rare_app
from jaxhybrid.app import sweep
from jaxhybrid.errors import ConfigError, RunError
from jaxhybrid.loop import metrics
from jaxhybrid.sweep import rare_study, uncertainty

# 1 s of the paper case, float32 as users get it: "singular" needs no contact. Over it sigma_min(J_hat)
# ranged 0.1102-0.1141 in 256 plain draws of the default links; a bound of 0.1103 makes "singular" a
# ~2 % event, so 20 simulations per level at p0 = 0.1 need a second level (2 chains of 10 states).
STUDY = {"integrator": {"duration": 1.0, "dtype": "float32"},
         "metrics": {"steady_start": 0.5, "sigma_singular": 0.1103},
         "rare": {"method": "subset", "margin": "singular", "samples_per_level": 20, "level_probability": 0.1,
                  "max_levels": 2}}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rare")
    sw = sweep.resolve(STUDY)
    return tmp, sw, sweep.run(tmp / "full", sw, progress=False, figures=True)


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_a_subset_study_writes_its_folder(study):
    tmp, sw, summary = study
    out = tmp / "full"
    r = summary["rare"]
    assert summary["method"] == "subset" and summary["margin"] == "singular" and len(r["levels"]) >= 2
    assert r["simulations"] == 20 + (len(r["levels"]) - 1) * 18
    rows = _rows(out / "draws.csv")
    assert len(rows) == r["simulations"] and rows[0]["sample"] == "0"
    assert summary["coordinates"] == rare_study.column_names(sw) == [f"z_links_{i}" for i in range(3)] + ["z_stiffness"]
    # each row's drawn settings are its z through the distributions' inverse CDFs
    Z = np.array([[float(row[c]) for c in summary["coordinates"]] for row in rows])
    values = rare_study.values_of(sw, Z)
    np.testing.assert_allclose([[float(row[f"links_{i}"]) for i in range(3)] for row in rows], values["links"],
                               rtol=1e-15)
    # the margin is negative exactly on the singular draws; the estimate is the levels' product, and
    # every failing simulation is one the study found
    g = np.array([float(row["margin_singular"]) for row in rows])
    flags = np.array([int(row["flags"]) for row in rows])
    assert np.array_equal(g < 0, (flags & metrics.SINGULAR) != 0)
    assert r["probability"] == pytest.approx(np.prod([lv["probability"] for lv in r["levels"]]), rel=1e-12)
    assert r["failures_found"] == len(np.unique(Z[g < 0], axis=0))
    assert [lv["threshold"] for lv in r["levels"]][-1] == 0 and r["levels"][0]["threshold"] > 0
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    for name in ("report.md", "levels.png", "config.toml", "sweep.json"):
        assert (out / name).stat().st_size > 0, name
    assert "subset simulation" in (out / "report.md").read_text()


def test_an_interrupted_study_resumes_to_the_identical_estimate(study, monkeypatch):
    tmp, sw, summary = study
    put = rare_app.FolderCache.put
    calls = []

    def interrupted(self, tag, batch):
        put(self, tag, batch)
        calls.append(tag)
        if len(calls) == 6:
            raise KeyboardInterrupt
    monkeypatch.setattr(rare_app.FolderCache, "put", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sweep.run(tmp / "cut", sw, progress=False, figures=False)
    monkeypatch.setattr(rare_app.FolderCache, "put", put)
    again = sweep.run(tmp / "cut", sw, progress=False, figures=False)
    assert again["rare"] == summary["rare"] and again["run"]["batches_computed_now"] == again["run"]["batches"] - 6
    assert (tmp / "cut" / "draws.csv").read_text() == (tmp / "full" / "draws.csv").read_text()


def test_a_folder_of_another_study_or_a_plain_sweep_is_refused(study):
    tmp, sw, _ = study
    other = sweep.resolve(STUDY, {"rare": {"seed": 1}})
    with pytest.raises(RunError, match="another configuration.*rare.seed: 0 in the folder, 1 now"):
        sweep.run(tmp / "full", other, progress=False, figures=False)
    assert sweep.fingerprint(sweep.resolve(STUDY, {"rare": {"method": "mc"}})) == sweep.fingerprint(
        sweep.resolve({k: v for k, v in STUDY.items() if k != "rare"}))  # mc: [rare] is not part of a plain sweep


@pytest.mark.parametrize("over, match", [
    ({"rare": {"level_probability": 0.7}}, r"rare.level_probability = 0.7"),
    ({"rare": {"samples_per_level": 25}}, r"rare.samples_per_level = 25: must be >= 10 with samples_per_level x "),
    ({"rare": {"margin": "contact"}}, r"rare.margin = 'contact'"),
    ({"rare": {"chain": "gibbs"}}, r"rare.chain = 'gibbs'"),
    ({"rare": {"methd": "ce"}}, r"methd.*did you mean"),
    ({"uncertainty": {"stiffness": {"dist": "normal", "mode": "relative", "mean": 1.0, "std": 0.2}}},
     r"uncertainty.stiffness: draw .*outside its range.*z = \+-8 standard deviations.*truncnormal"),
    ({"uncertainty": {"friction": {"dist": "grid", "mode": "absolute", "values": [0.0, 0.1]}}},
     r"uncertainty.friction: a grid is not a distribution"),
])
def test_bad_study_settings_are_refused_before_anything_compiles(tmp_path, over, match):
    with pytest.raises(ConfigError, match=match):
        sw = sweep.resolve(STUDY, over)
        sweep.run(tmp_path / "x", sw, progress=False, figures=False)
    assert not (tmp_path / "x").exists()


def test_normals_map_to_the_sweep_distributions():
    """Phi(z) then the inverse CDF: z = 0 is each distribution's median, and the uniform's z maps
    to low + Phi(z) (high - low) (the CDF of the standard normal, closed form)."""
    from math import erf, sqrt
    sw = sweep.resolve(STUDY, {"uncertainty": {"friction": {"dist": "truncnormal", "mode": "absolute", "mean": 0.1,
                                                            "std": 0.05, "low": 0.0, "high": 0.2}}})
    layout = uncertainty.standard_layout(sw.model, sweep.drawable_settings(sw.cfg))
    assert layout == (("links", 3), ("stiffness", 1), ("friction", 1))
    z = np.array([[0.0, 1.0, -2.0, 0.5, 0.0]])
    v = rare_study.values_of(sw, z)
    phi = lambda x: 0.5 * (1 + erf(x / sqrt(2)))
    links = np.asarray(sw.cfg["scenario"]["links"])
    np.testing.assert_allclose(v["links"][0], links * (0.8 + 0.4 * np.array([phi(0.0), phi(1.0), phi(-2.0)])),
                               rtol=1e-12)
    np.testing.assert_allclose(v["friction"][0], 0.1, rtol=1e-9)  # a symmetric truncnormal's median


# The simulator case of the comparison: STUDY's with the bound at 0.1100, the ~0.4 % quantile of
# sigma_min(J_hat) over a first 1e5 plain draws (at 0.1102 it was 1.2 %): a ~1e-3 to 1e-2 event,
# within reach of 1e5 plain draws.
COMPARE = {**STUDY, "metrics": {**STUDY["metrics"], "sigma_singular": 0.1100},
           "sweep": {"draws": 100_000, "series_dt": 0.5}}


@pytest.mark.slow
def test_subset_and_ce_agree_with_plain_monte_carlo_on_the_simulator(tmp_path):
    """Plain Monte Carlo over 1e5 draws (its Wilson interval) against subset simulation and
    cross-entropy (N = 1000, their own intervals) on the same failure, `singular`: the intervals
    overlap. Its numbers are in docs/rare.md."""
    mc = sweep.run(tmp_path / "mc", sweep.resolve({k: v for k, v in COMPARE.items() if k != "rare"}),
                   progress=False, figures=False)
    f = mc["failure"]["singular"]
    assert 1e-3 <= f["probability"] <= 1e-2, f
    rare_cfg = {"margin": "singular", "samples_per_level": 1000, "level_probability": 0.1, "max_levels": 6}
    out = {}
    for method in ("subset", "ce"):
        s = sweep.run(tmp_path / method, sweep.resolve(COMPARE, {"rare": {**rare_cfg, "method": method}}),
                      progress=False, figures=False)
        r = s["rare"]
        out[method] = r
        print(f"{method}: p = {r['probability']:.4g} [{r['interval'][0]:.4g}, {r['interval'][1]:.4g}], "
              f"CoV {r['cov']:.3f}, {r['simulations']} simulations")
        assert r["converged"]
        assert r["interval"][0] <= f["ci95"][1] and f["ci95"][0] <= r["interval"][1], (method, r, f)
    print(f"mc: p = {f['probability']:.4g} [{f['ci95'][0]:.4g}, {f['ci95'][1]:.4g}] ({f['count']} of 100000)")


def test_a_study_batch_is_the_plain_sweep_program_on_the_same_draw(study):
    """The cheap sibling of the slow comparison: a study's simulation of a point z is the plain
    sweep's block program on the draw z maps to (the same numbers, the same margin)."""
    tmp, sw, summary = study
    rows = _rows(tmp / "full" / "draws.csv")
    Z = np.array([[float(rows[i][c]) for c in summary["coordinates"]] for i in range(3)])
    sw = sw._replace(settings={**sw.settings, "block": summary["run"]["block"]})  # the same lanes: the same bits
    res, values = rare_study.evaluate(sw, rare_app.block.plan(sw), Z)
    for i in range(3):
        assert float(rows[i]["margin_singular"]) == float(res["margin_singular"][i])
        assert float(rows[i]["min_sigma_jhat"]) == float(res["min_sigma_jhat"][i])
        assert float(rows[i]["links_0"]) == float(values["links"][i, 0])


def _two_cells(study, seed):
    """The study's sweep at its block, its plan, and a batch of two cells (block + 3 random points)."""
    import jax
    _, sw, summary = study
    sw = sw._replace(settings={**sw.settings, "block": summary["run"]["block"]})
    plan = rare_app.block.plan(sw)
    Z = np.random.default_rng(seed).standard_normal((plan.block + 3, len(summary["coordinates"])))
    return sw, plan, rare_study.values_of(sw, Z), np.asarray(jax.random.PRNGKey(0), np.uint32)


def test_cells_on_two_devices_give_the_one_device_bits(study):
    """block.run_values runs a batch's cells one thread per local device at once (the study's and
    falsify's batches), every thread on the first CPU device (one compile: loop.devices.run_devices);
    a draw keeps its lane, so the bits are those of one thread running every cell."""
    from jaxhybrid.loop import devices
    import jax
    if len(jax.devices()) < 2:
        pytest.skip("one local device (conftest asks for one per CPU core)")
    sw, plan, values, key = _two_cells(study, 3)
    assert devices.run_devices(jax.devices()) == [jax.devices()[0]] * len(jax.devices())
    assert list(rare_app.block.placed(plan)) == [jax.devices()[0]]  # the params placed where they run
    one = rare_app.block.run_values(plan, values, key, devices=jax.devices()[:1])
    both = rare_app.block.run_values(plan, values, key)
    assert set(one) == set(both)
    for k in one:
        np.testing.assert_array_equal(one[k], both[k], err_msg=k)


def test_a_cluster_task_of_a_level_computes_what_the_local_threads_do(study):
    """``sweep --method subset --executor ray`` sends each block cell of a level to a Ray task,
    app.cluster.values_cell_task: run in this process (the Ray worker's function, without Ray),
    it builds the sweep's plan once and returns the local threads' bits for its cell; the cells
    put together are block.run_values' (the Ray scheduling itself: the slow
    test_rare_study_on_ray_matches_the_local_one)."""
    from jaxhybrid.app import cluster, config
    sw, plan, values, key = _two_cells(study, 4)
    jobs = rare_app.block.values_cells(plan, values, key)
    assert [j.at for j in jobs] == [0, plan.block] and len(jobs[1].keys) == 3
    got = [cluster.values_cell_task(sw, config.robot_digest(sw.cfg), job, None) for job in jobs]
    local = rare_app.block.run_values(plan, values, key)
    for k in local:
        np.testing.assert_array_equal(np.concatenate([g[0][1][k] for g in got]), local[k], err_msg=k)
    assert [g[0][0] for g in got] == [0, plan.block]


@pytest.mark.slow  # ~60 s (a local Ray instance, its workers compile). The default run's sibling:
# test_a_cluster_task_of_a_level_computes_what_the_local_threads_do (the task's function, without Ray)
def test_rare_study_on_ray_matches_the_local_one(study, ray_tmpdir):
    """``sweep --method subset --executor ray``: each level's block cells are Ray tasks (a local
    instance, workers of one device); the estimator stays in this process. The study equals the
    local one: the same draws.csv byte for byte, the same estimate."""
    from jaxhybrid.app.cluster import RaySettings
    tmp, sw, summary = study
    got = sweep.run(tmp / "ray", sw, progress=False, figures=False, ray=RaySettings(retries=1))
    assert (tmp / "ray" / "draws.csv").read_bytes() == (tmp / "full" / "draws.csv").read_bytes()
    assert got["rare"] == summary["rare"] and got["run"]["executor"] == "ray"
