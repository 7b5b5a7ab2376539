"""Each test gets the precision it says, whatever ran before it on the same worker (issue 30):
x64 on for a test that requests ``x64`` (or uses a module fixture that turned it on), off for
every other, and the x64 setting is part of the key of compiled programs and of ``run_cached``.

The tests run in file order on one worker (--dist loadfile), so each "after" test below runs
right after one that had x64 on. No closed loop is compiled here (a few tiny eager programs)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import conftest


def _on() -> bool:
    return bool(jax.config.jax_enable_x64)


def test_a_test_that_requests_x64_has_it(x64):
    assert _on()
    assert jnp.asarray(1.0).dtype == jnp.float64 and jnp.zeros(2, jnp.float64).dtype == jnp.float64


def test_a_float64_config_turns_x64_on_for_the_rest_of_the_test():
    """As the library does (scenario.set_precision): the test that builds float64 says so."""
    from jaxhybrid.loop import scenario
    assert not _on()
    assert scenario.set_precision("float64") == jnp.float64 and _on()


def test_the_next_test_has_x64_off():
    """Failed before issue 30: x64 stayed on for the rest of the process after either test above."""
    assert not _on()
    assert jnp.asarray(1.0).dtype == jnp.float32
    with pytest.warns(UserWarning, match="float64"):  # JAX makes it float32, and says so
        assert jnp.zeros(2, jnp.float64).dtype == jnp.float32


def test_compiled_programs_are_keyed_on_x64():
    """A program traced with x64 on is not reused with it off (jit's key holds the flag): the
    same function of the same float32 input compiles again, and float64 leaves are float32 in."""
    f = jax.jit(lambda x: x * 3.0)
    x32 = np.ones(3, np.float32)
    with jax.enable_x64(True):
        a64 = jnp.ones(3, jnp.float64)
        assert f(a64).dtype == jnp.float64
        f(x32)
    n = f._cache_size()
    assert f(x32).dtype == jnp.float32 and f._cache_size() == n + 1
    with pytest.warns(UserWarning, match="float64"):  # a float64 array left over from x64 on
        assert f(a64).dtype == jnp.float32


@pytest.fixture(scope="module")
def float64_state():
    """A module fixture that builds float64 arrays (as tests/test_tune.py's and
    tests/test_mjx_plant.py's do): the tests that use it run with x64 on."""
    jax.config.update("jax_enable_x64", True)
    return jnp.linspace(0.0, 1.0, 5, dtype=jnp.float64)


def test_a_module_fixture_that_turned_x64_on_keeps_it_for_its_tests(float64_state):
    assert _on() and float64_state.dtype == jnp.float64


def test_a_test_without_that_fixture_has_x64_off():
    assert not _on()


def test_the_fixture_again_from_its_cache(float64_state):
    """Its second user: the fixture is not set up again, x64 is on all the same."""
    assert _on() and (float64_state + 1.0).dtype == jnp.float64


def test_run_cached_is_keyed_on_the_precision(monkeypatch):
    """A float64 case comes with x64 on, fresh or cached; a float32 case run with x64 on is cached
    apart from the same case with x64 off. (``run`` is replaced by a stub: no compile.)"""
    calls = []
    monkeypatch.setattr(conftest, "run", lambda d: calls.append(_on()) or _on())
    # durations no other test uses: keys of their own in the shared cache (left there, unused)
    f64 = {"integrator": {"dtype": "float64", "duration": 0.13}}
    f32 = {"integrator": {"dtype": "float32", "duration": 0.13}}
    assert conftest.run_cached(f32) is False  # x64 off: computed with it off
    assert conftest.run_cached(f64) is True and _on()
    assert conftest.run_cached(f32) is True  # now with x64 on: not the x64-off result
    assert calls == [False, True, True]
    jax.config.update("jax_enable_x64", False)
    assert conftest.run_cached(f32) is False and conftest.run_cached(f64) is True and _on()
    assert calls == [False, True, True]  # both from the cache, the float64 one with x64 on
