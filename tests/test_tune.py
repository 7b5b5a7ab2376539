"""Gain tuning (issue 5): the gradient through the rollout against central differences, the
batch gradient against per-draw gradients, checkpointed against plain reverse mode, positive
gains after any step, resume on the same trajectory, and the CLI's gains.toml.

Every test shares one tiny float64 scenario (0.3 s, contact at ~0.08 s), so the suite compiles
the per-draw gradient program once."""
from __future__ import annotations

import csv
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from conftest import one_draw_loss, tuner_batch, tuner_gradient, tuner_value
from hypothesis import strategies as hs

from jaxhybrid.app import cli, config, tune
from jaxhybrid.app.tables import cell
from jaxhybrid.loop import devices, rollout
from jaxhybrid.sweep import block, statistics
from jaxhybrid.tune import cmaes, gain_space, objective, optimizer
from jaxhybrid.errors import ConfigError

# The paper's step start (task.start = "step"): the Lissajous' 0.1-m offset excites the tangential
# gains within the 0.3-s horizon (the smooth start's blend would barely have begun).
TINY = {"integrator": {"duration": 0.3, "dtype": "float64"}, "scenario": {"gap": 0.0003}, "task": {"start": "step"},
        "tune": {"iterations": 4, "batch": 2, "heldout_draws": 0, "checkpoint_every": 2, "learning_rate": 0.2}}
EXPERIMENT_TOML = """
[integrator]
duration = 0.3
dtype = "float64"
[scenario]
gap = 0.0003
[task]
start = "step"
"""
TINY_TOML = EXPERIMENT_TOML + """
[tune]
iterations = 4
batch = 2
heldout_draws = 0
checkpoint_every = 2
learning_rate = 0.2
"""


@pytest.fixture(scope="module")
def tiny():
    jax.config.update("jax_enable_x64", True)
    tn = tune.resolve(TINY)
    return tn, tune.setup_of(tn)


def _per_draw(tn, st, theta, segment=None, adjoint=None):
    """(J, G): per-draw costs and their flat gradients (a row per draw, the gains' columns in
    ``tn.space.names`` order) from the tuner's batch program (conftest.tuner_gradient)."""
    J, g = tuner_gradient(tn, st, theta, segment, adjoint)
    return J, np.concatenate([np.asarray(g[k]).reshape(len(J), -1) for k in tn.space.names], axis=1)


def test_gradient_matches_central_differences(tiny):
    tn, st = tiny
    p = st.plan
    # At theta = 0 draw 1's contact switch sits within 1e-5 of a step boundary under Lambda
    # (measured): the point is moved off it, 5 % up on every gain.
    theta = {k: v + 0.05 for k, v in gain_space.initial(tn.space, p.dtype).items()}
    J, G = _per_draw(tn, st, theta)
    assert np.all(np.isfinite(G)) and np.all(J > 0)
    value = tuner_value(tn, st)
    # h = 1e-5 in log-gain. Truncation is ~1e-10 relative; J's round-off (~1e-12 absolute,
    # measured) makes the differences good to ~1e-7 absolute. The contact switch is an event: the
    # gradient is the pathwise one with the switch step held (docs/tuning.md), and differences
    # across a moved switch would not agree with it; small h keeps the switch where it is.
    h = 1e-5
    labels = tn.space.labels()
    col = 0
    for k in tn.space.names:
        for i in range(int(np.prod(tn.space.shape(k)))):
            def shifted(d):
                th = dict(theta)
                th[k] = theta[k].reshape(-1).at[i].add(d).reshape(tn.space.shape(k))
                return th
            fd = (value(shifted(h)) - value(shifted(-h))) / (2 * h)
            # Relative error <= 1e-3; an entry whose derivative is at round-off level (K_p along
            # the normal, which the hybrid law projects out, or K_o about an axis with no attitude
            # error) is held to the differences' round-off instead.
            tol = 1e-3 * np.abs(fd) + 1e-7 * J
            assert np.all(np.abs(G[:, col] - fd) <= tol), (labels[col], G[:, col], fd)
            col += 1
    # The tuned force and adaptation gains do act on this horizon (the test is not vacuous).
    for name in ("Lambda", "gamma_f", "Gamma_p_2", "K_p_2", "K_o_1"):
        assert np.all(np.abs(G[:, labels.index(name)]) > 1e-6 * J), name


@pytest.mark.slow  # two more gradient programs: ~2 min of compile
def test_checkpointed_gradient_equals_plain(tiny):
    """Checkpoints of every period (segment 1) and of segments of 4 periods (30 periods: 7
    segments and a remainder of 2, recomputed in the backward pass) give the plain gradient."""
    tn, st = tiny
    theta = {k: v + 0.1 for k, v in gain_space.initial(tn.space, st.plan.dtype).items()}
    J0, G0 = _per_draw(tn, st, theta, segment=0)
    assert st.plan.config.n_records % 4 == 2
    for seg in (1, 4):
        J, G = _per_draw(tn, st, theta, segment=seg)
        np.testing.assert_allclose(J, J0, rtol=1e-12)
        np.testing.assert_allclose(G, G0, rtol=1e-9, atol=1e-12 * np.abs(G0).max())


def test_perturbed_state_of_the_tuned_gains(tiny):
    """The rollout's reverse mode carries cotangents only for the loop state that the tuned gains
    reach (rollout.perturbed_state): the joint angles, the controller's ODE state and the cost,
    not the measured p(0), the nominal surface or the step counter."""
    tn, st = tiny
    p = st.plan
    nums, keys = tuner_batch(st)
    draw = block.make_draw(p.config, p.basis, jax.tree_util.tree_map(lambda x: x[0], nums), keys[0])
    state = rollout.select(p.config).init(p.config, p.params, draw)
    gains = [jax.tree_util.keystr(k).startswith(".gains") for k, _ in jax.tree_util.tree_flatten_with_path(p.params)[0]]
    paths = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_flatten_with_path(state)[0]]
    reached = rollout.perturbed_state(p.config, p.params, draw, state, gains, [False] * len(paths))
    reached = {k for k, r in zip(paths, reached) if r}
    assert {".plant.theta", ".ctrl.ode.a_hat", ".ctrl.ode.phi_hat", ".acc.cost.xi2", ".acc.cost.force_err2"} <= reached
    assert not reached & {".ctrl.p0", ".ctrl.R0", ".ctrl.surface.radius", ".ctrl.surface.center", ".k"}
    assert rollout.perturbed_state(p.config, p.params, draw, state, [False] * len(gains), [False] * len(paths)) \
        == [False] * len(paths)


@pytest.mark.slow  # two more gradient programs: ~2 min of compile
def test_rk4_step_adjoint_equals_jax_reverse_mode(tiny):
    """The step's own reverse mode (loop.kinematic._step_adjoint: the discrete RK4 adjoint) against
    JAX's through the rolled stages, with and without checkpoints: the same derivative, summed
    in another order (round-off only, float64)."""
    tn, st = tiny
    theta = {k: v + 0.1 for k, v in gain_space.initial(tn.space, st.plan.dtype).items()}
    J_ref, G_ref = _per_draw(tn, st, theta, segment=1, adjoint="autodiff")
    for seg in (0, 1):
        J, G = _per_draw(tn, st, theta, segment=seg)
        np.testing.assert_allclose(J, J_ref, rtol=1e-12)
        np.testing.assert_allclose(G, G_ref, rtol=1e-9, atol=1e-12 * np.abs(G_ref).max())


