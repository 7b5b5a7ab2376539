"""The house rules (issue 12), checked without compiling anything: one Plant protocol with one
signature for the three plants, one Loop interface for both loops, the library below ``app``
never printing, the one did-you-mean hint and the one table writer."""
from __future__ import annotations

import csv
import inspect
import math
import sys
from pathlib import Path

import pytest

import jaxhybrid
from jaxhybrid.app import tables
from jaxhybrid.errors import ConfigError, did_you_mean
from jaxhybrid.loop import base, cascade, kinematic, rollout
from jaxhybrid.plants.base import Plant
from jaxhybrid.plants.dynamic import ChainPlant, MjxPlant
from jaxhybrid.plants.kinematic import KinematicPlant
from jaxhybrid.robot.model import paper as _paper

PAPER = _paper()

PLANTS = [KinematicPlant(), ChainPlant("euler"), MjxPlant("euler", 1e-3, "spring")]


@pytest.mark.parametrize("plant", PLANTS, ids=lambda p: type(p).__name__)
def test_every_plant_satisfies_the_one_protocol_with_one_signature(plant):
    assert isinstance(plant, Plant)
    for name in ("init", "observe", "step"):
        want = list(inspect.signature(getattr(Plant, name)).parameters)[1:]  # without self
        assert list(inspect.signature(getattr(plant, name)).parameters) == want, (type(plant).__name__, name)
    hash(plant)  # static: usable inside a jitted loop's static config


def test_both_loops_are_one_interface_selected_by_the_config():
    assert rollout.select(base.LoopConfig(plant="kinematic")) is kinematic.LOOP
    for kind in ("chain", "mjx"):
        assert rollout.select(base.LoopConfig(plant=kind)) is cascade.LOOP
    for loop in (kinematic.LOOP, cascade.LOOP):
        assert isinstance(loop, base.Loop)
        assert all(callable(f) for f in (loop.init, loop.step, loop.record, loop.probe, loop.estimates,
                                         loop.own_adjoint))
        # The step's own reverse mode: both pieces or neither (the rollout runs them, loop.rollout).
        assert (loop.step_with_slopes is None) == (loop.step_vjp is None)
    assert callable(kinematic.LOOP.step_vjp) and cascade.LOOP.step_vjp is None
    assert isinstance(cascade.plant(base.LoopConfig(plant="chain")), ChainPlant)
    assert isinstance(cascade.plant(base.LoopConfig(plant="mjx")), MjxPlant)


def test_step_counts_are_whole_record_periods():
    assert base.step_counts(30.0, 1e-3, 10) == (3000, 30000)
    assert base.step_counts(0.3, 1e-3, 7) == (42, 294)  # cut to whole record periods
    assert base.LoopConfig(duration=0.3, record_every=7).horizon == 294 * 1e-3


def test_the_library_below_app_never_prints():
    root = Path(jaxhybrid.__file__).parent
    offenders = [str(f.relative_to(root)) for part in ("robot", "surface", "control", "plants", "loop", "sweep", "tune")
                 for f in (root / part).glob("*.py") if "print(" in f.read_text()]
    assert offenders == []


def test_did_you_mean_is_the_closest_choice_or_nothing():
    assert did_you_mean("sweps", ["sweep", "tune"], "[{}]") == " (did you mean [sweep]?)"
    assert did_you_mean("rk5", ["rk4", "euler"], "{!r}") == " (did you mean 'rk4'?)"
    assert did_you_mean("zzzz", ["rk4", "euler"]) == ""
    e = ConfigError("gains.K_p = -1: out of range", field="gains.K_p")
    assert isinstance(e, ValueError) and e.field == "gains.K_p"


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError) as info:
        jaxhybrid.resolve_config({"gains": {"K_p": -1.0}})
    assert info.value.field == "gains.K_p"
    with pytest.raises(ConfigError) as info:
        jaxhybrid.resolve_config({"integrator": {"methd": "rk4"}})
    assert info.value.field == "integrator.methd" and "did you mean integrator.method?" in str(info.value)


