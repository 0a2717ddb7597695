"""The sweep's progress bar on stderr (an edge module)."""

from __future__ import annotations

import sys
import time

__all__ = ["SweepProgress"]


class SweepProgress:
    """One progress bar on stderr for the whole sweep, whatever runs the trials:
    trials done / total, failed and raised trials so far, elapsed time and ETA."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.enabled, self.start = total, 0, enabled, time.time()
        self.failed = self.errors = 0
        self.first = None  # when the first trial came back (after compilation)

    def note(self, text: str) -> None:
        """A line of its own (e.g. "compiling ..."), when enabled."""
        if self.enabled:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def update(self, n: int, label: str, failed: bool = False, error: bool = False) -> None:
        """``n`` more trials done (the last one ``label``; ``failed``: it lost the
        features or crashed; ``error``: it raised)."""
        now = time.time()
        if self.first is None:
            self.first = (now, self.done + n)
        self.done += n
        self.failed += int(failed) * n
        self.errors += int(error) * n
        if not self.enabled:
            return
        width = 24
        fill = int(width * self.done / max(self.total, 1))
        elapsed = now - self.start
        eta = "?"
        t0, n0 = self.first
        if self.done > n0 and now > t0:  # the rate after compilation
            eta = f"{(self.total - self.done) * (now - t0) / (self.done - n0):.0f} s"
        elif self.done >= self.total:
            eta = "0 s"
        flags = f" {self.failed} failed" + (f", {self.errors} raised" if self.errors else "")
        sys.stderr.write(
            f"\r[{'#' * fill}{'-' * (width - fill)}] {self.done}/{self.total}{flags} "
            f"{label:<30} {elapsed:5.0f} s, ETA {eta:<7}"
        )
        if self.done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()