def test_gradient_memory_picks_the_checkpointing(tiny):
    """Without checkpoints the backward pass keeps, per step, at least the four RK4 slopes of
    (theta, controller ODE) and at most those and the step's whole input state (plus each
    period's probe); the tuner drops the checkpoints exactly when the call's draws fit in
    gradient_memory_gb."""
    tn, st = tiny
    p = st.plan
    nums, keys = tuner_batch(st)
    one = jax.tree_util.tree_map(lambda x: x[0], nums)
    draw = block.make_draw(p.config, p.basis, one, keys[0])
    state = jax.eval_shape(lambda: rollout.select(p.config).init(p.config, p.params, draw))
    nbytes = lambda tree: sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree))
    slopes = 4 * nbytes((state.plant.theta, state.ctrl.ode))
    probe = jax.eval_shape(lambda s: jax.vjp(lambda s: rollout.observed(p.config, p.params, draw, s, "probe")[0],
                                             s)[1], state)
    n = p.config.n_steps
    kept = optimizer.kept_bytes(st)
    assert n * slopes <= kept <= n * (slopes + nbytes(state)) + p.config.n_records * nbytes(probe)
    budget = st.settings["gradient_memory_gb"] * 2 ** 30
    fits = int(budget // kept)
    assert optimizer.gradient_segment(st, fits) == 0
    assert optimizer.gradient_segment(st, fits + 1) == st.settings["segment_records"]
    none = st._replace(settings={**st.settings, "gradient_memory_gb": 0.0})
    assert optimizer.gradient_segment(none, 1) == st.settings["segment_records"]


@pytest.mark.slow
def test_nested_segment_checkpointing_equals_plain(tiny):
    tn, st = tiny
    theta = gain_space.initial(tn.space, st.plan.dtype)
    _, G1 = _per_draw(tn, st, theta, segment=1)
    _, G7 = _per_draw(tn, st, theta, segment=7)  # 30 records: 4 segments of 7 and a rest of 2
    np.testing.assert_allclose(G7, G1, rtol=1e-9, atol=1e-12 * np.abs(G1).max())


@pytest.mark.parametrize("segment", [1, 4, 7, 30, 31])
def test_segment_schedules_give_the_plain_gradient(x64, segment):
    """The default-run sibling of the two slow segment tests above: the segment schedules that
    ``segment`` > 1 adds to the tuner's gradient (rollout.checkpointed_segments for JAX's reverse
    mode, rollout.segments_forward/backward for the loop's own adjoint), on a toy period map
    (30 periods: segments of 4 and 7 leave remainders of 2; 30 and 31, one segment or none),
    against JAX's reverse mode through the plain scan. The rest of those programs, the periods'
    residuals and reverse, is the segment-0 program of the tests above."""
    n = 30
    a = jnp.array([0.9, -0.3, 0.2])

    def period(x, p):
        return jnp.tanh(p[0] * x + p[1] * jnp.roll(x, 1)) + p[2] * jnp.sin(x)
    periods = lambda p: lambda x, m: jax.lax.scan(lambda x, _: (period(x, p), None), x, None, length=m)[0]
    loss = lambda x: jnp.sum(x ** 2)
    x0 = jnp.linspace(-0.5, 0.7, 5)
    plain = jax.grad(lambda p, x: loss(periods(p)(x, n)), argnums=(0, 1))(a, x0)
    # JAX's reverse mode through checkpointed segments
    got = jax.grad(lambda p, x: loss(rollout.checkpointed_segments(periods(p), x, n, segment)), argnums=(0, 1))(a, x0)
    # the written-out reverse mode: residuals are the periods' inputs, reverse their VJPs
    def residuals(x, m):
        return jax.lax.scan(lambda x, _: (period(x, a), x), x, None, length=m)

    def reverse(carry, xs):
        def one(c, x):
            ct_x, p_bar = c
            dp, dx = jax.vjp(period, x, a)[1](ct_x)
            return (dp, p_bar + dx), None
        return jax.lax.scan(one, carry, xs, reverse=True)[0]
    x_n, saved = rollout.segments_forward(periods(a), x0, n, segment)
    np.testing.assert_array_equal(x_n, periods(a)(x0, n))
    ct_x, p_bar = rollout.segments_backward(residuals, reverse, (jax.grad(loss)(x_n), jnp.zeros(3)), saved, n, segment)
    for g in (got, (p_bar, ct_x)):
        # the same products of the same Jacobians, in the same order: round-off of float64
        np.testing.assert_allclose(g[0], plain[0], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(g[1], plain[1], rtol=1e-12, atol=1e-14)


@pytest.mark.slow  # a third gradient program: ~1 min of compile
def test_batch_gradient_is_the_mean_of_per_draw_gradients(tiny):
    tn, st = tiny
    p = st.plan
    theta = gain_space.initial(tn.space, p.dtype)
    J, G = _per_draw(tn, st, theta)
    bg = objective.combine(J, np.zeros(len(J), np.int32), G, "mean", 0.9)
    nums, keys = tuner_batch(st)

    def mean_loss(th):
        J, _ = objective._batch_value(p.config, 1, tn.space, st.weights, th, p.params, p.basis, nums, keys)
        return jnp.mean(J)
    direct = jax.jit(jax.grad(mean_loss))(theta)
    flat = np.concatenate([np.ravel(direct[k]) for k in tn.space.names])
    np.testing.assert_allclose(bg.grad, flat, rtol=1e-10, atol=1e-14 * np.abs(flat).max())
    np.testing.assert_allclose(bg.grad, G.mean(axis=0), rtol=1e-12)
    assert bg.loss == pytest.approx(J.mean(), rel=1e-12)


def test_cvar_aggregate_and_its_weights():
    rng = np.random.default_rng(0)
    J = rng.exponential(size=100)
    assert objective.aggregate(J, "cvar", 0.9) == pytest.approx(np.sort(J)[-10:].mean())
    J20 = rng.normal(size=20)
    top = np.sort(J20)[::-1]
    assert objective.aggregate(J20, "cvar", 0.875) == pytest.approx((top[0] + top[1] + 0.5 * top[2]) / 2.5)
    assert objective.aggregate(J20[:8], "cvar", 0.95) == pytest.approx(J20[:8].max())  # never under one draw
    # The weights are the aggregate's derivative (piecewise linear: central differences are exact).
    w = objective.aggregate_weights(J20, "cvar", 0.875)
    for i in range(20):
        e = np.zeros(20)
        e[i] = 1e-7
        fd = (objective.aggregate(J20 + e, "cvar", 0.875) - objective.aggregate(J20 - e, "cvar", 0.875)) / 2e-7
        assert fd == pytest.approx(w[i], abs=1e-6)
    # A non-finite draw is left out (and its gradient row dropped), never poisons the batch.
    G = rng.normal(size=(4, 3))
    G[2, 1] = np.nan
    bg = objective.combine(np.array([1.0, 2.0, 3.0, np.nan]), np.zeros(4), G, "mean", 0.9)
    assert bg.dropped == 2 and bg.loss == pytest.approx(1.5)
    np.testing.assert_allclose(bg.grad, G[:2].mean(axis=0))


class _Gradients:
    """grads_of for tail_gradient from a full (B, P) table, logging what it is asked for."""

    def __init__(self, G):
        self.G, self.calls = G, []

    def __call__(self, rows):
        self.calls.append(np.asarray(rows))
        return self.G[rows]


@settings(max_examples=60, deadline=None)
@given(seed=hs.integers(0, 2**31 - 1), n=hs.integers(1, 300), alpha=hs.sampled_from([0.5, 0.8, 0.875, 0.9, 0.95]),
       n_bad_J=hs.integers(0, 5), n_bad_tail=hs.integers(0, 4), n_bad_rest=hs.integers(0, 4),
       extra=hs.integers(0, 6))
def test_tail_gradient_is_combine_on_all_gradients(seed, n, alpha, n_bad_J, n_bad_tail, n_bad_rest, extra):
    """The CVaR gradient from the tail's gradients alone against combine() on every draw's.

    Non-finite J anywhere, non-finite gradients on the worst draws (dropped, the tail taken
    again) and on draws outside the tail (weight zero: ignored here, where combine would drop
    them, so its reference has those rows zeroed); calls of ``extra`` more rows than the tail
    (filled with the next-worst draws, then repeats past the batch)."""
    rng = np.random.default_rng(seed)
    J = rng.exponential(size=n)
    J[rng.choice(n, min(n_bad_J, n - 1), replace=False)] = np.nan
    G = rng.normal(size=(n, 3))
    order = np.argsort(-np.where(np.isfinite(J), J, -np.inf), kind="stable")
    order = order[np.isfinite(J[order])]
    k_max = objective.weighted_draws(n, "cvar", alpha)
    bad_tail = order[:min(n_bad_tail, len(order) - 1)]
    G[bad_tail, 0] = np.inf
    rest = order[k_max + len(bad_tail):]  # outside every tail the drops can reach
    bad_rest = rest[:n_bad_rest]
    G[bad_rest, 2] = np.nan
    ref_G = G.copy()
    ref_G[bad_rest] = 0.0
    ref = objective.combine(J, np.zeros(n), ref_G, "cvar", alpha)
    grads = _Gradients(G)
    capacity = min(k_max + extra, n + 1)
    bg = objective.tail_gradient(J, np.zeros(n), grads, capacity, "cvar", alpha, 3)
    assert bg.dropped == ref.dropped == int((~np.isfinite(J)).sum()) + len(bad_tail)
    np.testing.assert_array_equal(bg.grad, ref.grad)
    assert bg.loss == ref.loss or (np.isnan(bg.loss) and np.isnan(ref.loss))
    asked = np.unique(np.concatenate(grads.calls))
    assert all(len(c) == capacity for c in grads.calls)  # one program shape
    first = set(grads.calls[0].tolist())
    assert first >= set(np.flatnonzero(objective.aggregate_weights(J, "cvar", alpha) > 0).tolist())
    # One call unless a tail draw was dropped (then a further call only for draws new to the tail
    # that no filler covered).
    assert len(grads.calls) == 1 if len(bad_tail) == 0 else 1 <= len(grads.calls) <= 1 + len(bad_tail)
    assert bg.gradient_draws == len(asked)


def test_batch_gradient_takes_the_tail_gradients_only(tiny):
    """optimizer.batch_gradient (CVaR: forward pass of the batch, then the tail's gradients)
    against combine() on the per-draw gradients of the whole batch (the same compiled program,
    so the same lane arithmetic: equal to float64 round-off)."""
    tn, st = tiny
    assert tn.settings["aggregate"] == "cvar"
    theta = {k: v + 0.05 for k, v in gain_space.initial(tn.space, st.plan.dtype).items()}
    J, G = _per_draw(tn, st, theta)
    ref = objective.combine(J, np.zeros(len(J), np.int32), G, "cvar", tn.settings["cvar_alpha"])
    bg = optimizer.batch_gradient(st, theta, np.arange(2))
    # One tail draw, and the other as the filler of the lane-padded call (one program shape).
    assert objective.weighted_draws(2, "cvar", tn.settings["cvar_alpha"]) == 1
    assert bg.gradient_draws == devices.lane_batch(1, 2) == 2
    np.testing.assert_allclose(bg.J, J, rtol=1e-12)
    np.testing.assert_allclose(bg.grad, ref.grad, rtol=1e-12, atol=1e-14 * np.abs(ref.grad).max())
    assert bg.loss == pytest.approx(ref.loss, rel=1e-12) and bg.dropped == ref.dropped == 0


def test_any_step_keeps_the_gains_positive_definite_and_valid(tiny):
    tn, st = tiny
    rng = np.random.default_rng(1)
    p = st.plan
    opt, _ = optimizer.make_optimizer({**tn.settings, "learning_rate": 10.0, "clip_norm": 0.0})
    theta = gain_space.initial(tn.space, p.dtype)
    state = opt.init(theta)
    for _ in range(20):
        grad = {k: jnp.asarray(rng.normal(scale=1e6, size=tn.space.shape(k)), p.dtype) for k in tn.space.names}
        theta, state = optimizer.step(opt, theta, state, grad, st.lo, st.hi)
        g = gain_space.from_unconstrained(tn.space, theta, p.params).gains
        assert np.all(np.isfinite(np.asarray(g.K_p))) and np.all(np.asarray(g.K_p) > 0)
        assert np.all(np.asarray(g.K_o) > 0) and float(g.Lambda) > 0 and float(g.gamma_f) > 0
        assert np.min(np.linalg.eigvalsh(np.asarray(g.Gamma_p))) > 0
        table = gain_space.to_config(tn.space, theta, tn.sweep.cfg["gains"])
        config.resolve({"gains": table})  # a valid config: inside the [gains] ranges
        ratio = np.asarray(table["K_p"]) / 20.0
        assert np.all((ratio >= 0.1 - 1e-9) & (ratio <= 10.0 + 1e-9))  # tune.max_ratio = 10
    # Unbounded theta still gives positive (if extreme) gains: exp never crosses zero.
    wild = {k: jnp.full(tn.space.shape(k), -30.0, p.dtype) for k in tn.space.names}
    assert np.min(np.linalg.eigvalsh(np.asarray(gain_space.from_unconstrained(tn.space, wild, p.params)
                                                .gains.Gamma_p))) > 0


def _rows(path):
    with open(path) as fh:
        return [{k: v for k, v in r.items() if k != "seconds"} for r in csv.DictReader(fh)]


def test_resume_follows_the_same_trajectory(tiny, tmp_path):
    tn, _ = tiny
    tune.run(tmp_path / "whole", tn, progress=False, evaluate=False, figures=False)
    seen = []  # the Python API's progress_fn(done, total, metrics): each iteration, once checkpointed
    hist = tmp_path / "cut" / "history.csv"
    on = lambda done, total, row: seen.append((done, total, row, len(_rows(hist)) if hist.exists() else 0))
    assert tune.run(tmp_path / "cut", tn, progress=False, stop_after=2, evaluate=False, figures=False,
                    progress_fn=on) is None
    assert not (tmp_path / "cut" / "gains.toml").exists()
    assert len(_rows(tmp_path / "cut" / "history.csv")) == 2
    tune.run(tmp_path / "cut", tn, progress=False, evaluate=False, figures=False, progress_fn=on)
    whole, cut = _rows(tmp_path / "whole" / "history.csv"), _rows(tmp_path / "cut" / "history.csv")
    assert len(whole) == 4 and whole == cut
    # done rises to total across the resume; checkpoint_every = 2: history.csv is on disk at 2 and 4
    assert [(d, t, n) for d, t, _, n in seen] == [(1, 4, 0), (2, 4, 2), (3, 4, 2), (4, 4, 4)]
    assert [{k: cell(v) for k, v in r.items() if k != "seconds"} for _, _, r, _ in seen] == cut  # the rows
    assert (tmp_path / "whole" / "gains.toml").read_text() == (tmp_path / "cut" / "gains.toml").read_text()
    assert whole[0]["K_p_2"] != whole[-1]["K_p_2"]  # the gains did move
    # Another tuning configuration into the same folder is refused.
    other = tune.resolve(TINY, {"tune": {"learning_rate": 0.3}})
    with pytest.raises(ConfigError, match="another tuning configuration"):
        tune.run(tmp_path / "cut", other, progress=False, evaluate=False, figures=False)


def test_cmaes_is_deterministic_respects_the_box_and_resumes(tiny, tmp_path):
    """tune.method = "cmaes": the same seed asks the same candidates, every candidate lies in the
    gain box (a large sigma0 pushes them to it), and an interrupted run resumes (by replaying its
    history through a fresh strategy) to the uninterrupted run's history and gains."""
    tn = tune.resolve(TINY, {"tune": {"method": "cmaes", "iterations": 3, "popsize": 5, "sigma0": 3.0}})
    tune.run(tmp_path / "a", tn, progress=False, evaluate=False, figures=False)
    tune.run(tmp_path / "b", tn, progress=False, evaluate=False, figures=False)
    assert tune.run(tmp_path / "cut", tn, progress=False, stop_after=1, evaluate=False, figures=False) is None
    tune.run(tmp_path / "cut", tn, progress=False, evaluate=False, figures=False)
    a, b, cut = (_rows(tmp_path / d / "history.csv") for d in ("a", "b", "cut"))
    assert len(a) == 3 and a == b == cut
    assert (tmp_path / "a" / "gains.toml").read_text() == (tmp_path / "cut" / "gains.toml").read_text()
    with np.load(tmp_path / "a" / "checkpoint.npz") as z:
        X, F = z["opt.0000"], z["opt.0001"]
    assert X.shape == (3, 5, tn.space.size()) and np.all(np.isfinite(F))
    lo, hi = tune.bounds(tn.space, tn.sweep.cfg, tn.settings["max_ratio"])
    lo, hi = gain_space.flatten(tn.space, lo), gain_space.flatten(tn.space, hi)
    assert np.all(X >= lo - 1e-12) and np.all(X <= hi + 1e-12)
    # sigma0 = 3 against a box of +-ln(10) = +-2.3: unbounded, ~44 % of the entries would fall
    # outside; cma's transformation folds them in, and some lie close to the edge.
    assert np.max(np.abs(X) / hi) > 0.75
    assert len({r["K_p_2"] for r in a}) > 1  # the candidates differ
    # Each row is the generation's best candidate: its loss is the least of the generation's.
    assert [float(r["loss"]) for r in a] == pytest.approx(F.min(axis=1).tolist(), rel=1e-12)
    # Another seed, another search.
    other = tune.resolve(TINY, {"tune": {"method": "cmaes", "iterations": 1, "popsize": 5, "sigma0": 3.0,
                                         "seed": 5}})
    tune.run(tmp_path / "s5", other, progress=False, evaluate=False, figures=False)
    with np.load(tmp_path / "s5" / "checkpoint.npz") as z:
        assert not np.allclose(z["opt.0000"][0], X[0])


def test_cmaes_generation_is_one_program_per_group_with_each_candidates_own_loss(tiny):
    """CMA-ES evaluates a generation as calls of population_block candidates x the batch (one
    vmapped program per group, the last group padded with copies): each candidate gets the J and
    aggregate of its own forward batch (optimizer.evaluate, one program per candidate), and a
    group's bits do not depend on how many devices run the groups (each group runs whole on one).
    float64; the tolerance: the two programs fuse the same arithmetic differently, so they differ
    by reassociation only, ~eps per operation over the ~1,200 RK4 stages of the 0.3-s horizon
    (1e-10 relative leaves a factor of ~400 over 1,200 eps)."""
    tn, st = tiny
    cand = np.random.default_rng(0).normal(0.0, 0.3, (5, tn.space.size()))
    idx = np.arange(2)
    groups = cmaes.groups(st, cand, idx, 3)
    assert [g.count for g in groups] == [3, 2] and np.array_equal(groups[1].candidates[2], cand[4])
    both = cmaes.population_losses(st, cand, idx, 3)
    like = gain_space.initial(tn.space, st.plan.dtype)
    for got, x in zip(both, cand):
        alone = optimizer.evaluate(st, optimizer.unflatten(tn.space, x, like), idx)
        np.testing.assert_allclose(got.J, alone.J, rtol=1e-10)
        assert got.loss == pytest.approx(alone.loss, rel=1e-10) and np.array_equal(got.flags, alone.flags)
    one = jax.devices()[:1]
    on_one = cmaes.population_losses(st, cand, idx, 3, runner=lambda js: devices.DeviceThreads(
        js, lambda job, dev: cmaes.group_values(st, job, dev), one))
    assert all(np.array_equal(a.J, b.J) for a, b in zip(both, on_one))
    assert cmaes.population_block(tn.settings, 5, 2) == 3 and cmaes.population_block(
        {**tn.settings, "population_block": 4}, 5, 2) == 4


def test_a_cluster_task_of_a_generation_computes_what_the_local_threads_do(tiny):
    """``tune --executor ray`` sends each group of a generation to a Ray task,
    app.tune.population_task: run in this process (the Ray worker's function, without Ray), it
    builds the setup from the tune case once, runs the same group program and returns the local
    threads' bits, with this process's provenance digest; a node whose robot model file differs
    from the run's is refused, naming the node. The Ray scheduling itself: the slow
    test_tune_on_ray_matches_the_local_run."""
    from jaxhybrid import provenance
    from jaxhybrid.errors import RunError
    tn, st = tiny
    cand = np.random.default_rng(1).normal(0.0, 0.3, (5, tn.space.size()))
    jobs = cmaes.groups(st, cand, np.arange(2), 3)
    digest = config.robot_digest(tn.sweep.cfg)
    for job in jobs:
        (g, J, flags), prov, node = tune.population_task(tn, digest, job, None)
        want = cmaes.group_values(st, job)
        assert g == want[0] and np.array_equal(J, want[1]) and np.array_equal(flags, want[2])
        assert prov == provenance.digest(provenance.provenance(block=st.plan.block)) and node
    with pytest.raises(RunError, match=r"node .*: the robot's model file .* differs here from the run's"):
        tune.population_task(tn, "0" * 16, jobs[0], None)


@pytest.mark.slow  # ~150 s (two tuning runs, a local Ray instance whose workers compile). The default run's
# siblings: test_a_cluster_task_of_a_generation_computes_what_the_local_threads_do (the task's function) and
# tests/test_sweep.py's Ray test (the scheduling, a killed worker)
def test_tune_on_ray_matches_the_local_run(tmp_path, ray_tmpdir):
    """``tune --method cmaes --executor ray``: each generation's candidate groups and the held-out
    sweeps' blocks are Ray tasks (a local instance of this machine's cores: the groups of the
    local run's two devices). The history, the gains and the held-out draws equal the local run's."""
    from jaxhybrid.app.cluster import RaySettings
    jax.config.update("jax_enable_x64", True)
    tn = tune.resolve(TINY, {"tune": {"method": "cmaes", "iterations": 2, "popsize": 5, "heldout_draws": 4}})
    local = tune.run(tmp_path / "local", tn, progress=False, figures=False)
    on_ray = tune.run(tmp_path / "ray", tn, progress=False, figures=False, ray=RaySettings(retries=1))
    strip = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]
    assert strip(_rows(tmp_path / "ray" / "history.csv")) == strip(_rows(tmp_path / "local" / "history.csv"))
    assert on_ray["gains"] == local["gains"] and on_ray["run"]["executor"] == "ray"
    for name in ("before", "after"):
        assert ((tmp_path / "ray" / "heldout" / name / "draws.csv").read_bytes()
                == (tmp_path / "local" / "heldout" / name / "draws.csv").read_bytes()), name


# One adversarial round on the tiny scenario: 2 iterations per phase of 1 training draw, so that with
# the round's 1 point every batch pads to the 2 lanes of the programs the other tests compile (2
# devices); falsify's point the worst of 4 screened draws in blocks of 2, the CLI round trip's sweep
# program (no gradient step: the search itself is tests/test_falsify.py's).
ADVERSARIAL = {"sweep": {"block": 2},
               "tune": {"iterations": 2, "batch": 1, "adversarial_rounds": 1, "adversarial_points": 1},
               "falsify": {"starts": 1, "screen": 4, "iterations": 0, "cma_generations": 0}}


def test_an_adversarial_round_trains_on_the_worst_points_found_and_resumes(tiny, tmp_path):
    """tune.adversarial_rounds = 1: phase 0 is the plain run's (the same rows); round 1's falsify
    searches the training box with phase 0's selected gains (its snapshot holds them) and its
    worst point joins every batch of phase 1 (1 + 1 draws: the recorded loss is the aggregate over
    the training draw and that point's values), which starts from those gains; a run cut inside
    phase 1 resumes to the identical history and gains."""
    tn = tune.resolve(TINY, ADVERSARIAL)
    res = tune.run(tmp_path / "whole", tn, progress=False, evaluate=False, figures=False)
    rows = _rows(tmp_path / "whole" / "history.csv")
    assert [(r["iteration"], r["round"], r["draws"]) for r in rows] == \
        [("1", "0", "1"), ("2", "0", "1"), ("3", "1", "2"), ("4", "1", "2")]
    plain = tune.resolve(TINY, {"tune": {"iterations": 2, "batch": 1}})
    tune.run(tmp_path / "plain", plain, progress=False, evaluate=False, figures=False)
    assert _rows(tmp_path / "plain" / "history.csv") == rows[:2]
    (adv,) = res["adversarial"]
    folder = tmp_path / "whole" / adv["folder"]
    assert adv["round"] == 1 and folder == tmp_path / "whole" / "adversarial" / "round_1"
    snap = config.load_toml(folder / "config.toml")
    assert {k: snap["gains"][k] for k in adv["gains"]} == adv["gains"]
    labels = tn.space.labels()
    best = min(rows[:2], key=lambda r: float(r["loss"]))  # select = "best" over phase 0
    assert adv["from_iteration"] == int(best["iteration"])
    assert [float(rows[2][k]) for k in labels] == pytest.approx([float(best[k]) for k in labels], rel=1e-12)
    worst = json.loads((folder / "summary.json").read_text())["worst"][:1]
    assert [p["margin"] for p in adv["points"]] == [w["margin"] for w in worst]
    # the extra draw -1 is the point (its values, the search's noise key), after the sweep's
    values = {k: np.array([w["values"][k] for w in worst]) for k in worst[0]["values"]}
    key = np.asarray(jax.random.PRNGKey(tn.sweep.cfg["scenario"]["noise_seed"]), np.uint32)
    st = optimizer.with_extra(tune.setup_of(tn), values, key)
    assert optimizer.phase_indices(st, 2).tolist() == [0, -1]
    nums, keys = optimizer.training_numbers(st, [0, -1])
    own, own_keys, _ = block.numbers_for(st.train, st.plan, np.arange(1))
    for k in values:
        np.testing.assert_array_equal(np.asarray(getattr(nums, k))[1:], values[k])
        np.testing.assert_array_equal(np.asarray(getattr(nums, k))[:1], np.asarray(getattr(own, k)))
    np.testing.assert_array_equal(keys, np.concatenate([own_keys, [key]]))
    theta = gain_space.from_entries(tn.space, [float(rows[2][k]) for k in labels], tn.sweep.cfg["gains"],
                                    jnp.float64)
    assert optimizer.evaluate(st, theta, [0, -1]).loss == pytest.approx(float(rows[2]["loss"]), rel=1e-9)
    assert optimizer.evaluate(st, theta, [0]).loss != pytest.approx(float(rows[2]["loss"]), rel=1e-6)
    # cut inside round 1, resumed: the same rows and gains (the round's start is in the checkpoint)
    assert tune.run(tmp_path / "cut", tn, progress=False, stop_after=3, evaluate=False, figures=False) is None
    tune.run(tmp_path / "cut", tn, progress=False, evaluate=False, figures=False)
    assert _rows(tmp_path / "cut" / "history.csv") == rows
    assert (tmp_path / "cut" / "gains.toml").read_text() == (tmp_path / "whole" / "gains.toml").read_text()
    # the finished folder again (nothing to compute): tune.json keeps its rounds, replayed from their folders
    again = tune.run(tmp_path / "cut", tn, progress=False, evaluate=False, figures=False)
    assert again["adversarial"] == json.loads((tmp_path / "whole" / "tune.json").read_text())["adversarial"]
    best1 = min(rows[2:], key=lambda r: float(r["loss"]))  # the written gains: round 1's best row
    assert res["selected_iteration"] == int(best1["iteration"])
    assert f"iteration {best1['iteration']} of 4" in (tmp_path / "whole" / "gains.toml").read_text()


def test_cmaes_phase_starts_at_its_gains_with_the_extra_draws_and_resumes(tiny):
    """CMA-ES in an adversarial phase (the library's part; the command's is the gradient test
    above): the strategy is centred at the phase's start, every batch holds the extra draws, and
    a phase cut after one generation resumes (replaying that generation from the start) to the
    uncut phase's rows."""
    tn = tune.resolve(TINY, {"tune": {"method": "cmaes", "iterations": 2, "popsize": 5, "adversarial_rounds": 1,
                                      "batch": 1}})  # 1 + 1 extra draw: the 2 lanes the other tests compiled
    st = tune.setup_of(tn)
    extra_values = {k: v for k, v in block.numbers_for(st.train, st.plan, np.arange(5, 6))[2].items()}
    st1 = optimizer.with_extra(st, extra_values, np.zeros(2, np.uint32))
    x0 = np.full(tn.space.size(), 0.05)
    theta0 = optimizer.unflatten(tn.space, x0, gain_space.initial(tn.space, jnp.float64))
    begin = optimizer.TrainState(2, theta0, cmaes.start(st1).opt_state, [])
    assert np.array_equal(cmaes.replay(st1, begin, x0).mean, x0)
    whole = cmaes.train(st1, begin, tn.sweep.cfg["gains"], x0=x0)
    assert [(r["iteration"], r["round"], r["draws"]) for r in whole.history] == [(3, 1, 2), (4, 1, 2)]
    cut = cmaes.train(st1, begin, tn.sweep.cfg["gains"], lambda state: False, x0=x0)
    assert cut.iteration == 3
    resumed = cmaes.train(st1, cut, tn.sweep.cfg["gains"], x0=x0)
    strip = lambda h: json.dumps([{k: v for k, v in r.items() if k != "seconds"} for r in h])  # NaN as NaN
    assert strip(resumed.history) == strip(whole.history)


def test_gain_entries_round_trip_a_factor_on_a_vector_gain():
    """per_axis = false: one factor scales a vector gain; history.csv's column for it is the
    largest entry (as the box's bound), and the selected iterate comes back from the row (an
    earlier version zipped the whole vector onto the labels and could not select a best row)."""
    sp = gain_space.GainSpace(("K_p", "gamma_f"), per_axis=False)
    start = {"K_p": [1.0, 2.0, 3.0], "gamma_f": 0.5}
    theta = {"K_p": jnp.asarray(0.1, jnp.float32), "gamma_f": jnp.asarray(-0.2, jnp.float32)}
    table = gain_space.to_config(sp, theta, start)
    entries = gain_space.entries(sp, table)
    assert sp.labels() == ["K_p", "gamma_f"] and entries == pytest.approx([3.0 * np.exp(0.1), 0.5 * np.exp(-0.2)])
    row = {"iteration": 7, "loss": 1.0, **dict(zip(sp.labels(), entries.tolist()))}
    back, it = optimizer.chosen_theta(sp, "best", [{**row, "iteration": 6, "loss": 2.0}, row], theta, start)
    assert it == 7 and {k: float(v) for k, v in back.items()} == pytest.approx({"K_p": 0.1, "gamma_f": -0.2})


# The held-out rare-event study of the CLI round trip: 10 simulations at level 0 (and 9 more at level 1
# where fewer than one fails), in blocks of 2: the held-out sweeps' compiled program.
RARE_TOML = """
[sweep]
block = 2
[rare]
samples_per_level = 10
level_probability = 0.1
max_levels = 1
"""


def _cli_tune(tmp_path, capsys, extra_toml="", flags=()):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML + extra_toml)
    out = tmp_path / "t"
    assert cli.main(["tune", "--config", str(cfg), "--out", str(out), "--iterations", "2",
                     "--heldout-draws", "4", "--no-figures", *flags]) == 0
    return cfg, out, capsys.readouterr().err


