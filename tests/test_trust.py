"""Results people can trust (issue 13): a run folder never mixes runs (chunk manifests, the
provenance of versions and machine), the multi-process grid and its peer timeout, atomic
writes, the bounds on work, the dry run, the XLA flag probe, and "no compilation before a
config error". None of these tests compiles a program (a listener on XLA's compile event
checks it where it is the claim)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tracemalloc
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import expect_exit_2

from jaxhybrid import files, provenance
from jaxhybrid.app import bench, cli, sweep, tune, xla_flags
from jaxhybrid.errors import ConfigError, RunError
from jaxhybrid.sweep import block, executor, store
from jaxhybrid.tune import optimizer

SMALL = {"integrator": {"duration": 2.0}, "metrics": {"steady_start": 1.0},
         "sweep": {"draws": 12, "block": 4, "series_dt": 0.5}}

# ----------------------------------------------------------------------------- compile events

def test_the_compile_watch_sees_a_program(compiled):
    """The no_compile fixture can fail: a fresh jitted function is seen by its name."""
    def fresh_program(x):
        return x * 3.0 + 0.123
    jax.jit(fresh_program)(np.float32(1.0)).block_until_ready()
    assert "fresh_program" in compiled


_fails = expect_exit_2


def _toml(path: Path, d: dict) -> Path:
    from jaxhybrid.app import config
    body = "".join(config.to_toml({sec: tab}) + "\n" for sec, tab in d.items())
    path.write_text(body)
    return path


# ----------------------------------------------------------------------------- chunk manifests

@pytest.fixture(scope="module")
def small():
    sw = sweep.resolve(SMALL)
    p = block.plan(sw)
    return sw._replace(settings={**sw.settings, "block": p.block}), p


def _arrays(a, b):
    return {"index": np.arange(a, b), "m.peak_xi_m": np.zeros(b - a)}


def test_a_chunk_without_the_runs_manifest_is_refused(tmp_path, capsys, no_compile):
    cfg = _toml(tmp_path / "s.toml", SMALL)
    out = tmp_path / "s"
    (out / "chunks").mkdir(parents=True)
    np.savez(out / "chunks" / "000000000-000000004.npz", **_arrays(0, 4))  # hand-made, as in the issue
    _fails(capsys, ["sweep", "--config", str(cfg), "--out", str(out), "--quiet"],
           "000000000-000000004.npz", "without a run manifest")
    assert not (out / "draws.csv").exists() and not (out / "summary.json").exists()


def test_a_chunk_of_another_run_or_range_is_refused(tmp_path, small):
    sw, p = small
    out = tmp_path / "s"
    fp = sweep.fingerprint(sw)
    other = store.ChunkStore(out, "0123456789abcdef").create()
    other.write(0, 4, _arrays(0, 4))
    with pytest.raises(RunError, match="a chunk of another sweep"):
        store.ChunkStore(out, fp).missing(12)
    # A reader without the config accepts one run's chunks, not two runs'.
    assert store.ChunkStore(out).covered() == [(0, 4)]
    store.ChunkStore(out, fp).write(4, 8, _arrays(4, 8))
    with pytest.raises(RunError, match="a chunk of another sweep"):
        store.ChunkStore(out).covered()
    # A chunk file renamed to other draws: its manifest says which draws it holds.
    os.remove(other.path(0, 4))
    os.rename(out / "chunks" / "000000004-000000008.npz", out / "chunks" / "000000000-000000004.npz")
    with pytest.raises(RunError, match="its manifest holds draws 4..8, its name 0..4"):
        store.ChunkStore(out, fp).covered()


def test_a_damaged_chunk_is_refused_by_name(tmp_path):
    (tmp_path / "chunks").mkdir()
    bad = tmp_path / "chunks" / "000000000-000000004.npz"
    bad.write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(RunError, match="unreadable chunk file"):
        store.ChunkStore(tmp_path, "x").covered()
    # A whole manifest over a damaged data member: refused when the draws are read.
    st = store.ChunkStore(tmp_path, "x")
    st.write(0, 4, {"index": np.arange(4), "m.peak_xi_m": np.linspace(1.0, 2.0, 4)})
    raw = bytearray(bad.read_bytes())
    at = raw.find(np.linspace(1.0, 2.0, 4).tobytes())
    raw[at + 3] ^= 0xFF  # one byte of the metric, under the zip's CRC
    bad.write_bytes(bytes(raw))
    with pytest.raises(RunError, match=r"000000000-000000004.npz: an unreadable chunk file \(BadZipFile"):
        store.ChunkStore(tmp_path, "x").load(4)


# ----------------------------------------------------------------------------- provenance

def test_provenance_holds_what_changes_the_numbers():
    prov = provenance.provenance(block=256)
    num = prov["numeric"]
    for k in ("jaxhybrid", "jax", "jaxlib", "mujoco", "mujoco_mjx", "numpy", "XLA_FLAGS",
              "jax_threefry_partitionable", "cpu_isa"):
        assert k in num, k
    import importlib.metadata as md
    assert num["jax"] == md.version("jax") and num["mujoco"] == md.version("mujoco")
    assert num["numpy"] == np.__version__ and num["block"] == 256
    assert num["jax_threefry_partitionable"] == jax.config.jax_threefry_partitionable
    assert num["cpu_isa"].split()[0] == __import__("platform").machine()
    assert provenance.differences(prov, prov) == []
    changed = {"numeric": {**num, "jax": "0.0.1"}}
    assert provenance.differences(changed, prov) == [f"jax: '0.0.1' -> {num['jax']!r}"]


def test_the_device_count_flag_is_not_a_numeric_difference(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--b=1 --xla_force_host_platform_device_count=4 --a=2")
    assert provenance.xla_flags() == "--a=2 --b=1"


def test_a_resume_under_other_versions_is_refused_unless_overridden(tmp_path, small):
    sw, _ = small
    out = tmp_path / "s"
    out.mkdir()
    sweep.pin(out, sw)
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["provenance"]["numeric"]["block"] == sw.settings["block"]
    meta["provenance"]["numeric"]["jaxlib"] = "0.4.1"
    (out / "sweep.json").write_text(json.dumps(meta))
    with pytest.raises(RunError, match=r"jaxlib: '0.4.1' -> .*--ignore-provenance"):
        sweep.pin(out, sw)
    rec = sweep.pin(out, sw, ignore_provenance=True)
    assert rec["earlier_provenance"][0]["numeric"]["jaxlib"] == "0.4.1"
    assert json.loads((out / "sweep.json").read_text())["earlier_provenance"] == rec["earlier_provenance"]


def test_a_folder_without_provenance_and_a_damaged_sweep_json(tmp_path, small):
    sw, _ = small
    out = tmp_path / "s"
    out.mkdir()
    (out / "sweep.json").write_text(json.dumps({"fingerprint": sweep.fingerprint(sw), "block": sw.settings["block"]}))
    with pytest.raises(RunError, match="no provenance recorded"):
        sweep.pin(out, sw)
    assert sweep.pin(out, sw, ignore_provenance=True)["earlier_provenance"] == []
    (out / "sweep.json").write_text('{"fingerprint": ')
    with pytest.raises(RunError, match="sweep.json: unreadable"):
        sweep.pinned_block(out)


def test_the_x64_mode_is_part_of_the_provenance():
    assert provenance.provenance()["numeric"]["jax_enable_x64"] == bool(jax.config.jax_enable_x64)


def test_a_tuning_checkpoint_under_other_versions_is_refused(tmp_path):
    tn = tune.resolve(SMALL, {"tune": {"batch": 2, "iterations": 2}})
    st = tune.setup_of(tn)
    opt, _ = optimizer.make_optimizer(tn.settings)
    s0 = optimizer.start(st, opt)
    fp = tune.fingerprint(tn)
    prov = provenance.provenance(devices=len(jax.devices()))
    old = {"numeric": {**prov["numeric"], "devices": 64}, "machine": {}}
    tune.save_checkpoint(tmp_path / "checkpoint.npz", s0, fp, old)
    with pytest.raises(RunError, match="devices: 64 ->"):
        tune.load_checkpoint(tmp_path / "checkpoint.npz", fp, s0.theta, s0.opt_state, prov)
    state, earlier = tune.load_checkpoint(tmp_path / "checkpoint.npz", fp, s0.theta, s0.opt_state, prov,
                                          ignore_provenance=True)
    assert state.iteration == 0 and earlier == [old]


# ----------------------------------------------------------------------------- multi-process

def test_the_chunk_grid_depends_only_on_the_run(tmp_path, small):
    """Every draw is in exactly one chunk of the grid, whatever the chunk size, and the shards
    of a job array try every chunk, each its own first (the grid has no device count in it:
    the schedule takes none)."""
    from jaxhybrid.sweep import worker
    sw, p = small
    for chunk in (0, 3, 5):
        s = sw._replace(settings={**sw.settings, "chunk": chunk})
        st = store.ChunkStore(tmp_path / f"c{chunk}", "fp")
        sched = executor.schedule(s, p, st)
        assert sorted(d for a, b in sched.chunks for d in range(a, b)) == list(range(12)), chunk
        orders = [worker.claim_order(sched.chunks, sched.chunk, (k, 3)) for k in range(3)]
        assert all(sorted(o) == sched.chunks for o in orders)
        firsts = [o[0] for o in orders if len(sched.chunks) >= 3]
        assert len(set(firsts)) == len(firsts), chunk  # each shard starts on its own chunk


# ----------------------------------------------------------------------------- atomic writes

def test_an_interrupted_write_leaves_the_old_file(tmp_path):
    path = tmp_path / "bench.json"
    files.write_text(path, '{"points": 1}')

    def half_then_killed(fh):
        fh.write(b'{"poin')
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        files.write_atomic(path, half_then_killed)
    assert path.read_text() == '{"points": 1}'
    assert os.listdir(tmp_path) == ["bench.json"]  # no partial temporary left behind


def test_bench_keeps_every_point_it_measured_when_killed(tmp_path, monkeypatch):
    """bench.json is rewritten after each point, through the atomic writer: a kill during the
    third rewrite leaves the two points before it, whole."""
    calls = []

    def point(dtype, batch, *a, **kw):
        return {"scheme": kw.get("scheme"), "dtype": dtype, "batch": batch, "env_steps_per_s": 1.0,
                "compile_s": 0.0, "steps_per_repeat": 1}
    real = files.write_atomic

    def write(path, fn):
        calls.append(Path(path).name)
        if calls.count("bench.json") == 3 and Path(path).name == "bench.json":
            def killed(fh):
                fn(fh)
                raise KeyboardInterrupt  # after the bytes, before the rename
            return real(path, killed)
        return real(path, fn)
    monkeypatch.setattr(bench, "bench_point", point)
    monkeypatch.setattr(files, "write_atomic", write)
    with pytest.raises(KeyboardInterrupt):
        bench.bench(tmp_path, batches=(1, 2, 3), dtypes=("float32",), schemes=("kinematic",), log=lambda s: None)
    recs = json.loads((tmp_path / "bench.json").read_text())
    assert [r["batch"] for r in recs] == [1, 2]


def test_reproduce_writes_through_the_atomic_writer(tmp_path, monkeypatch):
    """Every file of a reproduce run folder is written by files.write_atomic (a temporary file,
    then the rename): the run is stubbed, the writes are real."""
    from jaxhybrid.app import reproduce
    written = []
    real = os.replace
    monkeypatch.setattr(files.os, "replace", lambda a, b: (written.append(Path(b).name), real(a, b)))
    fake = ({"status": "ok", "t_contact_s": 1.0}, {"t": np.zeros(3)})
    monkeypatch.setattr(reproduce, "run_case", lambda cfg: fake)
    reproduce.reproduce(tmp_path, runs=["paper"], figures=False, log=lambda s: None)
    from jaxhybrid.app import run_folder
    assert sorted(written) == sorted(p.name for p in tmp_path.iterdir() if p.name != run_folder.LOCK)
    assert set(written) == {"config.toml", "metrics.json", "metrics.csv", "timeseries.npz", "report.md",
                            run_folder.MARKER}


def test_figures_videos_and_mjcf_go_through_the_atomic_writer(tmp_path, monkeypatch):
    """The figures' one writer, the video writer and write_mjcf put complete files in place by
    rename (files.commit): a cut run leaves the old file or the new one."""
    import matplotlib.pyplot as plt
    from jaxhybrid.app import encode, figures
    from jaxhybrid.robot import mjcf
    written = []
    real = os.replace
    monkeypatch.setattr(files.os, "replace", lambda a, b: (written.append(Path(b).name), real(a, b)))
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    figures.save(fig, tmp_path, "fig.png")
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    encode.write_video(tmp_path / "v.gif", [np.zeros((16, 16, 3), np.uint8)] * 2, 10.0, (16, 16))
    mjcf.write_mjcf(tmp_path / "arm.xml", [0.3, 0.2, 0.1])
    assert written == ["fig.png", "v.gif", "arm.xml"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["arm.xml", "fig.png", "v.gif"]  # no temporary left


# ----------------------------------------------------------------------------- bounds on work

@pytest.mark.parametrize("over, field", [
    ({"integrator": {"dt": 1e-9}}, "integrator.dt"),
    ({"integrator": {"dt": 1e-4, "duration": 3600.0, "record_every": 1}}, "integrator.record_every"),
])
def test_horizons_beyond_the_bounds_are_refused(over, field, no_compile):
    from jaxhybrid.app import config
    with pytest.raises(ConfigError, match="allowed: at most") as e:
        config.resolve(over)
    assert e.value.field == field


def test_the_bound_on_steps_is_the_one_the_schema_documents():
    """1e8 steps at 1e-3 s is 1e5 s: the schema's longest horizon (3600 s) at dt = 1e-3 passes,
    and the bound is hit exactly past MAX_STEPS."""
    from jaxhybrid.app import config
    config.resolve({"integrator": {"duration": 3600.0, "record_every": 10}})
    dt = 3600.0 / config.MAX_STEPS
    config.resolve({"integrator": {"dt": dt, "duration": 3600.0, "record_every": 1000}})
    with pytest.raises(ConfigError, match="integrator.dt"):
        config.resolve({"integrator": {"dt": dt / 2, "duration": 3600.0, "record_every": 1000}})


def test_a_block_over_the_memory_budget_is_refused(small, no_compile):
    sw, p = small
    lane, _ = block.lane_bytes(p.config, p.params, p.nominal, p.basis, p.stride)
    budget = 64.0  # MiB: the 2-s horizon's lane is ~10 kB, so 65536 lanes need ~0.6 GiB
    fits = int(budget * 2**20 // lane)
    assert fits < 65536
    big = sw._replace(settings={**sw.settings, "block": 65536, "memory_budget_mb": budget})
    with pytest.raises(ConfigError, match=rf"allowed: block <= {fits}") as e:
        block.plan(big)
    assert e.value.field == "sweep.block"
    block.plan(big._replace(settings={**big.settings, "block": fits}))  # the bound itself passes


def test_a_sweep_too_large_for_its_results_is_refused_before_any_work(tmp_path, capsys, no_compile):
    cfg = _toml(tmp_path / "s.toml", SMALL)
    _fails(capsys, ["sweep", "--config", str(cfg), "--draws", "100000000", "--out", str(tmp_path / "s")],
           "sweep.draws = 100000000", "results_memory_mb", "allowed: draws <=")
    assert not (tmp_path / "s").exists()


def _peak_check(sw, n):
    tracemalloc.start()
    sweep.check(sw._replace(settings={**sw.settings, "draws": n}), range(n))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def test_the_draws_are_checked_in_slices_in_bounded_memory(small, monkeypatch):
    sw, _ = small
    # 16x the draws, the same peak (one slice's values): unsliced it would grow 16x.
    small_peak, big_peak = _peak_check(sw, sweep.CHECK_SLICE), _peak_check(sw, 16 * sweep.CHECK_SLICE)
    assert big_peak < 1.5 * small_peak, (small_peak, big_peak)
    # A bad draw is reported by its own index from whichever slice holds it.
    bad = sweep.resolve(SMALL, {"uncertainty": {"stiffness": {"dist": "normal", "mode": "absolute",
                                                               "mean": 1e4, "std": 1e5}}})
    with pytest.raises(ConfigError) as whole:
        sweep.check(bad, range(12))
    monkeypatch.setattr(sweep, "CHECK_SLICE", 4)
    with pytest.raises(ConfigError) as sliced:
        sweep.check(bad, range(12))
    assert str(sliced.value) == str(whole.value)


def test_all_zero_cost_weights_are_refused(no_compile):
    zero = {k: 0.0 for k in tune.COST_SCHEMA}
    with pytest.raises(ConfigError, match="every weight is 0") as e:
        tune.resolve({"tune": {"cost": zero}})
    assert e.value.field == "tune.cost"


@pytest.mark.parametrize("argv, needle", [
    (["--seconds", "nan"], "--seconds nan"), (["--seconds", "0"], "--seconds 0.0"),
    (["--batches", "1", "1000000"], "--batches"), (["--repeats", "100000"], "--repeats 100000"),
])
def test_bench_bounds_before_compiling(tmp_path, capsys, argv, needle, no_compile):
    _fails(capsys, ["bench", "--out", str(tmp_path / "b"), *argv], needle)
    assert not (tmp_path / "b").exists()


# ----------------------------------------------------------------------------- dry run

def test_config_dry_run_of_a_sweep_file(tmp_path, capsys, no_compile):
    cfg = _toml(tmp_path / "s.toml", SMALL)
    assert cli.main(["config", "--config", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "[sweep]" in out and "planned work" in out
    work = {line.split("=")[0].strip("# ").strip(): line.split("=", 1)[1].strip()
            for line in out.splitlines() if line.startswith("#   ")}
    assert work["draws"] == "12" and work["block"] == "4" and work["blocks"] == "3"
    assert int(work["steps_per_draw"]) == 2000 and int(work["env_steps"]) == 24000
    assert float(work["estimated_s"]) > 0 and float(work["memory_per_device_mib"]) > 0


def test_config_dry_run_of_a_tune_file_and_its_errors(tmp_path, capsys, no_compile):
    cfg = _toml(tmp_path / "t.toml", {**SMALL, "tune": {"batch": 3, "iterations": 2, "heldout_draws": 8}})
    assert cli.main(["config", "--config", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "[tune]" in out and "training_draws = 3" in out and "heldout_draws = 8" in out
    bad = _toml(tmp_path / "b.toml", {**SMALL, "tune": {"batch": 0}})
    _fails(capsys, ["config", "--config", str(bad)], str(bad), "tune.batch = 0")


def test_config_without_a_file_lists_the_sweep_and_tune_settings(capsys):
    assert cli.main(["config"]) == 0
    out = capsys.readouterr().out
    for name in ("[sweep]", "memory_budget_mb", "results_memory_mb", "[tune]", "[tune.cost]", "[integrator]"):
        assert name in out, name


# ----------------------------------------------------------------------------- XLA flag probe

def test_the_probe_refuses_an_unknown_flag_and_accepts_the_codegen_flag():
    assert not xla_flags.probe("--xla_this_flag_does_not_exist=1")
    assert xla_flags.probe(xla_flags.CPU_CODEGEN_FLAGS)  # the pinned jaxlib still knows it


def test_the_small_loop_threshold_joins_a_users_extra_options_and_keeps_theirs():
    from jaxhybrid.loop.devices import SMALL_LOOP_BYTES as B, SMALL_LOOP_OPTION as O, with_small_loops as small
    assert small("") == f"--xla_backend_extra_options={O}={B}"
    assert small("--a=1 --xla_backend_extra_options=k=v") == f"--a=1 --xla_backend_extra_options=k=v,{O}={B}"
    assert small(small("--a=1")) == small("--a=1")  # once
    assert small(f"--xla_backend_extra_options={O}=5") == f"--xla_backend_extra_options={O}=5"  # the user's


def test_the_fixed_parallelism_pass_joins_a_users_disabled_passes():
    from jaxhybrid.loop.devices import FIXED_PARALLELISM_PASS as P, with_fixed_parallelism as fix
    assert fix("") == f"--xla_disable_hlo_passes={P}"
    assert fix("--a=1 --xla_disable_hlo_passes=foo,bar") == f"--a=1 --xla_disable_hlo_passes=foo,bar,{P}"
    assert fix(fix("--a=1")) == fix("--a=1") == f"--a=1 --xla_disable_hlo_passes={P}"  # once


_PARTITIONS = ("import os, sys, json; import jaxhybrid\n"
               "if sys.argv[1] == 'on': jaxhybrid.use_cpu_cores()\n"
               "if sys.argv[1] == 'small': jaxhybrid.use_cpu_cores(small_loop_bytes=1 << 20)\n"
               "import jax, jax.numpy as jnp\n"
               "f = jax.jit(lambda x: jnp.sin(x) * 2 + jnp.cos(x))\n"
               "text = f.lower(jnp.ones((1024, 1024), jnp.float32)).compile().as_text()\n"
               "g = jax.jit(lambda x: jax.lax.fori_loop(0, 10, lambda i, x: jnp.sin(x) * 2 + x[::-1], x))\n"
               "small = g.lower(jnp.ones(4096, jnp.float32)).compile().as_text()\n"
               "print(json.dumps(['outer_dimension_partitions' in text, 'xla_cpu_small_call' in small,\n"
               "                  os.environ.get('XLA_FLAGS', '')]))")


@pytest.mark.parametrize("setup", ["on", "off", "small"])
def test_no_loop_is_cut_by_the_thread_count_once_cores_are_set_up(setup):
    """XLA:CPU cuts a large loop into parallel tasks by the process's thread count (NPROC, else
    the usable cores), which changes float32 round-off with the machine. After
    ``use_cpu_cores`` (what the CLI and the tests run) no loop of a compiled program is cut, with
    four threads asked for; without it, the same program is (so the check can fail). And a loop
    over 16 KiB of buffers runs as one kernel (an ``xla_cpu_small_call``) with
    ``small_loop_bytes`` = 1 MiB, as thunks without it (XLA's own threshold is 1 KiB)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["NPROC"] = "4"
    r = subprocess.run([sys.executable, "-c", _PARTITIONS, setup], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    cut, one_kernel, flags = json.loads(r.stdout.strip().splitlines()[-1])
    assert cut == (setup == "off"), flags
    assert one_kernel == (setup == "small"), flags


def test_a_rejected_flag_is_left_out_and_said_once(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXHYBRID_CACHE_DIR", str(tmp_path))
    asked = []
    probe = lambda flag: asked.append(flag) or False
    assert xla_flags.accepted("--xla_gone=false", probe) is False
    assert xla_flags.accepted("--xla_gone=false", probe) is False  # cached: asked once
    assert asked == ["--xla_gone=false"]
    # A fresh process whose XLA "rejects" the codegen flag: it starts without it, says so once.
    code = ("import os, json, pathlib; from jaxhybrid.app import xla_flags as x; "
            "x.probe = lambda f: False; n = x.setup_devices(); import jax; jax.devices(); "
            "print(json.dumps([n, os.environ.get('XLA_FLAGS', '')]))")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAXHYBRID_CACHE_DIR"] = str(tmp_path / "fresh")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    n, flags = json.loads(r.stdout.strip().splitlines()[-1])
    assert "fusion_emitters" not in flags and n >= 1
    assert r.stderr.count("does not accept --xla_cpu_use_fusion_emitters=false") == 1
