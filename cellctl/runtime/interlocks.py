"""The interlock monitor: its own thread reads every interlock, the laser and the robot at a fixed
rate, independent of what the job is doing, and reports trips. It also writes the PLC heartbeat
and kicks the robot's watchdog, so a hung cellctl leaves the laser disabled and the robot stopped.

A reading older than ``stale_after`` counts as not OK, and a read that fails is a lost link: the
monitor never falls back to the last good value. The monitor itself counts as a reading: when its
loop has not completed for ``stale_after``, :meth:`InterlockMonitor.check` says so, and the job
thread (which asks before every emission and while firing and moving) stops the cell.

Trips are edge-triggered: a condition trips once, and again only after it cleared or after
:meth:`rearm`. The enclosure is read and judged first, before the laser and the robot are read, so
a door never waits on a slow robot link. All causes found in one reading make one trip, with the
strongest of their reactions (abort over suspend over hold).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from cellctl.core.errors import CellError, DeviceTimeout
from cellctl.core.types import InterlockReading
from cellctl.core.vocab import Cause, Reaction, State
from cellctl.runtime import log

_log = log.get(__name__)

# states in which motion or emission may be under way (Holding and Stopping finish the tile being
# fired): suspend and hold reactions apply here; abort applies everywhere but Aborting and Aborted
ACTIVE_STATES = frozenset({State.STARTING, State.EXECUTE, State.HOLDING, State.UNHOLDING, State.SUSPENDING,
                           State.UNSUSPENDING, State.COMPLETING, State.STOPPING})

class SafetyView(Protocol):
    """What the monitor needs to know of the supervisor's safety state (it owns none of it)."""

    @property
    def permit_since(self) -> float | None:
        """When cellctl last granted the PLC its laser permit (None: not granted)."""

    @property
    def door_lock_expected(self) -> bool:
        """Whether cellctl has asked for the door lock (a released lock is not a trip)."""

    @property
    def hazard(self) -> bool:
        """Whether there is anything to stop: the permit on or a move under way."""


@dataclass(frozen=True)
class Trip:
    cause: Cause
    detail: str
    reaction: Reaction
    detected: float  # time.monotonic() when the reading that showed it arrived
    causes: tuple[Cause, ...] = ()  # every new cause of this reading, strongest first


def _reading_time(received: float, device_ts: float) -> float:
    """When a reading was taken: the device's own monotonic timestamp where it is plausible (a driver
    that caches readings reports their age that way), else when it arrived."""
    if 0.0 < device_ts <= received + 0.001:
        return min(received, device_ts)
    return received