def test_cli_tune_gains_file_feeds_sweep(tiny, tmp_path, capsys):
    """The CLI round trip: tune writes gains.toml, and the sweep with --gains on the same
    held-out draws reproduces the tuner's "after" evaluation (a tuning config is a sweep config
    plus [tune]); the held-out sweeps and this one share one compiled block program."""
    cfg, out, err = _cli_tune(tmp_path, capsys, RARE_TOML, ["--heldout-method", "subset"])
    assert "[1/2] loss" in err and "|g|" in err and "held-out evaluation" in err
    res = json.loads((out / "tune.json").read_text())
    ev = res["heldout"]
    # --heldout-method subset: a subset study of the tuned gains (their [gains] in its snapshot), its
    # estimate the product of its levels, every simulation a row of its draws.csv
    study = json.loads((out / "heldout" / "rare" / "summary.json").read_text())
    assert ev["rare"]["method"] == study["method"] == "subset" and ev["rare"]["margin"] == "any"
    assert ev["rare"]["probability"] == study["rare"]["probability"] == pytest.approx(
        np.prod([lv["probability"] for lv in study["rare"]["levels"]]), rel=1e-12)
    assert ev["rare"]["simulations"] in (10, 19) and len(_rows(out / "heldout" / "rare" / "draws.csv")) == \
        ev["rare"]["simulations"]
    snap = config.load_toml(out / "heldout" / "rare" / "config.toml")
    assert {k: snap["gains"][k] for k in config.load_gains(out / "gains.toml")["gains"]} == \
        config.load_gains(out / "gains.toml")["gains"]
    assert "subset simulation" in err and "heldout/rare/report.md" in (out / "report.md").read_text()
    assert set(ev) >= {"before", "after", "cvar_J_change", "failure_probability_change"}
    for name in ("before", "after"):  # the exact one-sided bound beside the Wilson interval (4 draws)
        k = ev[name]["failures"]
        assert ev[name]["failure_upper95"] == pytest.approx(statistics.clopper_pearson_upper(k, 4), rel=1e-12)
    assert "Clopper" in err or "C-P" in err
    # CVaR_0.9 over 2 draws: 0.2 tail draws, under 30, and the batch that would give 30.
    assert "rests on 0.2 tail draws" in err and "at least 300" in err
    assert res["provenance"]["numeric"]["devices"] == len(jax.devices())
    assert (out / "evaluation.csv").exists() and (out / "heldout" / "after" / "draws.csv").exists()
    gains = config.load_gains(out / "gains.toml")["gains"]
    assert set(gains) == set(tn_names(tiny))
    sw_out = tmp_path / "s"
    assert cli.main(["sweep", "--config", str(cfg), "--gains", str(out / "gains.toml"), "--draws", "4",
                     "--seed", "1", "--out", str(sw_out), "--no-figures", "--quiet"]) == 0
    a = (out / "heldout" / "after" / "draws.csv").read_text()
    assert (sw_out / "draws.csv").read_text() == a
    _check_report(out, res)  # report.md
    import jaxhybrid  # the folder in memory: tune.json and the history and evaluation tables
    run = jaxhybrid.load(out)
    assert run.kind == "tune" and run.summary == res and set(run.tables) == {"history", "evaluation"}
    assert list(run.evaluation["gains"]) == ["before", "after"] and run.evaluation["cvar_J"][1] == ev["after"]["cvar_J"]
    with open(out / "history.csv", newline="") as fh:
        assert len(run.history) == len(list(csv.DictReader(fh))) == 2
    # The finished folder again with --format parquet (nothing to compute): the tables as Parquet
    import pyarrow.parquet as pq
    assert cli.main(["tune", "--config", str(cfg), "--out", str(out), "--iterations", "2", "--heldout-draws", "4",
                     "--no-figures", "--quiet", "--format", "parquet", "--heldout-method", "subset"]) == 0
    with open(out / "history.csv", newline="") as fh:
        assert [{k: cell(v) for k, v in r.items()} for r in pq.read_table(out / "history.parquet").to_pylist()] \
            == list(csv.DictReader(fh))
    rows = pq.read_table(out / "evaluation.parquet").to_pylist()
    assert [r["gains"] for r in rows] == ["before", "after"] and rows[1]["cvar_J"] == ev["after"]["cvar_J"]
    assert rows[0]["failures"] == ev["before"]["failures"] and isinstance(rows[0]["failures"], int)
    assert (out / "heldout" / "after" / "draws.parquet").exists()


