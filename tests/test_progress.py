"""The sweep's progress bar (tqdm, app/progress.py): the first line, done/total draws, draws/s and
ETA, one redrawn line on a terminal, whole lines about every 10 % in a log file, nothing when
quiet. Nothing is compiled here."""
from __future__ import annotations

import io
import re

from jaxhybrid.app.progress import Progress


class Terminal(io.StringIO):
    def isatty(self):
        return True


def _feed(bar, total, step=1):
    for done in range(step, total + 1, step):
        bar.progress_fn(done, total, {"draws_per_s": 0.0, "failures": 0})
    if total % step:
        bar.progress_fn(total, total, {"draws_per_s": 0.0, "failures": 0})
    bar.close()


def test_a_log_file_gets_a_whole_line_about_every_tenth():
    log = io.StringIO()
    _feed(Progress(100, label="sweep run", stream=log), 100)
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert lines[0] == "sweep run: 100 draws to run"
    counts = [int(re.search(r" (\d+)/100 draws ", ln).group(1)) for ln in lines[1:]]
    assert counts == list(range(10, 101, 10)), counts  # a line per tenth, the last once
    assert re.search(r"100/100 draws \[elapsed \d\d:\d\d, ETA \d\d:\d\d, [\d.]+ draws/s\]", lines[-1]), lines[-1]


def test_blocks_larger_than_a_tenth_give_a_line_each_and_a_resume_says_so():
    log = io.StringIO()
    _feed(Progress(60, n_done=40, n_all=100, label="sweep r", stream=log), 60, step=25)
    lines = log.getvalue().splitlines()
    assert lines[0] == "sweep r: 60 draws to run (resuming: 40 of 100 already done)"
    assert [re.search(r" (\d+)/100 draws", ln).group(1) for ln in lines[1:]] == ["65", "90", "100"]


def test_a_terminal_gets_one_redrawn_line():
    tty = Terminal()
    _feed(Progress(50, label="sweep t", stream=tty), 50)
    first, bar, *rest = tty.getvalue().split("\n")
    assert first == "sweep t: 50 draws to run" and rest == [""]  # the bar's one line, ended at close
    assert bar.startswith("\r") and bar.count("\r") >= 2  # redrawn in place
    assert "50/50 draws" in bar.split("\r")[-1] and "ETA" in bar and "draws/s" in bar


def test_quiet_prints_nothing():
    for stream in (io.StringIO(), Terminal()):
        _feed(Progress(20, n_done=3, n_all=23, enabled=False, label="sweep q", stream=stream), 20)
        assert stream.getvalue() == ""