class InterlockMonitor:
    def __init__(self, devices, settings, machine, safety: SafetyView, on_trip: Callable[[Trip], None],
                 on_error: Callable[[str, BaseException], None] | None = None):
        self.devices = devices
        self.settings = settings
        self._machine = machine
        self._safety = safety
        self._on_trip = on_trip
        self._on_error = on_error
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reported: set[str] = set()
        self._lock = threading.Lock()
        self.latest: InterlockReading | None = None
        self.latest_at = 0.0
        self.laser_state = None
        self.laser_at = 0.0
        self.laser_fault: str | None = None
        self.robot_state = None
        self.robot_at = 0.0
        self.loop_at = 0.0  # when the last loop completed
        self.conditions: dict[str, str] = {}  # every condition the last complete loop found
        self.loops = 0
        self.trips = 0
        self.heartbeat_errors = 0
        self.errors = 0
        self._last_error: tuple[str, float] | None = None

    @property
    def thread(self) -> threading.Thread | None:
        return self._thread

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

    # --- queries -----------------------------------------------------------------------------------
    def stalled_for(self, now: float | None = None) -> float:
        """Seconds since the monitor last completed a loop (inf before the first)."""
        if self.loop_at == 0.0:
            return float("inf")
        return (time.monotonic() if now is None else now) - self.loop_at

    def check(self) -> tuple[Cause, str] | None:
        """(cause, why) for the first thing that forbids emission now, or None when every reading is
        fresh and OK: the monitor's own loop, the interlocks, the laser and the robot."""
        now = time.monotonic()
        limit = self.settings.stale_after
        stalled = self.stalled_for(now)
        if stalled > limit:
            if stalled == float("inf"):
                return Cause.STALE_READING, "the interlock monitor has not completed a reading yet"
            return Cause.STALE_READING, f"the interlock monitor last completed a reading {stalled * 1000:.0f} ms ago"
        reading = self.latest
        if reading is None:
            return Cause.STALE_READING, "no interlock reading yet"
        for what, at in (("interlock", self.latest_at), ("laser", self.laser_at), ("robot", self.robot_at)):
            if now - at > limit:
                return Cause.STALE_READING, f"{what} reading is {(now - at) * 1000:.0f} ms old"
        failed = reading.failed()
        if failed:
            return Cause(failed[0]), f"interlock not OK: {', '.join(failed)}"
        if self.laser_fault:
            return Cause.LASER_FAULT, f"laser fault: {self.laser_fault}"
        rs = self.robot_state
        if rs is not None and rs.emergency_stop:
            return Cause.ROBOT_EMERGENCY_STOP, "robot emergency stop"
        if rs is not None and rs.protective_stop:
            return Cause.ROBOT_PROTECTIVE_STOP, "robot protective stop"
        return None

    # --- the loop ------------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.settings.rate
        beat_period = 1.0 / self.settings.heartbeat_rate
        next_beat = 0.0
        next_t = time.monotonic()
        while not self._stop.is_set():
            conditions: dict[str, str] = {}
            beat = time.monotonic() >= next_beat
            if beat:
                next_beat = time.monotonic() + beat_period
            try:
                self._loop(conditions, beat)
            except Exception as exc:  # the monitor must outlive any bug: report it as a trip
                self._error("interlock monitor", exc)
                conditions[Cause.DEVICE_LINK] = f"interlock monitor error: {type(exc).__name__}: {exc}"
                self._evaluate(conditions, time.monotonic())
            with self._lock:
                self._reported &= set(conditions)  # a cleared condition may trip again later
            self.conditions = conditions
            self.loops += 1
            self.loop_at = time.monotonic()
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -5 * period:
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))

    def _loop(self, conditions: dict[str, str], beat: bool) -> None:
        d = self.devices
        limit = self.settings.stale_after
        # 1. the enclosure first, judged at once
        try:
            reading = d.enclosure.read_interlocks()
            received = time.monotonic()
            self.latest, self.latest_at = reading, _reading_time(received, reading.timestamp)
            lock_expected = self._safety.door_lock_expected
            for name in reading.failed():
                if name == Cause.DOOR_LOCKED and not lock_expected:
                    continue  # cellctl has not asked for the lock (or is releasing it)
                conditions[name] = f"{name} not OK"
            since = self._safety.permit_since  # None: cellctl has not asked for laser enable
            if since is not None and reading.all_ok() and not reading.laser_enable:
                if self.latest_at - since > limit:  # a reading from before the PLC could act on the permit is not it
                    conditions[Cause.LASER_ENABLE] = "the PLC dropped laser enable with every input OK"
        except CellError as exc:
            received = time.monotonic()
            conditions[Cause.DEVICE_LINK] = f"enclosure: {exc}"
        if self.latest is not None and received - self.latest_at > limit:
            conditions[Cause.STALE_READING] = f"interlock reading is {(received - self.latest_at) * 1000:.0f} ms old"
        self._evaluate(conditions, received)
        # 2. the laser
        try:
            ls = d.laser.read_state()
            received = time.monotonic()
            self.laser_state, self.laser_at = ls, _reading_time(received, ls.timestamp)
            self.laser_fault = ls.fault
            if ls.fault:
                conditions[Cause.LASER_FAULT] = f"laser fault: {ls.fault}"
        except DeviceTimeout as exc:
            received = time.monotonic()
            self.laser_fault = str(exc)
            conditions[Cause.LASER_TIMEOUT] = f"laser: {exc}"
        except CellError as exc:
            received = time.monotonic()
            self.laser_fault = str(exc)
            conditions.setdefault(Cause.DEVICE_LINK, f"laser: {exc}")
        self._evaluate(conditions, received)
        # 3. the robot
        try:
            rs = d.robot.read_state()
            received = time.monotonic()
            self.robot_state, self.robot_at = rs, _reading_time(received, rs.timestamp)
            if rs.emergency_stop:
                conditions[Cause.ROBOT_EMERGENCY_STOP] = "robot emergency stop"
            elif rs.protective_stop:
                conditions[Cause.ROBOT_PROTECTIVE_STOP] = "robot protective stop"
        except CellError as exc:
            received = time.monotonic()
            conditions.setdefault(Cause.DEVICE_LINK, f"robot: {exc}")
        # 4. heartbeat and watchdog
        if beat:
            self._heartbeat(conditions)
        now = time.monotonic()
        for what, at in (("laser", self.laser_at), ("robot", self.robot_at)):
            if at and now - at > limit:
                conditions.setdefault(Cause.STALE_READING, f"{what} reading is {(now - at) * 1000:.0f} ms old")
        self._evaluate(conditions, received)

    def _heartbeat(self, conditions: dict[str, str]) -> None:
        try:
            self.devices.enclosure.write_heartbeat()
        except CellError as exc:
            self.heartbeat_errors += 1
            conditions.setdefault(Cause.DEVICE_LINK, f"enclosure heartbeat: {exc}")
        try:
            self.devices.robot.kick_watchdog()
        except CellError as exc:
            conditions.setdefault(Cause.DEVICE_LINK, f"robot watchdog: {exc}")

    def _evaluate(self, conditions: dict[str, str], detected: float) -> None:
        """Trip once for every cause that is new since the last evaluation and applies in this state.
        A stale reading trips only while there is something to stop (the permit on, the robot moving):
        otherwise it only keeps the gate shut, which asks for fresh readings before anything moves."""
        state = self._machine.state
        reactions = self.settings.reactions
        fresh: list[tuple[str, str]] = []
        with self._lock:
            for cause in conditions:
                if cause in self._reported:
                    continue
                if cause == Cause.STALE_READING and not self._safety.hazard:
                    continue
                reaction = Reaction(reactions.get(cause, Reaction.ABORT))
                applies = (reaction == Reaction.ABORT and state not in (State.ABORTING, State.ABORTED)) or (
                    reaction in (Reaction.SUSPEND, Reaction.HOLD) and state in ACTIVE_STATES)
                if applies:
                    self._reported.add(cause)
                    fresh.append((cause, reaction))
        if not fresh:
            return
        fresh.sort(key=lambda cr: -cr[1].severity)
        cause, reaction = fresh[0]
        detail = "; ".join(conditions[c] for c, _ in fresh)
        self.trips += 1
        trip = Trip(Cause(cause), detail, reaction, detected, tuple(Cause(c) for c, _ in fresh))
        try:
            self._on_trip(trip)
        except Exception as exc:  # the handler failed: the monitor lives on, and says so
            self._error("trip handler", exc)

    def _error(self, where: str, exc: Exception) -> None:
        """Count every error; log and report one the first time, and again only every 5 s while it
        repeats, so that a persistent one cannot slow the loop down (tracebacks are not cheap)."""
        self.errors += 1
        text = f"{where}: {type(exc).__name__}: {exc}"
        now = time.monotonic()
        last = self._last_error
        if last is not None and last[0] == text and now - last[1] < 5.0:
            return
        self._last_error = (text, now)
        _log.error("interlock monitor error", where=where, error=text, repeats=self.errors)
        if self._on_error is not None:
            self._quiet_call(self._on_error, where, exc)

    @staticmethod
    def _quiet_call(fn, *args) -> None:
        try:
            fn(*args)
        except Exception:
            _log.exception("error handler failed")
