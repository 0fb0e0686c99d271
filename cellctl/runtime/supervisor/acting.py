"""PackML's acting states (Resetting, Starting, Holding, Unholding, Suspending, Unsuspending,
Completing, Stopping, Aborting, Clearing): the work each does before it completes, on the
sequencer thread, and the wait for Execute that the job's phases go through."""

from __future__ import annotations

import time

from cellctl.core.errors import CellError
from cellctl.core.vocab import Cause, JobStatus, Reaction, State
from cellctl.runtime.supervisor.context import CellContext
from cellctl.runtime.supervisor.devices import quiet
from cellctl.runtime.supervisor.reporting import Fault, Interrupted

# causes Clearing resets by itself (a latched laser fault, a robot stop) rather than refusing on
CLEARABLE = frozenset({Cause.LASER_FAULT, Cause.ROBOT_PROTECTIVE_STOP, Cause.ROBOT_EMERGENCY_STOP, Cause.LASER_ENABLE})


class ActingStates:
    def __init__(self, ctx: CellContext, report):
        self.ctx = ctx
        self._report = report  # journal and publish a fault record
        self.jobs = None  # the JobRunner, set once built (the job is what the acting states act on)

    def step(self, state: State) -> bool:
        """Do the work of ``state`` if it is an acting state outside Execute; False if it is not."""
        work = {State.RESETTING: self.reset, State.STARTING: self.start, State.COMPLETING: self.complete,
                State.STOPPING: self.stop, State.ABORTING: self.abort, State.CLEARING: self.clear,
                State.HOLDING: self.hold_like, State.SUSPENDING: self.hold_like,
                State.UNHOLDING: self.unhold_like, State.UNSUSPENDING: self.unhold_like}.get(state)
        if work is None:
            return False
        work(state)
        return True

    # --- the wait for Execute -------------------------------------------------------------------------
    def checkpoint(self) -> None:
        """Return once in Execute; carry out Holding/Suspending and the un- states on the way;
        raise Interrupted when the job must leave Execute for good."""
        ctx = self.ctx
        while not ctx.shutdown.is_set():
            state = ctx.machine.state
            if state == State.EXECUTE:
                return
            if state in (State.HOLDING, State.SUSPENDING):
                self.hold_like(state)
            elif state in (State.UNHOLDING, State.UNSUSPENDING):
                self.unhold_like(state)
                if self.jobs.firing_phase() and ctx.machine.state == State.EXECUTE:
                    ctx.safety.set_permit(True)
            elif state in (State.HELD, State.SUSPENDED):
                ctx.machine.wait_for(lambda s, s0=state: s != s0 or ctx.shutdown.is_set(), timeout=0.2)
            else:
                raise Interrupted(state.label)
        raise Interrupted("shutdown")

    # --- the acting states -----------------------------------------------------------------------------
    def _clear_trip(self) -> None:
        """A new start from a stand-still: forget the trip, and have the monitor report anything
        still present afresh (so a condition that arrived during the acting state is not lost)."""
        self.ctx.safety.trip.clear()
        self.ctx.monitor.rearm()

    def _reset_faults(self, what: str) -> None:
        d = self.ctx.devices
        try:
            if self.ctx.monitor.laser_fault:
                d.laser.reset_fault()
            rs = d.robot.read_state()
            if rs.protective_stop or rs.emergency_stop:
                d.robot.recover()
        except CellError as exc:
            raise Fault(Cause.DEVICE_LINK, f"{what} failed: {exc}") from None

    def reset(self, state: State = State.RESETTING) -> None:
        self._reset_faults("reset")
        self.ctx.safety.take_deferred()
        self._clear_trip()
        self.ctx.machine.state_complete(State.RESETTING)

    def lock_door(self, what: str) -> tuple[Cause, str] | None:
        """Ask the PLC to lock the door and wait until it reads locked; (cause, why) if it will not."""
        ctx = self.ctx
        ctx.devices.enclosure.lock_door(True)
        deadline = time.monotonic() + max(2.0, 10 * ctx.config.interlocks.stale_after)
        while time.monotonic() < deadline:
            r, at = ctx.monitor.latest, ctx.monitor.latest_at
            if r is not None and time.monotonic() - at < 0.5:
                if r.inputs.get("door_locked"):
                    ctx.safety.expect_door_lock(True)
                    return None
                if not r.inputs.get("door_closed"):
                    return Cause.DOOR_CLOSED, f"{what}: the door is open, it cannot be locked"
            time.sleep(0.002)
        return Cause.DOOR_LOCKED, f"{what}: the door did not lock"

    def _finish(self, state: State, blocked: tuple[Cause, str] | None) -> None:
        """Complete an acting state that leads to Execute. Anything that forbids emission gets its
        configured reaction: abort from here, or suspend/hold once in Execute (PackML knows Suspend and
        Hold only from Execute), so a door opened during Unsuspending ends Suspended again."""
        ctx, safety = self.ctx, self.ctx.safety
        self._clear_trip()
        if blocked is None:
            ctx.await_readings()  # readings taken after what this state did (a robot recovered, say)
            blocked = ctx.monitor.check()
        if blocked is not None:
            cause, why = blocked
            reaction = safety.reaction(cause)
            if reaction == Reaction.ABORT:
                raise Fault(cause, why)
            safety.defer(reaction, cause, why)
        record = None
        with ctx.machine.lock:
            deferred = safety.take_deferred()
            if not ctx.machine.state_complete(state):
                return
            if deferred is not None and ctx.machine.state == State.EXECUTE:
                reaction, cause, why = deferred
                t0 = time.monotonic()
                times = safety.safe_stop(why)
                after = safety.apply(reaction)
                record = safety.record(cause, f"{why} (during {state.label})", reaction, State.EXECUTE, after, t0,
                                       times, "sequencer")
        if record is not None:
            self._report(record)

    def start(self, state: State = State.STARTING) -> None:
        blocked = self.lock_door("Starting")
        self.jobs.started()
        self._finish(State.STARTING, blocked)

    def hold_like(self, state: State) -> None:
        ctx = self.ctx
        ctx.safety.drop_permit()
        if state == State.SUSPENDING:
            quiet(ctx.devices.robot.stop)
        ctx.safety.unlock_door()
        self.jobs.set_status(JobStatus.HELD if state == State.HOLDING else JobStatus.SUSPENDED)
        ctx.machine.state_complete(state)

    def unhold_like(self, state: State) -> None:
        ctx = self.ctx
        try:
            rs = ctx.devices.robot.read_state()
            if rs.protective_stop:
                ctx.devices.robot.recover()
        except CellError as exc:
            raise Fault(Cause.DEVICE_LINK, f"{state.label}: robot did not recover: {exc}") from None
        blocked = self.lock_door(state.label)
        self.jobs.set_status(JobStatus.RUNNING)
        self._finish(state, blocked)

    def complete(self, state: State = State.COMPLETING) -> None:
        self.ctx.safety.laser_off()
        self.ctx.safety.unlock_door()
        self.jobs.completed()
        self.ctx.machine.state_complete(State.COMPLETING)

    def stop(self, state: State = State.STOPPING) -> None:
        self.ctx.safety.safe_stop("Stop")
        self.ctx.safety.unlock_door()
        self.jobs.ended(JobStatus.STOPPED)
        self.ctx.machine.state_complete(State.STOPPING)

    def abort(self, state: State = State.ABORTING) -> None:
        self.ctx.safety.safe_stop("Abort")
        self.ctx.safety.unlock_door()
        self.ctx.safety.take_deferred()
        quiet(self.jobs.ended, JobStatus.ABORTED)
        self.ctx.machine.state_complete(State.ABORTING)

    def clear(self, state: State = State.CLEARING) -> None:
        """Clearing resets what a reset can (a latched laser fault, a robot stop) and completes only
        if no abort cause is left; otherwise back to Aborting, with the cause in the fault record."""
        self._reset_faults("Clearing")
        self.ctx.await_readings()  # readings after the resets
        blocked = self.clear_block()
        if blocked is None and self.ctx.monitor.laser_fault:
            blocked = (Cause.LASER_FAULT, f"laser fault: {self.ctx.monitor.laser_fault}")
        if blocked is not None:
            raise Fault(blocked[0], f"Clearing: {blocked[1]}")
        self.ctx.machine.state_complete(State.CLEARING)

    def clear_block(self) -> tuple[Cause, str] | None:
        """Why Clear must be refused: an abort cause that clearing cannot remove is still present (an
        e-stop pressed, the key off, a link down). Laser faults and robot stops are reset by Clearing."""
        from cellctl.core.vocab import LINK_CAUSES

        for cause, detail in sorted(dict(self.ctx.monitor.conditions).items()):
            if cause in CLEARABLE:
                continue
            if self.ctx.safety.reaction(cause) == Reaction.ABORT or cause in LINK_CAUSES:
                return Cause(cause), detail
        return None
