"""The ``[uncertainty]`` table: parsed and checked into a :class:`~jaxhybrid.sweep.uncertainty.UncertaintyModel`
(shapes against ``[scenario]``, arguments per distribution), and every draw's values checked
against the ``[scenario]`` ranges before anything compiles."""
from __future__ import annotations

from statistics import NormalDist

import numpy as np

from ..errors import ConfigError, did_you_mean
from ..sweep.uncertainty import (DEFAULT, DISTRIBUTIONS, DRAWABLE, DYNAMIC_ONLY, ESTIMATES, MODES, Distribution,
                                 UncertaintyModel, k_hat0)
from .config import SCHEMA


def _fail(where, msg):
    raise ConfigError(f"uncertainty.{where}: {msg}", field=f"uncertainty.{where}")


def parse(table: dict | None, scenario: dict, plant: str) -> UncertaintyModel:
    """Validate an ``[uncertainty]`` table (merged over :data:`DEFAULT`) against the resolved
    ``[scenario]`` (shapes) and the plant (masses are drawable for the dynamic plants only)."""
    merged = {k: (dict(v) if isinstance(v, dict) else v) for k, v in DEFAULT.items()}
    for k, v in (table or {}).items():
        merged[k] = v
    estimates = merged.pop("estimates")
    if estimates not in ESTIMATES:
        _fail("estimates", f"{estimates!r} is not one of {', '.join(map(repr, ESTIMATES))}"
              + did_you_mean(estimates, ESTIMATES, "{!r}"))
    out = []
    for name, body in merged.items():
        if name not in DRAWABLE:
            _fail(name, "not a drawable setting" + did_you_mean(name, DRAWABLE + ("estimates",), "uncertainty.{}")
                  + f"; drawable: estimates, {', '.join(DRAWABLE)}")
        if not isinstance(body, dict):
            _fail(name, "must be a table with dist, mode and the distribution's arguments")
        dist = body.get("dist")
        if dist not in DISTRIBUTIONS:
            _fail(f"{name}.dist", f"{dist!r} is not one of {', '.join(map(repr, DISTRIBUTIONS))}"
                  + did_you_mean(dist, DISTRIBUTIONS, "{!r}"))
        if dist == "fixed":
            continue
        if name in DYNAMIC_ONLY and plant == "kinematic":
            _fail(name, "drawn, but plant.kind = 'kinematic' has no masses; allowed: a dynamic plant "
                        "(plant.kind = 'chain' or 'mjx'), or dist = 'fixed'")
        mode = body.get("mode", "relative")
        if mode not in MODES:
            _fail(f"{name}.mode", f"{mode!r} is not one of {', '.join(map(repr, MODES))}")
        needed = DISTRIBUTIONS[dist]
        for k in body:
            if k not in ("dist", "mode") + needed:
                _fail(f"{name}.{k}", f"not an argument of dist = {dist!r}; its arguments: {', '.join(needed)}")
        shape = np.shape(scenario[name])
        args = []
        for k in needed:
            if k not in body:
                _fail(name, f"dist = {dist!r} needs {k!r} (arguments: {', '.join(needed)})")
            v = body[k]
            try:
                a = np.asarray(v, float)
            except (TypeError, ValueError):
                _fail(f"{name}.{k}", f"{v!r} is not a number or a list of numbers")
            if isinstance(v, (bool, str)) or not np.all(np.isfinite(a)):
                _fail(f"{name}.{k}", f"{v!r}: must be a finite number")
            if a.shape not in ((), shape):
                _fail(f"{name}.{k}", f"shape {a.shape}: must be a scalar or match scenario.{name}'s {shape}")
            args.append((k, np.broadcast_to(a, shape).copy()))
        a = dict(args)
        for k in ("std", "sigma"):
            if k in a and np.any(a[k] <= 0):
                _fail(f"{name}.{k}", f"{body[k]!r}: must be > 0")
        if "median" in a and np.any(a["median"] <= 0):
            _fail(f"{name}.median", f"{body['median']!r}: must be > 0")
        if "low" in a and np.any(a["low"] >= a["high"]):
            _fail(f"{name}.low", f"{body['low']!r}: must be < uncertainty.{name}.high = {body['high']!r}")
        if dist == "truncnormal":
            Phi = NormalDist().cdf
            mass = [Phi((h - m) / s) - Phi((l - m) / s) for l, h, m, s in
                    zip(a["low"].ravel(), a["high"].ravel(), a["mean"].ravel(), a["std"].ravel())]
            if min(mass) < 1e-9:
                _fail(f"{name}.low", "[low, high] lies more than 6 std from the mean: the truncated normal "
                                     "has no probability mass there")
        out.append(Distribution(name, dist, mode, tuple(args)))
    out.sort(key=lambda d: DRAWABLE.index(d.name))
    return UncertaintyModel(estimates, tuple(out))


def check_values(values: dict, scenario: dict, controller: dict, indices) -> None:
    """Every drawn value inside its [scenario] range, and the cross-setting rules the config
    checks for one case (k_hat_s(0) inside the projection, contact threshold above the noise),
    per draw, before anything is compiled. Names the setting, the draw and the allowed range."""
    for name, v in values.items():
        f = SCHEMA["scenario"][name]
        bad = f.outside(v, axis=tuple(range(1, v.ndim)))
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"uncertainty.{name}: draw {int(indices[j])} gives scenario.{name} = "
                              f"{np.round(v[j], 6).tolist()}, outside its range {f.range_text()}; narrow the "
                              f"distribution or use dist = 'truncnormal' with low/high inside the range")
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
