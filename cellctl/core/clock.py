"""The cell's clock: how long the cell's own processes take in real seconds.

A real cell runs in real time. A simulated one runs its processes (moves, rasters, dwells) faster
or slower than real time by a scale, and the supervisor must not know which it is: it waits for
cell time through the clock it is given, and keeps real time (``time.monotonic``) for what is about
the software itself: staleness of readings, the monitor's grace, the emission gate's deadlines.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Real monotonic seconds (the instants every layer compares)."""

    def real(self, cell_seconds: float) -> float:
        """Real seconds that ``cell_seconds`` of the cell's time take (a dwell, a move's budget)."""


class RealClock:
    """The cell's time is real time."""

    def now(self) -> float:
        return time.monotonic()

    def real(self, cell_seconds: float) -> float:
        return cell_seconds


REAL_CLOCK = RealClock()
