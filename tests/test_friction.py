"""The force-based normal estimator (SPEC §4.5 (a)) under friction (issue 13, §5;
docs/design.md, "The force-based estimator under friction").

The paper case with controller.estimator = "force", over 20 s (contact at ~4.4 s, the steady
window from 10 s holds the turning points at 12.5 s and 17.5 s, where the first-order filter
whirls), friction 0, 0.1, 0.2, 0.3 in one vmapped batch per law (friction is a drawn number,
not a static setting, so each law compiles once).

Stated bounds (requirements, not measurements): friction up to 0.3 may cost at most 50 % in
peak |xi| and peak |f_n - f_d| over the frictionless run of the same law; the orientation law
(30)-(32) is never more than 10 % worse than the classical law (19)-(20) at the same friction;
and the estimated normal stays within 3 deg of the true one in the steady state (the paper's
orientation error ~2e-2 is 1.1 deg; 3 deg is what the frictionless second-order filter's lag
allows with margin, and 9 deg is what the whirl produced).
"""
from __future__ import annotations

import functools
import json

import jax
import numpy as np
import pytest

from jaxhybrid.app import config
from jaxhybrid.loop import metrics, scenario
from jaxhybrid.loop import rollout as runner

FRICTIONS = (0.0, 0.1, 0.2, 0.3)
CASE = {"integrator": {"duration": 20.0}, "metrics": {"steady_start": 10.0}, "controller": {"estimator": "force"}}
FACTOR, MARGIN, MAX_ANGLE_DEG = 1.5, 0.10, 3.0


@functools.lru_cache(maxsize=None)
def _batch(key: str):
    """Peak |xi|, peak |f_n - f_d| and the largest steady-state normal-estimate angle [deg],
    per friction, for one law and filter."""
    over = json.loads(key)
    cfgs = [config.resolve(CASE, over, {"scenario": {"friction": mu}}) for mu in FRICTIONS]
    built = [scenario.build(c) for c in cfgs]
    lc, params = built[0][0], built[0][1]
    draws = jax.tree_util.tree_map(lambda *x: np.stack(x), *[b[2] for b in built])
    summ, rec = runner.simulate_batch(lc, params, draws)
    summ, rec = jax.tree_util.tree_map(np.asarray, (summ, rec))
    cos = np.clip(np.sum(rec.n_hat * rec.n_true, -1), -1.0, 1.0)
    steady = rec.t[0] >= cfgs[0]["metrics"]["steady_start"]
    angle = np.degrees(np.arccos(cos))[:, steady].max(axis=1)
    assert np.all(summ.flags == 0), [metrics.status_name(f) for f in summ.flags]
    return summ.peak_xi_m, summ.peak_force_err_N, angle


def _law(law, normal_filter="second_order"):
    return _batch(json.dumps({"controller": {"hybrid_law": law, "normal_filter": normal_filter}}, sort_keys=True))


@pytest.mark.parametrize("law", ["orientation", pytest.param("classical", marks=pytest.mark.slow)])
def test_friction_costs_at_most_the_stated_factor(law):  # the classical law's program: -m slow (CI time)
    xi, df, angle = _law(law)
    assert np.all(xi[1:] <= FACTOR * xi[0]), (law, xi)
    assert np.all(df[1:] <= FACTOR * df[0]), (law, df)
    assert np.all(angle <= MAX_ANGLE_DEG), (law, angle)


def test_the_orientation_law_is_never_worse_than_the_classical_by_more_than_the_margin():
    xi_o, df_o, _ = _law("orientation")
    xi_c, df_c, _ = _law("classical")
    assert np.all(xi_o <= (1 + MARGIN) * xi_c), (xi_o, xi_c)
    assert np.all(df_o <= (1 + MARGIN) * df_c), (df_o, df_c)


@pytest.mark.slow  # ~85 s (a third 20-s program): the diagnosis behind the default second-order filter. The default
# run keeps the second-order filter's own bounds (the tests above) on the same case
def test_the_first_order_filter_whirls_under_friction():
    """The diagnosis: SPEC's first-order filter, whose derivative feeds omega_s, is fine without
    friction and rings at friction 0.3 (peak |xi| several times the frictionless one, the normal
    estimate far off), on the same case; the second-order filter's frictionless run is within
    the stated factor of it (what its longer lag costs)."""
    xi, df, angle = _law("orientation", "first_order")
    assert xi[-1] > 3 * xi[0] and angle[-1] > 3 * MAX_ANGLE_DEG / 2, (xi, angle)
    xi2, df2, _ = _law("orientation")
    assert xi2[0] <= FACTOR * xi[0] and df2[0] <= FACTOR * df[0]


@pytest.mark.slow  # the cascade's program with the force estimator: ~1 min more
def test_the_cascade_runs_with_the_force_estimator():
    """With the second-order filter the §5 cascade (chain plant) works with estimator (a),
    which the first-order filter made diverge: finite, in contact, non-singular, and peak |xi|
    within the paper's reported ~2.5 mm (SPEC §6), without friction and at friction 0.3."""
    cfgs = [config.resolve(CASE, {"plant": {"kind": "chain"}, "scenario": {"friction": mu}}) for mu in (0.0, 0.3)]
    built = [scenario.build(c) for c in cfgs]
    draws = jax.tree_util.tree_map(lambda *x: np.stack(x), *[b[2] for b in built])
    summ, _ = runner.simulate_batch(built[0][0], built[0][1], draws)
    summ = jax.tree_util.tree_map(np.asarray, summ)
    assert np.all(summ.flags == 0), [metrics.status_name(f) for f in summ.flags]
    assert np.all(summ.peak_xi_m <= 2.5e-3), summ.peak_xi_m


def test_the_cascade_with_the_force_estimator_on_a_short_horizon():
    """The cheap sibling of test_the_cascade_runs_with_the_force_estimator (-m slow, 20 s): the
    §5 cascade (chain plant) with estimator (a) and the second-order filter, without friction and
    at friction 0.3 in one batch, over 6 s (contact at ~5.1 s) with the window [5.5, 6] s: in
    contact, finite, non-singular, peak |xi| within the paper's ~2.5 mm, and the estimated normal
    within MAX_ANGLE_DEG of the true one (the surface's, not the controller's) in the window."""
    cfgs = [config.resolve(CASE, {"integrator": {"duration": 6.0}, "metrics": {"steady_start": 5.5},
                                  "plant": {"kind": "chain"}, "scenario": {"friction": mu}}) for mu in (0.0, 0.3)]
    built = [scenario.build(c) for c in cfgs]
    draws = jax.tree_util.tree_map(lambda *x: np.stack(x), *[b[2] for b in built])
    summ, rec = jax.tree_util.tree_map(np.asarray, runner.simulate_batch(built[0][0], built[0][1], draws))
    assert np.all(summ.flags == 0), [metrics.status_name(f) for f in summ.flags]
    assert np.all(summ.peak_xi_m <= 2.5e-3), summ.peak_xi_m
    steady = rec.t[0] >= 5.5
    cos = np.clip(np.sum(rec.n_hat * rec.n_true, -1), -1.0, 1.0)[:, steady]
    angle = np.degrees(np.arccos(cos)).max(axis=1)
    assert np.all(angle <= MAX_ANGLE_DEG), angle
    assert np.all(rec.in_contact[:, steady])
