"""Property tests (hypothesis) of bad input: any config document with one fault (a wrong
type, a value out of range, an unknown key or section, malformed TOML), in any section of an
experiment, sweep or tune file, gives exit code 2 and one line naming the field (or the file),
never a traceback, and nothing of the closed loop is compiled (issue 13, §2)."""
from __future__ import annotations

import json
import math
import string
import tomllib

import pytest
from conftest import EAGER_HELPERS, CompileWatch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxhybrid.tune import falsify as falsify_search
from jaxhybrid.app import cli, config, reproduce, sweep, tune
from jaxhybrid.sweep import uncertainty as unc

SCHEMAS = {**config.SCHEMA, "sweep": sweep.SWEEP_SCHEMA, "tune": tune.TUNE_SCHEMA, "tune.cost": tune.COST_SCHEMA}
FIELDS = [(sec, k, f) for sec, fields in SCHEMAS.items() for k, f in fields.items()]
SECTIONS = set(config.SCHEMA) | set(sweep.OTHER_SECTIONS)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, (int,)):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def wrong_types(f):
    """Values of a type the field never takes."""
    if f.choices is not None:
        return st.one_of(st.integers(-5, 5), st.floats(allow_nan=False), st.booleans(),
                         st.text(string.ascii_letters, min_size=1, max_size=8).filter(lambda s: s not in f.choices))
    if f.kind == "bool":
        return st.one_of(st.integers(-5, 5), st.text(string.ascii_letters, min_size=1, max_size=6),
                         st.lists(st.booleans(), min_size=1, max_size=3))
    return st.one_of(st.text(string.ascii_letters, min_size=1, max_size=6), st.booleans(),
                     st.dictionaries(st.sampled_from(["a", "b"]), st.integers(0, 3), min_size=1),
                     st.lists(st.text("xy", min_size=1, max_size=2), min_size=1, max_size=3))


def out_of_range(f):
    """A number beyond one end of the field's range (or not finite)."""
    opts = [st.just(math.nan)]
    if f.hi is not None:
        hi = f.hi
        opts.append(st.floats(hi, hi * 10 + 10, exclude_min=not f.hi_open).map(
            lambda x: int(math.ceil(x)) if f.kind == "int" else x).filter(lambda x: f.outside(x)))
        opts.append(st.just(math.inf))
    if f.lo is not None:
        lo = f.lo
        opts.append(st.floats(lo - abs(lo) * 10 - 10, lo, exclude_max=not f.lo_open).map(
            lambda x: int(math.floor(x)) if f.kind == "int" else x).filter(lambda x: f.outside(x)))
    return st.one_of(*opts)


numeric = [(s, k, f) for s, k, f in FIELDS
           if f.choices is None and f.kind != "bool" and (f.lo is not None or f.hi is not None)]
identifier = st.text(string.ascii_lowercase + "_", min_size=2, max_size=12)


@st.composite
def faulty_documents(draw):
    """(TOML text, what the message must name)."""
    kind = draw(st.sampled_from(["wrong_type", "out_of_range", "unknown_key", "unknown_section", "malformed"]))
    if kind == "malformed":
        text = draw(st.sampled_from(["[scenario\nf_d = 1\n", "[gains]\nK_p = = 3\n", "[sweep]\ndraws = [1, \n",
                                     "= 5\n", "[a]\n[a]\n", "[gains]\nK_p = 1\nK_p = 2\n", "x = 'unterminated\n"]))
        return text, "not valid TOML"
    if kind == "unknown_section":
        name = draw(identifier.filter(lambda s: s not in SECTIONS))
        return f"[{name}]\nx = 1\n", f"[{name}]"
    if kind == "unknown_key":
        sec = draw(st.sampled_from(sorted(SCHEMAS)))
        key = draw(identifier.filter(lambda k: k not in SCHEMAS[sec]
                                     and not (sec == "tune" and k in ("gains", "cost"))))
        return f"[{sec}]\n{key} = 1\n", f"{sec}.{key}"
    if kind == "wrong_type":
        sec, key, f = draw(st.sampled_from(FIELDS))
        value = draw(wrong_types(f))
    else:
        sec, key, f = draw(st.sampled_from(numeric))
        value = draw(out_of_range(f))
    return f"[{sec}]\n{key} = {toml_value(value)}\n", f"{sec}.{key}"


def _would_run(*a, **kw):
    raise AssertionError("a faulty document was accepted and would have started work")


@pytest.fixture(scope="module")
def compiles():
    with CompileWatch() as names:
        yield names


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(doc=faulty_documents(), command=st.sampled_from(["config", "reproduce", "sweep", "tune"]))
def test_a_faulty_document_gets_exit_2_naming_the_field(doc, command, tmp_path, capsys, compiles):
    text, needle = doc
    _check_document(text, needle, command, tmp_path, capsys, compiles)


