"""A log line that may be asked for thousands of times a second, kept to a few lines a minute.

A misbehaving or hostile HMI can send refused requests as fast as the network carries them; one
warning each would fill the disk (83,686 lines in a 100,000-payload fuzz run). :class:`Throttled`
logs the first ``burst`` of each ``interval`` one by one, counts the rest, and writes one summary
line with the count when the interval is over. The totals are kept for the cell's status.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any


class Throttled:
    def __init__(self, emit: Callable[..., Any], summary: str, *, burst: int = 10, interval: float = 60.0,
                 clock: Callable[[], float] = time.monotonic):
        if burst < 0 or interval <= 0:
            raise ValueError("burst must be >= 0 and interval > 0")
        self._emit = emit
        self._summary = summary
        self.burst = burst
        self.interval = interval
        self._clock = clock
        self._lock = threading.Lock()
        self._start = clock()
        self._in_window = 0
        self._suppressed = 0
        self._last: dict[str, Any] = {}
        self.total = 0  # every event since start, logged or not

    def __call__(self, message: str, **fields: Any) -> None:
        """One event: logged if the window's burst is not used up, else counted."""
        with self._lock:
            pending = self._roll()
            self.total += 1
            self._in_window += 1
            log_it = self._in_window <= self.burst
            if not log_it:
                self._suppressed += 1
                self._last = fields
        if pending:
            self._emit(self._summary, **pending)
        if log_it:
            self._emit(message, **fields)

    def tick(self) -> None:
        """Write the summary of a finished window now, not only at the next event."""
        with self._lock:
            pending = self._roll()
        if pending:
            self._emit(self._summary, **pending)

    def _roll(self) -> dict[str, Any] | None:
        now = self._clock()
        if now - self._start < self.interval:
            return None
        pending = None
        if self._suppressed:
            pending = {"not_logged": self._suppressed, "interval_s": round(now - self._start, 1), "total": self.total,
                       **{f"last_{k}": v for k, v in self._last.items()}}
        self._start, self._in_window, self._suppressed, self._last = now, 0, 0, {}
        return pending
