"""Shared fixtures. Compiled programs are cached per static config so the suite compiles
each distinct closed loop once (JAX compiles take seconds each on a 2-core machine)."""
from __future__ import annotations

import functools
import logging
import os
import shutil
import tempfile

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

# Short horizon shared by the closed-loop tests: contact at ~4.45 s, 3.5 s in contact.
SHORT = {"integrator": {"duration": 8.0}, "metrics": {"steady_start": 6.0}}


# One persistent compilation cache for the session, never the user's (issue 30: CI under 20
# minutes): a fresh folder that both xdist workers, their in-process CLI calls and the CLI
# subprocesses share, so a program that another test (in another file, worker or process)
# compiled is loaded from disk. A loaded program is the compiled one: the numbers are the same.
# Tests that check the cache give it a folder of their own; JAXHYBRID_COMPILE_CACHE set by the
# caller (a folder, or "off") wins.
def pytest_configure(config):
    if hasattr(config, "workerinput"):  # an xdist worker: the controller's folder
        folder = config.workerinput.get("jaxhybrid_compile_cache")
    elif "JAXHYBRID_COMPILE_CACHE" in os.environ:
        folder = None
    else:
        folder = config._jaxhybrid_compile_cache = tempfile.mkdtemp(prefix="jaxhybrid-test-xla-")
    if folder:
        os.environ["JAXHYBRID_COMPILE_CACHE"] = folder
    from jaxhybrid.app.xla_flags import use_compile_cache
    use_compile_cache()  # before the first compilation (JAX reads the setting once)


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node):
    node.workerinput["jaxhybrid_compile_cache"] = getattr(node.config, "_jaxhybrid_compile_cache", None)


