"""A sweep's rare-event study (issue 33): the failure probability of a sweep's uncertainty model
by subset simulation or cross-entropy importance sampling (:mod:`jaxhybrid.sweep.rare`).

The space is the standard normal one of the sweep's ``[uncertainty]`` distributions: one column
per component of each drawn setting (:func:`jaxhybrid.sweep.uncertainty.standard_layout`), a
point Z mapped to a draw by u = Phi(z) and each distribution's inverse CDF
(:func:`~jaxhybrid.sweep.uncertainty.values_from_normals`), so Z ~ N(0, I) is the plain sweep's
draw distribution exactly, bounded ones included. The limit state is the draw's failure margin
of the chosen kind (``[rare] margin``: :data:`jaxhybrid.loop.metrics.MARGIN_KINDS`; negative
exactly when the draw fails that way). A batch runs through the sweep's own block program, in
cells of its block width.

Sensor noise is not a coordinate of the space: every evaluation uses the noise sequence of draw 0
of the sweep's seed, so the estimate is the failure probability given that realisation (with
``force_noise_std = 0`` there is none). A grid setting is not a distribution: refused.

The library writes nothing: ``cache`` (``get(tag)`` -> the stored batch or None, ``put(tag,
batch)``) lets the caller store each batch as it is computed and hand it back on a resume, which
then replays the estimator to the identical result (the estimator's random numbers depend on the
margins alone).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from ..errors import ConfigError
from ..loop import scenario
from ..loop.metrics import MARGIN_KINDS
from . import block, rare, uncertainty


class RareSettings(NamedTuple):
    """A study's method and settings: ``method`` in rare.METHODS (mc: the plain sweep, not run
    here), the margin kind, and the estimators' settings."""

    method: str = "subset"
    margin: str = "any"
    subset: rare.SubsetSettings = rare.SubsetSettings()
    ce: rare.CESettings = rare.CESettings()


class Batch(NamedTuple):
    """One evaluated batch: its tag, the standard normal points Z (n, d), the drawn values they
    map to, and the per-draw results (the Summary's fields as host arrays)."""

    tag: str
    Z: np.ndarray
    values: dict
    summary: dict


def check_study(sweep_case: block.Sweep, settings: RareSettings) -> None:
    """What a study needs of the sweep, before anything compiles: a drawn distribution and no grid."""
    if settings.margin not in MARGIN_KINDS:
        raise ConfigError(f"rare.margin = {settings.margin!r}: allowed: {', '.join(MARGIN_KINDS)}", field="rare.margin")
    if sweep_case.model.grid is not None:
        raise ConfigError(f"uncertainty.{sweep_case.model.grid.name}: a grid is not a distribution; the rare-event "
                          f"methods (--method {settings.method}) need every drawn setting drawn from one",
                          field=f"uncertainty.{sweep_case.model.grid.name}")
    if not dimension(sweep_case):
        raise ConfigError("uncertainty: nothing is drawn, so there is no failure probability to estimate",
                          field="uncertainty")
    (rare.check_subset if settings.method == "subset" else rare.check_ce)(
        settings.subset if settings.method == "subset" else settings.ce)


def layout(sweep_case: block.Sweep) -> tuple:
    return uncertainty.standard_layout(sweep_case.model, scenario.drawable_settings(sweep_case.cfg))


def dimension(sweep_case: block.Sweep) -> int:
    """The number of standard normal coordinates of the sweep's uncertainty."""
    return sum(size for _, size in layout(sweep_case))


def column_names(sweep_case: block.Sweep) -> list[str]:
    """z_NAME (a scalar setting) or z_NAME_i (a component): the table's columns of Z."""
    return [f"z_{name}" if size == 1 else f"z_{name}_{i}" for name, size in layout(sweep_case) for i in range(size)]


def values_of(sweep_case: block.Sweep, Z) -> dict:
    """The drawn settings' values at standard normals Z (n, d)."""
    return uncertainty.values_from_normals(sweep_case.model, scenario.drawable_settings(sweep_case.cfg), Z)


def evaluate(sweep_case: block.Sweep, plan: block.Plan, Z, check: Callable | None = None,
             runner=None) -> tuple[dict, dict]:
    """(per-draw results as host arrays by Summary field, drawn values) of the draws at standard
    normals Z (n, d): the sweep's block program over cells of its width, the last one padded.
    ``check(values)``: the caller's check of the drawn values (raises on a value out of range);
    ``runner``: what runs the cells (:func:`jaxhybrid.sweep.block.run_values`; default the local devices)."""
    values = values_of(sweep_case, Z)
    if check is not None:
        check(values)
    key = uncertainty.noise_keys(sweep_case.settings["seed"], [0], sweep_case.model)[0]
    return block.run_values(plan, values, key, runner=runner), values


def study(sweep_case: block.Sweep, plan: block.Plan, settings: RareSettings, cache=None, check: Callable | None = None,
          progress: Callable | None = None, runner=None) -> tuple[rare.Estimate, list[Batch]]:
    """Run the study: (the estimate, every batch evaluated, in order). ``progress(stage,
    simulations, level)`` after each batch (the estimator's callback); ``cache`` and ``check``
    as in the module docstring and :func:`evaluate`; ``runner`` runs each level's cells
    (:func:`evaluate`: a cluster's tasks; the estimator stays here)."""
    check_study(sweep_case, settings)
    batches: list[Batch] = []
    field = f"margin_{settings.margin}"

    def g(tag, Z):
        got = cache.get(tag) if cache is not None else None
        if got is not None and got.Z.shape == Z.shape and np.array_equal(got.Z, Z):
            batch = got
        else:
            summary, values = evaluate(sweep_case, plan, Z, check, runner)
            batch = Batch(tag, np.asarray(Z, np.float64), values, summary)
            if cache is not None:
                cache.put(tag, batch)
        batches.append(batch)
        return batch.summary[field]

    d = dimension(sweep_case)
    if settings.method == "subset":
        est = rare.subset_simulation(g, d, settings.subset, progress)
    else:
        est = rare.cross_entropy(g, d, settings.ce, progress)
    return est, batches
