"""A dependency-free progress bar on stderr for the command-line tools."""
from __future__ import annotations

import sys
import time


class Progress:
    """``[#####.....] 5/10 what, 0.42 s each``; redrawn in place on a terminal, every 10% otherwise."""

    def __init__(self, total: int, what: str = "items", enabled: bool = True, stream=None):
        self.total, self.what, self.enabled = max(int(total), 0), what, enabled
        self.stream = stream or sys.stderr
        self.done, self.t0 = 0, time.time()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_tenth = -1

    def update(self, n: int = 1, note: str = "") -> None:
        self.done += n
        if not self.enabled:
            return
        tenth = 10 * self.done // max(self.total, 1)
        if not self.tty and tenth == self._last_tenth and self.done != self.total:
            return
        self._last_tenth = tenth
        width = 24
        fill = width * self.done // max(self.total, 1)
        rate = (time.time() - self.t0) / max(self.done, 1)
        line = (f"[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} {self.what}, {rate:.2f} s each"
                f"{'  ' + note if note else ''}")
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
