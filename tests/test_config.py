"""Every validation error fires, names the field and the allowed range, before compiling."""
import re

import pytest

from jaxhybrid.app import config
from jaxhybrid.errors import ConfigError


@pytest.mark.parametrize("override, field, allowed", [
    ({"gains": {"K_p": -1.0}}, "gains.K_p", "(0.0"),
    ({"gains": {"K_p": 0.0}}, "gains.K_p", "(0.0"),
    ({"gains": {"K_o": [1.0, 2.0]}}, "gains.K_o", "scalar or 3-vector"),
    ({"gains": {"Lambda": 0.0}}, "gains.Lambda", "(0.0"),
    ({"gains": {"gamma_f": -1e-3}}, "gains.gamma_f", "[0.0"),
    ({"gains": {"Gamma_p": [[1, 2, 0], [0, 1, 0], [0, 0, 1]]}}, "gains.Gamma_p", "symmetric"),
    ({"gains": {"Gamma_p": [[1, 0, 0], [0, -1, 0], [0, 0, 1]]}}, "gains.Gamma_p", "positive semi-definite"),
    ({"gains": {"Gamma_p": -1.0}}, "gains.Gamma_p", "positive semi-definite"),
    ({"controller": {"tau_v": 1e-4}}, "integrator.dt", "tau_v"),
    ({"controller": {"contact_threshold": 10.0}}, "controller.contact_threshold", "scenario.f_d"),
    ({"integrator": {"record_every": 7}}, "integrator.record_every", "divide"),
    ({"integrator": {"duration": 1.0005}}, "integrator.duration", "whole number"),
    ({"scenario": {"axis_tilt_deg": [0.0, 75.0]}}, "scenario.axis_tilt_deg", "[-60.0, 60.0]"),
    ({"gains": {"Gamma_p": [[1, 2, 0], [2, 1, 0], [0, 0, 1]]}}, "gains.Gamma_p", "positive semi-definite"),
    ({"gains": {"K_p": "fast"}}, "gains.K_p", "not a number"),
    ({"integrator": {"dt": 0.0}}, "integrator.dt", "(0.0"),
    ({"integrator": {"dt": -1e-3}}, "integrator.dt", "(0.0"),
    ({"integrator": {"dt": 40.0}}, "integrator.dt", "integrator.duration"),
    ({"integrator": {"method": "rk45"}}, "integrator.method", "'rk4'"),
    ({"integrator": {"dtype": "float16"}}, "integrator.dtype", "'float32'"),
    ({"integrator": {"record_every": 0}}, "integrator.record_every", "[1"),
    ({"integrator": {"record_every": 2.5}}, "integrator.record_every", "integer"),
    ({"controller": {"hybrid_law": "clasical"}}, "controller.hybrid_law", "did you mean 'classical'"),
    ({"controller": {"estimator": "vision"}}, "controller.estimator", "'nominal'"),
    ({"controller": {"k_hat_min": 5e4}}, "controller.k_hat_min", "controller.k_hat_max"),
    ({"controller": {"contact_threshold": 0.05}, "scenario": {"force_noise_std": 0.1}},
     "controller.contact_threshold", "force_noise_std"),
    ({"scenario": {"links": [0.3, 0.2]}}, "scenario.links", "3-vector"),
    ({"scenario": {"links": [0.3, -2.5, 0.1]}}, "scenario.links", "[-2.0, 2.0]"),
    ({"scenario": {"theta0": [0.0] * 5}}, "scenario.theta0", "6-vector"),
    ({"scenario": {"stiffness_hat_scale": 10.0}}, "scenario.stiffness_hat_scale", "k_hat_min"),
    ({"scenario": {"friction": float("nan")}}, "scenario.friction", "not finite"),
    ({"metrics": {"steady_start": 31.0}}, "metrics.steady_start", "integrator.duration"),
])
def test_bad_value_names_field_value_and_range(override, field, allowed):
    with pytest.raises(ConfigError, match=f"^{re.escape(field)}.*{re.escape(allowed)}") as e:
        config.resolve(override)
    msg = str(e.value)
    assert msg.startswith(field), msg
    assert allowed in msg, msg


