"""The tunable gains in an unconstrained space: gain = gain_0 * exp(theta) (issue 5).

Every theta gives positive gains, so every optimiser step keeps K_p, K_o, Gamma_p, ... positive
definite (dynamax's ``to_unconstrained`` / ``from_unconstrained``). theta = 0 is the initial
gains; theta is a log-ratio, so a gradient step of 0.1 changes a gain by ~10 % whatever its
units. A diagonal gain is tuned per axis (``per_axis``) or by one common factor. A box
[theta_lo, theta_hi] keeps the gains inside the config schema's ranges (so ``gains.toml`` is
always a valid config) and within ``max_ratio`` of the start (:func:`jaxhybrid.app.tune.bounds`).

Names are the [gains] settings of the config. Gamma_p is tuned through its diagonal, and so must
start diagonal; Gamma_d (the cascade's relative dynamic adaptation gain) is one factor on every
parameter's rate. With ``controller.law`` a baseline or a user's law (control.law), the names are
that law's gains, the table ``[gains.<law>]`` (``GainSpace.law``), each scaled entry by entry.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

# name -> (Params field, per-axis size of the unconstrained vector, "n" / "n_k" the robot's joints /
# kinematic parameters); None is one scalar.
KINEMATIC = {"K_p": ("gains", 3), "K_o": ("gains", 3), "K_f": ("gains", None), "Gamma_p": ("gains", "n_k"),
             "gamma_f": ("gains", None), "Lambda": ("gains", None)}
CASCADE = {"K_d": ("dgains", "n"), "Lambda_d": ("dgains", "n"), "Gamma_d": ("dgains", None)}
TUNABLE = {**KINEMATIC, **CASCADE}


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Static: which gains are tuned and how (part of the compiled program)."""

    names: tuple[str, ...]
    per_axis: bool = True
    n_k: int = 3  # the robot's number of kinematic parameters (Gamma_p's diagonal)
    n: int = 6    # the robot's number of joints (K_d's and Lambda_d's diagonals)
    law: str | None = None    # the law whose [gains.<law>] table is tuned (None: the paper's [gains])
    law_shapes: tuple = ()    # its gains' (name, shape of the default) pairs

    def shape(self, name: str) -> tuple[int, ...]:
        if self.law is not None:
            shape = dict(self.law_shapes)[name]
            return tuple(shape) if self.per_axis else ()
        n = TUNABLE[name][1]
        n = {"n_k": self.n_k, "n": self.n}.get(n, n)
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


def config_form(name, v):
    """A gain as theta scales it: Gamma_p's diagonal when it is given as a 3x3, else itself."""
    v = np.asarray(v, float)
    return np.diag(v) if (name == "Gamma_p" and v.ndim == 2) else v


def raw(space: GainSpace, table: dict, name: str):
    """The gain ``name`` of a [gains] table (a config's, gains.toml's) as it is written there:
    ``table[name]``, or for a law's gains ``table[law][name]``."""
    return table[name] if space.law is None else table[space.law][name]


def value(space: GainSpace, table: dict, name: str):
    """:func:`raw` as theta scales it (:func:`config_form`; a law's gains entry by entry)."""
    return config_form(name, raw(space, table, name)) if space.law is None else np.asarray(raw(space, table, name),
                                                                                          float)


def table_of(space: GainSpace, flat: dict) -> dict:
    """The [gains] table of the tuned gains ``{name: value}``: as is, or ``{law: {...}}`` for a law's
    gains (gains.toml's ``[gains.<law>]``, which ``--gains`` applies)."""
    return flat if space.law is None else {space.law: flat}


def initial(space: GainSpace, dtype) -> dict:
    """theta = 0: the config's gains."""
    return {k: jnp.zeros(space.shape(k), dtype) for k in space.names}


def from_unconstrained(space: GainSpace, theta: dict, params):
    """Params with each tuned gain = its value in ``params`` times exp(theta)."""
    gains, dgains = params.gains, params.dgains
    if space.law is not None:  # a law's gains, entry by entry
        law = dict(gains.law)
        for k in space.names:
            law[k] = law[k] * jnp.exp(theta[k])
        return params._replace(gains=gains._replace(law=law))
    for k in space.names:
        s = jnp.exp(theta[k])
        if TUNABLE[k][0] == "gains":
            g = getattr(gains, k)
            g = g * (s[:, None] * jnp.eye(g.shape[0], dtype=g.dtype) if (k == "Gamma_p" and s.ndim) else s)
            gains = gains._replace(**{k: g})
        else:
            dgains = dgains._replace(**{k: getattr(dgains, k) * s})
    return params._replace(gains=gains, dgains=dgains)


def to_config(space: GainSpace, theta: dict, start_gains: dict) -> dict:
    """The [gains] table of the tuned gains (what gains.toml holds), in the config's units;
    ``start_gains``: the config's [gains] (theta = 0)."""
    out = {}
    for k in space.names:
        s = np.exp(np.asarray(theta[k], float))
        v = value(space, start_gains, k)
        g = (np.broadcast_to(v, space.shape(k)) if space.shape(k) else v) * s
        out[k] = g.tolist() if np.ndim(g) else float(g)
    return table_of(space, out)


def flatten(space: GainSpace, tree: dict) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(tree[k], float)) for k in space.names])


def entries(space: GainSpace, table: dict) -> np.ndarray:
    """One value per label (:meth:`GainSpace.labels`) of a [gains] table: each entry of a gain
    tuned per axis; for one factor on a vector gain its largest entry (the factor scales every
    entry alike; the box bounds the largest: jaxhybrid.app.tune.bounds)."""
    out = []
    for k in space.names:
        v = value(space, table, k)
        out.append(np.ravel(np.broadcast_to(v, space.shape(k))) if space.shape(k) else [np.max(v)])
    return np.concatenate(out).astype(float)


def from_entries(space: GainSpace, values, start_gains: dict, dtype) -> dict:
    """theta of gains given by their :func:`entries` (the inverse of :func:`to_config` up to
    rounding): log(value / the start's)."""
    flat = np.log(np.asarray(values, float) / entries(space, start_gains))
    out, at = {}, 0
    for k in space.names:
        n = int(np.prod(space.shape(k)))
        out[k] = jnp.asarray(np.reshape(flat[at:at + n], space.shape(k)), dtype)
        at += n
    return out
