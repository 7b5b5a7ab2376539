"""The worst robot in the uncertainty box (issue 33): the search of ``jaxhybrid falsify``.

It minimises a draw's failure margin g (:func:`jaxhybrid.loop.metrics.failure_margins`: negative
exactly when the draw fails that way) over the drawn settings of a sweep, inside the box its
``[uncertainty]`` distributions cover, per component: a uniform's or a truncnormal's
[low, high], a normal's mean +- z_box std, a lognormal's median exp(+-z_box sigma) (``z_box``
= 3 by default, the central 99.7 %), in the setting's own units (a relative one times its
nominal). The search runs in the box's unit coordinates s in [0, 1]^d, x = lo + s (hi - lo),
where the projection onto the box is a clip:

1. **screen**: the sweep's own draws 0 .. screen-1 (their values clipped into the box), one
   forward rollout each; the ``starts`` lowest margins start the search (multi-start);
2. **projected gradient descent** on g(s), every start in one batch: optax Adam, then
   s <- clip(s, 0, 1). The gradient is forward mode (``jax.jacfwd``, d tangents carried along
   one rollout: no residual is kept, so the memory is the forward pass's at any horizon)
   through the sweep's rollout (:func:`jaxhybrid.loop.rollout.rollout_metrics`);
3. **gradient-free fallback**: a start whose gradient was zero or not finite at some iteration
   (a margin flat there, a counted time, a discrete switch, a rollout that went non-finite), or
   whose lowest margin has not gone down for ``patience`` iterations (the gradient inside one
   step of a margin that steps, such as contact_lost's whole milliseconds: it ranks the points of
   a step, but cannot see the next one), continues with CMA-ES (the ``cma`` package, bounded to
   the unit box) from its best point for ``cma_generations`` generations; the populations of all
   such starts form one batch. The gradient phase ends early once every start has fallen back.

Each start keeps its best point (the lowest margin evaluated on its path, with its flags and how
it was found). Every rollout uses one noise realisation, ``PRNGKey(scenario.noise_seed)``: the
one ``jaxhybrid reproduce`` uses for the same config, so a worst point written out as a config
reproduces it.

The library writes nothing: ``cache`` (``get(tag)`` -> a stored :class:`Batch` or None,
``put(tag, batch)``) stores each evaluated batch as it is computed; the search is a
deterministic function of the evaluations, so a resume replays the stored ones to the identical
result (as :mod:`jaxhybrid.sweep.rare_study`).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..errors import ConfigError
from ..loop import rollout, scenario
from ..loop.metrics import MARGIN_KINDS
from ..sweep import block, uncertainty
from .cmaes import default_popsize as cma_popsize  # CMA-ES's default population


class FalsifySettings(NamedTuple):
    """The search's settings (the ``[falsify]`` table: :data:`jaxhybrid.app.sweep.FALSIFY_SCHEMA`)."""

    margin: str = "any"
    starts: int = 4
    screen: int = 64
    iterations: int = 20
    learning_rate: float = 0.05
    z_box: float = 3.0
    patience: int = 5
    cma_generations: int = 10
    cma_sigma: float = 0.2
    seed: int = 0


class Box(NamedTuple):
    """The uncertainty box: ((name, shape), ...) of the drawn settings in DRAWABLE order, and the
    flat lower and upper corners (d,) in the settings' own units."""

    layout: tuple
    lo: np.ndarray
    hi: np.ndarray

    @property
    def dimension(self) -> int:
        return len(self.lo)

    def values(self, S) -> dict:
        """{name: float64 (n, *shape)} at unit coordinates S (n, d)."""
        X = self.lo + np.asarray(S, np.float64) * (self.hi - self.lo)
        out, at = {}, 0
        for name, shape in self.layout:
            size = int(np.prod(shape, dtype=int))
            out[name] = X[:, at:at + size].reshape((len(X),) + tuple(shape))
            at += size
        return out

    def coordinates(self, values: dict) -> np.ndarray:
        """The unit coordinates (n, d) of drawn values, clipped into the box."""
        X = np.concatenate([np.asarray(values[name], np.float64).reshape(len(values[name]), -1)
                            for name, _ in self.layout], axis=1)
        width = np.where(self.hi > self.lo, self.hi - self.lo, 1.0)
        return np.clip((X - self.lo) / width, 0.0, 1.0)

    def column_names(self) -> list[str]:
        """NAME (a scalar setting) or NAME_i (a component)."""
        return [name if not shape else f"{name}_{i}" for name, shape in self.layout
                for i in range(int(np.prod(shape, dtype=int)))]


