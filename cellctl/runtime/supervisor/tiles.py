"""Tile execution and the emission gate: the one place cellctl commands emission.

For each tile: ``moving``, move and settle (every reading fresh before the move), ``settled``, load
the pattern and the power; then the gate reads the devices and must find the machine in Execute,
every interlock fresh and OK, the laser healthy and the robot settled at the tile's pose; the tile
is journaled ``firing`` (durably); then, under the emission lock and the machine's lock, so that no
transition can slip in between, the last check looks again (state, pending trip, the monitor's
fresh readings) and only then is the laser told to fire. A trip in between is seen by that last
check; a firing record for a tile that was never fired is taken back. While the tile fires, the
laser, the interlocks and the robot are watched; anything wrong cuts the laser and puts the tile
in doubt.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from cellctl.core import geometry
from cellctl.core.errors import CellError, DeviceFault, DeviceTimeout
from cellctl.core.vocab import FINISHED_TILE_STATES, Cause, Event, Mode, Phase, State
from cellctl.core.vocab import TileState as T
from cellctl.runtime.ledger import TileLedger
from cellctl.runtime.supervisor.context import CellContext
from cellctl.runtime.supervisor.devices import quiet
from cellctl.runtime.supervisor.reporting import Fault, Interrupted
from cellctl.runtime.supervisor.standoff import StandoffStep

Blocked = tuple[Cause | str, str]  # (cause, why): a cause, or "state" / "trip" for the machine's own


class TileExecutor:
    def __init__(self, ctx: CellContext, checkpoint: Callable[[], None], phase: Callable[[str], None]):
        self.ctx = ctx
        self._checkpoint = checkpoint
        self._phase = phase
        self.standoff = StandoffStep(ctx)
        self._with_standoff = True
        self.current: int | None = None  # the tile being moved to, fired or finished, by its number

    # --- the tile loop ------------------------------------------------------------------------------
    def run(self, job, ledger: TileLedger, on_done: Callable[[float], None], standoff: bool = True,
            reregister: Callable[[], None] | None = None) -> None:
        """Every tile not done or skipped, in order; tiles in doubt wait for the operator. Without
        ``standoff`` (calibration marks, fired at standoffs around focus on purpose) the distance
        sensors are not asked."""
        self._with_standoff = standoff
        self.await_decisions(job, ledger)
        self._phase(Phase.TILES)
        self._checkpoint()
        safety = self.ctx.safety
        safety.set_permit(True)
        first = job.plan.first_number  # a later pass's plan: the job's earlier tiles are finished
        for rec in ledger.tiles():
            if rec.state in FINISHED_TILE_STATES or rec.seq < first:
                continue
            while True:
                self._checkpoint()
                if reregister is not None and job.reregister:  # asked while held: the part moved
                    reregister()
                if not safety.permit:
                    safety.set_permit(True)
                state = ledger.state(rec.seq)
                if state in FINISHED_TILE_STATES:
                    break
                if state == T.FIRING:  # a firing record with no outcome: never fire it again unasked
                    self.in_doubt(job, ledger, rec.seq, "found firing with no outcome recorded")
                    continue
                if state in (T.MOVING, T.SETTLED):
                    ledger.set(rec.seq, T.PLANNED)
                if state == T.IN_DOUBT:
                    self.await_decisions(job, ledger)
                    continue
                t0 = time.perf_counter()
                if self.execute(job, ledger, rec.seq, job.plan.tile(rec.seq)):
                    on_done(time.perf_counter() - t0)
                    break
        self.current = None
        safety.set_permit(False)

    def await_decisions(self, job, ledger: TileLedger) -> None:
        announced = False
        while True:
            doubt = ledger.in_doubt()
            if not doubt:
                return
            if not announced:
                self._phase(Phase.DECISIONS)
                self.ctx.emit("event", {"kind": Event.IN_DOUBT, "job": job.id, "tiles": doubt,
                                        "message": f"{len(doubt)} tile(s) in doubt: decide refire or skip"})
                announced = True
            self._checkpoint()
            self.ctx.wait_change(0.2)

    def in_doubt(self, job, ledger: TileLedger, number: int, why: str) -> None:
        if quiet(ledger.set, number, T.IN_DOUBT, f"tile #{number} in doubt: {why}", True) is None:
            self.ctx.emit("event", {"kind": Event.IN_DOUBT, "job": job.id, "tiles": [number], "message": why})

    def execute(self, job, ledger: TileLedger, number: int, tile) -> bool:
        """Move, settle, fire one tile. False when it must be tried again (after a hold, say)."""
        ctx, d, safety = self.ctx, self.ctx.devices, self.ctx.safety
        self.current = number
        ledger.set(number, T.MOVING)
        try:
            self.move_and_settle(tile.pose)
            checked = self.standoff.enabled and self._with_standoff
            pose = self._standoff(job, ledger, number, tile) if checked else tile.pose
            ledger.set(number, T.SETTLED)
            recipe = job.recipe  # the layer's, written and read back before its tiles (layers.py)
            d.laser.load_pattern(tile.pattern(passes=recipe.passes if recipe is not None else 1))
            power = tile.power if tile.power is not None else recipe.power if recipe is not None else ctx.config.laser.power
            d.laser_source.set_power(power)
            blocked = self.gate(pose)  # reads devices: a lost link raises here
        except BaseException:
            quiet(ledger.set, number, T.PLANNED)
            raise
        if blocked is not None:
            ledger.set(number, T.PLANNED)
            return self._gate_closed(*blocked, pose)
        gate_t = time.monotonic()
        firing = {"recipe_id": job.recipe.id, "readback": job.readback} if job.recipe is not None else None
        ledger.set(number, T.FIRING, f"tile #{number} ({tile.id}) firing", data=firing)  # durable, before arming
        fired = False
        try:
            with safety.emission_lock:
                blocked = self.last_check(pose, gate_t)
                if blocked is None:
                    d.laser_source.emission_on()
                    d.laser.arm()
                    with ctx.machine.lock:  # no transition between this look and the beam coming on
                        blocked = self.last_check(pose, gate_t)
                        if blocked is None:
                            fired = True  # from here on, whatever happens, the tile may have been fired
                            d.laser.fire()
                if blocked is not None:
                    safety.laser_off()
        except BaseException as exc:
            safety.laser_off()
            if fired:
                self.in_doubt(job, ledger, number, f"the laser did not start the tile cleanly: {exc}")
            else:
                quiet(ledger.unfire, number, f"{type(exc).__name__}: {exc}")
            if isinstance(exc, CellError):
                ctx.await_reaction(Cause.LASER_TIMEOUT if isinstance(exc, DeviceTimeout) else Cause.LASER_FAULT,
                                   f"laser: {exc}")
            raise
        if blocked is not None:
            ledger.unfire(number, f"the last check before emission refused: {blocked[1]}")
            return self._gate_closed(*blocked, pose)
        try:
            if safety.trip.is_set():
                safety.laser_off()
                self.in_doubt(job, ledger, number, "a trip arrived as the tile started")
                raise Interrupted("trip at the start of the tile")
            t_fire = time.monotonic()
            self._await_tile(job, ledger, number, tile, pose)
            job.laser_on_s += time.monotonic() - t_fire
        except BaseException as exc:  # whatever it was, the laser is off and the tile is not left firing
            safety.laser_off()
            if ledger.state(number) == T.FIRING:
                self.in_doubt(job, ledger, number, f"the tile did not finish: {type(exc).__name__}: {exc}")
            raise
        ledger.set(number, T.DONE, f"tile #{number} ({tile.id}) done")
        job.fired_poses[number] = tuple(pose)
        d.laser.emission_off()
        d.laser_source.emission_off()
        return True

    def _standoff(self, job, ledger: TileLedger, number: int, tile) -> Sequence[float]:
        """The distance sensors at the settled pose: the pose the tile fires from (corrected within
        the touch-up limits, the robot re-settled there), or a Fault that holds the job."""
        actual = self.ctx.devices.robot.read_state().tcp_pose
        chk = self.standoff.check(job, tile, actual)
        fields = {"tile": number, **chk.journal()}
        if chk.refused:
            self.ctx.journal.event(job.id, Event.STANDOFF, f"tile #{number} ({tile.id}) not fired: {chk.refused}",
                                   fields, durable=True)
            raise Fault(Cause.STANDOFF, f"tile #{number}: {chk.refused}")
        what = "corrected" if chk.corrected_pose is not None else "in focus"
        self.ctx.journal.event(job.id, Event.STANDOFF, f"tile #{number} ({tile.id}) standoff "
                               f"{chk.error * 1000:+.2f} mm, tilt {chk.tilt:.2f} deg: {what}", fields)
        if chk.corrected_pose is None:
            return tile.pose
        dp, da = geometry.pose_distance(chk.corrected_pose, actual)
        lim = self.ctx.config.limits
        if dp > lim.settle_tolerance or np.degrees(da) > lim.settle_angle:
            self.move_and_settle(chk.corrected_pose)
        return chk.corrected_pose

    # --- the gate -----------------------------------------------------------------------------------
    def gate(self, pose: Sequence[float]) -> Blocked | None:
        """(cause, why) emission must not start now, from fresh device readings, or None."""
        blocked = self.last_check(pose, None)
        if blocked is not None:
            return blocked
        ls = self.ctx.devices.laser.read_state()
        if ls.fault:
            return Cause.LASER_FAULT, f"laser not ready: fault {ls.fault}"
        if not ls.enabled:
            return Cause.LASER_ENABLE, "laser not ready: laser enable is off"
        rs = self.ctx.devices.robot.read_state()
        if rs.protective_stop:
            return Cause.ROBOT_PROTECTIVE_STOP, "robot protective stop"
        if rs.emergency_stop:
            return Cause.ROBOT_EMERGENCY_STOP, "robot emergency stop"
        if rs.moving:
            return Cause.MOVE_TIMEOUT, "robot is not settled"
        return self._at_pose(rs, pose)

    def _at_pose(self, rs, pose: Sequence[float]) -> Blocked | None:
        dp, da = geometry.pose_distance(rs.tcp_pose, pose)
        lim = self.ctx.config.limits
        if dp > lim.settle_tolerance or np.degrees(da) > lim.settle_angle:
            return Cause.MOVE_TIMEOUT, f"robot is {dp * 1000:.2f} mm / {np.degrees(da):.2f} deg from the operation point"
        return None

    def last_check(self, pose: Sequence[float], since: float | None) -> Blocked | None:
        """The checks that need no device I/O: state, pending trip, mode, the monitor's fresh
        readings, and (with ``since``) any robot reading newer than the gate's own."""
        ctx = self.ctx
        state = ctx.machine.state
        if state != State.EXECUTE:
            return "state", f"state is {state.label}"
        if ctx.safety.trip.is_set():
            return "trip", "a trip is pending"
        if ctx.machine.mode == Mode.MANUAL:
            return "state", "unit mode is Manual"
        blocked = ctx.monitor.check()
        if blocked is not None:
            return blocked
        rs = ctx.monitor.robot_state
        if since is not None and rs is not None and rs.timestamp >= since:
            if rs.moving:
                return Cause.MOVE_TIMEOUT, "robot is moving"
            return self._at_pose(rs, pose)
        return None

    def _gate_closed(self, cause: Cause | str, why: str, pose: Sequence[float]) -> bool:
        """The gate refused: let a pending trip or command take the state out of Execute, or let the
        gate open (a late reading, a PLC granting enable a cycle later): False, the tile is tried
        again. When neither happens within the grace, the refusal is the fault of its cause."""
        ctx = self.ctx
        if cause == "state":
            return False
        if ctx.monitor_stalled():
            raise Fault(Cause.STALE_READING, f"emission refused: {why}")
        deadline = time.monotonic() + ctx.grace() + 0.05
        while time.monotonic() < deadline:
            if ctx.machine.state != State.EXECUTE or ctx.shutdown.is_set():
                return False
            time.sleep(0.002)
            if self.gate(pose) is None:
                return False
        if cause == "trip":
            raise Fault(Cause.INTERNAL_ERROR, "emission refused: a trip is pending but the state is still Execute")
        raise Fault(Cause(cause), f"emission refused: {why}")

    def _await_tile(self, job, ledger: TileLedger, number: int, tile, pose: Sequence[float]) -> None:
        ctx, d, safety = self.ctx, self.ctx.devices, self.ctx.safety
        lim = ctx.config.limits
        fire_t0 = time.monotonic()
        deadline = fire_t0 + ctx.budget(ctx.config.laser.fire_timeout)

        def cut(why: str) -> None:
            safety.cut()
            self.in_doubt(job, ledger, number, why)

        while True:
            if safety.trip.is_set() or ctx.machine.state not in (State.EXECUTE, State.HOLDING, State.STOPPING):
                cut("the tile was interrupted while firing")
                raise Interrupted("trip while firing")
            try:
                ls = d.laser.read_state()
            except CellError as exc:
                cut(f"lost the laser while firing: {exc}")
                ctx.await_reaction(Cause.LASER_TIMEOUT if isinstance(exc, DeviceTimeout) else Cause.DEVICE_LINK, str(exc))
            if ls.fault:
                cut(f"laser fault while firing: {ls.fault}")
                ctx.await_reaction(Cause.LASER_FAULT, f"laser fault while firing: {ls.fault}")
            if ls.tile_done and not ls.busy:
                return
            if not ls.busy:
                cut("the laser stopped before the tile completed")
                ctx.await_reaction(Cause.LASER_ENABLE, "the laser stopped before the tile completed")
            blocked = ctx.monitor.check()
            if blocked is not None:
                seen = time.monotonic()
                cut(f"while firing: {blocked[1]}")
                ctx.await_reaction(blocked[0], f"while firing: {blocked[1]}", seen)
            rs = ctx.monitor.robot_state
            if rs is not None and rs.timestamp >= fire_t0:
                dp, _ = geometry.pose_distance(rs.tcp_pose, pose)
                if dp > 4 * lim.settle_tolerance:
                    cut(f"robot moved {dp * 1000:.1f} mm while firing")
                    raise Fault(Cause.MOVE_TIMEOUT, f"robot moved {dp * 1000:.1f} mm while firing")
            if time.monotonic() > deadline:
                cut("the laser did not report the tile complete in time")
                raise Fault(Cause.LASER_TIMEOUT, f"tile not complete after {ctx.config.laser.fire_timeout:g} s")
            time.sleep(0.001)

    # --- motion -------------------------------------------------------------------------------------
    def move_and_settle(self, pose: Sequence[float]) -> None:
        try:
            self._move_and_settle(pose)
        except (Fault, Interrupted):
            raise
        except CellError as exc:
            # a robot call failed mid-move: a protective stop, say, that the monitor is about to
            # hold on; let it decide, and make a lost link the fault only if it does not
            try:
                self.robot_ok(self.ctx.devices.robot.read_state())
            except (Fault, Interrupted):
                raise
            except CellError:
                pass
            self.ctx.await_reaction(Cause.DEVICE_LINK, f"robot: {exc}")

    def _move_and_settle(self, pose: Sequence[float]) -> None:
        ctx = self.ctx
        d, lim = ctx.devices, ctx.config.limits
        why = d.robot.check_reachable(pose)
        if why:
            self.robot_ok(d.robot.read_state())  # a stopped robot answers "unreachable" to anything
            raise Fault(Cause.MOVE_TIMEOUT, f"pose unreachable: {why}")
        self.await_fresh("before a move")
        rs = d.robot.read_state()
        self.robot_ok(rs)
        if ctx.safety.trip.is_set() or ctx.shutdown.is_set() or ctx.machine.state != State.EXECUTE:
            raise Interrupted("no move: the job is stopping")
        ctx.safety.moving(True)
        try:
            try:
                d.robot.move_linear(pose, lim.speed, lim.acceleration)
            except DeviceFault as exc:
                self.robot_ok(d.robot.read_state())
                raise Fault(Cause.MOVE_TIMEOUT, f"move refused: {exc}") from None
            rs = d.robot.read_state()
            dist, _ = geometry.pose_distance(rs.tcp_pose, pose)
            deadline = time.monotonic() + ctx.budget(2 * dist / lim.speed + 2.0 + lim.move_timeout)
            settle_tol, angle_tol = lim.settle_tolerance, np.radians(lim.settle_angle)
            stale = ctx.config.interlocks.stale_after
            while True:
                state = ctx.machine.state
                if ctx.safety.trip.is_set() or state != State.EXECUTE:
                    quiet(d.robot.stop)
                    raise Interrupted(f"move interrupted ({state.label})")
                self.robot_ok(rs)
                if not rs.moving:
                    dp, da = geometry.pose_distance(rs.tcp_pose, pose)
                    if dp <= settle_tol and da <= angle_tol:
                        return
                stalled = ctx.monitor.stalled_for()
                if stalled > stale:  # nobody watches the interlocks: no motion either
                    quiet(d.robot.stop)
                    raise Fault(Cause.STALE_READING, f"the interlock monitor last completed a reading "
                                                     f"{stalled * 1000:.0f} ms ago: robot stopped")
                if time.monotonic() > deadline:
                    quiet(d.robot.stop)
                    raise Fault(Cause.MOVE_TIMEOUT, f"robot did not reach the pose within {lim.move_timeout:g} s")
                time.sleep(0.001)
                rs = d.robot.read_state()
        except BaseException:
            quiet(d.robot.stop)
            raise
        finally:
            ctx.safety.moving(False)

    def await_fresh(self, what: str) -> None:
        """Before anything moves: every reading fresh and OK. A late reading (the monitor was starved
        by planning, say) is waited for; anything else is the monitor's to trip on."""
        ctx = self.ctx
        deadline = time.monotonic() + ctx.grace()
        while True:
            blocked = ctx.monitor.check()
            if blocked is None:
                return
            if ctx.machine.state != State.EXECUTE or ctx.shutdown.is_set():
                raise Interrupted(f"{what}: {blocked[1]}")
            if time.monotonic() > deadline:
                raise Fault(blocked[0], f"{what}: {blocked[1]}")
            time.sleep(0.001)

    def robot_ok(self, rs) -> None:
        if rs.emergency_stop:
            quiet(self.ctx.devices.robot.stop)
            self.ctx.await_reaction(Cause.ROBOT_EMERGENCY_STOP, "robot emergency stop")
        if rs.protective_stop:
            quiet(self.ctx.devices.robot.stop)
            self.ctx.await_reaction(Cause.ROBOT_PROTECTIVE_STOP, "robot protective stop")
