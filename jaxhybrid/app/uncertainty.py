"""The ``[uncertainty]`` table: parsed and checked into a :class:`~jaxhybrid.sweep.uncertainty.UncertaintyModel`
(shapes against ``[scenario]``, arguments per distribution), and every draw's values checked
against the ``[scenario]`` ranges before anything compiles."""
from __future__ import annotations

from statistics import NormalDist

import numpy as np

from ..errors import ConfigError
from ..loop.sampling import steps_per_period
from ..loop.scenario import number_section
from ..sweep.uncertainty import (DEFAULT, DISTRIBUTIONS, DRAWABLE, DYNAMIC_ONLY, ESTIMATES, KINEMATIC_ONLY, MODES,
                                 Distribution,
                                 UncertaintyModel, k_hat0)
from .config import SCHEMA, as_numbers, echo, fastest_filter, suggest


def _fail(where, msg):
    raise ConfigError(f"uncertainty.{where}: {msg}", field=f"uncertainty.{where}")


def parse(table: dict | None, scenario: dict, plant: str, sources: dict | None = None) -> UncertaintyModel:
    """Validate an ``[uncertainty]`` table (merged over :data:`DEFAULT`) against the resolved
    ``[scenario]`` (shapes) and the plant (masses are drawable for the dynamic plants only).
    ``sources``: per entry of ``table`` (a drawn setting, or ``estimates``), the 'FILE: ' prefix
    of the file that set it (:func:`jaxhybrid.app.config.source`), put before an error in it."""
    try:
        return _parse(table, scenario, plant)
    except ConfigError as e:
        key = (e.field or "").split(".")[1:2]
        where = (sources or {}).get(key[0], "") if key else ""
        if not where or str(e).startswith(where):
            raise
        raise ConfigError(where + str(e), field=e.field) from None