class Batch(NamedTuple):
    """One evaluated batch: its tag, the unit coordinates S (n, d), the margins and flags (n,),
    and for a gradient batch the gradients dg/ds (n, d) (else an (n, 0) array)."""

    tag: str
    S: np.ndarray
    margin: np.ndarray
    flags: np.ndarray
    grad: np.ndarray


class Point(NamedTuple):
    """A start's best point: its unit coordinates, the drawn values, the margin and flags there,
    and what found it (screen, gradient or cma) in which batch."""

    start: int
    s: np.ndarray
    values: dict
    margin: float
    flags: int
    found_by: str
    tag: str


class Result(NamedTuple):
    points: list          # Point per start, the lowest margin first
    history: list         # rows: stage, step, start, margin, best, grad_norm
    box: Box
    simulations: int      # rollouts run (a gradient evaluation counts once; it carries d tangents)
    gradient_evaluations: int
    batches: list         # every Batch, in order


def check_search(sweep_case: block.Sweep, settings: FalsifySettings) -> None:
    """What the search needs of the sweep, before anything compiles."""
    if settings.margin not in MARGIN_KINDS:
        raise ConfigError(f"falsify.margin = {settings.margin!r}: allowed: {', '.join(MARGIN_KINDS)}",
                          field="falsify.margin")
    grid = sweep_case.model.grid
    if grid is not None:
        raise ConfigError(f"uncertainty.{grid.name}: a grid is not a box; falsify searches the box of drawn "
                          f"distributions", field=f"uncertainty.{grid.name}")
    if not sweep_case.model.parameters:
        raise ConfigError("uncertainty: nothing is drawn, so there is no box to search", field="uncertainty")
    if settings.starts > settings.screen:
        raise ConfigError(f"falsify.starts = {settings.starts}: the starts are the worst of the screen's draws; "
                          f"allowed: <= falsify.screen = {settings.screen}", field="falsify.starts")


def box(sweep_case: block.Sweep, z_box: float) -> Box:
    """The box of the sweep's drawn distributions (module docstring)."""
    nominal_of = scenario.drawable_settings(sweep_case.cfg)
    layout, lo, hi = [], [], []
    for d in sweep_case.model.parameters:
        nominal = np.asarray(nominal_of[d.name], float)
        if d.dist in ("uniform", "truncnormal"):
            a, b = d.arg("low"), d.arg("high")
        elif d.dist == "normal":
            a, b = d.arg("mean") - z_box * d.arg("std"), d.arg("mean") + z_box * d.arg("std")
        else:  # lognormal
            a, b = d.arg("median") * np.exp(-z_box * d.arg("sigma")), d.arg("median") * np.exp(z_box * d.arg("sigma"))
        a, b = (np.broadcast_to(uncertainty.setting_value(d, nominal, np.asarray(v, float)), nominal.shape)
                for v in (a, b))
        layout.append((d.name, tuple(nominal.shape)))
        lo.append(np.minimum(a, b).ravel())
        hi.append(np.maximum(a, b).ravel())
    return Box(tuple(layout), np.concatenate(lo), np.concatenate(hi))


def noise_key(sweep_case: block.Sweep) -> np.ndarray:
    """The one noise realisation of every rollout: PRNGKey(scenario.noise_seed), as reproduce's."""
    return np.asarray(jax.random.PRNGKey(sweep_case.cfg["scenario"]["noise_seed"]), np.uint32)


def _numbers(nominal, layout, lo, hi, s):
    """The scenario numbers at unit coordinates s (d,): the box's settings from s, the rest nominal."""
    x = lo + s * (hi - lo)
    fields, at = nominal._asdict(), 0
    for name, shape in layout:
        size = int(np.prod(shape, dtype=int))
        fields[name] = x[at:at + size].reshape(shape).astype(jnp.result_type(fields[name]))
        at += size
    return scenario.ScenarioNumbers(**fields)


def margins_at(config, stride, layout, params, basis, nominal, lo, hi, s, key):
    """(g of every kind in MARGIN_KINDS' order (K,), flags) of one draw at unit coordinates s: the
    sweep's rollout (:func:`block.make_draw`, :func:`rollout.rollout_metrics`) and its Summary's
    margin_* fields (every kind at once: one program whichever kind the search minimises)."""
    numbers = _numbers(nominal, layout, lo, hi, s)
    summ, _ = rollout.rollout_metrics(config, params, block.make_draw(config, basis, numbers, key), stride)
    return jnp.stack([getattr(summ, f"margin_{k}") for k in MARGIN_KINDS]), summ.flags


