"""Gradients of any loss of the final loop state, at the tuner's speed: ``jaxhybrid.value_and_grad``.

``value_and_grad(loss, wrt)`` returns a jitted function ``(config, params, draw) -> (value,
gradient)``: ``loss(final)`` is any scalar JAX function of the final loop state (the kinematic
:class:`~jaxhybrid.loop.kinematic.LoopState` or the cascade's), typically of its accumulators
``final.acc`` (:class:`~jaxhybrid.loop.metrics.Accumulators`: ``final.acc.cost.force_err2`` is
int (f_n - f_d)^2 dt [N^2 s], ``final.acc.sum_xi2`` ...) or the controller's final estimates
(``final.ctrl.ode``: a_hat, phi_hat = 1 / k_hat_s). The rollout is the tuner's,
:func:`jaxhybrid.loop.rollout.rollout_final`: with the step's own adjoint where the loop has one
(the kinematic RK4 step), its record periods checkpointed by ``segment``, nothing recorded, so
the gradient costs a few forward passes
(docs/performance.md) where JAX's plain reverse mode through :func:`~jaxhybrid.loop.rollout.rollout`
keeps every record and every stage.

The program is the tuner's (``LoopConfig.differentiable``: the step's own adjoint and a smooth
sigma_min(J_hat)), so its value is the forward pass of that program; it agrees with
:func:`~jaxhybrid.loop.rollout.simulate`'s to round-off. A gain the configured laws never read
(``K_f`` under the default adaptive force law, ``Gamma_d`` of a kinematic plant, ...) has an
exact zero gradient: the loss does not depend on it.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import numpy as np

from ..errors import ConfigError
from .base import Draw, LoopConfig, Params
from . import devices
from .rollout import check_draws, kept_bytes, rollout_final

WRT = ("gains", "params", "draw")


def value_and_grad(loss: Callable, wrt: str = "gains", *, batched: bool = False, segment: int | None = None,
                   memory_gb: float = 2.0, has_aux: bool = False):
    """``f(config, params, draw) -> (value, gradient)`` of ``loss(final loop state)``.

    ``wrt``: "gains" (the gradient is a :class:`~jaxhybrid.control.controller.Gains` pytree),
    "params" (a :class:`~jaxhybrid.loop.base.Params`: the gains and the controller's numeric
    settings) or "draw" (a :class:`~jaxhybrid.loop.base.Draw`: the sensitivity to the drawn
    truth and the initial estimates). ``batched``: ``draw`` has a leading axis of draws, and the
    values and gradients come back per draw (a leading axis on each), as the tuner computes them,
    the draws sharded over every device (as :func:`~jaxhybrid.loop.rollout.simulate_batch`).
    ``segment``: the backward pass's checkpointing (:func:`~jaxhybrid.loop.rollout.rollout_final`;
    None: 0, every step kept, when the draws' residuals fit ``memory_gb`` GiB, else 1, one state
    per record period). ``has_aux``: ``loss`` returns (value, aux), as in ``jax.value_and_grad``.

    A new ``loss`` is a new program (one compile; the persistent compile cache keeps it for
    the next process, ``jaxhybrid.set_compile_cache``)."""
    if wrt not in WRT:
        raise ConfigError(f"wrt = {wrt!r}: allowed: {', '.join(WRT)}", field="wrt")
    if not callable(loss):
        raise ConfigError(f"loss: {type(loss).__name__}: must be a function of the final loop state", field="loss")
    if segment is not None and (not isinstance(segment, int) or segment < 0):
        raise ConfigError(f"segment = {segment!r}: allowed: None or an integer >= 0", field="segment")

    def one(config: LoopConfig, seg: int, params: Params, draw: Draw):
        def of(x):
            p, d = (params._replace(gains=x), draw) if wrt == "gains" else (x, draw) if wrt == "params" \
                else (params, x)
            return loss(rollout_final(config, p, d, seg))
        x = params.gains if wrt == "gains" else params if wrt == "params" else draw
        return jax.value_and_grad(of, has_aux=has_aux)(x)

    @functools.partial(jax.jit, static_argnums=(0, 1))
    def program(config, seg, params, draw):
        if batched:
            return jax.vmap(lambda d: one(config, seg, params, d))(draw)
        return one(config, seg, params, draw)

    chosen = {}  # (config, the shapes) -> segment: kept_bytes traces the rollout, so once per shape

    def call(config: LoopConfig, params: Params, draw: Draw):
        config = dataclasses.replace(config, differentiable=True)
        seg = segment
        if seg is None:
            key = (config, tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in
                                 jax.tree_util.tree_leaves((params, draw))))
            if key not in chosen:
                single = jax.tree_util.tree_map(lambda x: x[0], draw) if batched else draw
                n = int(np.shape(jax.tree_util.tree_leaves(draw)[0])[0]) if batched else 1
                chosen[key] = 0 if n * kept_bytes(config, params, single) <= memory_gb * 2 ** 30 else 1
            seg = chosen[key]
        if not batched:
            return program(config, seg, params, draw)
        check_draws(config, draw)
        n = jax.tree_util.tree_leaves(draw)[0].shape[0]
        placed, padded = devices.shard_batch(draw, n)  # over every device, as simulate_batch
        out = program(config, seg, params, placed)
        return out if padded == n else jax.tree_util.tree_map(lambda x: x[:n], out)

    call.__doc__ = f"(value, d loss / d {wrt}) of {getattr(loss, '__name__', 'the loss')}" + \
        (" per draw (a leading axis of draws)" if batched else "")
    return call
