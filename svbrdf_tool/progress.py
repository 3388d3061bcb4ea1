"""A dependency-free progress bar on stderr (quiet when ``enabled`` is False).

On a terminal it redraws one line; otherwise it prints a line at every 10 %.
"""

from __future__ import annotations

import sys
import threading
import time


class Progress:
    """``with Progress(total, "fitting", unit="texels") as p: p.update(n)``."""

    def __init__(self, total: int, desc: str, unit: str = "it", enabled: bool = True, stream=None):
        self.total = max(int(total), 1)
        self.desc = desc
        self.unit = unit
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.done = 0
        self.t0 = time.perf_counter()
        self._last_draw = 0.0
        self._last_decile = -1
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._lock = threading.Lock()

    def update(self, n: int = 1) -> None:
        with self._lock:
            self.done = min(self.done + int(n), self.total)
            if self.enabled:
                self._draw()

    def _draw(self, final: bool = False) -> None:
        now = time.perf_counter()
        frac = self.done / self.total
        elapsed = now - self.t0
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        if self._tty:
            if not final and now - self._last_draw < 0.1:
                return
            width = 24
            bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
            eta_s = f"{eta:5.0f}s" if eta != float("inf") else "    ?"
            self.stream.write(f"\r{self.desc:<12} [{bar}] {frac:4.0%} {rate:9.0f} {self.unit}/s eta {eta_s}")
            if final:
                self.stream.write("\n")
            self.stream.flush()
            self._last_draw = now
        else:
            decile = int(frac * 10)
            if decile != self._last_decile or final:
                if final and decile == self._last_decile:
                    return
                self._last_decile = decile
                self.stream.write(f"{self.desc}: {frac:4.0%} ({self.done}/{self.total} {self.unit}, {elapsed:.1f} s)\n")
                self.stream.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.enabled and exc[0] is None:
            with self._lock:
                self._draw(final=True)
        elif self.enabled and self._tty:
            self.stream.write("\n")
        return False
