"""Bad values get a one-line message and exit code 2 naming the field, the file and what is allowed
(issue 30, item 3): a dt so small that the step count overflows, lists nested too deep, a huge
list or text (echoed in short), wrongly shaped [task] point and step lists, an unhashable
[uncertainty] distribution, text or booleans where numbers belong, integers beyond the float
range, and a scalar where the [sweep] or [tune.cost] table belongs. None of these starts work or
compiles a program of the closed loop."""
from __future__ import annotations

import pytest
from conftest import expect_exit_2

from jaxhybrid.app import config, reproduce, sweep, tune

_fails = expect_exit_2


def _would_run(*a, **kw):
    raise AssertionError("a faulty document was accepted and would have started work")


@pytest.fixture(autouse=True)
def no_work(monkeypatch):
    """A document that were accepted fails the test at once instead of running."""
    for mod, name in ((sweep.executor, "execute"), (tune, "train"), (reproduce, "run_case"),
                      (sweep, "planned_work"), (tune, "planned_work")):
        monkeypatch.setattr(mod, name, _would_run)


def _argv(command, path, tmp_path):
    return [command, "--config", str(path)] + ([] if command == "config" else ["--out", str(tmp_path / "o")])


def _check(tmp_path, capsys, command, text, *needles, named=True):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    err = _fails(capsys, _argv(command, p, tmp_path), *needles, *((str(p),) if named else ()))
    assert not (tmp_path / "o").exists()
    return err


# ----------------------------------------------------------------------------- counts from floats

@pytest.mark.parametrize("command", ["reproduce", "config"])
def test_a_dt_whose_step_count_overflows(tmp_path, capsys, command, no_compile):
    """30 s / 5e-324 s is inf steps (int() of it an OverflowError): refused with the range of dt."""
    _check(tmp_path, capsys, command, "[integrator]\ndt = 5e-324\n", "integrator.dt = 5e-324",
           "allowed: at most", "dt >=")


@pytest.mark.parametrize("command", ["sweep", "config"])
def test_a_record_period_whose_series_count_overflows(tmp_path, capsys, command, no_compile):
    """A one-step horizon of 5e-324 s is valid, but the sweep's 0.1-s series over that record period
    is inf samples: refused naming sweep.series_dt."""
    text = "[integrator]\nduration = 5e-324\ndt = 5e-324\nrecord_every = 1\n[sweep]\ndraws = 2\n"
    _check(tmp_path, capsys, command, text, "sweep.series_dt", "record period", named=False)


# ----------------------------------------------------------------------------- deep nesting

# tomllib itself fails on these before any value is read: config.load_toml turns them into a
# config error naming the file.

def test_a_5000_deep_list_is_refused_at_load_time(tmp_path, capsys, no_compile):
    """tomllib recurses once per level and raises RecursionError on its own (Python 3.11, from
    ~450 levels): a config error naming the file."""
    d = 5000
    _check(tmp_path, capsys, "reproduce", "[gains]\nK_p = " + "[" * d + "1" + "]" * d + "\n", "nested too deeply")


def test_an_integer_of_5000_digits_is_refused_at_load_time(tmp_path, capsys, no_compile):
    """tomllib's int() of it exceeds Python's int-to-text limit (4300 digits): ValueError."""
    _check(tmp_path, capsys, "config", "[scenario]\nf_d = " + "9" * 5000 + "\n", "a number too long")


@pytest.mark.parametrize("command", ["reproduce", "config"])
def test_a_400_deep_list_that_parses_is_refused_in_short(tmp_path, capsys, command, no_compile):
    d = 400
    err = _check(tmp_path, capsys, command, "[gains]\nK_p = " + "[" * d + "1.0" + "]" * d + "\n",
                 "gains.K_p", "nested more than")
    assert len(err) < 400, err


def test_a_deep_uncertainty_argument(tmp_path, capsys, no_compile):
    d = 300
    err = _check(tmp_path, capsys, "sweep", '[uncertainty.stiffness]\ndist = "uniform"\nlow = '
                 + "[" * d + "0.5" + "]" * d + "\nhigh = 1.5\n", "uncertainty.stiffness.low", "nested more than",
                 named=False)
    assert len(err) < 400, err


