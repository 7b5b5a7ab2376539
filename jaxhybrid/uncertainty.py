"""The Monte-Carlo uncertainty model: distributions over the truth and the initial estimates.

A sweep config's ``[uncertainty.NAME]`` tables (NAME a drawable ``[scenario]`` setting) say how
each number is drawn; everything not named keeps its ``[scenario]`` value. Draw ``i`` depends
only on ``(seed, i)``: component ``c`` of parameter ``NAME`` is a function of the counter-based
key ``fold_in(fold_in(fold_in(PRNGKey(seed), i), index of NAME), c)``, so adding draws, changing
the chunking, the device count or the set of drawn parameters leaves every other number as it was.

Distributions (of a number ``x``; ``mode`` says what it means):

- ``uniform``: ``low``, ``high``;  ``normal``: ``mean``, ``std``;
- ``lognormal``: ``median``, ``sigma`` (``x = median * exp(sigma z)``);
- ``truncnormal``: ``mean``, ``std``, ``low``, ``high`` (a normal conditioned on [low, high]);
- ``fixed``: not drawn (switches a default off).

``mode = "relative"``: value = nominal * x (``low = 0.8, high = 1.2`` is +-20 %);
``mode = "absolute"``: value = x, in the setting's own units.

Default (the paper's levels, SPEC §3): link lengths +-20 % and stiffness +-50 %, uniform,
relative, around the ``[scenario]`` values. ``estimates = "nominal"`` (default) keeps the
controller's initial estimates at the nominal robot (``a_hat_k(0) = links_hat_scale *`` the
``[scenario]`` links, not the drawn ones): the controller is the paper case's, the robot is
drawn. ``estimates = "truth"`` scales the drawn truth instead (the paper case's own relation).
"""
from __future__ import annotations

import dataclasses
import difflib
from statistics import NormalDist

import jax
import jax.numpy as jnp
import numpy as np

from .config import SCHEMA, ConfigError

# Drawable [scenario] settings, in a fixed order: the order is part of each number's RNG key.
DRAWABLE = ("links", "theta0", "stiffness", "radius", "gap", "axis_offset", "axis_tilt_deg", "friction",
            "force_noise_std", "links_hat_scale", "stiffness_hat_scale", "masses", "masses_hat_scale")
NOISE_STREAM = len(DRAWABLE)  # the per-draw sensor-noise key's stream index
DYNAMIC_ONLY = ("masses", "masses_hat_scale")

DISTRIBUTIONS = {"uniform": ("low", "high"), "normal": ("mean", "std"), "lognormal": ("median", "sigma"),
                 "truncnormal": ("mean", "std", "low", "high"), "fixed": ()}
MODES = ("relative", "absolute")
ESTIMATES = ("nominal", "truth")

DEFAULT = {
    "estimates": "nominal",
    "links": {"dist": "uniform", "mode": "relative", "low": 0.8, "high": 1.2},
    "stiffness": {"dist": "uniform", "mode": "relative", "low": 0.5, "high": 1.5},
}


@dataclasses.dataclass(frozen=True)
class Distribution:
    """How one [scenario] setting is drawn; ``args`` broadcast to the setting's shape."""

    name: str
    dist: str
    mode: str
    args: tuple  # ((arg name, float64 array of the setting's shape), ...)

    def arg(self, key):
        return dict(self.args)[key]


@dataclasses.dataclass(frozen=True)
class UncertaintyModel:
    estimates: str
    parameters: tuple  # Distribution, in DRAWABLE order (drawn ones only)

    @property
    def names(self):
        return tuple(d.name for d in self.parameters)

    def to_dict(self) -> dict:
        out = {"estimates": self.estimates}
        for d in self.parameters:
            body = {"dist": d.dist, "mode": d.mode}
            body.update({k: (v.tolist() if v.ndim else float(v)) for k, v in d.args})
            out[d.name] = body
        return out


def _fail(where, msg):
    raise ConfigError(f"uncertainty.{where}: {msg}")


def parse(table: dict | None, scenario: dict, plant: str) -> UncertaintyModel:
    """Validate an ``[uncertainty]`` table (merged over :data:`DEFAULT`) against the resolved
    ``[scenario]`` (shapes) and the plant (masses are drawable for the dynamic plants only)."""
    merged = {k: (dict(v) if isinstance(v, dict) else v) for k, v in DEFAULT.items()}
    for k, v in (table or {}).items():
        merged[k] = v
    estimates = merged.pop("estimates")
    if estimates not in ESTIMATES:
        hint = difflib.get_close_matches(str(estimates), ESTIMATES, 1)
        _fail("estimates", f"{estimates!r} is not one of {', '.join(map(repr, ESTIMATES))}"
              + (f" (did you mean {hint[0]!r}?)" if hint else ""))
    out = []
    for name, body in merged.items():
        if name not in DRAWABLE:
            hint = difflib.get_close_matches(name, DRAWABLE + ("estimates",), 1)
            _fail(name, "not a drawable setting" + (f" (did you mean uncertainty.{hint[0]}?)" if hint else "")
                  + f"; drawable: estimates, {', '.join(DRAWABLE)}")
        if not isinstance(body, dict):
            _fail(name, "must be a table with dist, mode and the distribution's arguments")
        dist = body.get("dist")
        if dist not in DISTRIBUTIONS:
            hint = difflib.get_close_matches(str(dist), DISTRIBUTIONS, 1)
            _fail(f"{name}.dist", f"{dist!r} is not one of {', '.join(map(repr, DISTRIBUTIONS))}"
                  + (f" (did you mean {hint[0]!r}?)" if hint else ""))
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


