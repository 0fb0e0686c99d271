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

from cellctl.core.errors import CellError, DeviceTimeout
from cellctl.core.types import InterlockReading
from cellctl.runtime import log
from cellctl.runtime.machine import State

_log = log.get(__name__)

# states in which motion or emission may be under way (Holding and Stopping finish the tile being
# fired): suspend and hold reactions apply here; abort applies everywhere but Aborting and Aborted
ACTIVE_STATES = frozenset({State.STARTING, State.EXECUTE, State.HOLDING, State.UNHOLDING, State.SUSPENDING,
                           State.UNSUSPENDING, State.COMPLETING, State.STOPPING})

SEVERITY = {"hold": 1, "suspend": 2, "abort": 3}

# causes that are not an input of the enclosure
LINK_CAUSES = frozenset({"device_link", "stale_reading", "laser_timeout"})


def strongest(reactions) -> str:
    return max(reactions, key=lambda r: SEVERITY.get(r, 3))


@dataclass(frozen=True)
class Trip:
    cause: str  # the reactions key: door_closed, estop_ok, laser_fault, device_link, ...
    detail: str
    reaction: str  # suspend | hold | abort
    detected: float  # time.monotonic() when the reading that showed it arrived
    causes: tuple[str, ...] = ()  # every new cause of this reading, strongest first


def _reading_time(received: float, device_ts: float) -> float:
    """When a reading was taken: the device's own monotonic timestamp where it is plausible (a driver
    that caches readings reports their age that way), else when it arrived."""
    if 0.0 < device_ts <= received + 0.001:
        return min(received, device_ts)
    return received


class InterlockMonitor:
    def __init__(self, devices, settings, state: Callable[[], State], permit_on: Callable[[], float | bool | None],
                 on_trip: Callable[[Trip], None], door_lock_expected: Callable[[], bool] = lambda: True,
                 on_error: Callable[[str, BaseException], None] | None = None,
                 hazard: Callable[[], bool] = lambda: True):
        self.devices = devices
        self.settings = settings
        self._state = state
        self._permit_on = permit_on
        self._on_trip = on_trip
        self._door_lock_expected = door_lock_expected
        self._on_error = on_error
        self._hazard = hazard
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

    def check(self) -> tuple[str, str] | None:
        """(cause, why) for the first thing that forbids emission now, or None when every reading is
        fresh and OK: the monitor's own loop, the interlocks, the laser and the robot."""
        now = time.monotonic()
        limit = self.settings.stale_after
        stalled = self.stalled_for(now)
        if stalled > limit:
            if stalled == float("inf"):
                return "stale_reading", "the interlock monitor has not completed a reading yet"
            return "stale_reading", f"the interlock monitor last completed a reading {stalled * 1000:.0f} ms ago"
        reading = self.latest
        if reading is None:
            return "stale_reading", "no interlock reading yet"
        for what, at in (("interlock", self.latest_at), ("laser", self.laser_at), ("robot", self.robot_at)):
            if now - at > limit:
                return "stale_reading", f"{what} reading is {(now - at) * 1000:.0f} ms old"
        failed = reading.failed()
        if failed:
            return failed[0], f"interlock not OK: {', '.join(failed)}"
        if self.laser_fault:
            return "laser_fault", f"laser fault: {self.laser_fault}"
        rs = self.robot_state
        if rs is not None and rs.emergency_stop:
            return "robot_emergency_stop", "robot emergency stop"
        if rs is not None and rs.protective_stop:
            return "robot_protective_stop", "robot protective stop"
        return None

    def fresh_ok(self) -> tuple[bool, str]:
        blocked = self.check()
        return (True, "") if blocked is None else (False, blocked[1])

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
                conditions["device_link"] = f"interlock monitor error: {type(exc).__name__}: {exc}"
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
            lock_expected = self._door_lock_expected()
            for name in reading.failed():
                if name == "door_locked" and not lock_expected:
                    continue  # cellctl has not asked for the lock (or is releasing it)
                conditions[name] = f"{name} not OK"
            # permit_on: the instant cellctl's permit was granted (True: long ago), None/False: not asked
            since = self._permit_on()
            if since is not None and since is not False and reading.all_ok() and not reading.laser_enable:
                since = 0.0 if since is True else float(since)
                if self.latest_at - since > limit:  # a reading from before the PLC could act on the permit is not it
                    conditions["laser_enable"] = "the PLC dropped laser enable with every input OK"
        except CellError as exc:
            received = time.monotonic()
            conditions["device_link"] = f"enclosure: {exc}"
        if self.latest is not None and received - self.latest_at > limit:
            conditions["stale_reading"] = f"interlock reading is {(received - self.latest_at) * 1000:.0f} ms old"
        self._evaluate(conditions, received)
        # 2. the laser
        try:
            ls = d.laser.read_state()
            received = time.monotonic()
            self.laser_state, self.laser_at = ls, _reading_time(received, ls.timestamp)
            self.laser_fault = ls.fault
            if ls.fault:
                conditions["laser_fault"] = f"laser fault: {ls.fault}"
        except DeviceTimeout as exc:
            received = time.monotonic()
            self.laser_fault = str(exc)
            conditions["laser_timeout"] = f"laser: {exc}"
        except CellError as exc:
            received = time.monotonic()
            self.laser_fault = str(exc)
            conditions.setdefault("device_link", f"laser: {exc}")
        self._evaluate(conditions, received)
        # 3. the robot
        try:
            rs = d.robot.read_state()
            received = time.monotonic()
            self.robot_state, self.robot_at = rs, _reading_time(received, rs.timestamp)
            if rs.emergency_stop:
                conditions["robot_emergency_stop"] = "robot emergency stop"
            elif rs.protective_stop:
                conditions["robot_protective_stop"] = "robot protective stop"
        except CellError as exc:
            received = time.monotonic()
            conditions.setdefault("device_link", f"robot: {exc}")
        # 4. heartbeat and watchdog
        if beat:
            self._heartbeat(conditions)
        now = time.monotonic()
        for what, at in (("laser", self.laser_at), ("robot", self.robot_at)):
            if at and now - at > limit:
                conditions.setdefault("stale_reading", f"{what} reading is {(now - at) * 1000:.0f} ms old")
        self._evaluate(conditions, received)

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

    def _evaluate(self, conditions: dict[str, str], detected: float) -> None:
        """Trip once for every cause that is new since the last evaluation and applies in this state.
        A stale reading trips only while there is something to stop (the permit on, the robot moving):
        otherwise it only keeps the gate shut, which asks for fresh readings before anything moves."""
        state = self._state()
        reactions = self.settings.reactions
        fresh: list[tuple[str, str]] = []
        with self._lock:
            for cause in conditions:
                if cause in self._reported:
                    continue
                if cause == "stale_reading" and not self._hazard():
                    continue
                reaction = reactions.get(cause, "abort")
                applies = (reaction == "abort" and state not in (State.ABORTING, State.ABORTED)) or (
                    reaction in ("suspend", "hold") and state in ACTIVE_STATES)
                if applies:
                    self._reported.add(cause)
                    fresh.append((cause, reaction))
        if not fresh:
            return
        fresh.sort(key=lambda cr: -SEVERITY.get(cr[1], 3))
        cause, reaction = fresh[0]
        detail = "; ".join(conditions[c] for c, _ in fresh)
        self.trips += 1
        trip = Trip(cause, detail, reaction, detected, tuple(c for c, _ in fresh))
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