def _check_document(text, needle, command, tmp_path, capsys, compiles):
    """``text`` through ``command``: exit code 2, one line naming ``needle`` and the file, no work."""
    if command == "reproduce" and text.startswith(("[sweep]", "[tune", "[uncertainty")) and needle != "not valid TOML":
        needle = "unknown section [" + text[1:].split("]")[0].split(".")[0] + "]"
    path = tmp_path / "faulty.toml"
    path.write_text(text)
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        assert needle == "not valid TOML"
    argv = [command, "--config", str(path)] + ([] if command == "config" else ["--out", str(tmp_path / "run")])
    capsys.readouterr()
    with pytest.MonkeyPatch.context() as mp:  # a document that were valid must not start a run
        for mod, name in ((sweep.executor, "execute"), (tune, "train"), (reproduce, "run_case"),
                          (sweep, "planned_work"), (falsify_search, "falsify")):
            mp.setattr(mod, name, _would_run)
        code = cli.main(argv)
    assert code == 2, text
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert needle in err and str(path) in err, (needle, err)
    assert not (tmp_path / "run").exists()
    assert set(compiles) <= EAGER_HELPERS, compiles


# ----------------------------------------------------------------------------- [uncertainty] and [task] lists

# Valid arguments per distribution (relative to the nominal value); each fault below breaks one.
UNC_ARGS = {"uniform": {"low": 0.9, "high": 1.1}, "normal": {"mean": 1.0, "std": 0.01},
            "lognormal": {"median": 1.0, "sigma": 0.01},
            "truncnormal": {"mean": 1.0, "std": 0.01, "low": 0.9, "high": 1.1}}
UNC_NAMES = [n for n in unc.DRAWABLE if n not in unc.DYNAMIC_ONLY]  # masses: refused for the kinematic plant
words = st.text(string.ascii_letters, min_size=1, max_size=6)


def not_a_number():
    """An entry no number list takes: text, a boolean, a table, a list of text, an integer beyond
    the float range."""
    return st.one_of(words, st.booleans(), st.dictionaries(st.sampled_from(["a", "b"]), st.integers(0, 3), min_size=1),
                     st.lists(words, min_size=1, max_size=2), st.just(10**400), st.just(-(10**400)))


def bad_argument():
    """A value no distribution argument takes (a scalar or a list shaped as the setting)."""
    return st.one_of(not_a_number(), st.sampled_from([math.nan, math.inf, -math.inf]),
                     st.lists(not_a_number(), min_size=1, max_size=3),
                     st.just([1.0, 1.0, 1.0, 1.0]), st.just([[[[1.0]]]]), st.just([[1.0], 1.0]), st.just([]))


@st.composite
def faulty_uncertainty(draw):
    """(TOML text of an [uncertainty] table with one fault, the field the message must name)."""
    name = draw(st.sampled_from(UNC_NAMES))
    dist = draw(st.sampled_from(sorted(UNC_ARGS)))
    body = {"dist": dist, "mode": draw(st.sampled_from(unc.MODES)), **UNC_ARGS[dist]}
    kind = draw(st.sampled_from(["dist", "mode", "argument", "non_positive", "low_high", "unknown_argument",
                                 "missing_argument", "not_a_table", "estimates", "not_drawable"]))
    field = f"uncertainty.{name}"
    if kind == "dist":
        body["dist"] = draw(st.one_of(not_a_number(), st.integers(-3, 3),
                                      words.filter(lambda w: w not in unc.DISTRIBUTIONS)))
        field += ".dist"
    elif kind == "mode":
        body["mode"] = draw(st.one_of(not_a_number(), st.integers(-3, 3), words.filter(lambda w: w not in unc.MODES)))
        field += ".mode"
    elif kind == "argument":
        k = draw(st.sampled_from(sorted(UNC_ARGS[dist])))
        body[k] = draw(bad_argument())
        field += f".{k}"
    elif kind == "non_positive" and dist in ("normal", "lognormal", "truncnormal"):
        k = draw(st.sampled_from([k for k in ("std", "sigma", "median") if k in body]))
        body[k] = draw(st.floats(-10.0, 0.0))
        field += f".{k}"
    elif kind == "low_high" and "low" in body:
        body["low"] = draw(st.floats(1.1, 10.0))
        field += ".low"
    elif kind == "unknown_argument":
        k = draw(identifier.filter(lambda k: k not in ("dist", "mode", *UNC_ARGS[dist])))
        body[k] = 1.0
        field += f".{k}"
    elif kind == "missing_argument":
        body.pop(draw(st.sampled_from(sorted(UNC_ARGS[dist]))))
    elif kind == "not_a_table":
        return f"[uncertainty]\n{name} = {toml_value(draw(st.one_of(not_a_number(), st.floats(-1, 1))))}\n", field
    elif kind == "estimates":
        value = draw(st.one_of(not_a_number(), st.integers(-3, 3), words.filter(lambda w: w not in unc.ESTIMATES)))
        return f"[uncertainty]\nestimates = {toml_value(value)}\n", "uncertainty.estimates"
    elif kind == "not_drawable":
        name = draw(identifier.filter(lambda k: k not in (*unc.DRAWABLE, "estimates")))
        field = f"uncertainty.{name}"
    else:  # non_positive / low_high for a distribution without those arguments: a bad dist instead
        body["dist"] = [dist]
        field += ".dist"
    lines = "".join(f"{k} = {toml_value(v)}\n" for k, v in body.items())
    return f"[uncertainty.{name}]\n{lines}", field


