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
- ``fixed``: not drawn (switches a default off);
- ``grid``: ``values``, a list: draw i takes ``values[i % len(values)]`` (a stability-margin
  sweep, :func:`margin`). The other settings of draw i are drawn as those of draw ``i // len(values)``
  (and so is its sensor noise): every grid value meets the same robots (common random numbers),
  so the margin's differences are the grid's, not the draws'. One setting at most is a grid.

Drawable: the ``[scenario]`` truth and initial estimates, and the realistic loop's numbers
(``[scenario]`` velocity_lag, force_bias, force_filter_tau; ``[controller]`` period and delay:
a drawn period is rounded to a whole number of plant steps, a drawn delay to a whole number of
periods, :mod:`jaxhybrid.loop.sampling`), and the dynamic plants' joint friction (``[scenario]``
joint_damping, joint_friction: :mod:`jaxhybrid.plants.friction`).

``mode = "relative"``: value = nominal * x (``low = 0.8, high = 1.2`` is +-20 %);
``mode = "absolute"``: value = x, in the setting's own units.

Default (the paper's levels, SPEC §3): link lengths +-20 % and stiffness +-50 %, uniform,
relative, around the ``[scenario]`` values. ``estimates = "nominal"`` (default) keeps the
controller's initial estimates at the nominal robot (``a_hat_k(0) = links_hat_scale *`` the
``[scenario]`` links, not the drawn ones): the controller is the paper case's, the robot is
drawn. ``estimates = "truth"`` scales the drawn truth instead (the paper case's own relation).

The ``[uncertainty]`` table is parsed and every draw checked by :mod:`jaxhybrid.app.uncertainty`.
"""
from __future__ import annotations

import dataclasses
import functools
from statistics import NormalDist

import jax
import jax.numpy as jnp
import numpy as np

from ..loop.scenario import initial_estimate

# Drawable settings, in a fixed order: the order is part of each number's RNG key (stream).
DRAWABLE = ("links", "theta0", "stiffness", "radius", "gap", "axis_offset", "axis_tilt_deg", "friction",
            "force_noise_std", "links_hat_scale", "stiffness_hat_scale", "masses", "masses_hat_scale",
            "velocity_lag", "force_bias", "force_filter_tau", "period", "delay", "joint_damping", "joint_friction")
NOISE_STREAM = 13  # the per-draw sensor-noise key's stream index (the settings after it skip it)
DYNAMIC_ONLY = ("masses", "masses_hat_scale", "joint_damping", "joint_friction")
KINEMATIC_ONLY = ("velocity_lag",)

DISTRIBUTIONS = {"uniform": ("low", "high"), "normal": ("mean", "std"), "lognormal": ("median", "sigma"),
                 "truncnormal": ("mean", "std", "low", "high"), "fixed": (), "grid": ("values",)}


def stream(name: str) -> int:
    """The RNG stream of a drawable setting: its place in DRAWABLE, past the noise's stream."""
    i = DRAWABLE.index(name)
    return i if i < NOISE_STREAM else i + 1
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

    @property
    def grid(self) -> Distribution | None:
        """The setting drawn on a grid (dist = "grid"), if any."""
        return next((d for d in self.parameters if d.dist == "grid"), None)

    def replicate(self, indices) -> np.ndarray:
        """The draw whose other settings (and noise) draw i shares: i // len(grid) with a grid, else i."""
        indices = np.asarray(indices, np.int64)
        g = self.grid
        return indices // len(g.arg("values")) if g is not None else indices

    def to_dict(self) -> dict:
        out = {"estimates": self.estimates}
        for d in self.parameters:
            body = {"dist": d.dist, "mode": d.mode}
            body.update({k: (v.tolist() if v.ndim else float(v)) for k, v in d.args})
            out[d.name] = body
        return out


MIN_COMPONENTS = 6  # components drawn at least (the paper arm's theta0 and masses: one program for all)


@functools.partial(jax.jit, static_argnames="components")
def _uniform_bits(seed, indices, stream, components: int = MIN_COMPONENTS):
    """uint32[n, components, 2]: 64 random bits per (draw, component) from threefry; integers
    only, so the same with and without jax_enable_x64. Component c's bits depend on (seed, i,
    stream, c) only, so a robot with more joints or parameters draws the first six as any other."""
    base = jax.random.PRNGKey(seed)

    def one(i):
        k = jax.random.fold_in(jax.random.fold_in(base, i), stream)
        return jax.vmap(lambda c: jax.random.bits(jax.random.fold_in(k, c), (2,), jnp.uint32))(
            jnp.arange(components))
    return jax.vmap(one)(indices)


def _bits(seed, indices, stream, components: int = MIN_COMPONENTS) -> np.ndarray:
    # Pad the index list to a power of two (>= 256): one compiled program per size class.
    indices = np.asarray(indices, np.uint32)
    n = len(indices)
    size = max(256, 1 << max(n - 1, 1).bit_length())
    padded = np.zeros(size, np.uint32)
    padded[:n] = indices
    return np.asarray(_uniform_bits(np.uint32(seed), padded, np.uint32(stream),
                                    components=max(components, MIN_COMPONENTS)))[:n]


def uniforms(seed: int, indices, stream: int, size: int) -> np.ndarray:
    """float64 (n, size) uniforms in the open interval (0, 1), a pure function of (seed, i, stream, c)."""
    bits = _bits(seed, indices, stream, size)[:, :size].astype(np.uint64)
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
    shared = model.replicate(indices)
    out = {}
    for d in model.parameters:
        nominal = np.asarray(scenario[d.name], float)
        if d.dist == "grid":
            values = d.arg("values")
            x = values[indices % len(values)]
        else:
            u = uniforms(seed, shared, stream(d.name), max(nominal.size, 1))
            x = sample(d, u.reshape((len(indices),) + nominal.shape))
        out[d.name] = setting_value(d, nominal, x)
    return out


def setting_value(d: Distribution, nominal, x):
    """A drawn x as the setting's value: nominal * x (mode relative) or x itself (absolute)."""
    return nominal * x if d.mode == "relative" else x


def standard_layout(model: UncertaintyModel, scenario: dict) -> tuple:
    """((name, components), ...): the columns of the standard normal space the rare-event methods
    search (jaxhybrid.sweep.rare), one per component of each drawn setting in DRAWABLE order. A
    grid is not a distribution and has none (the rare-event methods refuse it)."""
    return tuple((d.name, max(np.asarray(scenario[d.name]).size, 1)) for d in model.parameters if d.dist != "grid")


def values_from_normals(model: UncertaintyModel, scenario: dict, Z) -> dict[str, np.ndarray]:
    """{name: float64 (n, *shape)} from standard normals Z (n, d) in the columns of
    :func:`standard_layout`: u = Phi(z), then each distribution's inverse CDF (:func:`sample`), so
    that Z ~ N(0, I) gives exactly the sweep's distributions, bounded ones included."""
    Z = np.asarray(Z, np.float64)
    out, at = {}, 0
    for name, size in standard_layout(model, scenario):
        d = next(p for p in model.parameters if p.name == name)
        nominal = np.asarray(scenario[name], float)
        u = _ndtr(Z[:, at:at + size])
        u = np.clip(u, np.finfo(float).tiny, 1.0 - np.finfo(float).eps / 2)  # the open interval
        out[name] = setting_value(d, nominal, sample(d, u.reshape((len(Z),) + nominal.shape)))
        at += size
    return out


def upper_bound(d: Distribution, nominal) -> float:
    """The largest value a distribution can draw (a static size: the delay line's length), or inf."""
    if d.dist == "grid":
        x = d.arg("values")
    elif d.dist in ("uniform", "truncnormal"):
        x = d.arg("high")
    else:
        return float("inf")
    x = np.asarray(nominal, float) * x if d.mode == "relative" else np.asarray(x, float)
    return float(np.max(x))


def noise_keys(seed: int, indices, model: UncertaintyModel | None = None) -> np.ndarray:
    """uint32 (n, 2): each draw's sensor-noise PRNG key, from (seed, i) only (with a grid, the
    replicate i // len(grid): :meth:`UncertaintyModel.replicate`)."""
    shared = np.asarray(indices, np.int64) if model is None else model.replicate(indices)
    return _bits(seed, shared, NOISE_STREAM)[:, 0, :]


def k_hat0(values: dict, scenario: dict, estimates: str, n: int) -> np.ndarray:
    """k_hat_s(0) per draw, by the rule :func:`jaxhybrid.sweep.block.make_draw` forms it with."""
    scale = values.get("stiffness_hat_scale", np.full(n, scenario["stiffness_hat_scale"]))
    drawn = values.get("stiffness", np.full(n, scenario["stiffness"]))
    return initial_estimate(scale, drawn, None if estimates == "truth" else np.full(n, scenario["stiffness"]))
