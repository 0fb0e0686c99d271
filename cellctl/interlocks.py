"""The interlock monitor: its own thread reads every interlock, the laser and the robot at a fixed
rate, independent of what the job is doing, and reports trips. It also writes the PLC heartbeat
and kicks the robot's watchdog, so a hung cellctl leaves the laser disabled and the robot stopped.

A reading older than ``stale_after`` counts as not OK, and a read that fails is a lost link: the
monitor never falls back to the last good value.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

from cellctl import log
from cellctl.machine import State
from drivers.base import CellError, DeviceTimeout, InterlockReading

_log = log.get(__name__)

# states in which motion or emission may be under way: suspend and hold reactions apply here
ACTIVE_STATES = frozenset({State.STARTING, State.EXECUTE, State.UNHOLDING, State.UNSUSPENDING, State.COMPLETING})


@dataclass(frozen=True)
class Trip:
    cause: str  # the reactions key: door_closed, estop_ok, laser_fault, device_link, ...
    detail: str
    reaction: str  # suspend | hold | abort
    detected: float  # time.monotonic()


class InterlockMonitor:
    def __init__(self, devices, settings, state: Callable[[], State], permit_on: Callable[[], bool],
                 on_trip: Callable[[Trip], None]):
        self.devices = devices
        self.settings = settings
        self._state = state
        self._permit_on = permit_on
        self._on_trip = on_trip
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reported: set[str] = set()
        self._lock = threading.Lock()
        self.latest: InterlockReading | None = None
        self.latest_at = 0.0
        self.laser_fault: str | None = None
        self.robot_state = None
        self.loops = 0
        self.heartbeat_errors = 0

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="interlock-monitor", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def rearm(self) -> None:
        """Forget reported trips, so a condition still present trips again (after a resume)."""
        with self._lock:
            self._reported.clear()

    # --- queries for the emission gate ---------------------------------------------------------
    def fresh_ok(self) -> tuple[bool, str]:
        reading, at = self.latest, self.latest_at
        if reading is None:
            return False, "no interlock reading yet"
        age = time.monotonic() - at
        if age > self.settings.stale_after:
            return False, f"interlock reading is {age * 1000:.0f} ms old"
        if not reading.all_ok():
            return False, f"interlock not OK: {', '.join(reading.failed())}"
        if self.laser_fault:
            return False, f"laser fault: {self.laser_fault}"
        return True, ""

    # --- the loop ------------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.settings.rate
        beat_period = 1.0 / self.settings.heartbeat_rate
        next_beat = 0.0
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            conditions: dict[str, str] = {}
            try:
                self._poll(conditions)
                if now >= next_beat:
                    next_beat = now + beat_period
                    self._heartbeat(conditions)
                self._evaluate(conditions)
            except Exception as exc:  # the monitor must outlive any bug: report it as a trip
                _log.exception("interlock monitor error")
                self._evaluate({"device_link": f"interlock monitor error: {exc}"})
            self.loops += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -5 * period:
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))

    def _poll(self, conditions: dict[str, str]) -> None:
        d = self.devices
        try:
            reading = d.enclosure.read_interlocks()
            self.latest, self.latest_at = reading, time.monotonic()
            for name in reading.failed():
                conditions[name] = f"{name} not OK"
            if self._permit_on() and reading.all_ok() and not reading.laser_enable:
                conditions["laser_enable"] = "the PLC dropped laser enable with every input OK"
        except CellError as exc:
            conditions["device_link"] = f"enclosure: {exc}"
        if self.latest is not None and time.monotonic() - self.latest_at > self.settings.stale_after:
            conditions["stale_reading"] = f"interlock reading is {(time.monotonic() - self.latest_at) * 1000:.0f} ms old"
        try:
            ls = d.laser.read_state()
            self.laser_fault = ls.fault
            if ls.fault:
                conditions["laser_fault"] = f"laser fault: {ls.fault}"
        except DeviceTimeout as exc:
            self.laser_fault = str(exc)
            conditions["laser_timeout"] = f"laser: {exc}"
        except CellError as exc:
            self.laser_fault = str(exc)
            conditions["device_link"] = f"laser: {exc}"
        try:
            rs = d.robot.read_state()
            self.robot_state = rs
            if rs.emergency_stop:
                conditions["robot_emergency_stop"] = "robot emergency stop"
            elif rs.protective_stop:
                conditions["robot_protective_stop"] = "robot protective stop"
        except CellError as exc:
            conditions["device_link"] = f"robot: {exc}"

    def _heartbeat(self, conditions: dict[str, str]) -> None:
        try:
            self.devices.enclosure.write_heartbeat()
        except CellError as exc:
            self.heartbeat_errors += 1
            conditions.setdefault("device_link", f"enclosure heartbeat: {exc}")
        try:
            self.devices.robot.kick_watchdog()
        except CellError as exc:
            conditions.setdefault("device_link", f"robot watchdog: {exc}")

    def _evaluate(self, conditions: dict[str, str]) -> None:
        state = self._state()
        reactions = self.settings.reactions
        with self._lock:
            self._reported &= set(conditions)  # a cleared condition may trip again later
            fresh = [c for c in conditions if c not in self._reported]
        for cause in fresh:
            reaction = reactions.get(cause, "abort")
            applies = (reaction == "abort" and state not in (State.ABORTING, State.ABORTED)) or (
                reaction in ("suspend", "hold") and state in ACTIVE_STATES
            )
            if not applies:
                continue
            with self._lock:
                self._reported.add(cause)
            self._on_trip(Trip(cause, conditions[cause], reaction, time.monotonic()))
