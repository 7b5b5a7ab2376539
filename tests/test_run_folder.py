"""One run per folder under any race (issue 30, item 1) and the write errors of item 3: the
run-kind marker every command checks, the exclusive lock a run holds on its folder (tested with
real concurrent processes over many trials), ``--out ""``, unwritable folders, a full disk.

Only the disk-full test computes (a tiny sweep, in a subprocess); the others are refused before
anything compiles."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import expect_exit_2

from jaxhybrid.app import run_folder
from jaxhybrid.errors import RunError

REPO = Path(__file__).resolve().parents[1]
BASE = "[integrator]\nduration = 0.3\n[metrics]\nsteady_start = 0.1\n"
TUNE = BASE + "[tune]\niterations = 1\nbatch = 2\nheldout_draws = 0\n"


def _cfg(tmp_path, text=BASE, name="base.toml") -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _commands(tmp_path, out) -> list[list[str]]:
    """Every command that writes a run folder, each pointed at ``out``."""
    return [["reproduce", "--config", _cfg(tmp_path), "--out", out, "--no-figures"],
            ["sweep", "--config", _cfg(tmp_path), "--draws", "4", "--out", out, "--quiet", "--no-figures"],
            ["tune", "--config", _cfg(tmp_path, TUNE, "tune.toml"), "--out", out, "--quiet", "--no-figures"],
            ["bench", "--out", out, "--schemes", "kinematic", "--batches", "1", "--dtypes", "float32"]]


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- --out and kinds

@pytest.mark.parametrize("i", range(4))
def test_an_empty_out_is_refused(tmp_path, capsys, i, no_compile, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = _commands(tmp_path, "")[i]
    before = sorted(os.listdir(tmp_path))
    expect_exit_2(capsys, argv, "--out ''", "current folder")
    assert sorted(os.listdir(tmp_path)) == before  # nothing written into the current folder


@pytest.mark.parametrize("kind,files", [
    ("sweep", {run_folder.MARKER: '{"kind": "sweep", "format": 1}\n'}),
    ("tune", {run_folder.MARKER: '{"kind": "tune", "format": 1}\n'}),
    ("reproduce", {run_folder.MARKER: '{"kind": "reproduce", "format": 1}\n'}),
    # folders of earlier versions (no marker): the file only that command writes
    ("sweep", {"sweep.json": "{}", "config.toml": "# a sweep\n", "report.md": "# a sweep\n"}),
    ("tune", {"tune.json": "{}", "config.toml": "# a tune\n", "report.md": "# a tune\n"}),
    ("reproduce", {"metrics.json": "{}", "config.toml": "# a reproduce\n", "report.md": "# a reproduce\n"}),
])
def test_commands_never_write_into_another_commands_folder(tmp_path, capsys, kind, files, no_compile):
    out = tmp_path / "run"
    out.mkdir()
    for name, text in files.items():
        (out / name).write_text(text)
    before = _snapshot(out)
    for argv in _commands(tmp_path, str(out)):
        if argv[0] == kind or (argv[0] == "bench" and kind != "reproduce"):
            continue  # the same kind is the resume path (a bench is checked against one kind, enough)
        expect_exit_2(capsys, argv, f"holds a `jaxhybrid {kind}` run", f"`jaxhybrid {argv[0]}`")
        assert _snapshot(out) == before, argv[0]  # config.toml and report.md untouched


def test_the_marker_is_written_once_a_run_claims_its_folder(tmp_path):
    with run_folder.claim(tmp_path / "a", "sweep") as c:
        assert c.kind == "sweep" and c.stale is None
        assert json.loads((tmp_path / "a" / run_folder.MARKER).read_text())["kind"] == "sweep"
        rec = json.loads((tmp_path / "a" / run_folder.LOCK).read_text())
        assert rec["pid"] == os.getpid() and rec["kind"] == "sweep"
    assert (tmp_path / "a" / run_folder.LOCK).read_text() == ""  # released cleanly: no record left
    assert run_folder.folder_kind(tmp_path / "a") == "sweep"
    with pytest.raises(RunError, match="holds a `jaxhybrid sweep` run"):
        with run_folder.claim(tmp_path / "a", "tune"):
            pass


# ----------------------------------------------------------------------------- the lock

def test_a_run_into_a_folder_in_use_is_refused_naming_its_holder(tmp_path, capsys, no_compile):
    """Any second run into a held folder, of the same configuration or not, through every command."""
    for argv in _commands(tmp_path, str(tmp_path / "held")):
        kind = argv[0]
        with run_folder.claim(tmp_path / "held", kind):
            expect_exit_2(capsys, argv, "in use by", f"pid {os.getpid()}", "one run per folder")
        with contextlib.suppress(FileNotFoundError):
            (tmp_path / "held" / run_folder.MARKER).unlink()  # the next command's kind


RACER = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    from jaxhybrid.app import run_folder
    from jaxhybrid.errors import RunError
    root, me, trials = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
    print("ready", flush=True)
    while not (root / "go").exists():
        time.sleep(0.01)
    t0 = float((root / "go").read_text())
    held, refused = {}, []
    for k in range(trials):
        while time.time() < t0 + 0.4 * k:
            pass
        try:
            with run_folder.claim(root / f"trial{k}", "sweep"):
                t_in = time.time()
                (root / f"trial{k}" / "owner").write_text(me)
                time.sleep(0.25)  # while held, nobody else may claim or write
                assert (root / f"trial{k}" / "owner").read_text() == me
                held[k] = (t_in, time.time())
        except RunError as exc:
            assert "in use by" in str(exc) and "one run per folder" in str(exc), exc
            refused.append(k)
    print(json.dumps({"held": held, "refused": refused}))
""")


