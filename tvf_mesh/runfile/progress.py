"""A tiny stderr progress bar for long jobs (simulation chunks, report reading/plotting).

Enabled by default only when stderr is a TTY or the environment has ``TVF_PROGRESS=1``
(``TVF_PROGRESS=0`` disables it); nothing is drawn until the job has run for more than
``delay_s`` (2 s), so short jobs stay silent. This is the only place library code writes to stderr.
"""

from __future__ import annotations

import os
import sys
import time
from types import TracebackType
from typing import TextIO


def _default_enabled(stream: TextIO) -> bool:
    env = os.environ.get("TVF_PROGRESS")
    if env is not None and env.strip() != "":
        return env.strip() not in ("0", "false", "no", "off")
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class Progress:
    """``Progress(total, label, enabled=None)``; call :meth:`update` / :meth:`set`, then :meth:`close`
    (or use it as a context manager)."""

    def __init__(
        self,
        total: float,
        label: str,
        enabled: bool | None = None,
        *,
        stream: TextIO | None = None,
        delay_s: float = 2.0,
        width: int = 30,
        min_interval_s: float = 0.1,
    ) -> None:
        self.total = float(total) if total and total > 0 else 0.0
        self.label = label
        self.stream: TextIO = stream if stream is not None else sys.stderr
        self.enabled = _default_enabled(self.stream) if enabled is None else bool(enabled)
        self.delay_s = float(delay_s)
        self.width = int(width)
        self.min_interval_s = float(min_interval_s)
        self.value = 0.0
        self._start = time.monotonic()
        self._last_draw = -float("inf")
        self._drawn = False
        self._closed = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def update(self, n: float = 1.0) -> None:
        """Advance by n."""
        self.set(self.value + n)

    def set(self, value: float, label: str | None = None) -> None:
        """Set the absolute progress (and optionally relabel)."""
        self.value = float(value)
        if label is not None:
            self.label = label
        self._maybe_draw(force=False)

    def _line(self, now: float) -> str:
        elapsed = now - self._start
        if self.total > 0:
            frac = min(max(self.value / self.total, 0.0), 1.0)
            filled = round(frac * self.width)
            bar = "#" * filled + "-" * (self.width - filled)
            eta = f" eta {elapsed * (1 - frac) / frac:5.0f}s" if 0 < frac < 1 else ""
            return f"\r{self.label} [{bar}] {100 * frac:5.1f}% {elapsed:5.0f}s{eta}"
        return f"\r{self.label} {self.value:g} {elapsed:5.0f}s"

    def _maybe_draw(self, force: bool) -> None:
        if not self.enabled or self._closed:
            return
        now = time.monotonic()
        if now - self._start <= self.delay_s:
            return
        if not force and now - self._last_draw < self.min_interval_s:
            return
        self._last_draw = now
        self._drawn = True
        try:
            self.stream.write(self._line(now))
            self.stream.flush()
        except (OSError, ValueError):
            self.enabled = False

    def close(self) -> None:
        """Draw the final state (if the bar was ever shown) and end the line."""
        if self._closed:
            return
        if self._drawn:
            self._maybe_draw(force=True)
            try:
                self.stream.write("\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass
        self._closed = True


__all__ = ["Progress"]
