"""What the supervisor's parts share: the config, the devices, the machine, the journal, the safety
state, the monitor, the clock, and the sequencer's shutdown flag and condition."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cellctl.core.clock import Clock
from cellctl.core.vocab import Cause
from cellctl.runtime.supervisor.reporting import Fault, Interrupted


@dataclass
class CellContext:
    config: Any  # CellConfig
    devices: Any  # Devices
    machine: Any  # PackMLMachine
    journal: Any  # Journal
    clock: Clock
    emit: Callable[[str, dict], None]
    safety: Any = None  # SafetyState, set once built
    monitor: Any = None  # InterlockMonitor, set once built
    shutdown: threading.Event = field(default_factory=threading.Event)
    cv: threading.Condition = field(default_factory=threading.Condition)

    # --- cell time ---------------------------------------------------------------------------------
    def dwell(self, cell_seconds: float) -> None:
        """A dwell in the cell's time (a camera settling, say); cut short by a shutdown."""
        real = self.clock.real(cell_seconds)
        if real > 0:
            self.shutdown.wait(real)

    def budget(self, cell_seconds: float) -> float:
        """Real seconds to allow for something that takes ``cell_seconds`` of the cell's time: as
        given on a real cell, scaled (but never to nothing) on a faster one, so a stalled move or
        a laser that never finishes is found as fast as the rest."""
        return max(self.clock.real(cell_seconds), 0.01 * cell_seconds)

    # --- waiting ----------------------------------------------------------------------------------
    def notify(self) -> None:
        with self.cv:
            self.cv.notify_all()

    def wait_change(self, timeout: float) -> None:
        with self.cv:
            self.cv.wait(timeout)

    def await_readings(self) -> None:
        """Until the monitor has completed a whole loop that began after now (bounded)."""
        loops = self.monitor.loops
        deadline = time.monotonic() + 3.0 / self.config.interlocks.rate + 0.05
        while self.monitor.loops < loops + 2 and time.monotonic() < deadline:
            time.sleep(0.001)

    # --- the monitor's view, for the sequencer -------------------------------------------------------
    def grace(self) -> float:
        """How long the monitor may take to notice and react to what the job thread saw first."""
        s = self.config.interlocks
        return s.stale_after + 3.0 / s.rate + 0.02

    def monitor_stalled(self) -> bool:
        return self.monitor.stalled_for() > self.config.interlocks.stale_after

    def await_reaction(self, cause: Cause, why: str, seen: float | None = None) -> None:
        """The job thread found a condition the monitor owns (an interlock, a robot stop, a lost
        reading): let the monitor trip on it, so that one fault record with the right reaction comes
        of it; if the state has not left Execute within the grace, fault here with ``cause``. A
        stalled monitor will not trip on anything: that is a fault at once."""
        from cellctl.core.vocab import State

        seen = time.monotonic() if seen is None else seen
        if self.monitor_stalled():
            raise Fault(Cause.STALE_READING, why, seen)
        deadline = time.monotonic() + self.grace()
        while time.monotonic() < deadline:
            if self.machine.state != State.EXECUTE or self.shutdown.is_set():
                raise Interrupted(why)
            time.sleep(0.001)
        raise Fault(cause, why, seen)