def test_one_run_per_folder_under_real_races(tmp_path):
    """4 processes race for each of 20 fresh folders at the same instant. In every trial the
    times the folder was held never overlap (nobody claimed it or wrote into it while another
    held it), and the races were real: most attempts were refused as "in use"."""
    procs, trials = 4, 20
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    ps = [subprocess.Popen([sys.executable, "-c", RACER, str(tmp_path), str(i), str(trials)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
          for i in range(procs)]
    for p in ps:  # every racer imported (jax, mujoco), then all start together
        assert p.stdout.readline().strip() == "ready"
    (tmp_path / "go").write_text(str(time.time() + 0.3))
    outs = [p.communicate(timeout=180) for p in ps]
    assert all(p.returncode == 0 for p in ps), [o[1][-2000:] for o in outs]
    res = [json.loads(o[0].strip().splitlines()[-1]) for o in outs]
    for k in range(trials):
        spans = sorted(r["held"][str(k)] for r in res if str(k) in r["held"])
        assert spans, k  # somebody got it
        assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:])), (k, spans)  # one at a time
    refused = sum(len(r["refused"]) for r in res)
    assert refused >= trials, refused  # contention happened: at least one refusal a trial on average


def test_a_lock_left_by_a_killed_run_is_taken_over_and_reported_stale(tmp_path):
    holder = textwrap.dedent("""
        import sys, time
        from jaxhybrid.app import run_folder
        with run_folder.claim(sys.argv[1], "sweep"):
            print("held", flush=True)
            time.sleep(600)
    """)
    p = subprocess.Popen([sys.executable, "-c", holder, str(tmp_path / "run")], stdout=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert p.stdout.readline().strip() == "held"
        with pytest.raises(RunError, match=f"in use by `jaxhybrid sweep` \\(pid {p.pid} on host"):
            with run_folder.claim(tmp_path / "run", "sweep"):
                pass
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=30)
        with run_folder.claim(tmp_path / "run", "sweep") as c:  # the OS released it: taken over
            assert c.stale is not None and c.stale["pid"] == p.pid
    finally:
        p.kill()


# ----------------------------------------------------------------------------- unwritable outputs

def _mount(target: Path, *options) -> bool:
    target.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(target)],
                       capture_output=True)
    return r.returncode == 0


@contextlib.contextmanager
def mounted(target: Path, *options):
    if os.geteuid() != 0 or not _mount(target, *options):
        pytest.skip("mounting a tmpfs needs root (CI and the dev machines run as root)")
    try:
        yield target
    finally:
        subprocess.run(["umount", "-l", str(target)], capture_output=True)


def test_paths_that_cannot_be_a_run_folder(tmp_path, capsys, no_compile):
    (tmp_path / "afile").write_text("x")
    os.symlink(tmp_path / "loop1", tmp_path / "loop2")
    os.symlink(tmp_path / "loop2", tmp_path / "loop1")
    os.symlink(tmp_path / "nowhere" / "x", tmp_path / "dangling")
    cases = {"afile/run": "afile is a file, not a folder", "loop1": "a symbolic link loop",
             "loop1/run": "a symbolic link loop", "dangling": "a symbolic link to a missing target"}
    for i, (rel, needle) in enumerate(cases.items()):
        argv = _commands(tmp_path, str(tmp_path / rel))[i % 3]
        expect_exit_2(capsys, argv, needle)


