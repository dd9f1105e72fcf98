"""A small progress bar on standard error: frames done, frames per second, time left.

Shown only on a terminal and not with ``--quiet``; silent otherwise.
"""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, total: int | None = None, enabled: bool | None = None, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = (self.stream.isatty() if hasattr(self.stream, "isatty") else False) if enabled is None else enabled
        self.label = label
        self.total = total if total and total > 0 else None
        self.done = 0
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, done: int | None = None, total: int | None = None) -> None:
        self.done = self.done + 1 if done is None else done
        if total:
            self.total = total
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.1 and (self.total is None or self.done < self.total):
            return
        self._last = now
        el = max(now - self.t0, 1e-9)
        rate = self.done / el
        if self.total:
            frac = min(self.done / self.total, 1.0)
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            left = (self.total - self.done) / rate if rate > 0 else float("inf")
            msg = f"\r{self.label} [{bar}] {self.done}/{self.total} {rate:6.1f}/s {left:5.0f}s left"
        else:
            msg = f"\r{self.label} {self.done} {rate:6.1f}/s"
        self.stream.write(msg)
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
