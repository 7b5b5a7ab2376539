"""The examples of experiments/ (issue 14) on a fresh clone: the UR5e polishing a sphere swept and
tuned on short horizons (float32, the default path), and every example config valid."""
from pathlib import Path

import numpy as np
import pytest

from jaxhybrid.app import config, sweep, tune

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
UR5E_SWEEP = str(EXPERIMENTS / "ur5e_sphere_sweep.toml")


@pytest.mark.parametrize("name", ["ur5e_sphere", "panda_table", "ur5e_realistic"])
def test_example_configs_resolve(name):
    cfg = config.resolve(str(EXPERIMENTS / f"{name}.toml"))
    assert cfg["robot"]["model"] in ("ur5e", "panda") and cfg["scenario"]["approach"] == [0.0, 0.0, -1.0]
    sw = sweep.resolve(str(EXPERIMENTS / f"{name}_sweep.toml"))
    for sec in ("robot", "surface", "task", "scenario"):  # the sweep file repeats the case
        assert sw.cfg[sec] == cfg[sec]


def test_the_realistic_cascade_example_has_joint_friction():
    from jaxhybrid.loop import scenario
    cfg = config.resolve(str(EXPERIMENTS / "ur5e_realistic_cascade.toml"))
    lc = scenario.make_config(cfg)
    assert cfg["plant"]["kind"] == "chain" and lc.realistic and lc.joint_friction
    assert cfg["scenario"]["joint_friction"] == [2.0, 2.0, 1.5, 0.5, 0.5, 0.5]


@pytest.mark.slow  # the UR5e sweep program: ~45 s; the cheap sibling is test_config's validation of every
# example and test_robots' UR5e closed loop
def test_ur5e_sphere_sweep_reaches_contact_on_every_draw(tmp_path):
    """6 s (contact at ~4 s), 4 draws of the example's uncertainty."""
    sw = sweep.resolve(UR5E_SWEEP, {"integrator": {"duration": 6.0}, "metrics": {"steady_start": 5.0},
                                    "sweep": {"draws": 4, "chunk": 4}})
    summary = sweep.run(tmp_path / "s", sw, progress=False, figures=False)
    rows = (tmp_path / "s" / "draws.csv").read_text().splitlines()
    assert len(rows) == 5
    assert summary["status_counts"]["ok"] == 4, summary["status_counts"]
    assert 'model = "ur5e"' in (tmp_path / "s" / "config.toml").read_text()  # the snapshot


@pytest.mark.slow  # 70-110 s on 2 cores: kept out of CI's 20-min run (the paper arm's case of it runs there)
def test_ur5e_sphere_tune_lowers_the_cost(tmp_path):
    """Three Adam steps on the example, contact within a 0.4-s horizon (gap 0.3 mm), float32:
    the tuned gains are a valid config and the training loss does not rise (the first run of the
    cost on a sphere: an exact zero xi during the symmetric approach gave a NaN gradient before
    metrics.norm)."""
    tn = tune.resolve(UR5E_SWEEP, {"integrator": {"duration": 0.4}, "metrics": {"cost_start": 0.1},
                                   "scenario": {"gap": 0.0003, "nominal_gap": 0.0003},
                                   "tune": {"iterations": 3, "batch": 2, "heldout_draws": 0, "learning_rate": 0.1}})
    tune.run(tmp_path / "t", tn, progress=False, evaluate=False, figures=False)
    gains = config.load_gains(tmp_path / "t" / "gains.toml")
    config.resolve(str(EXPERIMENTS / "ur5e_sphere.toml"), gains)
    assert len(gains["gains"]["Gamma_p"]) == 6  # one rate per UR5e kinematic parameter
    hist = (tmp_path / "t" / "history.csv").read_text().splitlines()
    head = hist[0].split(",")
    loss = [float(r.split(",")[head.index("loss")]) for r in hist[1:]]
    assert np.all(np.isfinite(loss)) and loss[-1] <= loss[0]


def test_draws_of_more_than_six_components_extend_the_first_six():
    """The Panda's 7 joint angles are drawn (over the sweep of panda_table_sweep.toml, whose links
    are 6 since link1.z lies before joint 1); each component's uniform depends on (seed, draw,
    setting, component) only, so the first six are those of a 6-vector setting."""
    from jaxhybrid.sweep.uncertainty import uniforms
    idx = np.arange(5)
    u7, u6 = uniforms(3, idx, 0, 7), uniforms(3, idx, 0, 6)
    assert u7.shape == (5, 7)
    np.testing.assert_array_equal(u7[:, :6], u6)
    sw = sweep.resolve(str(EXPERIMENTS / "panda_table_sweep.toml"), {"sweep": {"draws": 8}, "uncertainty": {
        "theta0": {"dist": "uniform", "mode": "relative", "low": 0.99, "high": 1.01}}})
    sweep.check(sw, range(8))  # every draw in range, the 7-vector included
    assert np.shape(sw.cfg["scenario"]["theta0"]) == (7,) and "theta0" in sw.model.names


def test_ur5e_cascade_example_is_the_kinematic_case_through_the_cascade():
    case, casc = (config.resolve(str(EXPERIMENTS / f"{n}.toml")) for n in ("ur5e_sphere", "ur5e_sphere_cascade"))
    assert casc["plant"]["kind"] == "chain"
    for sec in ("robot", "surface", "task"):
        assert casc[sec] == case[sec]
    assert {k for k in case["scenario"] if case["scenario"][k] != casc["scenario"][k]} == {"masses_hat_scale"} or \
        case["scenario"]["masses_hat_scale"] == casc["scenario"]["masses_hat_scale"]


@pytest.mark.slow  # 70-110 s on 2 cores: kept out of CI's 20-min run (the paper arm's case of it runs there)
def test_ur5e_sphere_cascade_sweep_draws_masses(tmp_path):
    """The cascade on the UR5e's chain plant, swept over its kinematic parameters and link masses
    (+-20 %), 6 s (contact at ~4 s), float32: every draw ok, and the masses column differs between
    draws."""
    sw = sweep.resolve(UR5E_SWEEP, {"plant": {"kind": "chain"}, "integrator": {"duration": 6.0},
                                    "metrics": {"steady_start": 5.0},
                                    "uncertainty": {"masses": {"dist": "uniform", "mode": "relative", "low": 0.8,
                                                               "high": 1.2}},
                                    "sweep": {"draws": 3, "chunk": 3}})
    summary = sweep.run(tmp_path / "s", sw, progress=False, figures=False)
    assert summary["status_counts"]["ok"] == 3, summary["status_counts"]
    head, *rows = [r.split(",") for r in (tmp_path / "s" / "draws.csv").read_text().splitlines()]
    col = [i for i, h in enumerate(head) if h.startswith("masses")]
    assert col and len({r[col[0]] for r in rows}) == 3