def _check_report(out, res):
    """report.md of the CLI's tuning run (2 iterations, 4 held-out draws, --no-figures): the
    changed settings, the held-out before/after table and the training losses as tune.json holds
    them, the status counts; then heldout_before_after.png, drawn by the report's own code from
    the held-out folders (as a run with figures does), inline."""
    from report_checks import check_report, close, interval, section, table

    from jaxhybrid.app import report
    changed, unchanged = ["integrator.duration", "scenario.gap", "tune.iterations", "tune.heldout_draws"], \
        ["tune.cvar_alpha", "integrator.dt", "sweep.seed"]
    md = check_report(out, changed, unchanged)
    assert "`--no-figures`" in section(md, "Figures") and "![" not in md
    ev = res["heldout"]
    held = table(md, "Held-out evaluation")
    assert list(held) == ["before", "after"]
    for name, row in held.items():
        r = ev[name]
        for col, key in (("CVaR_0.9 J", "cvar_J"), ("mean J", "mean_J"), ("p95 J", "p95_J")):
            close(row[col], r[key], digits=6)
        close(row["failure probability"], r["failure_probability"])
        close(row["95 % upper bound (Clopper–Pearson)"], r["failure_upper95"])
        assert interval(row["95 % CI (Wilson)"]) == pytest.approx(r["failure_ci95"], rel=6e-4)
        assert int(row["failures"]) == r["failures"]
    loss = table(md, "Training")
    for which, key in (("first", "initial_training_loss"), ("best", "best_training_loss"),
                       ("last", "final_training_loss")):
        close(loss[which]["value"], res[key], digits=6)
    assert {k: (int(r["before"]), int(r["after"])) for k, r in table(md, "Status").items()} == \
        {k: (v, ev["after"]["status_counts"][k]) for k, v in ev["before"]["status_counts"].items()}
    assert set(table(md, "Tuned gains")) == set(res["gains"])
    assert "(heldout/before/report.md)" in md and (out / "heldout" / "after" / "report.md").is_file()
    report.write_tune(out, res, (out / "config.toml").read_text(), tune.snapshot(tune.resolve()), True)
    md = check_report(out, changed, unchanged)
    assert re.findall(r"!\[[^\]]*\]\(([^)]+)\)", section(md, "Figures")) == ["heldout_before_after.png"]
    assert (out / "heldout_before_after.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow  # reproduce's program on top: over CI's 20-min budget
def test_cli_tune_gains_file_feeds_reproduce(tiny, tmp_path, capsys):
    _, out, _ = _cli_tune(tmp_path, capsys)
    gains = config.load_gains(out / "gains.toml")["gains"]
    exp = tmp_path / "experiment.toml"  # reproduce takes the experiment sections only
    exp.write_text(EXPERIMENT_TOML)
    assert cli.main(["reproduce", "--config", str(exp), "--gains", str(out / "gains.toml"), "--runs", "paper",
                     "--no-figures", "--out", str(tmp_path / "r")]) == 0
    snap = config.load_toml(tmp_path / "r" / "config.toml")["gains"]
    for k, v in gains.items():
        np.testing.assert_allclose(snap[k], v)


def test_cli_reproduce_gains_file_is_the_config_route(tmp_path, capsys):
    """The cheap sibling of test_cli_tune_gains_file_feeds_reproduce (-m slow: a tuning run on top):
    `reproduce --gains FILE` runs FILE's [gains] over --config, so its metrics equal, bit for bit,
    those of the same gains written into the config itself (the same compiled program, an
    independent route to the gains), and differ from the config's own gains; config.toml holds
    them. A gains.toml as tune writes it: the tuned gains only, K_p per axis."""
    gains = {"K_p": [26.0, 17.0, 23.0], "Lambda": 2.6, "gamma_f": 1.6e-3}
    table = "[gains]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in gains.items())
    (tmp_path / "gains.toml").write_text(table)
    (tmp_path / "experiment.toml").write_text(EXPERIMENT_TOML)
    (tmp_path / "with_gains.toml").write_text(EXPERIMENT_TOML + table)
    runs = {"file": ["--config", str(tmp_path / "experiment.toml"), "--gains", str(tmp_path / "gains.toml")],
            "config": ["--config", str(tmp_path / "with_gains.toml")],
            "none": ["--config", str(tmp_path / "experiment.toml")]}
    metrics = {}
    for name, args in runs.items():
        assert cli.main(["reproduce", *args, "--runs", "paper", "--no-figures", "--out", str(tmp_path / name)]) == 0
        metrics[name] = json.loads((tmp_path / name / "metrics.json").read_text())["paper"]
    capsys.readouterr()
    assert metrics["file"] == metrics["config"]
    assert metrics["file"]["peak_force_err_N"] != metrics["none"]["peak_force_err_N"]  # the gains acted
    snap = config.load_toml(tmp_path / "file" / "config.toml")["gains"]
    for k, v in gains.items():
        np.testing.assert_array_equal(snap[k], v)
    assert config.load_toml(tmp_path / "none" / "config.toml")["gains"]["Lambda"] != gains["Lambda"]


def tn_names(tiny):
    return tiny[0].space.names


@pytest.mark.parametrize("over, match", [
    ({"tune": {"gains": ["K_q"]}}, r"unknown gain 'K_q' \(did you mean 'K_p'\?\)"),
    ({"tune": {"gains": ["K_f"]}}, "used only by the fixed force law"),
    ({"tune": {"gains": ["K_d"]}}, "gain of the dynamic cascade"),
    ({"tune": {"heldout_seed": 0}}, "must differ from tune.seed"),
    ({"tune": {"learnig_rate": 0.1}}, r"unknown setting tune.learnig_rate \(did you mean tune.learning_rate\?\)"),
    ({"tune": {"cost": {"xi": -1.0}}}, r"tune.cost.xi = -1.0: out of range"),
    ({"tune": {"cvar_alpha": 1.0}}, r"tune.cvar_alpha = 1.0: out of range"),
    ({"tune": {"method": "cma"}}, r"tune.method = 'cma': unknown option \(did you mean 'cmaes'\?\)"),
    ({"tune": {"sigma0": 0.0}}, r"tune.sigma0 = 0.0: out of range"),
    ({"tune": {"gradient_memory_gb": -1.0}}, r"tune.gradient_memory_gb = -1.0: out of range"),
    ({"gains": {"Gamma_p": 0.0}}, "a tuned gain must be > 0"),
    ({"tune": {"adversarial_rounds": 1, "adversarial_points": 5}},
     r"tune.adversarial_points = 5: .*allowed: <= falsify.starts = 4"),
    ({"tune": {"adversarial_rounds": -1}}, r"tune.adversarial_rounds = -1: out of range"),
])
def test_bad_tune_settings_are_refused_before_compiling(over, match):
    with pytest.raises(ConfigError, match=match):
        tune.resolve(over)


def test_a_gains_file_holds_only_gains(tmp_path):
    f = tmp_path / "g.toml"
    f.write_text("[gains]\nK_p = 30.0\n[scenario]\ngap = 0.01\n")
    with pytest.raises(ConfigError, match=r"one \[gains\] table and nothing else \(found \[scenario\]\)"):
        config.load_gains(f)
    f.write_text("[gains]\nK_pp = 30.0\n")
    with pytest.raises(ConfigError, match="did you mean gains.K_p"):
        config.load_gains(f)
    f.write_text("[gains]\nK_p = -3.0\n")
    with pytest.raises(ConfigError, match="gains.K_p = -3.0"):
        config.resolve(config.load_gains(f))


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["chain", "mjx"])
def test_cascade_gains_gradient_matches_central_differences(plant):
    """K_d, Lambda_d and Gamma_d of the §5 cascade on the pure-JAX chain and on MJX (float64,
    0.1 s, one factor per gain): the same checks as the kinematic gains, through the dynamics
    (for MJX, through mjx.step: the differentiable MJX loop)."""
    jax.config.update("jax_enable_x64", True)
    tn = tune.resolve({"plant": {"kind": plant}, "integrator": {"duration": 0.1, "dtype": "float64"},
                       "scenario": {"gap": 0.0003},
                       "tune": {"gains": ["K_d", "Lambda_d", "Gamma_d", "Lambda"], "per_axis": False, "batch": 2}})
    st = tune.setup_of(tn)
    p = st.plan
    theta = {k: v + 0.05 for k, v in gain_space.initial(tn.space, p.dtype).items()}
    J, G = _per_draw(tn, st, theta)
    value = tuner_value(tn, st)
    h = 1e-5
    for col, k in enumerate(tn.space.names):
        fd = (value({**theta, k: theta[k] + h}) - value({**theta, k: theta[k] - h})) / (2 * h)
        assert np.all(np.abs(G[:, col] - fd) <= 1e-3 * np.abs(fd) + 1e-7 * J), (k, G[:, col], fd)
        assert np.all(np.abs(G[:, col]) > 1e-6 * J), k