# ----------------------------------------------------------------------------- short echoes

def test_a_long_list_is_echoed_in_short(tmp_path, capsys, no_compile):
    n = 20000
    err = _check(tmp_path, capsys, "reproduce", "[gains]\nK_p = [" + ", ".join(["1.0"] * n) + "]\n",
                 "gains.K_p = [1.0, 1.0,", f"({n} entries)", "wrong shape (20000,)", "allowed: scalar or 3-vector")
    assert len(err) < 400, err


def test_a_long_text_is_echoed_in_short(tmp_path, capsys, no_compile):
    n = 200_000
    err = _check(tmp_path, capsys, "config", '[surface]\nkind = "' + "x" * n + '"\n',
                 "surface.kind = 'xxx", f"({n} characters)", "unknown option", "allowed: one of 'cylinder'")
    assert len(err) < 400, err


def test_a_long_uncertainty_argument_is_echoed_in_short(tmp_path, capsys, no_compile):
    n = 20000
    err = _check(tmp_path, capsys, "sweep", '[uncertainty.stiffness]\ndist = "uniform"\nlow = ['
                 + ", ".join(["0.5"] * n) + "]\nhigh = 1.5\n", "uncertainty.stiffness.low", f"({n} entries)",
                 named=False)
    assert len(err) < 400, err


def test_a_long_unknown_key_is_echoed_in_short(tmp_path, capsys, no_compile):
    n = 100_000
    err = _check(tmp_path, capsys, "reproduce", "[gains]\n" + "k" * n + " = 1\n", "unknown setting gains.kkk",
                 f"({n} characters)")
    assert len(err) < 600, err


# ----------------------------------------------------------------------------- [task] lists

TASK = [
    ('path = "waypoints"\npoints = [[{a=1}, 2.0]]\n', "task.points", "not a number"),
    ('path = "waypoints"\npoints = [[[1,2],[3,4]]]\n', "task.points", "number pairs (shape (1, 2, 2), not k x 2)"),
    ('path = "waypoints"\npoints = [[0.05, 0.0], [0.1]]\n', "task.points", "ragged lists"),
    ('path = "waypoints"\npoints = [[0.05, "0.1"]]\n', "task.points", "not a number"),
    ('path = "waypoints"\npoints = [[0.05, true]]\n', "task.points", "not a number"),
    ('path = "waypoints"\npoints = [0.05, 0.1]\n', "task.points", "number pairs (shape (2,), not k x 2)"),
    ('path = "waypoints"\npoints = []\n', "task.points", "number pairs (shape (0,), not k x 2)"),
    ('force = "steps"\nsteps = [[[1, 2]]]\n', "task.steps", "(shape (1, 1, 2), not k x 2)"),
    ('force = "steps"\nsteps = [[[1, 2], 3]]\n', "task.steps", "mixes numbers and lists"),
    ('force = "steps"\nsteps = [[1.0, 15.0], [2.0, {f=3}]]\n', "task.steps", "not a number"),
]


@pytest.mark.parametrize("body, field, why", TASK)
@pytest.mark.parametrize("command", ["reproduce", "config"])
def test_a_malformed_task_list(tmp_path, capsys, body, field, why, command, no_compile):
    _check(tmp_path, capsys, command, "[task]\n" + body, f"{field} = ", why, "allowed: a list of [a, b] pairs")


# ----------------------------------------------------------------------------- numbers

NUMBERS = [
    ('[scenario]\nlinks = ["0.3", "0.2", "0.1"]\n', "scenario.links", "entry '0.3' is not a number"),
    ("[gains]\nK_p = [true, 1.0, 1.0]\n", "gains.K_p", "entry True is not a number"),
    ("[gains]\nGamma_p = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, false]]\n", "gains.Gamma_p", "not a number"),
    ("[scenario]\nf_d = true\n", "scenario.f_d", "not a number"),
    ("[integrator]\nrecord_every = true\n", "integrator.record_every", "not a number"),
    ("[scenario]\nf_d = " + "9" * 400 + "\n", "scenario.f_d = 99999", "beyond the float range"),
    ("[scenario]\naxis_offset = [0, 0, -" + "9" * 400 + "]\n", "scenario.axis_offset", "beyond the float range"),
]