def test_the_table_writer_round_trips_exactly(tmp_path):
    x = [0.1, 1 / 3, float("nan"), 1e-300, -2.5e17]
    tables.write_columns(tmp_path / "t.csv", {"x": x, "n": [1, 2, 3, 4, 5], "s": list("abcde"),
                                              "b": [True, False, True, False, True]})
    with open(tmp_path / "t.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    back = [float(r["x"]) for r in rows]
    assert all(a == b or (math.isnan(a) and math.isnan(b)) for a, b in zip(x, back))
    assert [int(r["n"]) for r in rows] == [1, 2, 3, 4, 5] and [r["s"] for r in rows] == list("abcde")
    assert [r["b"] for r in rows] == ["True", "False", "True", "False", "True"]
    tables.write_rows(tmp_path / "r.csv", {"a": {"v": 1.5, "w": None}, "b": {"v": 2, "w": "x"}}, index="run")
    assert (tmp_path / "r.csv").read_text() == "run,v,w\na,1.5,\nb,2,x\n"


def _csv_value(text, kind):
    """A CSV cell as the value it stands for (what pandas would read)."""
    if text == "":
        return None
    return {"f": float, "i": int, "b": lambda t: t == "True", "s": str}[kind](text)


def test_a_parquet_table_holds_the_csvs_values(tmp_path):
    """--format parquet: the same table as the CSV, typed (NaN, None, ints, bools, strings,
    float32 from a numpy column), and the file keeps its stem."""
    import numpy as np
    import pyarrow.parquet as pq
    cols = {"x": np.array([0.1, 1 / 3, np.nan, 1e-300, -2.5e17]), "x32": np.array([0.1, 2, 3, np.nan, 5], np.float32),
            "n": np.arange(5, dtype=np.int64), "s": np.array(list("abcde")),
            "b": np.array([True, False, True, False, True]),
            "opt": [1.5, None, float("nan"), 2, None], "name": ["u", None, "w", "x", "y"],
            "mixed": ["a", 1.5, None, 2, True], "none": [None] * 5}
    kinds = {"x": "f", "x32": "f", "n": "i", "s": "s", "b": "b", "opt": "f", "name": "s", "mixed": "s", "none": "f"}
    csv_path = tables.write_columns(tmp_path / "t.csv", cols)
    pq_path = tables.write_columns(tmp_path / "t.csv", cols, "parquet")
    assert csv_path.name == "t.csv" and pq_path.name == "t.parquet"
    back = pq.read_table(pq_path).to_pylist()
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(back) == len(rows) == 5 and list(back[0]) == list(cols)
    for got, want in zip(back, rows):
        for k, kind in kinds.items():
            a, b = got[k], _csv_value(want[k], kind)
            if k == "mixed":  # a column of mixed kinds holds the CSV's text of each cell
                assert a == (None if want[k] == "" else want[k]), (k, a, want[k])
            elif isinstance(b, float) and math.isnan(b):
                assert isinstance(a, float) and math.isnan(a), (k, a)
            else:
                assert a == b and type(a) is type(b), (k, a, b)
    schema = pq.read_schema(pq_path)
    assert str(schema.field("x32").type) == "float" and str(schema.field("n").type) == "int64"
    assert str(schema.field("b").type) == "bool" and str(schema.field("s").type) == "string"
    tables.write_rows(tmp_path / "r", {"a": {"v": 1.5, "w": None}, "b": {"v": 2, "w": "x"}}, index="run", fmt="parquet")
    assert pq.read_table(tmp_path / "r.parquet").to_pylist() == [{"run": "a", "v": 1.5, "w": None},
                                                                 {"run": "b", "v": 2.0, "w": "x"}]


def test_a_parquet_table_is_written_atomically(tmp_path, monkeypatch):
    """Through files.write_atomic (a temporary file, then the rename), as every file is."""
    from jaxhybrid import files
    real, renamed = files.os.replace, []
    monkeypatch.setattr(files.os, "replace", lambda a, b: (renamed.append(Path(b).name), real(a, b)))
    tables.write_columns(tmp_path / "t", {"x": [1.0, 2.0]}, "parquet")
    assert renamed == ["t.parquet"] and [p.name for p in tmp_path.iterdir()] == ["t.parquet"]


def test_the_table_format_is_checked_before_any_work(monkeypatch):
    assert tables.table_format(None) == "csv" and tables.table_format("parquet") == "parquet"
    with pytest.raises(ConfigError, match=r"--format 'parquett': unknown table format \(did you mean 'parquet'\?\); "
                                          r"allowed: csv, parquet") as info:
        tables.table_format("parquett")
    assert info.value.field == "--format"
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # as if pyarrow were not installed
    with pytest.raises(ConfigError, match=r"--format parquet: needs pyarrow.*pip install 'jaxhybrid\[parquet\]'"):
        tables.table_format("parquet")
    assert tables.table_format("csv") == "csv"


def test_the_kinematic_plants_sampled_step_is_exact_for_u_held(x64):
    """theta + dt u (eq. 5 with u held), and the next sample's friction direction is the true
    tool velocity J_p(theta, a_k) u (against central differences of the forward kinematics)."""
    import jax.numpy as jnp
    import numpy as np

    from jaxhybrid.robot import kinematics
    cfg = jaxhybrid.resolve_config({"integrator": {"dtype": "float64"}})
    _, _, draw = jaxhybrid.build(cfg)
    plant = KinematicPlant()
    state = plant.init(draw.truth)
    _, contact = plant.observe(draw.truth, state)
    u = jnp.asarray([0.1, -0.2, 0.3, -0.1, 0.2, 0.05])
    new = plant.step(draw.truth, state, u, contact, 1e-3)
    np.testing.assert_array_equal(new.theta, state.theta + 1e-3 * u)
    h = 1e-6
    p = lambda s: kinematics.tool_position(PAPER, state.theta + s * u, draw.truth.a_k)
    np.testing.assert_allclose(new.v_tool, (p(h) - p(-h)) / (2 * h), rtol=1e-8, atol=1e-12)
