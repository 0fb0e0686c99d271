"""The safety state of the cell and the reactions to trips: one object owns the laser permit, the
door lock cellctl asked for, whether a move is under way, the pending trip and the emission lock.

Safety actions come before bookkeeping everywhere: on any trip or fault the order is laser off
(scan head, source, PLC permit), robot stop, the PackML reaction, then journal and report. The
monitor reads this object's public properties (``permit_since``, ``door_lock_expected``,
``hazard``) and calls :meth:`on_trip`; the sequencer calls :meth:`fault` for what it finds itself.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import structlog

from cellctl.core.errors import CommandRefused
from cellctl.core.vocab import Cause, Command, Reaction, State
from cellctl.runtime.interlocks import Trip
from cellctl.runtime.supervisor.devices import quiet
from cellctl.runtime.supervisor.reporting import FaultRecord

_log = structlog.get_logger(__name__)

# acting states that complete into Execute: a suspend or hold reaction that arrives here waits for it
TO_EXECUTE = frozenset({State.STARTING, State.UNHOLDING, State.UNSUSPENDING})
# states already on their way to a stand-still: a suspend or hold reaction refused here is satisfied
# by the safe stop itself (the machine is holding, suspending or stopping anyway)
STANDING_DOWN = frozenset({State.HOLDING, State.HELD, State.SUSPENDING, State.SUSPENDED, State.STOPPING,
                           State.STOPPED, State.COMPLETING, State.COMPLETE, State.IDLE, State.RESETTING})


class SafetyState:
    def __init__(self, devices, machine, reactions: dict[Cause, Reaction],
                 report: Callable[[FaultRecord], None], submit: Callable[..., None],
                 on_error: Callable[[str, BaseException], None], current_tile: Callable[[], int | None]):
        self.devices = devices
        self.machine = machine
        self.reactions = reactions
        self._report = report  # journal and publish a fault record (slow: disk sync, listeners)
        self._submit = submit  # run something on the reporter thread
        self._on_error = on_error
        self._current_tile = current_tile
        self.trip = threading.Event()  # set by every safe stop; cleared by a new start from a stand-still
        self.emission_lock = threading.RLock()  # held from the last check before emission to fire()
        self._permit_since: float | None = None
        self._door_lock_expected = False
        self._motion = False
        self.cut_at: float | None = None  # when the job thread last cut the laser on something it saw
        # a suspend/hold reaction (reaction, cause, detail) waiting for the acting state to reach Execute
        self._deferred: tuple[Reaction, Cause, str] | None = None
        self.records: list[FaultRecord] = []

    # --- what the monitor reads ---------------------------------------------------------------------
    @property
    def permit_since(self) -> float | None:
        """When the PLC was last given cellctl's laser permit (readings from before may not show it)."""
        return self._permit_since

    @property
    def permit(self) -> bool:
        return self._permit_since is not None

    @property
    def door_lock_expected(self) -> bool:
        return self._door_lock_expected

    @property
    def hazard(self) -> bool:
        """Anything to stop: the laser permit on, or a move commanded that has not settled."""
        return self.permit or self._motion

    # --- motion and permit, as the sequencer commands them -----------------------------------------
    def moving(self, on: bool) -> None:
        self._motion = on

    def set_permit(self, on: bool) -> None:
        if not on:
            self._permit_since = None
            self.devices.enclosure.set_laser_permit(False)
            return
        self.devices.enclosure.set_laser_permit(True)
        self._permit_since = time.monotonic()

    def drop_permit(self) -> None:
        """Permit off, never raising (Holding, Suspending)."""
        self._permit_since = None
        quiet(self.devices.enclosure.set_laser_permit, False)

    def expect_door_lock(self, locked: bool) -> None:
        self._door_lock_expected = locked

    def unlock_door(self) -> None:
        self._door_lock_expected = False  # first, so the monitor does not take the release for a trip
        quiet(self.devices.enclosure.lock_door, False)

    # --- stopping -------------------------------------------------------------------------------------
    def laser_off(self) -> float:
        """Every path that can stop emission, scan head first; returns when it was first commanded."""
        t = time.monotonic()
        d = self.devices
        self._permit_since = None
        quiet(d.laser.emission_off)
        quiet(d.laser_source.emission_off)
        quiet(d.enclosure.set_laser_permit, False)
        return t

    def cut(self) -> float:
        """Laser off on something the job thread saw itself; the instant goes into its fault record."""
        self.cut_at = self.laser_off()
        return self.cut_at

    def safe_stop(self, reason: str) -> tuple[float, float]:
        """Laser off first, then robot stop; returns the instants (emission off, robot stop)."""
        self.trip.set()
        t_laser = self.laser_off()
        t_robot = time.monotonic()
        quiet(self.devices.robot.stop)
        # a job thread inside the emission section may be between its last check and fire(): once it
        # leaves, off again (it checks for the trip after fire() and cuts the laser itself as well)
        if self.emission_lock.acquire(timeout=0.1):
            self.emission_lock.release()
        else:
            _log.error("emission section still busy 100 ms after a safe stop", reason=reason)
        self.laser_off()
        return t_laser, t_robot

    # --- reactions -------------------------------------------------------------------------------------
    def reaction(self, cause: Cause) -> Reaction:
        return Reaction(self.reactions.get(cause, Reaction.ABORT))

    def defer(self, reaction: Reaction, cause: Cause, detail: str) -> None:
        with self.machine.lock:
            if self._deferred is None or reaction.severity > self._deferred[0].severity:
                self._deferred = (reaction, cause, detail)

    def take_deferred(self) -> tuple[Reaction, Cause, str] | None:
        with self.machine.lock:
            deferred, self._deferred = self._deferred, None
            return deferred

    def apply(self, reaction: Reaction, cause: Cause | None = None, detail: str = "") -> State:
        """Command the PackML reaction, after the safe stop. A Suspend or Hold the machine refuses in
        Starting, Unholding or Unsuspending waits and is applied as the state reaches Execute; in a
        state already standing down the safe stop is the reaction; anywhere else it becomes Abort."""
        with self.machine.lock:
            state = self.machine.state
            try:
                self.machine.command(reaction.command)
            except CommandRefused:
                if reaction == Reaction.ABORT:
                    pass  # Aborting or Aborted already
                elif state in TO_EXECUTE and cause is not None:
                    self.defer(reaction, cause, detail)
                elif state not in STANDING_DOWN and state not in (State.ABORTING, State.ABORTED):
                    quiet(self.machine.command, Command.ABORT)
            return self.machine.state

    def record(self, cause: Cause, detail: str, reaction: Reaction, before: State, after: State, detected: float,
               times: tuple[float, float], source: str, causes: tuple[Cause, ...] = (),
               tile: int | None = None) -> FaultRecord:
        rec = FaultRecord(cause=cause, detail=detail, reaction=reaction, state_before=before, state_after=after,
                          source=source, detected=detected, emission_off=times[0], robot_stop=times[1],
                          causes=causes or (cause,), tile=tile)
        self.records.append(rec)
        return rec

    def on_trip(self, trip: Trip) -> None:
        """Called on the monitor thread: act first, report after (on the reporter thread)."""
        try:
            tile = self._current_tile()
            times = self.safe_stop(trip.detail)
            before = self.machine.state
            after = self.apply(trip.reaction, trip.cause, trip.detail)
            rec = self.record(trip.cause, trip.detail, trip.reaction, before, after, trip.detected, times, "monitor",
                              trip.causes, tile)
        except Exception as exc:
            self._on_error("trip", exc)
            self.laser_off()
            quiet(self.devices.robot.stop)
            return
        self._submit(self._report, rec)

    def fault(self, cause: Cause, detail: str, source: str = "job", detected: float | None = None) -> None:
        """A fault the job thread found: safe stop, then the configured reaction. Never raises."""
        try:
            t0 = time.monotonic() if detected is None else detected
            tile = self._current_tile()
            cut, self.cut_at = self.cut_at, None
            t_laser, t_robot = self.safe_stop(detail)
            if cut is not None and cut >= t0:  # the job thread already cut the laser when it saw it
                t_laser = min(t_laser, cut)
            reaction = self.reaction(cause)
            before = self.machine.state
            after = self.apply(reaction, cause, detail)
            self._report(self.record(cause, detail, reaction, before, after, t0, (t_laser, t_robot), source, (), tile))
        except Exception as exc:
            self._on_error("fault handling", exc)
            self.laser_off()
            quiet(self.devices.robot.stop)
            quiet(self.machine.command, Command.ABORT)
