"""The sweep's progress bar on stderr, drawn by tqdm: done/total draws, draws/s, elapsed, ETA.

On a terminal tqdm redraws one line; in a log file (a stream that is not a tty) a whole line
is written about every 10 % of the draws instead of carriage-return redraws. The first line
says how many draws this run computes (and, on a resume, how many were already done).
"""
from __future__ import annotations

import math
import sys

from tqdm import tqdm

BAR_FORMAT = ("{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} draws "
              "[elapsed {elapsed}, ETA {remaining}, {rate_noinv_fmt}]")


class _LogLines(tqdm):
    """tqdm for a stream that is not a terminal: each display is a whole line (tqdm's own
    extension point, ``display``), never the same count twice (tqdm shows the bar at its
    start and its close)."""

    def __init__(self, *args, **kwargs):
        self._last_n = kwargs.get("initial", 0)  # no line for the start: the header said it
        super().__init__(*args, **kwargs)

    def display(self, msg=None, pos=None):
        if msg == "" or self.n == self._last_n:  # tqdm clearing its line, or nothing new
            return False
        self._last_n = self.n
        self.fp.write((self.__str__() if msg is None else msg) + "\n")
        self.fp.flush()
        return True

    def close(self):
        if not self.disable:
            self.display()  # the last count, unless written already
            self.leave = False  # so tqdm's close writes neither the bar again nor a "\n"
        super().close()


class Progress:
    """The bar of ``total`` draws to compute, ``n_done`` of ``n_all`` being done before (a
    resume); ``enabled=False`` (``--quiet``) prints nothing."""

    def __init__(self, total: int, n_done: int = 0, n_all: int | None = None, enabled: bool = True,
                 label: str = "", stream=None):
        self.total, self.done, self.enabled, self.label = total, 0, enabled, label
        self.before = n_done
        self.n_all = n_all if n_all is not None else total
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        if enabled:
            resumed = f" (resuming: {n_done} of {self.n_all} already done)" if n_done else ""
            print(f"{label}: {total} draws to run{resumed}", file=self.stream, flush=True)
        common = dict(total=self.n_all, initial=n_done, desc=label, file=self.stream, disable=not enabled,
                      unit=" draws", bar_format=BAR_FORMAT, smoothing=0)  # smoothing 0: the average rate
        if self.tty:
            self.bar = tqdm(dynamic_ncols=True, **common)
        else:  # a line at each tenth of this run's draws; no time-based redraws (maxinterval inf)
            self.bar = _LogLines(miniters=max(1, math.ceil(total / 10)), mininterval=0, maxinterval=math.inf,
                                 ascii=True, ncols=80, **common)

    def update(self, n: int) -> None:
        self.done += n
        self.bar.update(n)

    def progress_fn(self, done: int, total: int, metrics: dict) -> None:
        """The library's ``progress_fn(done, total, metrics)`` callback (done: draws so far)."""
        del total, metrics  # Unused: the bar knows its total and measures its own rate.
        if done > self.done:
            self.update(done - self.done)

    def close(self) -> None:
        self.bar.close()