@pytest.mark.parametrize("body, field, why", NUMBERS)
@pytest.mark.parametrize("command", ["reproduce", "config"])
def test_text_or_booleans_as_numbers(tmp_path, capsys, body, field, why, command, no_compile):
    err = _check(tmp_path, capsys, command, body, field, why, "allowed:")
    assert len(err) < 400, err


def test_a_sweep_setting_as_a_boolean(tmp_path, capsys, no_compile):
    _check(tmp_path, capsys, "sweep", "[sweep]\ndraws = true\n", "sweep.draws = True", "not a number")


# ----------------------------------------------------------------------------- [uncertainty]

UNCERTAIN = [
    ('[uncertainty.links]\ndist = ["uniform"]\n', "uncertainty.links.dist", "is not one of"),
    ('[uncertainty.links]\ndist = {kind = "uniform"}\n', "uncertainty.links.dist", "is not one of"),
    ('[uncertainty.links]\ndist = "uniform"\nmode = ["relative"]\nlow = 0.8\nhigh = 1.2\n',
     "uncertainty.links.mode", "is not one of"),
    ('[uncertainty]\nestimates = ["truth"]\n', "uncertainty.estimates", "is not one of"),
    ('[uncertainty.links]\ndist = "uniform"\nlow = ["0.8", "0.8", "0.8"]\nhigh = 1.2\n',
     "uncertainty.links.low", "entry '0.8' is not a number"),
    ('[uncertainty.links]\ndist = "uniform"\nlow = [true, 0.8, 0.8]\nhigh = 1.2\n',
     "uncertainty.links.low", "entry True is not a number"),
    ('[uncertainty.links]\ndist = "uniform"\nlow = 0.8\nhigh = [[1.2, 1.2], 1.2]\n',
     "uncertainty.links.high", "mixes numbers and lists"),
    ('[uncertainty.stiffness]\ndist = "uniform"\nlow = 0.5\nhigh = ' + "9" * 400 + "\n",
     "uncertainty.stiffness.high", "beyond the float range"),
]


@pytest.mark.parametrize("body, field, why", UNCERTAIN)
@pytest.mark.parametrize("command", ["sweep", "config"])
def test_a_malformed_uncertainty_table(tmp_path, capsys, body, field, why, command, no_compile):
    err = _check(tmp_path, capsys, command, body, field, why, named=False)
    assert len(err) < 400, err


# ----------------------------------------------------------------------------- scalars for tables

@pytest.mark.parametrize("command", ["sweep", "config"])
@pytest.mark.parametrize("value", ["0", "false", '""', "[]"])
def test_a_falsy_scalar_as_the_sweep_table(tmp_path, capsys, command, value, no_compile):
    _check(tmp_path, capsys, command, f"sweep = {value}\n", "[sweep] must be a table")


@pytest.mark.parametrize("command", ["tune", "config"])
@pytest.mark.parametrize("value", ["0", "false", '""', "[]"])
def test_a_falsy_scalar_as_the_tune_cost_table(tmp_path, capsys, command, value, no_compile):
    _check(tmp_path, capsys, command, f"[tune]\ncost = {value}\n", "[tune.cost] must be a table")


def test_a_scalar_as_an_experiment_table_names_it(tmp_path, capsys, no_compile):
    err = _check(tmp_path, capsys, "reproduce", "gains = 0\n", "[gains] must be a table")
    assert "gains" in err


def test_the_short_echo_helper():
    """One helper abbreviates every echoed value: short values as repr, long lists with their
    length, long text with its length, deep lists cut."""
    assert config.echo(-1.0) == "-1.0"
    assert config.echo([0.3, 0.2, 0.1]) == "[0.3, 0.2, 0.1]"
    assert config.echo("cylinder") == "'cylinder'"
    long = config.echo(list(range(10**6)))
    assert long.endswith("(1000000 entries)") and len(long) < 100
    assert config.echo("x" * 10**6).endswith("(1000000 characters)")
    deep = [1.0]
    for _ in range(5000):
        deep = [deep]
    assert len(config.echo(deep)) < 40
    assert "digits" in config.echo(10**5000)
    assert len(config.echo(int("9" * 400))) < 60