def test_cascade_gains_directional_derivative_matches_central_differences(x64):
    """The cheap sibling of test_cascade_gains_gradient_matches_central_differences (-m slow: the
    cascade's gradient program compiles for minutes, and for over a minute even at 5 steps):
    the tuner's cost J of one draw through the §5 cascade on the pure-JAX chain (3 steps: K_d
    and Lambda_d act on the first torque, Gamma_d through the adapted parameters on the third
    step's state; cost from t = 0), differentiated in forward mode along d = 1 in each of the
    log-gains K_d, Lambda_d, Gamma_d, op by op (jax.disable_jit: nothing to compile but the ops),
    against central differences of J. Forward mode through the same objective the tuner's
    reverse mode transposes (no custom_vjp on the cascade's path: JAX's own rules both ways).

    Tolerance: h = 1e-5 in log-gain; the truncation (~h^2 of J's third derivative, ~1e-10 J)
    and J's float64 round-off (~1e-12 J over 3 steps) over h give ~1e-7 absolute here (J ~ 1e4,
    measured error 1e-8): 1e-6 of the derivative (-62). Each gain's own part is far above that
    (K_d -50, Lambda_d -11, Gamma_d -1.4; measured), so a lost or wrong path of any fails."""
    tn = tune.resolve({"plant": {"kind": "chain"}, "integrator": {"duration": 0.003, "record_every": 1,
                                                                  "dtype": "float64"},
                       "scenario": {"gap": 0.0003}, "metrics": {"cost_start": 0.0}, "task": {"start": "step"},
                       "tune": {"gains": ["K_d", "Lambda_d", "Gamma_d"], "per_axis": False, "batch": 2}})
    J, theta = one_draw_loss(tn)
    theta = {k: v + 0.05 for k, v in theta.items()}
    h = 1e-5
    with jax.disable_jit():
        J0, dJ = jax.jvp(J, (theta,), ({k: jnp.ones_like(v) for k, v in theta.items()},))
        fd = (J({k: v + h for k, v in theta.items()}) - J({k: v - h for k, v in theta.items()})) / (2 * h)
    assert np.isfinite(float(dJ)) and float(J0) > 0
    assert abs(float(dJ) - float(fd)) <= 1e-6 * abs(float(fd)), (float(dJ), float(fd))
    assert abs(float(fd)) > 10.0  # the gains act within the 3 steps (the test is not vacuous)


