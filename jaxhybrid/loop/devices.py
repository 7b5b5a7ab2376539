"""Use every CPU core: one JAX CPU device per core, and batches sharded across them.

XLA on CPU runs one program's small element-wise kernels on essentially one core; with
one CPU device per core and the draws sharded over a mesh, each core runs its own share
(measured 2.1x on 2 cores at batch 1024, see docs/performance.md).
"""
from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


# XLA's newer CPU fusion emitters run this program's many small fused loops ~1.4x slower
# than the classic elemental emitter (measured, docs/performance.md).
CPU_CODEGEN_FLAGS = "--xla_cpu_use_fusion_emitters=false"


def use_cpu_cores(n: int | None = None, codegen_flags: bool = True) -> int:
    """Ask JAX for ``n`` CPU devices (default: the core count) and, unless XLA_FLAGS already
    says otherwise, the faster CPU code generator. Call before the first JAX computation;
    afterwards it changes nothing. Returns the number of devices JAX will use."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return len(jax.devices())
    flags = os.environ.get("XLA_FLAGS", "")
    if codegen_flags and "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + CPU_CODEGEN_FLAGS).strip()
    if "xla_force_host_platform_device_count" in flags:
        return len(jax.devices())
    n = n or os.cpu_count() or 1
    jax.config.update("jax_num_cpu_devices", int(n))
    return n


def batch_sharding():
    """Sharding of a leading batch axis over all devices (None with a single device)."""
    devs = jax.devices()
    if len(devs) == 1:
        return None
    return NamedSharding(Mesh(np.array(devs), ("draws",)), PartitionSpec("draws"))


def shard_batch(tree, batch: int):
    """Pad the leading axis to a multiple of the device count (repeating the last draw) and
    shard it; returns (tree, padded size). The padding is sliced off by the caller."""
    sh = batch_sharding()
    if sh is None:
        return tree, batch
    n = len(jax.devices())
    padded = -(-batch // n) * n
    if padded != batch:
        tree = jax.tree_util.tree_map(
            lambda x: np.concatenate([x, np.repeat(np.asarray(x)[-1:], padded - batch, axis=0)]), tree)
    return jax.device_put(tree, sh), padded
