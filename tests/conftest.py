"""Shared fixtures. Compiled programs are cached per static config so the suite compiles
each distinct closed loop once (JAX compiles take seconds each on a 2-core machine)."""
from __future__ import annotations

import functools
import logging
import os

import jax
import numpy as np
import pytest

import jaxhybrid
from jaxhybrid.app import config
from jaxhybrid.loop import metrics, scenario
from jaxhybrid.loop import rollout as runner

# The production setup (one CPU device per core, the faster codegen), as the CLI uses,
# fixed here so no test depends on which test first touched JAX.
jaxhybrid.use_cpu_cores()
# The CLI turns on JAX's persistent compilation cache in the user's cache folder; the suite's
# in-process CLI calls leave it off (tests that check the cache give it a folder of their own).
os.environ.setdefault("JAXHYBRID_COMPILE_CACHE", "off")

# Short horizon shared by the closed-loop tests: contact at ~4.45 s, 3.5 s in contact.
SHORT = {"integrator": {"duration": 8.0}, "metrics": {"steady_start": 6.0}}


@pytest.fixture
def x64():
    """Tests that need float64 say so. x64 stays on afterwards (JAX does not support turning
    it off between computations); float32 code builds explicit float32 arrays regardless."""
    jax.config.update("jax_enable_x64", True)
    yield


def deep_merge(*dicts):
    out = {}
    for d in dicts:
        for sec, body in d.items():
            out.setdefault(sec, {}).update(body)
    return out


def run(*overrides):
    """Resolve, build and simulate one case: (metrics dict, Summary, Record)."""
    cfg = config.resolve(deep_merge(*overrides))
    lc, params, draw = scenario.build(cfg)
    summ, rec = runner.simulate(lc, params, draw)
    return metrics.summary_to_dict(summ), summ, jax.tree_util.tree_map(np.asarray, rec)


@functools.lru_cache(maxsize=None)
def _cached(key):
    import json
    return run(json.loads(key))


def run_cached(*overrides):
    import json
    return _cached(json.dumps(deep_merge(*overrides), sort_keys=True))


def assert_same_loop(rx, rc, tol):
    """Two records of the same sampled cascade (e.g. MJX and the chain plant) agree to ``tol``:
    the tool path, the torques and sigma (relative to their peaks)."""
    import numpy as np
    np.testing.assert_allclose(rx.p, rc.p, rtol=tol, atol=tol)
    np.testing.assert_allclose(rx.tau, rc.tau, rtol=tol, atol=tol * np.abs(rc.tau).max())
    np.testing.assert_allclose(rx.sigma, rc.sigma, rtol=tol, atol=tol * np.abs(rc.sigma).max())


def expect_exit_2(capsys, argv, *needles):
    """The CLI ends with exit code 2 and ONE line on stderr holding every needle, no traceback."""
    from jaxhybrid.app import cli
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


# Validation may run JAX's own eager helpers (the draws' random bits, dtype conversions of the
# parameters); a program of the closed loop (the block, the rollout, the gradient) never.
EAGER_HELPERS = {"_uniform_bits", "convert_element_type", "broadcast_in_dim", "concatenate", "reshape"}


class CompileWatch(logging.Handler):
    """Collects the names of the XLA programs compiled while installed (jax_log_compiles on)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.names: list[str] = []

    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Compiling "):
            self.names.append(msg.split()[1].removeprefix("jit(").split(")")[0])

    def __enter__(self):
        logging.getLogger("jax").addHandler(self)
        jax.config.update("jax_log_compiles", True)
        return self.names

    def __exit__(self, *exc):
        jax.config.update("jax_log_compiles", False)
        logging.getLogger("jax").removeHandler(self)

