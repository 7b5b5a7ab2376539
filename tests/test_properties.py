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

from jaxhybrid.app import cli, config, reproduce, sweep, tune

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


numeric = [(s, k, f) for s, k, f in FIELDS if f.choices is None and f.kind != "bool" and (f.lo is not None or f.hi is not None)]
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
        key = draw(identifier.filter(lambda k: k not in SCHEMAS[sec] and not (sec == "tune" and k in ("gains", "cost"))))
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
    if command == "reproduce" and text.startswith(("[sweep]", "[tune")) and needle != "not valid TOML":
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
                          (sweep, "planned_work")):
            mp.setattr(mod, name, _would_run)
        code = cli.main(argv)
    assert code == 2, text
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert needle in err and str(path) in err, (needle, err)
    assert not (tmp_path / "run").exists()
    assert set(compiles) <= EAGER_HELPERS, compiles