@pytest.mark.parametrize("override, text", [
    ({"gain": {"K_p": 1.0}}, "did you mean [gains]"),
    ({"gains": {"Kp": 1.0}}, "did you mean gains.K_p"),
    ({"controller": {"estimator_kind": "force"}}, "unknown setting controller.estimator_kind"),
])
def test_unknown_names_are_errors_with_suggestions(override, text):
    with pytest.raises(ConfigError, match=text.replace("[", r"\[").replace("]", r"\]")):
        config.resolve(override)


def test_toml_round_trip_and_file_errors(tmp_path):
    cfg = config.resolve({"scenario": {"radius": 0.3}, "controller": {"estimator": "force"}})
    p = tmp_path / "c.toml"
    p.write_text(config.to_toml(cfg))
    assert config.resolve(p) == cfg
    bad = tmp_path / "bad.toml"
    bad.write_text("[gains]\nK_p = -3\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: gains\.K_p = -3: out of range; allowed"):
        config.resolve(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("[gains\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.resolve(broken)
    with pytest.raises(ConfigError, match="not found"):
        config.resolve(tmp_path / "missing.toml")


def test_the_snapshot_round_trips_through_tomllib():
    """resolve -> to_toml (tomli-w) -> tomllib -> resolve gives the same config, floats exact;
    numpy scalars and arrays, tuples and None (left out) are written as plain TOML."""
    import tomllib

    import numpy as np
    for over in (None, {"scenario": {"radius": 0.1 + 0.2, "links": [1 / 3, 0.2286, 1e-3]},
                        "gains": {"Gamma_p": [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1 / 7]]},
                        "task": {"path": "waypoints", "points": [[0.01, 0.0], [0.01, 0.02]]}}):
        cfg = config.resolve(over)
        back = tomllib.loads(config.to_toml(cfg))
        assert config.resolve(back) == cfg
        assert back["scenario"]["radius"] == cfg["scenario"]["radius"]  # repr: the same float
        if over is None:
            assert cfg["task"]["points"] is None and "points" not in back["task"]  # None: left out
    doc = {"gains": {"K_p": np.float64(0.1), "n": np.int64(3), "on": np.bool_(True),
                     "L": np.array([1.5, 2.0], np.float32),
                     "M": np.eye(2), "t": (1, 2.5), "gone": None, "x": 2.0 ** -1074},
           "uncertainty": {"estimates": "nominal", "links": {"dist": "uniform", "low": np.float64(0.8)}}}
    assert tomllib.loads(config.to_toml(doc)) == {
        "gains": {"K_p": 0.1, "n": 3, "on": True, "L": [1.5, 2.0], "M": [[1.0, 0.0], [0.0, 1.0]], "t": [1, 2.5],
                  "x": 5e-324},
        "uncertainty": {"estimates": "nominal", "links": {"dist": "uniform", "low": 0.8}}}
    assert "[uncertainty.links]" in config.to_toml(doc)  # a nested table: its own [a.b] header


def test_sweep_and_tune_snapshots_resolve_to_the_same_run(tmp_path):
    """config.toml of a sweep and of a tuning run (tables [sweep], [uncertainty.NAME], [tune],
    [tune.cost]) reloads to the same fingerprint (nothing compiled)."""
    import tomllib

    from pathlib import Path

    from jaxhybrid.app import sweep, tune
    experiments = Path(__file__).resolve().parents[1] / "experiments"
    sw = sweep.resolve(experiments / "ur5e_sphere_sweep.toml")
    assert sweep.fingerprint(sweep.resolve(tomllib.loads(sweep.snapshot(sw)))) == sweep.fingerprint(sw)
    tn = tune.resolve(experiments / "tune_paper.toml")
    p = tmp_path / "config.toml"
    p.write_text(tune.snapshot(tn))
    again = tune.resolve(p)
    assert tune.fingerprint(again) == tune.fingerprint(tn) and again.settings == tn.settings
    assert tomllib.loads(p.read_text())["tune"]["cost"] == tn.weights


def test_defaults_are_the_paper_case():
    cfg = config.resolve()
    paper = {"K_p": 20.0, "K_o": 10.0, "K_f": 0.04, "Gamma_p": 20.0, "gamma_f": 2e-3, "Lambda": 2.0}
    assert {k: cfg["gains"][k] for k in paper} == paper
    assert cfg["scenario"]["stiffness"] == 1e4 and cfg["scenario"]["links_hat_scale"] == 0.8
    assert cfg["integrator"]["dt"] == 1e-3 and cfg["integrator"]["duration"] == 30.0
    assert cfg["metrics"]["steady_start"] == 15.0
    assert cfg["plant"]["kind"] == "kinematic" and cfg["integrator"]["method"] == "rk4"


def test_dynamic_plant_settings():
    cfg = config.resolve({"plant": {"kind": "chain"}})
    assert cfg["plant"]["integrator"] == "euler"
    with pytest.raises(ConfigError, match=r"plant.integrator = 'implicit': unknown option"):
        config.resolve({"plant": {"kind": "mjx", "integrator": "implicit"}})
    with pytest.raises(ConfigError, match=r"plant.kind = 'chian': unknown option \(did you mean 'chain'\?\)"):
        config.resolve({"plant": {"kind": "chian"}})
    with pytest.raises(ConfigError, match=r"controller.normal_filter = 'first_order' with controller.estimator = "
                                          r"'force' and plant.kind = 'chain'.*allowed: normal_filter = 'second_order'"):
        config.resolve({"plant": {"kind": "chain"},
                        "controller": {"estimator": "force", "normal_filter": "first_order"}})
    config.resolve({"plant": {"kind": "chain"}, "controller": {"estimator": "force"}})  # the second-order filter
    # A scalar K_d = 20 puts the light wrist past the sampled loop's stability (measured: NaN in 0.5 s).
    with pytest.raises(ConfigError, match=r"gains.K_d = 20.0.*joint 4 .*> 1 .*allowed: K_d_i <="):
        config.resolve({"plant": {"kind": "chain"}, "gains": {"K_d": 20.0}})
    config.resolve({"plant": {"kind": "chain"}, "gains": {"K_d": 20.0}, "integrator": {"dt": 2e-4}})
    config.resolve({"gains": {"K_d": 20.0}})  # the kinematic scheme has no Slotine–Li loop
    # tau_u only matters for the filtered reference acceleration
    config.resolve({"plant": {"kind": "chain"}, "controller": {"tau_u": 1e-3}})
    with pytest.raises(ConfigError, match=r"integrator.dt = 0.001.*controller.tau_u"):
        config.resolve({"plant": {"kind": "chain"}, "controller": {"tau_u": 1e-3, "reference_accel": "filtered"}})
    with pytest.raises(ConfigError, match=r"gains.K_d = .*wrong shape"):
        config.resolve({"gains": {"K_d": [1.0, 2.0]}})
    with pytest.raises(ConfigError, match=r"gains.Gamma_s = .*positive semi-definite"):
        config.resolve({"gains": {"Gamma_s": [[1.0, 2.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}})
    with pytest.raises(ConfigError, match=r"scenario.masses = .*out of range"):
        config.resolve({"scenario": {"masses": [1.0, 1.0, 1.0, 1.0, 1.0, -1.0]}})


def test_non_diagonal_spd_adaptation_gain_is_accepted():
    cfg = config.resolve({"gains": {"Gamma_p": [[2.0, -1.0, 0.0], [-1.0, 2.0, 0.0], [0.0, 0.0, 1.0]]}})
    assert cfg["gains"]["Gamma_p"][0][1] == -1.0


def test_every_experiment_config_validates():
    from pathlib import Path
    files = sorted((Path(__file__).parent.parent / "experiments").glob("*.toml"))
    assert len(files) >= 4
    from jaxhybrid.app import sweep, tune
    import tomllib
    for f in files:  # read as `jaxhybrid config --config` reads them: by the tables they hold
        doc = tomllib.loads(f.read_text())
        if "tune" in doc:
            tune.resolve(f)
        elif {"sweep", "uncertainty", "rare", "falsify"} & set(doc):
            sweep.resolve(f)
        else:
            config.resolve(f)
