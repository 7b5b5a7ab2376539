"""The tunable gains in an unconstrained space: gain = gain_0 * exp(theta) (issue 5).

Every theta gives positive gains, so every optimiser step keeps K_p, K_o, Gamma_p, ... positive
definite (dynamax's ``to_unconstrained`` / ``from_unconstrained``). theta = 0 is the initial
gains; theta is a log-ratio, so a gradient step of 0.1 changes a gain by ~10 % whatever its
units. A diagonal gain is tuned per axis (``per_axis``) or by one common factor. A box
[theta_lo, theta_hi] keeps the gains inside the config schema's ranges (so ``gains.toml`` is
always a valid config) and within ``max_ratio`` of the start.

Names are the [gains] settings of the config. Gamma_p is tuned through its diagonal, and so must
start diagonal; Gamma_d (the cascade's relative dynamic adaptation gain) is one factor on every
parameter's rate.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .config import SCHEMA, ConfigError

# name -> (Params field, per-axis size of the unconstrained vector); () is one scalar.
KINEMATIC = {"K_p": ("gains", 3), "K_o": ("gains", 3), "K_f": ("gains", None), "Gamma_p": ("gains", 3),
             "gamma_f": ("gains", None), "Lambda": ("gains", None)}
CASCADE = {"K_d": ("dgains", 6), "Lambda_d": ("dgains", 6), "Gamma_d": ("dgains", None)}
TUNABLE = {**KINEMATIC, **CASCADE}


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Static: which gains are tuned and how (part of the compiled program)."""

    names: tuple[str, ...]
    per_axis: bool = True

    def shape(self, name: str) -> tuple[int, ...]:
        n = TUNABLE[name][1]
        return (n,) if (self.per_axis and n) else ()

    def size(self) -> int:
        return sum(int(np.prod(self.shape(k))) for k in self.names)

    def labels(self) -> list[str]:
        """One name per entry of the flattened theta (for tables and progress lines)."""
        out = []
        for k in self.names:
            n = int(np.prod(self.shape(k)))
            out += [k] if not self.shape(k) else [f"{k}_{i + 1}" for i in range(n)]
        return out


