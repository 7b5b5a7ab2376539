"""A dependency-free progress bar for long sweeps: done/total, draws/s, ETA, on stderr.

On a terminal it redraws one line; in a log file (not a tty) it prints a line every 10 %.
"""
from __future__ import annotations

import sys
import time


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class Progress:
    def __init__(self, total: int, n_done: int = 0, n_all: int | None = None, enabled: bool = True,
                 label: str = "", stream=None):
        self.total, self.done, self.enabled, self.label = total, 0, enabled, label
        self.before = n_done
        self.n_all = n_all if n_all is not None else total
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_decile = -1
        if enabled:
            resumed = f" (resuming: {n_done} of {self.n_all} already done)" if n_done else ""
            print(f"{label}: {total} draws to run{resumed}", file=self.stream, flush=True)

    def line(self) -> str:
        el = time.perf_counter() - self.t0
        rate = self.done / el if el > 0 and self.done else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        eta_s = _hms(eta) if eta == eta else "?"
        return (f"{self.label} [{bar}] {self.before + self.done}/{self.n_all} draws  "
                f"{rate:.1f} draws/s  elapsed {_hms(el)}  ETA {eta_s}")

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        if self.tty:
            print("\r" + self.line(), end="", file=self.stream, flush=True)
        else:
            dec = int(10 * self.done / max(self.total, 1))
            if dec != self._last_decile:
                self._last_decile = dec
                print(self.line(), file=self.stream, flush=True)

    def progress_fn(self, done: int, total: int, metrics: dict) -> None:
        """The library's ``progress_fn(done, total, metrics)`` callback (done: draws so far)."""
        del total, metrics  # Unused: the bar knows its total and measures its own rate.
        self.update(done - self.done)

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=self.stream, flush=True)