def pytest_unconfigure(config):
    folder = getattr(config, "_jaxhybrid_compile_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)


# Precision, per test (issue 30): jax_enable_x64 is process-wide, and with --dist loadfile a worker
# runs whatever files it is handed, so a test must not inherit it from the tests before it (a
# float32 program traced with x64 on need not round as one traced with it off: a decay rate moved
# between 21.0 and 24.0 /s). Every test starts with x64 off (as users run the default path),
# unless it requests ``x64`` or uses a module/session-scoped fixture whose setup turned x64 on
# (such a fixture holds float64 arrays, which a program run with x64 off would silently make
# float32); every test ends with x64 off. A test that builds a float64 config turns x64 on
# itself (``scenario.set_precision``, as in the library) for the rest of that test. Switching
# x64 off after float64 work is supported (``jax.enable_x64`` is JAX's public context manager
# for the same flag), and jit's caches are keyed on it (``include_in_jit_key``), so a program
# compiled under one setting is never reused under the other (tests/test_precision.py).
_X64_FIXTURES: set[tuple[str, str]] = set()  # (baseid, argname) of such higher-scoped fixtures


@pytest.hookimpl(hookwrapper=True)
def pytest_fixture_setup(fixturedef, request):
    yield
    # x64 is off when a higher-scoped fixture's setup starts (the test before ended with it off)
    # unless a fixture it depends on turned it on (recorded as well) or JAX_ENABLE_X64 is set:
    # in each case the fixture built its values with x64 on, and its tests get it.
    if fixturedef.scope != "function" and jax.config.jax_enable_x64:
        _X64_FIXTURES.add((fixturedef.baseid, fixturedef.argname))


def _visible(baseid: str, nodeid: str) -> bool:
    return not baseid or nodeid == baseid or nodeid.startswith((baseid + "::", baseid + "/"))


def wants_x64(request) -> bool:
    """Whether this test runs with x64 on: it requests ``x64`` (directly or through a fixture),
    or one of its fixtures is a higher-scoped one whose setup turned x64 on."""
    names = set(request.fixturenames)
    return "x64" in names or any(name in names and _visible(baseid, request.node.nodeid)
                                 for baseid, name in _X64_FIXTURES)


@pytest.fixture(autouse=True)
def _precision(request):
    jax.config.update("jax_enable_x64", wants_x64(request))
    yield
    jax.config.update("jax_enable_x64", False)


@pytest.fixture
def x64():
    """Tests that need float64 say so: x64 is on during the test and off after it (the autouse
    ``_precision`` above turns it on for any test whose fixtures include ``x64``, so a test
    module's own module-scoped ``x64`` fixture, as tests/test_adjoint.py has, works too)."""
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
def _cached(key, x64_on):
    import json
    return run(json.loads(key))


def run_cached(*overrides):
    """``run``, cached per process. A float64 case turns x64 on first (as ``run`` would, through
    ``scenario.set_precision``), so a cached float64 result comes with x64 on as a fresh one
    does; and the key holds the x64 setting, so a float32 case run with x64 on (after a float64
    one in the same test) is never handed to a test running it with x64 off, or back."""
    import json
    merged = deep_merge(*overrides)
    scenario.set_precision(config.resolve(merged)["integrator"]["dtype"])
    return _cached(json.dumps(merged, sort_keys=True), bool(jax.config.jax_enable_x64))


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



@pytest.fixture
def compiled():
    """The names of the XLA programs compiled in the test body."""
    with CompileWatch() as names:
        yield names


@pytest.fixture
def no_compile(compiled):
    """Nothing of the closed loop is compiled in the test body (only EAGER_HELPERS)."""
    yield
    assert set(compiled) <= EAGER_HELPERS, compiled


@pytest.fixture
def ray_tmpdir(monkeypatch):
    """A Ray session folder of this test's own, removed after it: a short path under /tmp (Ray's
    AF_UNIX sockets live under it, at most 107 bytes), set as RAY_TMPDIR for this process and the
    CLI processes it starts."""
    import shutil
    import tempfile
    folder = tempfile.mkdtemp(prefix="jhray-", dir="/tmp")
    monkeypatch.setenv("RAY_TMPDIR", folder)
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


# The tuner's programs as the gradient tests call them (tests/test_tune.py, tests/test_laws.py):
# one set-up, so that each test's assertions are all it says.

def tuner_batch(st, indices=(0, 1)):
    """(nums, keys): the training draws ``indices`` as the tuner places them (sharded over the
    devices), so the tests and ``tune.run`` share one compiled gradient program."""
    from jaxhybrid.loop import devices
    from jaxhybrid.sweep import block
    nums, keys, _ = block.numbers_for(st.train, st.plan, np.asarray(indices))
    (nums, keys), padded = devices.shard_batch((block.batched(st.plan, nums, len(indices)), keys), len(indices))
    assert padded == len(indices)
    return nums, keys


def tuner_gradient(tn, st, theta, segment=None, adjoint=None, indices=(0, 1)):
    """(J, g): per-draw costs and their gradient per gain from the tuner's batch program
    (``segment``: its checkpoint segment, the tuner's own by default; ``adjoint``: the step's
    reverse mode, LoopConfig.adjoint)."""
    import dataclasses

    from jaxhybrid.tune import objective, optimizer
    p = st.plan
    nums, keys = tuner_batch(st, indices)
    seg = optimizer.gradient_segment(st, len(keys)) if segment is None else segment
    cfg = p.config if adjoint is None else dataclasses.replace(p.config, adjoint=adjoint)
    J, _, g = objective.batch_value_and_grad(cfg, seg, tn.space, st.weights, theta, p.params, p.basis, nums, keys)
    return np.asarray(J), g


def tuner_value(tn, st, indices=(0, 1)):
    """theta -> per-draw J of the same batch, by the tuner's value program (for differences)."""
    from jaxhybrid.tune import objective
    p = st.plan
    nums, keys = tuner_batch(st, indices)
    return lambda th: np.asarray(objective.batch_value(p.config, 1, tn.space, st.weights, th, p.params, p.basis,
                                                       nums, keys)[0])


def one_draw_loss(tn):
    """(J, theta): J(theta), the tuner's cost of training draw 0 alone (objective.draw_loss, no
    batch axis: for forward mode or jax.disable_jit), and the initial log-gains."""
    from jaxhybrid.app import tune
    from jaxhybrid.sweep import block
    from jaxhybrid.tune import gain_space, objective
    st = tune.setup_of(tn)
    p = st.plan
    nums, keys, _ = block.numbers_for(st.train, p, np.arange(1))
    one = jax.tree_util.tree_map(lambda x: x[0], block.batched(p, nums, 1))

    def J(th):
        return objective.draw_loss(p.config, 0, tn.space, st.weights, th, p.params, p.basis, one, keys[0])[0]
    return J, gain_space.initial(tn.space, p.dtype)