def _batch_value_and_grad(config, stride, layout, params, basis, nominal, lo, hi, S, key):
    def one(s):
        f = lambda s: (lambda g, flags: (g, (g, flags)))(*margins_at(config, stride, layout, params, basis,
                                                                     nominal, lo, hi, s, key))
        grad, (g, flags) = jax.jacfwd(f, has_aux=True)(s)
        return g, flags, grad
    return jax.vmap(one)(S)


# (config, stride, layout) static: one compiled program per search.
batch_value_and_grad = jax.jit(_batch_value_and_grad, static_argnums=(0, 1, 2))


def gradient_config(config):
    """The loop of the gradient program: the tuner's differentiable one (a sigma_min(J_hat) with its
    derivative: the sweep's stops it), with JAX's own derivative of every step (forward mode
    cannot run the tuner's hand-written reverse one)."""
    return dataclasses.replace(config, differentiable=True, adjoint="autodiff")


def gradients(plan: block.Plan, b: Box, field: str, S, key) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(g (n,), flags (n,), dg/ds (n, d)) at unit coordinates S (n, d), forward mode."""
    dtype, k = plan.dtype, MARGIN_KINDS.index(field.removeprefix("margin_"))
    g, flags, G = batch_value_and_grad(gradient_config(plan.config), plan.stride, b.layout, plan.params, plan.basis,
                                       plan.nominal, jnp.asarray(b.lo, dtype), jnp.asarray(b.hi, dtype),
                                       jnp.asarray(S, dtype), jnp.asarray(key, jnp.uint32))
    return np.asarray(g, np.float64)[:, k], np.asarray(flags), np.asarray(G, np.float64)[:, k]


def _worst_first(g: np.ndarray) -> np.ndarray:
    """Indices by margin, lowest first (NaN last), ties by index."""
    return np.argsort(np.where(np.isnan(g), np.inf, g), kind="stable")


def _usable(g, G) -> np.ndarray:
    """Rows whose gradient can take a step: finite, not all zero, at a finite margin."""
    return np.isfinite(g) & np.all(np.isfinite(G), axis=1) & np.any(G != 0, axis=1)


def _cma_fitness(g) -> list[float]:
    """What CMA-ES ranks: the margin, -inf (a non-finite rollout: the worst failure) as a huge
    negative number and NaN as a huge positive one (cma wants finite values)."""
    g = np.asarray(g, np.float64)
    return np.where(np.isnan(g), 1e300, np.where(np.isneginf(g), -1e300, np.minimum(g, 1e300))).tolist()


def falsify(sweep_case: block.Sweep, plan: block.Plan, settings: FalsifySettings, cache=None,
            progress: Callable | None = None) -> Result:
    """Run the search (module docstring). Every point is inside the box, so a caller that checked
    the box's corners (:meth:`Box.values` at 0 and 1) checked every value a setting's range
    bounds. ``progress(stage, step, best margin)`` after each batch."""
    check_search(sweep_case, settings)
    b, key, field = box(sweep_case, settings.z_box), noise_key(sweep_case), f"margin_{settings.margin}"
    batches, history = [], []

    def run(tag, S, with_grad):
        got = cache.get(tag) if cache is not None else None
        if got is not None and got.S.shape == S.shape and np.array_equal(got.S, S):
            batch = got
        elif with_grad:
            g, flags, G = gradients(plan, b, field, S, key)
            batch = Batch(tag, S, g, flags, G)
        else:
            summary = block.run_values(plan, b.values(S), key)
            batch = Batch(tag, S, np.asarray(summary[field], np.float64), summary["flags"], np.zeros((len(S), 0)))
        if got is not batch and cache is not None:
            cache.put(tag, batch)
        batches.append(batch)
        return batch

    # 1. screen: the sweep's draws 0 .. screen-1, clipped into the box
    drawn = uncertainty.draw_values(sweep_case.model, scenario.drawable_settings(sweep_case.cfg),
                                    sweep_case.settings["seed"], np.arange(settings.screen))
    screen = run("screen", b.coordinates(drawn), False)
    chosen = _worst_first(screen.margin)[:settings.starts]
    best = [Point(k, screen.S[i].copy(), {}, float(screen.margin[i]), int(screen.flags[i]), "screen", "screen")
            for k, i in enumerate(chosen)]
    for k, p in enumerate(best):
        history.append({"stage": "screen", "step": 0, "start": k, "margin": p.margin, "best": p.margin,
                        "grad_norm": float("nan")})
    if progress is not None:
        progress("screen", 0, min(p.margin for p in best))

    def keep(k, s, g, flags, how, tag):
        if g < best[k].margin or (np.isnan(best[k].margin) and not np.isnan(g)):
            best[k] = Point(k, np.asarray(s, np.float64).copy(), {}, float(g), int(flags), how, tag)

    # 2. projected gradient descent, every start in one batch
    S = screen.S[chosen].copy()
    opt = optax.adam(settings.learning_rate)
    state = opt.init(jnp.asarray(S))
    fallback = np.zeros(len(S), bool)
    since = np.zeros(len(S), int)  # gradient iterations since a start's lowest margin last went down
    for it in range(1, settings.iterations + 1):
        batch = run(f"gradient {it}", S, True)
        usable = _usable(batch.margin, batch.grad)
        fallback |= ~usable
        for k in range(len(S)):
            was = best[k].margin
            keep(k, S[k], batch.margin[k], batch.flags[k], "gradient", batch.tag)
            since[k] = 0 if best[k].margin < was else since[k] + 1
            history.append({"stage": "gradient", "step": it, "start": k, "margin": float(batch.margin[k]),
                            "best": best[k].margin, "grad_norm": float(np.linalg.norm(batch.grad[k]))})
        fallback |= since >= settings.patience
        G = np.where(usable[:, None], batch.grad, 0.0)
        updates, state = opt.update(jnp.asarray(G), state)
        S = np.clip(np.asarray(optax.apply_updates(jnp.asarray(S), updates), np.float64), 0.0, 1.0)
        if progress is not None:
            progress("gradient", it, min(p.margin for p in best))
        if fallback.all():  # no start has a gradient to follow: on to CMA-ES
            break

    # 3. CMA-ES where the gradient could not go on
    stalled = [k for k in range(len(best)) if fallback[k] and not np.isneginf(best[k].margin)]
    if stalled and settings.cma_generations > 0:
        _cma(settings, b, stalled, best, run, keep, history, progress)

    points = sorted(best, key=lambda p: (np.inf if np.isnan(p.margin) else p.margin, p.start))
    values = b.values(np.stack([p.s for p in points]))
    points = [p._replace(values={k: v[j] for k, v in values.items()}) for j, p in enumerate(points)]
    n_grad = sum(len(x.S) for x in batches if x.grad.shape[1])
    return Result(points, history, b, sum(len(x.S) for x in batches), n_grad, batches)


def _cma(settings, b, stalled, best, run, keep, history, progress):
    import cma
    lam = cma_popsize(b.dimension)
    strategies = {}
    for k in stalled:
        rng = np.random.default_rng([settings.seed, k])
        opts = {"bounds": [0.0, 1.0], "popsize": lam, "randn": (lambda r: lambda *shape: r.standard_normal(shape))(rng),
                "seed": np.nan, "verbose": -9, "verb_disp": 0, "verb_log": 0, "tolfun": 0.0, "tolx": 0.0,
                "tolfunhist": 0.0, "tolstagnation": 10**9}
        strategies[k] = cma.CMAEvolutionStrategy(best[k].s.tolist(), settings.cma_sigma, opts)
    for gen in range(1, settings.cma_generations + 1):
        asked = {k: np.clip(np.asarray(es.ask(), np.float64), 0.0, 1.0) for k, es in strategies.items()}
        batch = run(f"cma {gen}", np.concatenate([asked[k] for k in stalled]), False)
        for j, k in enumerate(stalled):
            rows = slice(j * lam, (j + 1) * lam)
            g, flags = batch.margin[rows], batch.flags[rows]
            strategies[k].tell(list(asked[k]), _cma_fitness(g))
            i = int(_worst_first(g)[0])
            keep(k, asked[k][i], g[i], flags[i], "cma", batch.tag)
            history.append({"stage": "cma", "step": gen, "start": k, "margin": float(g[i]), "best": best[k].margin,
                            "grad_norm": float("nan")})
        if progress is not None:
            progress("cma", gen, min(p.margin for p in best))