def test_an_immutable_or_read_only_folder(tmp_path, capsys, no_compile):
    imm = tmp_path / "imm"
    imm.mkdir()
    if subprocess.run(["chattr", "+i", str(imm)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i needs root and a filesystem with attributes")
    try:
        for argv in _commands(tmp_path, str(imm / "run"))[:3] + _commands(tmp_path, str(imm))[:3]:
            expect_exit_2(capsys, argv, "cannot write there", "give a folder you can write")
    finally:
        subprocess.run(["chattr", "-i", str(imm)])
    with mounted(tmp_path / "ro", "ro", "size=64k") as ro:
        for argv in _commands(tmp_path, str(ro / "run"))[:3]:
            expect_exit_2(capsys, argv, "Read-only file system")


def test_a_write_error_mid_run_is_one_line(tmp_path, capsys, monkeypatch, no_compile):
    """An OSError from the run's own writes (here: the first, reproduce's config.toml) is the one line."""
    import errno
    from jaxhybrid.app import reproduce

    def full(path, text):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    monkeypatch.setattr(reproduce, "write_text", full)
    expect_exit_2(capsys, _commands(tmp_path, str(tmp_path / "s"))[0], "disk full", "config.toml",
                  "rerun the same command")


SWEEP = BASE + "[sweep]\nseries_dt = 0.1\n"


BUSY = textwrap.dedent("""
    import sys, threading, time
    import jax, jax.numpy as jnp
    from jax import lax
    from jaxhybrid.app import cli

    def busy():  # a device worker: back and forth between Python and XLA, as the sweep's are
        f = jax.jit(lambda x: lax.fori_loop(0, 200_000, lambda i, v: v * 1.0000001 + 1e-9, x))
        while True:
            f(jnp.ones(64)).block_until_ready()

    def main(argv=None):  # a command that stops with an error while its workers still compute
        for _ in range(2):
            threading.Thread(target=busy, daemon=True).start()
        time.sleep(1.5)
        return 2
    cli.main = main
    cli.entry()
""")


def test_the_console_script_ends_cleanly_while_device_threads_compute(tmp_path):
    """A run stopped by an error (a full disk) with its device threads still inside XLA: the
    console script exits with the command's code. A plain interpreter exit aborts there in C++
    ("terminate called ... FATAL: exception not rethrown", rc 134: the full-disk sweep of issue 30)."""
    r = subprocess.run([sys.executable, "-c", BUSY], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2 and "terminate called" not in r.stderr, (r.returncode, r.stderr[-2000:])


@pytest.mark.slow  # three real sweeps in subprocesses (~1.5 min alone, 4.5 on a busy machine); the default
# run has the one-line write error (above) and the console script's clean exit with busy threads
def test_a_full_disk_is_one_line_and_the_run_resumes_to_the_same_numbers(tmp_path):
    """A real process on a 64-KiB tmpfs: the disk fills after a few chunks (exit 2, one line, no
    C++ abort: rc 134 before), the chunks written are intact, and after space is freed the same
    command finishes with the numbers of an uninterrupted run."""
    env = {**os.environ, "JAXHYBRID_COMPILE_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(REPO)}
    cfg = _cfg(tmp_path, SWEEP)
    argv = lambda out: [sys.executable, "-m", "jaxhybrid.app.cli", "sweep", "--config", cfg, "--draws", "48",
                        "--block", "4", "--chunk", "4", "--seed", "3", "--out", str(out), "--quiet", "--no-figures"]
    ref = subprocess.run(argv(tmp_path / "ref"), capture_output=True, text=True, env=env, timeout=600)
    assert ref.returncode == 0, ref.stderr[-3000:]
    with mounted(tmp_path / "disk", "size=64k") as disk:
        r = subprocess.run(argv(disk / "run"), capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr and "disk full" in r.stderr, r.stderr
        chunks = sorted((disk / "run" / "chunks").glob("*.npz"))
        assert 0 < len(chunks) < 12
        subprocess.run(["mount", "-o", "remount,size=8m", str(disk)], check=True)
        r = subprocess.run(argv(disk / "run"), capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        from jaxhybrid.app import sweep
        a, b = sweep.load(tmp_path / "ref"), sweep.load(disk / "run")
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow  # 7 trials of two real sweeps each: ~2-4 min; its default-run siblings are the races above
def test_two_sweeps_started_at_once_into_one_folder_never_mix(tmp_path):
    """The issue's repro: seed 7 and seed 8 at the same moment into one --out, 7 trials. One run
    ends 0 and owns everything in the folder; the other exits 2 (the folder is in use, or holds
    the other sweep) without writing."""
    env = {**os.environ, "JAXHYBRID_COMPILE_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(REPO)}
    cfg = _cfg(tmp_path, SWEEP)
    argv = lambda seed, out: [sys.executable, "-m", "jaxhybrid.app.cli", "sweep", "--config", cfg, "--draws", "16",
                              "--block", "8", "--chunk", "8", "--seed", str(seed), "--out", str(out), "--quiet",
                              "--no-figures"]
    from jaxhybrid.app import sweep
    for trial in range(7):
        out = tmp_path / f"X{trial}"
        ps = {seed: subprocess.Popen(argv(seed, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=env) for seed in (7, 8)}
        res = {seed: (p.wait(timeout=600), p.stderr.read()) for seed, p in ps.items()}
        codes = sorted(rc for rc, _ in res.values())
        assert codes == [0, 2], (trial, res)
        winner = next(seed for seed, (rc, _) in res.items() if rc == 0)
        loser_err = next(err for rc, err in res.values() if rc == 2)
        assert "in use by" in loser_err or "another configuration" in loser_err, loser_err
        import tomllib
        assert tomllib.loads((out / "config.toml").read_text())["sweep"]["seed"] == winner
        rows = sweep.load(out)  # every chunk of the fingerprint in sweep.json, i.e. the winner's
        summary = json.loads((out / "summary.json").read_text())
        assert summary["draws"] == len(rows["index"]) == 16