def _parse(table: dict | None, scenario: dict, plant: str) -> UncertaintyModel:
    """:func:`parse` without the file names: each [uncertainty.NAME] table's rules in the order a
    reader fixes them (the name, the distribution, the plant, the mode, the arguments, their
    shapes and ranges), one after the other, so the first error is the first fault (87 lines)."""
    if table is None:
        table = {}
    if not isinstance(table, dict):
        raise ConfigError(f"[uncertainty] must be a table, got uncertainty = {echo(table)}", field="uncertainty")
    merged = {k: (dict(v) if isinstance(v, dict) else v) for k, v in DEFAULT.items()}
    for k, v in table.items():
        merged[k] = v
    estimates = merged.pop("estimates")
    if not isinstance(estimates, str) or estimates not in ESTIMATES:
        _fail("estimates", f"{echo(estimates)} is not one of {', '.join(map(repr, ESTIMATES))}"
              + suggest(estimates, ESTIMATES, "{!r}"))
    out = []
    for name, body in merged.items():
        if name not in DRAWABLE:
            raise ConfigError(f"uncertainty.{echo(name, name=True)}: not a drawable setting"
                              + suggest(name, DRAWABLE + ("estimates",), "uncertainty.{}")
                              + f"; drawable: estimates, {', '.join(DRAWABLE)}", field=f"uncertainty.{name}")
        if not isinstance(body, dict):
            _fail(name, f"{echo(body)}: must be a table with dist, mode and the distribution's arguments")
        dist = body.get("dist")
        if not isinstance(dist, str) or dist not in DISTRIBUTIONS:
            _fail(f"{name}.dist", f"{echo(dist)} is not one of {', '.join(map(repr, DISTRIBUTIONS))}"
                  + suggest(dist, DISTRIBUTIONS, "{!r}"))
        if dist == "fixed":
            continue
        if name in DYNAMIC_ONLY and plant == "kinematic":
            _fail(name, "drawn, but plant.kind = 'kinematic' has no rigid-body dynamics (masses, joint friction); "
                        "allowed: a dynamic plant "
                        "(plant.kind = 'chain' or 'mjx'), or dist = 'fixed'")
        if name in KINEMATIC_ONLY and plant != "kinematic":
            _fail(name, f"drawn, but the joints' velocity lag is the kinematic plant's and plant.kind = "
                        f"{plant!r}; allowed: plant.kind = 'kinematic', or dist = 'fixed'")
        mode = body.get("mode", "relative")
        if not isinstance(mode, str) or mode not in MODES:
            _fail(f"{name}.mode", f"{echo(mode)} is not one of {', '.join(map(repr, MODES))}"
                  + suggest(mode, MODES, "{!r}"))
        needed = DISTRIBUTIONS[dist]
        for k in body:
            if k not in ("dist", "mode") + needed:
                raise ConfigError(f"uncertainty.{name}.{echo(k, name=True)}: not an argument of dist = {dist!r}; "
                                  f"its arguments: {', '.join(needed)}", field=f"uncertainty.{name}.{k}")
        shape = np.shape(scenario[name])
        where = f"{number_section(name)}.{name}"
        if dist == "grid":
            out.append(_grid(name, body, shape, where, mode))
            continue
        args = []
        for k in needed:
            if k not in body:
                _fail(name, f"dist = {dist!r} needs {k!r} (arguments: {', '.join(needed)})")
            v = body[k]
            a, why = as_numbers(v) if not isinstance(v, (bool, str)) else (None, "not a number")
            if why:
                _fail(f"{name}.{k}", f"{echo(v)}: {why}; allowed: a finite number, or a list of them shaped "
                                     f"as {where} {shape}")
            if not np.all(np.isfinite(a)):
                _fail(f"{name}.{k}", f"{echo(v)}: must be a finite number")
            if a.shape not in ((), shape):
                _fail(f"{name}.{k}", f"{echo(v)}: shape {a.shape}: must be a scalar or match {where}'s "
                                     f"{shape}")
            args.append((k, np.broadcast_to(a, shape).copy()))
        a = dict(args)
        for k in ("std", "sigma"):
            if k in a and np.any(a[k] <= 0):
                _fail(f"{name}.{k}", f"{echo(body[k])}: must be > 0")
        if "median" in a and np.any(a["median"] <= 0):
            _fail(f"{name}.median", f"{echo(body['median'])}: must be > 0")
        if "low" in a and np.any(a["low"] >= a["high"]):
            _fail(f"{name}.low", f"{echo(body['low'])}: must be < uncertainty.{name}.high = {echo(body['high'])}")
        if dist == "truncnormal":
            Phi = NormalDist().cdf
            mass = [Phi((h - m) / s) - Phi((l - m) / s) for l, h, m, s in
                    zip(a["low"].ravel(), a["high"].ravel(), a["mean"].ravel(), a["std"].ravel())]
            if min(mass) < 1e-9:
                _fail(f"{name}.low", "[low, high] lies more than 6 std from the mean: the truncated normal "
                                     "has no probability mass there")
        if name == "delay" and dist in ("normal", "lognormal"):
            _fail(f"{name}.dist", f"{dist!r} is unbounded, and the delay line's length is fixed before the run; "
                                  f"allowed: 'uniform', 'truncnormal' or 'grid'")
        out.append(Distribution(name, dist, mode, tuple(args)))
    grids = [d.name for d in out if d.dist == "grid"]
    if len(grids) > 1:
        _fail(f"{grids[1]}.dist", f"'grid' for {' and '.join(grids)}: one setting at most is a grid (the "
                                  f"margin figure's axis); allowed: one grid, the others drawn")
    out.sort(key=lambda d: DRAWABLE.index(d.name))
    return UncertaintyModel(estimates, tuple(out))


MAX_GRID = 1000  # values of a grid