def bad_pair(key):
    """An entry of a list of [a, b] pairs that is not a valid pair of ``key`` (points: [u, v] in
    [-10, 10] m; steps: [t, f] in [0, 1e4])."""
    x = st.floats(0.01, 0.09)
    out = (st.floats(10.5, 1e3) | st.floats(-1e3, -10.5)) if key == "points" else st.floats(-1e3, -0.01)
    return st.one_of(st.tuples(x).map(list), st.tuples(x, x, x).map(list),          # not two entries
                     st.tuples(x, not_a_number()).map(list), st.tuples(not_a_number(), x).map(list),
                     st.tuples(x, x).map(lambda p: [list(p)]), st.tuples(x, x).map(lambda p: [[p[0]], p[1]]),
                     st.tuples(out, x).map(list), st.just([math.nan, 0.05]),
                     not_a_number(), x)                                               # no list at all


@st.composite
def faulty_task_lists(draw):
    """(TOML text of a [task] whose points or steps list has one fault, the field to name)."""
    key = draw(st.sampled_from(["points", "steps"]))
    head = 'path = "waypoints"' if key == "points" else 'force = "steps"'
    good = st.tuples(st.floats(0.01, 0.09), st.floats(0.01, 0.09)).map(list) if key == "points" else \
        st.tuples(st.floats(0.0, 20.0), st.floats(5.0, 20.0)).map(list)
    kind = draw(st.sampled_from(["entry", "not_a_list", "empty", "missing", "rule"]))
    if kind == "missing":
        return f"[task]\n{head}\n", f"task.{key}"
    if kind == "entry":
        pairs = draw(st.lists(good, max_size=3))
        pairs.insert(draw(st.integers(0, len(pairs))), draw(bad_pair(key)))
        value = pairs
    elif kind == "not_a_list":
        value = draw(st.one_of(not_a_number(), st.floats(0.01, 0.09), st.just([0.05, 0.05])))
    elif kind == "empty":
        value = draw(st.sampled_from([[], [[]], [[], []]]))
    elif key == "points":  # the path's rule: no two consecutive points coincide (p(0) = [0, 0] first)
        p = draw(good)
        value = draw(st.sampled_from([[[0.0, 0.0]], [p, p], [p, [0.05, 0.05], [0.05, 0.05]]]))
    else:  # the force profile's rules: increasing times, every force above the contact threshold
        value = draw(st.sampled_from([[[2.0, 15.0], [1.0, 15.0]], [[1.0, 15.0], [1.0, 12.0]], [[1.0, 0.01]],
                                      [[1.0, 15.0], [3.0, 0.0]]]))
    return f"[task]\n{head}\n{key} = {toml_value(value)}\n", f"task.{key}"


_FAULTY_TABLES = dict(doc=st.one_of(faulty_uncertainty(), faulty_task_lists()),
                      command=st.sampled_from(["config", "reproduce", "sweep", "tune", "falsify"]))


# ~0.7 s an example (a sweep's draws are checked): 40 in the default run, 300 with -m slow
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(**_FAULTY_TABLES)
def test_a_faulty_uncertainty_table_or_task_list_gets_exit_2_naming_it(doc, command, tmp_path, capsys, compiles):
    """[uncertainty.*] tables (read by sweep, tune, falsify and config; an unknown section to
    reproduce) and the [task] point and step lists (read by every command)."""
    text, needle = doc
    _check_document(text, needle, command, tmp_path, capsys, compiles)


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(**_FAULTY_TABLES)
def test_many_faulty_uncertainty_tables_and_task_lists_get_exit_2_naming_them(doc, command, tmp_path, capsys,
                                                                               compiles):
    """The default run's property test over more examples."""
    text, needle = doc
    _check_document(text, needle, command, tmp_path, capsys, compiles)