def check(space: GainSpace, cfg: dict) -> None:
    """Every tuned gain exists for this plant and law, and is positive (log space): before any
    compilation."""
    plant, law = cfg["plant"]["kind"], cfg["controller"]["force_law"]
    if not space.names:
        raise ConfigError("tune.gains = []: name at least one gain; allowed: " + ", ".join(TUNABLE))
    seen = set()
    for k in space.names:
        if k not in TUNABLE:
            import difflib
            hint = difflib.get_close_matches(k, TUNABLE, 1)
            raise ConfigError(f"tune.gains: unknown gain {k!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                              + f"; allowed: {', '.join(TUNABLE)}")
        if k in seen:
            raise ConfigError(f"tune.gains: {k!r} is listed twice")
        seen.add(k)
        if k in CASCADE and plant == "kinematic":
            raise ConfigError(f"tune.gains: {k!r} is a gain of the dynamic cascade, but plant.kind = 'kinematic'; "
                              f"allowed with the kinematic plant: {', '.join(KINEMATIC)}")
        if k == "K_f" and law != "fixed":
            raise ConfigError(f"tune.gains: 'K_f' is used only by the fixed force law (22), but "
                              f"controller.force_law = {law!r} (its gradient would be zero)")
        if k == "gamma_f" and law != "mrac":
            raise ConfigError(f"tune.gains: 'gamma_f' is used only by the MRAC force law, but "
                              f"controller.force_law = {law!r}")
        v = np.asarray(cfg["gains"][k], float)
        if k == "Gamma_p" and v.ndim == 2 and not np.allclose(v, np.diag(np.diag(v))):
            raise ConfigError(f"gains.Gamma_p = {cfg['gains'][k]!r}: tuning Gamma_p needs a diagonal start "
                              f"(a scalar, 3 entries, or a diagonal 3x3); its diagonal is tuned")
        if np.any(_config_form(k, v) <= 0):
            raise ConfigError(f"gains.{k} = {cfg['gains'][k]!r}: a tuned gain must be > 0 (it is tuned in log "
                              f"space; 0 disables the term, and stays 0)")


def _config_form(name, v):
    v = np.asarray(v, float)
    return np.diag(v) if (name == "Gamma_p" and v.ndim == 2) else v


def initial(space: GainSpace, dtype) -> dict:
    """theta = 0: the config's gains."""
    return {k: jnp.zeros(space.shape(k), dtype) for k in space.names}


def from_unconstrained(space: GainSpace, theta: dict, params):
    """Params with each tuned gain = its value in ``params`` times exp(theta)."""
    gains, dgains = params.gains, params.dgains
    for k in space.names:
        s = jnp.exp(theta[k])
        if TUNABLE[k][0] == "gains":
            g = getattr(gains, k)
            g = g * (s[:, None] * jnp.eye(3, dtype=g.dtype) if (k == "Gamma_p" and s.ndim) else s)
            gains = gains._replace(**{k: g})
        else:
            dgains = dgains._replace(**{k: getattr(dgains, k) * s})
    return params._replace(gains=gains, dgains=dgains)


def bounds(space: GainSpace, cfg: dict, max_ratio: float) -> tuple[dict, dict]:
    """(theta_lo, theta_hi): the schema's range of each gain and the ratio box around the start,
    per entry. For the cascade, K_d also stays under the sampled Slotine–Li stability bound
    that config validation enforces (checked with the largest Lambda_d the box allows)."""
    lo, hi = {}, {}
    for k in space.names:
        f = SCHEMA["gains"][k]
        g0 = _start(space, cfg, k)
        top = np.full_like(g0, np.inf if f.hi is None else f.hi * (1 - 1e-9))
        bottom = np.full_like(g0, 0.0 if f.lo is None else f.lo)
        bottom = np.where(bottom > 0, bottom * (1 + 1e-9), bottom)
        if k == "K_d":
            top = np.minimum(top, _k_d_limit(space, cfg, max_ratio))
        lo[k] = np.log(np.maximum(g0 / max_ratio, np.maximum(bottom, 1e-300)) / g0)
        hi[k] = np.log(np.minimum(g0 * max_ratio, top) / g0)
        if np.any(hi[k] < 0):
            raise ConfigError(f"gains.{k} = {cfg['gains'][k]!r}: already above the largest value tuning allows")
    return lo, hi


def _start(space, cfg, k) -> np.ndarray:
    """The start value in theta's shape: the per-axis entries, or the factor's reference (the
    largest entry, so the box bounds the largest)."""
    v = _config_form(k, cfg["gains"][k])
    if space.shape(k):
        return np.broadcast_to(v, space.shape(k)).astype(float).copy()
    return np.asarray(np.max(v), float)


def _k_d_limit(space, cfg, max_ratio):
    from .config import slotine_li_inertia
    M_ii = slotine_li_inertia(cfg)
    L = np.broadcast_to(np.asarray(cfg["gains"]["Lambda_d"], float), (6,))
    if "Lambda_d" in space.names:
        L = L * max_ratio
    k_max = np.maximum((1.0 / cfg["integrator"]["dt"] - L) * M_ii, 0.0) * (1 - 1e-6)
    if space.shape("K_d"):
        return k_max
    K0 = np.broadcast_to(np.asarray(cfg["gains"]["K_d"], float), (6,))
    return np.min(k_max / K0) * np.max(K0)  # one factor: the tightest joint binds


def to_config(space: GainSpace, theta: dict, cfg: dict) -> dict:
    """The [gains] table of the tuned gains (what gains.toml holds), in the config's units."""
    out = {}
    for k in space.names:
        s = np.exp(np.asarray(theta[k], float))
        v = _config_form(k, cfg["gains"][k])
        g = (np.broadcast_to(v, space.shape(k)) if space.shape(k) else v) * s
        out[k] = g.tolist() if np.ndim(g) else float(g)
    return out


def flatten(space: GainSpace, tree: dict) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(tree[k], float)) for k in space.names])