def _grid(name, body, shape, where, mode) -> Distribution:
    """dist = "grid": ``values`` a non-empty list of finite numbers (each broadcast to the
    setting's shape) or of values shaped as the setting."""
    if "values" not in body:
        _fail(name, "dist = 'grid' needs 'values', e.g. values = [0, 1, 2, 4]")
    v = body["values"]
    a, why = as_numbers(v) if isinstance(v, list) else (None, "not a list")
    if not why and (a.ndim < 1 or not len(a)):
        why = "an empty list"
    if not why and len(a) > MAX_GRID:
        why = f"{len(a)} values"
    if why:
        _fail(f"{name}.values", f"{echo(v)}: {why}; allowed: a list of 1 to {MAX_GRID} numbers (or of values "
                                f"shaped as {where} {shape})")
    if not np.all(np.isfinite(a)):
        _fail(f"{name}.values", f"{echo(v)}: must be finite numbers")
    if a.shape[1:] not in ((), shape):
        _fail(f"{name}.values", f"{echo(v)}: each value must be a number or shaped as {where} {shape}")
    if len(np.unique(a.reshape(len(a), -1), axis=0)) != len(a):
        _fail(f"{name}.values", f"{echo(v)}: a value is repeated")
    if a.ndim == 1:  # one number per value: broadcast to the setting's shape
        a = a.reshape((len(a),) + (1,) * len(shape))
    return Distribution(name, "grid", mode, (("values", np.broadcast_to(a, (len(a),) + shape).copy()),))


def check_values(values: dict, cfg: dict, indices) -> None:
    """Every drawn value inside its [scenario] (or [controller]) range, and the cross-setting
    rules the config checks for one case (k_hat_s(0) inside the projection, contact threshold
    above the noise, the control period under half the fastest filter), per draw, before anything
    is compiled. Names the setting, the draw and the allowed range."""
    scenario, controller = cfg["scenario"], cfg["controller"]
    for name, v in values.items():
        f = SCHEMA[number_section(name)][name]
        bad = f.outside(v, axis=tuple(range(1, v.ndim)))
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"uncertainty.{name}: draw {int(indices[j])} gives {number_section(name)}.{name} = "
                              f"{np.round(v[j], 6).tolist()}, outside its range {f.range_text()}; narrow the "
                              f"distribution or use dist = 'truncnormal' with low/high inside the range")
    if "period" in values:  # as the loop rounds it (loop.sampling)
        dt = cfg["integrator"]["dt"]
        period = steps_per_period(values["period"], dt) * dt
        tau, names = fastest_filter(cfg)
        if np.any(period > 0.5 * tau * (1 + 1e-9)):
            j = int(np.argmax(period))
            raise ConfigError(f"uncertainty.period: draw {int(indices[j])} gives controller.period = {period[j]:g} s "
                              f"(rounded to whole steps of integrator.dt = {dt:g} s); it must stay <= half the "
                              f"fastest filter time constant min({names}) / 2 = {0.5 * tau:g} s")
    noise = values.get("force_noise_std", np.full(len(indices), scenario["force_noise_std"]))
    if np.any(controller["contact_threshold"] < 3.0 * noise):
        j = int(np.argmax(noise))
        raise ConfigError(f"uncertainty.force_noise_std: draw {int(indices[j])} gives {noise[j]:g} N; "
                          f"controller.contact_threshold = {controller['contact_threshold']!r} must be >= 3 x "
                          f"the noise (a false contact), so the noise must stay <= "
                          f"{controller['contact_threshold'] / 3:g} N")


def check_estimates(values: dict, scenario: dict, controller: dict, estimates: str, indices) -> None:
    k0 = k_hat0(values, scenario, estimates, len(indices))
    bad = (k0 < controller["k_hat_min"]) | (k0 > controller["k_hat_max"])
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise ConfigError(f"uncertainty: draw {int(indices[j])} gives k_hat_s(0) = {k0[j]:g} N/m, outside "
                          f"[controller.k_hat_min, controller.k_hat_max] = [{controller['k_hat_min']:g}, "
                          f"{controller['k_hat_max']:g}] (the projection's set); narrow uncertainty.stiffness "
                          f"or uncertainty.stiffness_hat_scale, or widen the bounds")