MAX_COMPONENTS = 6  # the largest drawable setting (theta0, masses)


@jax.jit
def _uniform_bits(seed, indices, stream):
    """uint32[n, MAX_COMPONENTS, 2]: 64 random bits per (draw, component) from threefry; integers
    only, so the same with and without jax_enable_x64."""
    base = jax.random.PRNGKey(seed)

    def one(i):
        k = jax.random.fold_in(jax.random.fold_in(base, i), stream)
        return jax.vmap(lambda c: jax.random.bits(jax.random.fold_in(k, c), (2,), jnp.uint32))(
            jnp.arange(MAX_COMPONENTS))
    return jax.vmap(one)(indices)


def _bits(seed, indices, stream) -> np.ndarray:
    # Pad the index list to a power of two (>= 256): one compiled program per size class.
    indices = np.asarray(indices, np.uint32)
    n = len(indices)
    size = max(256, 1 << max(n - 1, 1).bit_length())
    padded = np.zeros(size, np.uint32)
    padded[:n] = indices
    return np.asarray(_uniform_bits(np.uint32(seed), padded, np.uint32(stream)))[:n]


def uniforms(seed: int, indices, stream: int, size: int) -> np.ndarray:
    """float64 (n, size) uniforms in the open interval (0, 1), a pure function of (seed, i, stream, c)."""
    bits = _bits(seed, indices, stream)[:, :size].astype(np.uint64)
    word = (bits[..., 0] << np.uint64(21)) ^ (bits[..., 1] >> np.uint64(11))  # 53 bits
    return (word.astype(np.float64) + 0.5) / 2.0**53


_ndtri = np.vectorize(NormalDist().inv_cdf, otypes=[float])
_ndtr = np.vectorize(NormalDist().cdf, otypes=[float])


def sample(d: Distribution, u: np.ndarray) -> np.ndarray:
    """The distribution's x from uniforms u (inverse CDF: one uniform per number)."""
    if d.dist == "uniform":
        return d.arg("low") + u * (d.arg("high") - d.arg("low"))
    if d.dist == "normal":
        return d.arg("mean") + d.arg("std") * _ndtri(u)
    if d.dist == "lognormal":
        return d.arg("median") * np.exp(d.arg("sigma") * _ndtri(u))
    m, s = d.arg("mean"), d.arg("std")
    lo, hi = _ndtr((d.arg("low") - m) / s), _ndtr((d.arg("high") - m) / s)
    return np.clip(m + s * _ndtri(lo + u * (hi - lo)), d.arg("low"), d.arg("high"))


def draw_values(model: UncertaintyModel, scenario: dict, seed: int, indices) -> dict[str, np.ndarray]:
    """{name: float64 array (n, *shape)}: each drawn setting's value for draws ``indices``."""
    indices = np.asarray(indices, np.int64)
    out = {}
    for d in model.parameters:
        nominal = np.asarray(scenario[d.name], float)
        u = uniforms(seed, indices, DRAWABLE.index(d.name), max(nominal.size, 1))
        x = sample(d, u.reshape((len(indices),) + nominal.shape))
        out[d.name] = nominal * x if d.mode == "relative" else x
    return out


def noise_keys(seed: int, indices) -> np.ndarray:
    """uint32 (n, 2): each draw's sensor-noise PRNG key, from (seed, i) only."""
    return _bits(seed, indices, NOISE_STREAM)[:, 0, :]


def check_values(values: dict, scenario: dict, controller: dict, indices) -> None:
    """Every drawn value inside its [scenario] range, and the cross-setting rules the config
    checks for one case (k_hat_s(0) inside the projection, contact threshold above the noise),
    per draw, before anything is compiled. Names the setting, the draw and the allowed range."""
    for name, v in values.items():
        f = SCHEMA["scenario"][name]
        bad = np.zeros(len(v), bool)
        axes = tuple(range(1, v.ndim))
        if f.lo is not None:
            bad |= np.any(v <= f.lo if f.lo_open else v < f.lo, axis=axes)
        if f.hi is not None:
            bad |= np.any(v >= f.hi if f.hi_open else v > f.hi, axis=axes)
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


def k_hat0(values: dict, scenario: dict, estimates: str, n: int) -> np.ndarray:
    """k_hat_s(0) per draw, as :func:`jaxhybrid.scenario.make_draw` will form it."""
    scale = values.get("stiffness_hat_scale", np.full(n, scenario["stiffness_hat_scale"]))
    basis = values.get("stiffness", np.full(n, scenario["stiffness"])) if estimates == "truth" \
        else np.full(n, scenario["stiffness"])
    return scale * basis


def check_estimates(values: dict, scenario: dict, controller: dict, estimates: str, indices) -> None:
    k0 = k_hat0(values, scenario, estimates, len(indices))
    bad = (k0 < controller["k_hat_min"]) | (k0 > controller["k_hat_max"])
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise ConfigError(f"uncertainty: draw {int(indices[j])} gives k_hat_s(0) = {k0[j]:g} N/m, outside "
                          f"[controller.k_hat_min, controller.k_hat_max] = [{controller['k_hat_min']:g}, "
                          f"{controller['k_hat_max']:g}] (the projection's set); narrow uncertainty.stiffness "
                          f"or uncertainty.stiffness_hat_scale, or widen the bounds")