def test_tuning_in_memory_is_the_run_folders_and_saves_to_it(tiny, tmp_path):
    """jaxhybrid.tune(config) without out=: the training and the held-out before/after in memory,
    the history (less its seconds), the gains and the held-out draws equal to the run folder's of
    ``jaxhybrid.tune(config, out=DIR)``; .save(DIR) writes a folder that jaxhybrid.load reads back
    equal and that the command treats as finished; what needs a folder says so."""
    import pandas as pd
    import jaxhybrid
    cfg = {**TINY, "tune": {**TINY["tune"], "iterations": 2, "heldout_draws": 2}}
    r = jaxhybrid.tune(cfg, progress=False)
    assert r.folder is None and list(r.history["iteration"]) == [1, 2] and set(r.heldout) == {"before", "after"}
    on_disk = jaxhybrid.tune(cfg, out=tmp_path / "cli", progress=False, figures=False)
    no_seconds = lambda df: df.drop(columns="seconds")
    pd.testing.assert_frame_equal(no_seconds(r.history), no_seconds(on_disk.history))
    assert r.gains == on_disk.gains
    pd.testing.assert_frame_equal(r.evaluation, on_disk.evaluation)
    for name in ("before", "after"):
        pd.testing.assert_frame_equal(r.heldout[name].draws, on_disk.heldout[name].draws)
    r.save(tmp_path / "saved", figures=False)
    back = jaxhybrid.load(tmp_path / "saved")
    assert type(back).__name__ == "TuneResult" and back.gains == r.gains
    pd.testing.assert_frame_equal(back.history, r.history)  # the seconds too: the checkpoint's rows
    pd.testing.assert_frame_equal(back.evaluation, r.evaluation)
    assert (tmp_path / "saved" / "gains.toml").read_text() == (tmp_path / "cli" / "gains.toml").read_text()
    assert [f.get_label() for f in back.plot()] == ["loss", "heldout_before_after"]
    with pytest.raises(ConfigError, match="tune.adversarial_rounds = 1: runs in a run folder"):
        jaxhybrid.tune([TINY, {"tune": {"adversarial_rounds": 1}}])


def test_the_tuning_notebook_runs(tiny):
    """docs/notebooks/tuning.ipynb (tuning and the before/after): every code cell executed, its asserts
    its checks, in this process, where its programs are compiled already (the TINY CMA-ES and held-out programs;
    tests/notebooks.py)."""
    from notebooks import run_notebook
    run_notebook("tuning")
