"""The supervisor: owns the devices, the PackML machine and the journal, and sequences a job.

One sequencer thread does the acting states' work (Resetting, Starting, Holding, ...) and runs the
job's phases inside Execute: interlock check, scan, plan, operator approval, tiles. The interlock
monitor runs on its own thread and cuts the laser the moment anything trips. Operator commands
arrive from any thread (CLI, HMI) and are answered at once; long work happens on the sequencer.

Emission is commanded only inside ``_fire``, under the emission lock, after ``_gate`` has seen the
machine in Execute, every interlock fresh and OK, the laser healthy and the robot settled at the
tile's pose; the tile is journaled as ``firing`` (durably) before the laser is armed.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from cellctl import geometry, log
from cellctl.config import LoadedConfig
from cellctl.interlocks import InterlockMonitor, Trip
from cellctl.journal import Journal
from cellctl.machine import Command, Mode, PackMLMachine, State
from cellctl.planning.plan import Plan, plan_from_json
from drivers.base import (
    CaptureError,
    CellError,
    CommandRefused,
    DeviceError,
    DeviceTimeout,
    PlanError,
)
from drivers.registry import DriverContext, open_device

_log = log.get(__name__)

DEVICE_KINDS = ("enclosure", "laser_source", "laser", "robot", "camera")


class Devices:
    """The cell's devices, opened from the config's driver URLs."""

    def __init__(self, ctx: DriverContext):
        self.ctx = ctx
        self.enclosure = open_device("enclosure", ctx)
        self.laser_source = open_device("laser_source", ctx)
        self.laser = open_device("laser", ctx)
        self.robot = open_device("robot", ctx)
        self.camera = open_device("camera", ctx)
        self.connected = False

    def connect(self) -> None:
        done = []
        try:
            for kind in DEVICE_KINDS:
                getattr(self, kind).connect()
                done.append(kind)
        except BaseException:
            for kind in reversed(done):
                _quiet(getattr(self, kind).close)
            raise
        self.connected = True

    def close(self) -> None:
        for kind in reversed(DEVICE_KINDS):
            _quiet(getattr(self, kind).close)
        self.connected = False


def _quiet(fn: Callable, *args) -> Exception | None:
    try:
        fn(*args)
        return None
    except Exception as exc:  # safety actions must all be tried, whatever one of them raises
        _log.warning("safety action failed", action=getattr(fn, "__qualname__", str(fn)), error=str(exc))
        return exc


@dataclass(frozen=True)
class JobSpec:
    name: str = "job"
    captures: tuple[str, ...] = ()  # capture folders or recordings instead of scanning with the camera
    prompts: tuple[tuple[int, int], ...] | None = None

    def to_dict(self) -> dict:
        return {"name": self.name, "captures": list(self.captures),
                "prompts": [list(p) for p in self.prompts] if self.prompts else None}

    @classmethod
    def from_dict(cls, d: Any) -> "JobSpec":
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise CommandRefused("job: must be an object with name, captures, prompts")
        unknown = set(d) - {"name", "captures", "prompts"}
        if unknown:
            raise CommandRefused(f"job: unknown key {sorted(unknown)[0]!r}")
        name = d.get("name", "job")
        if not isinstance(name, str) or not name or len(name) > 200:
            raise CommandRefused("job.name: must be a non-empty string of at most 200 characters")
        caps = d.get("captures") or []
        if not isinstance(caps, list) or not all(isinstance(c, str) and c for c in caps):
            raise CommandRefused("job.captures: must be a list of paths")
        prompts = d.get("prompts")
        if prompts is not None:
            if not isinstance(prompts, list) or not all(
                isinstance(p, list) and len(p) == 2 and all(isinstance(v, int) and v >= 0 for v in p) for p in prompts
            ):
                raise CommandRefused("job.prompts: must be a list of [u, v] pixel pairs")
            prompts = tuple(tuple(p) for p in prompts)
        return cls(name=name, captures=tuple(caps), prompts=prompts)


@dataclass
class JobRun:
    id: str
    spec: JobSpec
    plan: Plan | None = None
    plan_files: dict[str, str] = field(default_factory=dict)
    approved: bool = False
    rejected: str | None = None
    phase: str = "loaded"
    phase_times: dict[str, float] = field(default_factory=dict)
    started: float | None = None
    tile_seconds: list[float] = field(default_factory=list)


class _Interrupted(Exception):
    """The job cannot go on in the current state (stopping, aborting): leave the phase."""


class _Fault(CellError):
    def __init__(self, cause: str, detail: str):
        super().__init__(detail)
        self.cause = cause


Listener = Callable[[str, dict], None]


class Supervisor:
    def __init__(self, loaded: LoadedConfig, journal: Journal, *, out_dir: Path | None = None,
                 flat_out: bool = False, time_scale: float = 1.0, shared: dict | None = None,
                 devices: Devices | None = None):
        self.loaded = loaded
        self.config = loaded.config
        self.journal = journal
        self.out_dir = Path(out_dir) if out_dir else journal.path.parent / "jobs"
        self.flat_out = flat_out
        self.time_scale = time_scale
        self.ctx = DriverContext(self.config, loaded.base_dir, shared if shared is not None else {})
        self.devices = devices or Devices(self.ctx)
        self.machine = PackMLMachine()
        self.machine.add_listener(self._on_state)
        self.monitor = InterlockMonitor(self.devices, self.config.interlocks, lambda: self.machine.state,
                                        lambda: self._permit, self._on_trip)
        self.job: JobRun | None = None
        from cellctl.planning.worker import PlanWorker

        self.planner = PlanWorker()
        self._listeners: list[Listener] = []
        self._cv = threading.Condition()
        self._trip = threading.Event()
        self._emission_lock = threading.Lock()
        self._permit = False
        self._firing_seq: int | None = None
        self._shutdown = threading.Event()
        self._thread: threading.Thread | None = None
        self.faults: list[dict] = []
        self.last_fault: str | None = None
        self.current_target: Sequence[float] | None = None

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Connect the devices, start the monitor and the sequencer, reopen an unfinished job."""
        self.planner.start()
        self.devices.connect()
        self.devices.robot.set_tool(self.config.T_flange_laser, self.config.limits.payload)
        _quiet(self.devices.enclosure.set_laser_permit, False)
        self.monitor.start()
        self._thread = threading.Thread(target=self._sequencer, name="sequencer", daemon=True)
        self._thread.start()
        self._recover_jobs()

    def shutdown(self, reason: str = "shutdown") -> None:
        """Laser off, robot stop, threads joined, devices closed. Safe to call twice."""
        self._shutdown.set()  # first: the sequencer must not start another move or tile
        self.safe_stop(reason)
        with self._cv:
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        self.monitor.stop()
        self.planner.close()
        if self.job is not None and self.machine.state not in (State.COMPLETE, State.STOPPED, State.ABORTED, State.IDLE):
            self.journal.event(self.job.id, "note", f"cellctl stopped during {self.machine.state.label}", durable=True)
        self.devices.close()

    def threads_alive(self) -> dict[str, bool]:
        """Whether the sequencer and the interlock monitor threads run (the daemon's watchdog)."""
        monitor = self.monitor._thread
        return {"sequencer": self._thread is not None and self._thread.is_alive(),
                "interlock-monitor": monitor is not None and monitor.is_alive()}

    def subscribe(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def _emit(self, kind: str, data: dict) -> None:
        for listener in list(self._listeners):
            try:
                listener(kind, data)
            except Exception:
                _log.exception("listener failed", kind=kind)

    # --- safety ----------------------------------------------------------------------------------
    def laser_off(self) -> float:
        """Every path that can stop emission, scan head first; returns when it was first commanded."""
        t = time.monotonic()
        d = self.devices
        _quiet(d.laser.emission_off)
        _quiet(d.laser_source.emission_off)
        _quiet(d.enclosure.set_laser_permit, False)
        self._permit = False
        return t

    def safe_stop(self, reason: str) -> dict:
        """Laser off first, then robot stop. Returns the instants, for the fault report."""
        self._trip.set()
        t_laser = self.laser_off()
        t_robot = time.monotonic()
        _quiet(self.devices.robot.stop)
        # a job thread inside the emission gate may have armed in between: once it leaves, off again
        if self._emission_lock.acquire(timeout=0.05):
            self._emission_lock.release()
        self.laser_off()
        return {"emission_off": t_laser, "robot_stop": t_robot, "reason": reason}

    def _on_trip(self, trip: Trip) -> None:
        """Called on the monitor thread: act first, report after."""
        times = self.safe_stop(trip.detail)
        cmd = {"suspend": Command.SUSPEND, "hold": Command.HOLD, "abort": Command.ABORT}[trip.reaction]
        before = self.machine.state
        try:
            self.machine.command(cmd)
        except CommandRefused:
            pass
        record = {
            "cause": trip.cause, "detail": trip.detail, "reaction": trip.reaction, "state_before": before.label,
            "state_after": self.machine.state.label, "detected": trip.detected,
            "to_emission_off_s": times["emission_off"] - trip.detected, "to_robot_stop_s": times["robot_stop"] - trip.detected,
            "tile": self._firing_seq,
        }
        self._record_fault(record)

    def _record_fault(self, record: dict) -> None:
        self.faults.append(record)
        self.last_fault = record["detail"]
        job_id = self.job.id if self.job else None
        _quiet(self.journal.event, job_id, "fault", f"{record['cause']}: {record['detail']} -> {record['reaction']}",
               {k: v for k, v in record.items() if k != "detected"}, True)
        _log.warning("trip", **{k: v for k, v in record.items() if k != "detected"})
        self._emit("event", {"kind": "fault", **{k: v for k, v in record.items() if k != "detected"}})
        with self._cv:
            self._cv.notify_all()

    def _fault(self, cause: str, detail: str) -> None:
        """A fault the job thread found: safe stop, then the configured reaction."""
        t0 = time.monotonic()
        times = self.safe_stop(detail)
        reaction = self.config.interlocks.reactions.get(cause, "abort")
        cmd = {"suspend": Command.SUSPEND, "hold": Command.HOLD, "abort": Command.ABORT, "stop": Command.STOP}[reaction]
        before = self.machine.state
        try:
            self.machine.command(cmd)
        except CommandRefused:
            if reaction != "abort" and before not in (State.ABORTING, State.ABORTED):
                _quiet(self.machine.command, Command.ABORT)
        self._record_fault({
            "cause": cause, "detail": detail, "reaction": reaction, "state_before": before.label,
            "state_after": self.machine.state.label, "to_emission_off_s": times["emission_off"] - t0,
            "to_robot_stop_s": times["robot_stop"] - t0, "tile": self._firing_seq,
        })

    # --- operator commands (any thread) --------------------------------------------------------
    def _log_command(self, operator: str, name: str, args: dict, ok: bool, message: str) -> None:
        job_id = self.job.id if self.job else None
        _quiet(self.journal.event, job_id, "command", f"{operator}: {name} -> {'ok' if ok else 'refused'}: {message}",
               {"operator": operator, "command": name, "args": args, "ok": ok, "message": message}, True)
        self._emit("event", {"kind": "command", "operator": operator, "command": name, "ok": ok, "message": message})

    def run_command(self, name: str, args: dict | None = None, operator: str = "local") -> dict:
        """One entry point for every operator command; the answer is a dict with ``ok``."""
        args = args or {}
        handlers: dict[str, Callable[[dict], str]] = {
            **{c.name.lower(): (lambda a, c=c: self._pack(c)) for c in Command},
            "load": self._cmd_load,
            "resume": self._cmd_resume,
            "approve": lambda a: self._cmd_approve(True, a),
            "reject": lambda a: self._cmd_approve(False, a),
            "decide": self._cmd_decide,
            "mode": self._cmd_mode,
        }
        handler = handlers.get(name)
        if handler is None:
            msg = f"unknown command {name!r}; known: {', '.join(sorted(handlers))}"
            self._log_command(operator, name, args, False, msg)
            return {"ok": False, "error": msg}
        try:
            message = handler(args)
        except CommandRefused as exc:
            self._log_command(operator, name, args, False, str(exc))
            return {"ok": False, "error": str(exc), "state": self.machine.state.label}
        except CellError as exc:
            self._log_command(operator, name, args, False, str(exc))
            return {"ok": False, "error": str(exc), "state": self.machine.state.label}
        self._log_command(operator, name, args, True, message)
        return {"ok": True, "message": message, "state": self.machine.state.label,
                "job": self.job.id if self.job else None}

    def _pack(self, cmd: Command) -> str:
        state = self.machine.state
        label = cmd.label
        if cmd == Command.START:
            if self.job is None or self.job.phase in ("complete", "rejected"):
                raise CommandRefused(f"{label} refused: no job loaded (load a job first)")
            if self.machine.mode == Mode.MANUAL:
                raise CommandRefused(f"{label} refused: unit mode is Manual")
        if cmd in (Command.START, Command.UNHOLD, Command.UNSUSPEND, Command.RESET) and state in (
                State.IDLE, State.HELD, State.SUSPENDED, State.STOPPED, State.COMPLETE):
            ok, why = self._interlocks_ok(ignore=("door_locked",))
            if not ok and cmd != Command.RESET:
                raise CommandRefused(f"{label} refused: {why}")
        if cmd in (Command.ABORT, Command.SUSPEND) and self.machine.state in (
                set(State) - {State.ABORTING, State.ABORTED}):
            if cmd == Command.ABORT or state == State.EXECUTE:
                self.safe_stop(f"{label} command")
        new = self.machine.command(cmd)
        if cmd in (Command.UNHOLD, Command.UNSUSPEND, Command.RESET, Command.CLEAR):
            self.monitor.rearm()
        with self._cv:
            self._cv.notify_all()
        return f"{label} accepted: state is {new.label}"

    def _interlocks_ok(self, ignore: tuple[str, ...] = ()) -> tuple[bool, str]:
        reading = self.monitor.latest
        if reading is None or time.monotonic() - self.monitor.latest_at > self.config.interlocks.stale_after * 5:
            return False, "no fresh interlock reading"
        failed = [n for n in reading.failed() if n not in ignore]
        if failed:
            return False, f"interlock not OK: {', '.join(failed)}"
        if self.monitor.laser_fault:
            return False, f"laser fault: {self.monitor.laser_fault}"
        return True, ""

    def _require_state(self, what: str, states: set[State]) -> None:
        if self.machine.state not in states:
            raise CommandRefused(f"{what} refused: state is {self.machine.state.label}")

    def _cmd_load(self, args: dict) -> str:
        self._require_state("Load", {State.IDLE, State.STOPPED, State.COMPLETE, State.ABORTED})
        spec = JobSpec.from_dict(args.get("job", {k: v for k, v in args.items() if k in ("name", "captures", "prompts")}))
        for c in spec.captures:
            if not self.ctx.resolve(c).exists():
                raise CommandRefused(f"Load refused: capture {c!r} does not exist")
        if self.job is not None and self.job.phase not in ("complete", "rejected"):
            self.journal.set_status(self.job.id, "stopped", f"job replaced by a new job {spec.name!r}")
        job_id = self.journal.create_job(self.config.cell.id, spec.name, spec.to_dict())
        self.job = JobRun(job_id, spec)
        self._emit("event", {"kind": "job", "job": job_id, "message": f"job {spec.name!r} loaded"})
        return f"job {job_id} loaded"

    def _cmd_resume(self, args: dict) -> str:
        self._require_state("Resume", {State.IDLE, State.STOPPED, State.COMPLETE, State.ABORTED})
        job_id = args.get("job")
        if not isinstance(job_id, str):
            raise CommandRefused("resume: needs 'job', the id of a job in the journal")
        self._reopen(job_id)
        assert self.job is not None
        return f"job {job_id} reopened at phase {self.job.phase}"

    def _cmd_approve(self, approve: bool, args: dict) -> str:
        what = "Approve" if approve else "Reject"
        if self.job is None or self.job.phase != "approval":
            raise CommandRefused(f"{what} refused: no plan is waiting for approval")
        with self._cv:
            if approve:
                self.job.approved = True
            else:
                self.job.rejected = str(args.get("reason") or "rejected by the operator")
            self._cv.notify_all()
        return f"plan {'approved' if approve else 'rejected'}"

    def _cmd_decide(self, args: dict) -> str:
        if self.job is None:
            raise CommandRefused("decide refused: no job loaded")
        seq, decision = args.get("tile"), args.get("decision")
        if not isinstance(seq, int) or isinstance(seq, bool):
            raise CommandRefused("decide: 'tile' must be the tile's sequence number (an integer)")
        if decision not in ("refire", "skip"):
            raise CommandRefused("decide: 'decision' must be 'refire' or 'skip'")
        rec = {t.seq: t for t in self.journal.tiles(self.job.id)}.get(seq)
        if rec is None:
            raise CommandRefused(f"decide refused: job has no tile #{seq}")
        if rec.state != "in_doubt":
            raise CommandRefused(f"decide refused: tile #{seq} is {rec.state}, not in doubt")
        new = "planned" if decision == "refire" else "skipped"
        self.journal.tile(self.job.id, seq, new, f"tile #{seq} ({rec.tile_id}) in doubt: operator chose {decision}",
                          durable=True)
        with self._cv:
            self._cv.notify_all()
        return f"tile #{seq} will be {'fired again' if decision == 'refire' else 'skipped'}"

    def _cmd_mode(self, args: dict) -> str:
        name = str(args.get("mode", "")).upper()
        if name not in Mode.__members__:
            raise CommandRefused(f"mode: must be one of {', '.join(m.label for m in Mode)}")
        self.machine.set_mode(Mode[name])
        return f"unit mode is {Mode[name].label}"

    # --- journal recovery ------------------------------------------------------------------------
    def _recover_jobs(self) -> None:
        unfinished = self.journal.unfinished_jobs()
        if unfinished:
            self._reopen(unfinished[0].id)

    def _reopen(self, job_id: str) -> None:
        rec = self.journal.job(job_id)
        doubt = self.journal.recover(job_id)
        run = JobRun(rec.id, JobSpec.from_dict(rec.spec))
        if rec.plan:
            run.plan = plan_from_json(rec.plan, f"journal {job_id}")
            run.approved = rec.status in ("running", "held", "suspended") or any(
                t.state != "planned" for t in self.journal.tiles(job_id))
            run.phase = "tiles" if run.approved else "approval"
        self.job = run
        self.journal.event(job_id, "job", f"job reopened ({len(doubt)} tile(s) in doubt)", {"in_doubt": doubt},
                           durable=True)
        _log.info("job reopened", job=job_id, in_doubt=doubt, phase=run.phase)
        self._emit("event", {"kind": "job", "job": job_id, "message": "job reopened", "in_doubt": doubt})

    # --- state machine reactions ------------------------------------------------------------------
    def _on_state(self, before: State, after: State, cause: str) -> None:
        job_id = self.job.id if self.job else None
        _quiet(self.journal.event, job_id, "state", f"{before.label} -> {after.label} ({cause})",
               {"from": before.label, "to": after.label, "cause": cause})
        light = {State.EXECUTE: (False, False, True), State.ABORTED: (True, False, False),
                 State.ABORTING: (True, False, False)}.get(after, (False, True, False))
        _quiet(self.devices.enclosure.set_stack_light, *light)
        self._emit("state", {"state": after.label, "state_id": int(after), "previous": before.label,
                             "mode": self.machine.mode.label, "cause": cause})
        with self._cv:
            self._cv.notify_all()

    def _sequencer(self) -> None:
        while not self._shutdown.is_set():
            state = self.machine.state
            try:
                if state == State.RESETTING:
                    self._do_reset()
                elif state == State.STARTING:
                    self._do_start()
                elif state == State.EXECUTE:
                    self._run_job()
                elif state in (State.HOLDING, State.SUSPENDING, State.UNHOLDING, State.UNSUSPENDING):
                    self._checkpoint_outside_job()
                elif state == State.COMPLETING:
                    self._do_complete()
                elif state == State.STOPPING:
                    self._do_stop()
                elif state == State.ABORTING:
                    self._do_abort()
                elif state == State.CLEARING:
                    self._do_clear()
                else:
                    self.machine.wait_for(lambda s, s0=state: s != s0, timeout=0.2)
            except _Interrupted:
                continue
            except _Fault as exc:
                self._fault(exc.cause, str(exc))
            except Exception as exc:  # no exception may leave the laser on or kill the sequencer
                _log.exception("sequencer error", state=state.label)
                self._fault("device_link" if isinstance(exc, DeviceError) else "stale_reading",
                            f"{type(exc).__name__}: {exc}")

    def _sleep(self, seconds: float) -> None:
        """A dwell in the cell's time (scaled in simulation)."""
        if seconds * self.time_scale > 0:
            self._shutdown.wait(seconds * self.time_scale)

    def _wait_state(self, timeout: float) -> None:
        with self._cv:
            self._cv.wait(timeout)

    # acting states ---------------------------------------------------------------------------------
    def _do_reset(self) -> None:
        d = self.devices
        try:
            if self.monitor.laser_fault:
                d.laser.reset_fault()
            rs = d.robot.read_state()
            if rs.protective_stop or rs.emergency_stop:
                d.robot.recover()
        except CellError as exc:
            raise _Fault("device_link", f"reset failed: {exc}") from None
        self._trip.clear()
        self.machine.state_complete(State.RESETTING)

    def _lock_door(self, what: str) -> None:
        self.devices.enclosure.lock_door(True)
        deadline = time.monotonic() + max(2.0, 10 * self.config.interlocks.stale_after)
        while time.monotonic() < deadline:
            r = self.monitor.latest
            if r is not None and r.inputs.get("door_locked") and time.monotonic() - self.monitor.latest_at < 0.5:
                return
            time.sleep(0.002)
        raise _Fault("door_locked", f"{what}: the door did not lock")

    def _do_start(self) -> None:
        self._lock_door("Starting")
        ok, why = self._interlocks_ok()
        if not ok:
            raise _Fault("device_link", f"Starting: {why}")
        self._trip.clear()
        self.monitor.rearm()
        if self.job and self.job.started is None:
            self.job.started = time.monotonic()
        self.machine.state_complete(State.STARTING)

    def _do_hold_like(self, state: State) -> None:
        self._permit = False
        _quiet(self.devices.enclosure.set_laser_permit, False)
        if state == State.SUSPENDING:
            _quiet(self.devices.robot.stop)
        _quiet(self.devices.enclosure.lock_door, False)
        if self.job:
            self.journal.set_status(self.job.id, "held" if state == State.HOLDING else "suspended")
        self.machine.state_complete(state)

    def _do_unhold_like(self, state: State) -> None:
        try:
            rs = self.devices.robot.read_state()
            if rs.protective_stop:
                self.devices.robot.recover()
        except CellError as exc:
            raise _Fault("device_link", f"{state.label}: robot did not recover: {exc}") from None
        self._lock_door(state.label)
        ok, why = self._interlocks_ok()
        if not ok:
            raise _Fault("device_link", f"{state.label}: {why}")
        self._trip.clear()
        self.monitor.rearm()
        if self.job:
            self.journal.set_status(self.job.id, "running")
        self.machine.state_complete(state)

    def _checkpoint_outside_job(self) -> None:
        state = self.machine.state
        if state in (State.HOLDING, State.SUSPENDING):
            self._do_hold_like(state)
        elif state in (State.UNHOLDING, State.UNSUSPENDING):
            self._do_unhold_like(state)

    def _do_complete(self) -> None:
        self.laser_off()
        _quiet(self.devices.enclosure.lock_door, False)
        if self.job:
            self.journal.set_status(self.job.id, "complete")
            self.job.phase = "complete"
            self.journal.store_report(self.job.id, self.report())
        self.machine.state_complete(State.COMPLETING)

    def _do_stop(self) -> None:
        self.safe_stop("Stop")
        _quiet(self.devices.enclosure.lock_door, False)
        if self.job and self.job.phase not in ("complete", "rejected"):
            self.journal.set_status(self.job.id, "stopped")
        self.machine.state_complete(State.STOPPING)

    def _do_abort(self) -> None:
        self.safe_stop("Abort")
        _quiet(self.devices.enclosure.lock_door, False)
        if self.job and self.job.phase not in ("complete", "rejected"):
            _quiet(self.journal.set_status, self.job.id, "aborted")
        self.machine.state_complete(State.ABORTING)

    def _do_clear(self) -> None:
        self.machine.state_complete(State.CLEARING)

    # the job ------------------------------------------------------------------------------------------
    def _checkpoint(self) -> None:
        """Return once in Execute; carry out Holding/Suspending and the un- states on the way;
        raise _Interrupted when the job must leave Execute for good."""
        while not self._shutdown.is_set():
            state = self.machine.state
            if state == State.EXECUTE:
                return
            if state in (State.HOLDING, State.SUSPENDING):
                self._do_hold_like(state)
            elif state in (State.UNHOLDING, State.UNSUSPENDING):
                self._do_unhold_like(state)
                if self.job and self.job.phase == "tiles":
                    self._set_permit(True)
            elif state in (State.HELD, State.SUSPENDED):
                self.machine.wait_for(lambda s, s0=state: s != s0, timeout=0.2)
            else:
                raise _Interrupted(state.label)
        raise _Interrupted("shutdown")

    def _phase(self, name: str) -> None:
        assert self.job is not None
        self.job.phase = name
        self.job.phase_times.setdefault(name, 0.0)
        self.journal.event(self.job.id, "phase", f"phase {name}")
        self._emit("progress", self.progress())

    def _timed(self, name: str, fn: Callable[[], Any]) -> Any:
        self._phase(name)
        t0 = time.perf_counter()
        try:
            return fn()
        finally:
            assert self.job is not None
            self.job.phase_times[name] = self.job.phase_times.get(name, 0.0) + time.perf_counter() - t0

    def _run_job(self) -> None:
        job = self.job
        if job is None:
            raise _Fault("device_link", "Execute without a job")
        self._checkpoint()
        self.journal.set_status(job.id, "running" if job.approved else "scanning")
        if job.plan is None:
            self._timed("interlocks", self._check_interlocks)
            captures = self._timed("scan", self._scan)
            self._timed("plan", lambda: self._plan(captures))
        if not job.approved:
            self._timed("approval", self._await_approval)
        self._timed("tiles", self._run_tiles)
        self._checkpoint()
        self.machine.state_complete(State.EXECUTE)

    def _check_interlocks(self) -> None:
        self._checkpoint()
        ok, why = self._interlocks_ok()
        if not ok:
            raise _Fault("device_link", f"interlock check: {why}")
        self.journal.event(self.job.id if self.job else None, "note", "interlocks OK")

    def _camera_pose_for(self, eye, target) -> np.ndarray:
        up = self.config.up
        T = geometry.look_at(eye, target, up)
        if abs(np.dot(T[:3, 2], up)) > 0.99:  # looking straight along up: any roll will do
            T = geometry.look_at(eye, target, [1.0, 0.0, 0.0])
        return T

    def _scan(self) -> list:
        job = self.job
        assert job is not None
        if job.spec.captures:
            from cellctl.perception.sources import load_captures

            return load_captures([str(self.ctx.resolve(c)) for c in job.spec.captures])
        cam = self.config.camera
        T_flange_camera, T_flange_laser = self.config.T_flange_camera, self.config.T_flange_laser
        captures = []
        for k, view in enumerate(cam.views):
            self._checkpoint()
            T_base_camera = self._camera_pose_for(view.eye, view.target)
            T_base_tcp = T_base_camera @ geometry.invert(T_flange_camera) @ T_flange_laser
            pose = geometry.matrix_to_pose(T_base_tcp)
            self._move_and_settle(pose)
            self._sleep(cam.settle_time)
            actual = self.devices.robot.read_state().tcp_pose
            T_actual = geometry.pose_to_matrix(actual) @ geometry.invert(T_flange_laser) @ T_flange_camera
            capture = None
            last: Exception | None = None
            for attempt in range(3):
                try:
                    capture = self.devices.camera.capture(T_actual, cam.capture_timeout)
                    break
                except DeviceTimeout as exc:
                    _log.warning("capture timed out", view=k, attempt=attempt + 1, error=str(exc))
                    last = exc
            if capture is None:
                raise _Fault("camera_timeout", f"camera: no frame for view {k} after 3 tries ({last})")
            captures.append(capture)
            self.journal.event(job.id, "scan", f"view {k} captured", {"view": k, "pose": list(actual)})
        return captures

    def _plan(self, captures) -> None:
        from cellctl.planning.planner import PlanParams, apply_reach
        from cellctl.planning.worker import Interrupted, PlanRequest

        job = self.job
        assert job is not None
        self._checkpoint()
        self.journal.set_status(job.id, "planning")
        prompts = list(job.spec.prompts) if job.spec.prompts else [self.config.camera.prompt] * len(captures)
        req = PlanRequest(captures=list(captures), config=self.config, prompts=prompts, out_dir=str(self.job_dir()),
                          title=f"Plan for job {job.spec.name} ({job.id})")
        going = lambda: not self._shutdown.is_set() and self.machine.state not in (  # noqa: E731
            State.STOPPING, State.STOPPED, State.ABORTING, State.ABORTED)
        try:
            result = self.planner.run(req, going)
            plan = apply_reach(result.plan, result.surface, PlanParams.from_config(self.config),
                               self.devices.robot.check_reachable)
            if plan is not result.plan:
                plan.save(Path(result.files["plan"]))
        except Interrupted:
            raise _Interrupted("planning interrupted") from None
        except (PlanError, CaptureError) as exc:
            job.rejected = str(exc)
            job.phase = "rejected"
            self.journal.set_status(job.id, "rejected", f"plan refused: {exc}")
            self._emit("event", {"kind": "plan_refused", "job": job.id, "message": str(exc)})
            _log.error("plan refused", job=job.id, reason=str(exc))
            self.laser_off()
            _quiet(self.machine.command, Command.STOP)
            raise _Interrupted("plan refused") from None
        job.plan = plan
        job.plan_files = result.files
        self.journal.store_plan(job.id, plan.to_json(), [(t.id, t.pass_) for t in plan.tiles])
        self.journal.set_status(job.id, "awaiting_approval")
        _log.info("plan stored", job=job.id, tiles=len(plan.tiles), seconds=round(result.seconds, 2))
        self._emit("plan", {"job": job.id, "plan": plan.to_json(), "files": job.plan_files})

    def job_dir(self) -> Path:
        assert self.job is not None
        return self.out_dir if self.flat_out else self.out_dir / self.job.id

    def _await_approval(self) -> None:
        job = self.job
        assert job is not None
        if self.config.plan.approval == "auto":
            job.approved = True
            self.journal.event(job.id, "plan", "plan approved automatically (plan.approval = auto)", durable=True)
        while not job.approved:
            self._checkpoint()
            if job.rejected:
                self.journal.set_status(job.id, "rejected", f"plan rejected: {job.rejected}")
                job.phase = "rejected"
                _quiet(self.machine.command, Command.STOP)
                raise _Interrupted("rejected")
            self._wait_state(0.2)
        self.journal.set_status(job.id, "running")

    def _await_decisions(self) -> None:
        job = self.job
        assert job is not None
        announced = False
        while True:
            doubt = [t.seq for t in self.journal.tiles(job.id) if t.state == "in_doubt"]
            if not doubt:
                return
            if not announced:
                self._phase("decisions")
                self._emit("event", {"kind": "in_doubt", "job": job.id, "tiles": doubt,
                                     "message": f"{len(doubt)} tile(s) in doubt: decide refire or skip"})
                announced = True
            self._checkpoint()
            self._wait_state(0.2)

    def _set_permit(self, on: bool) -> None:
        self.devices.enclosure.set_laser_permit(on)
        self._permit = on

    def _run_tiles(self) -> None:
        job = self.job
        assert job is not None and job.plan is not None
        self._await_decisions()
        self._phase("tiles")
        self._checkpoint()
        self._set_permit(True)
        tiles = job.plan.tiles
        for rec in self.journal.tiles(job.id):
            if rec.state in ("done", "skipped"):
                continue
            while True:
                self._checkpoint()
                if not self._permit:
                    self._set_permit(True)
                state = self.journal.tile_state(job.id, rec.seq)
                if state in ("done", "skipped"):
                    break
                if state == "in_doubt":
                    self._await_decisions()
                    continue
                t0 = time.perf_counter()
                if self._execute_tile(rec.seq, tiles[rec.seq]):
                    job.tile_seconds.append(time.perf_counter() - t0)
                    self._emit("progress", self.progress())
                    break
        self._set_permit(False)

    def _execute_tile(self, seq: int, tile) -> bool:
        """Move, settle, fire one tile. False when it must be tried again after a hold."""
        job = self.job
        assert job is not None
        d = self.devices
        self.journal.tile(job.id, seq, "moving")
        try:
            self._move_and_settle(tile.pose)
        except _Interrupted:
            self.journal.tile(job.id, seq, "planned")
            raise
        self.journal.tile(job.id, seq, "settled")
        d.laser.load_pattern(tile.pattern())
        d.laser_source.set_power(self.config.laser.power)
        with self._emission_lock:
            why = self._gate(tile.pose)
            if why:
                self.journal.tile(job.id, seq, "planned")
                return self._gate_closed(why)
            self.journal.tile(job.id, seq, "firing", f"tile #{seq} ({tile.id}) firing")
            self._firing_seq = seq
            step = "arm"
            try:
                d.laser_source.emission_on()
                d.laser.arm()
                step = "fire"
                d.laser.fire()
            except CellError as exc:
                self.laser_off()
                self._firing_seq = None
                if step == "arm":  # refused before the fire command: nothing was ablated
                    self.journal.tile(job.id, seq, "planned", f"tile #{seq} not fired: {exc}", durable=True)
                else:
                    self._in_doubt(seq, f"laser did not confirm the fire command: {exc}")
                if self._await_trip():  # e.g. a door opened as the laser armed: the monitor names it
                    raise _Interrupted("trip while arming") from None
                raise _Fault("laser_timeout" if isinstance(exc, DeviceTimeout) else "laser_fault", str(exc)) from None
        try:
            self._await_tile(seq, tile)
        finally:
            self._firing_seq = None
        d.laser.emission_off()
        d.laser_source.emission_off()
        self.journal.tile(job.id, seq, "done", f"tile #{seq} ({tile.id}) done")
        return True

    def _in_doubt(self, seq: int, why: str) -> None:
        assert self.job is not None
        _quiet(self.journal.tile, self.job.id, seq, "in_doubt", f"tile #{seq} in doubt: {why}", True)
        self._emit("event", {"kind": "in_doubt", "job": self.job.id, "tiles": [seq], "message": why})

    def _gate(self, pose: Sequence[float]) -> str:
        """Why emission must not start now, or '' when everything says it may."""
        if self.machine.state != State.EXECUTE:
            return f"state is {self.machine.state.label}"
        if self._trip.is_set():
            return "a trip is pending"
        if self.machine.mode == Mode.MANUAL:
            return "unit mode is Manual"
        ok, why = self.monitor.fresh_ok()
        if not ok:
            return why
        ls = self.devices.laser.read_state()
        if ls.fault or not ls.enabled:
            return f"laser not ready (fault {ls.fault}, enabled {ls.enabled})"
        rs = self.devices.robot.read_state()
        if rs.moving or rs.protective_stop or rs.emergency_stop:
            return "robot is not settled"
        dp, da = geometry.pose_distance(rs.tcp_pose, pose)
        lim = self.config.limits
        if dp > lim.settle_tolerance or np.degrees(da) > lim.settle_angle:
            return f"robot is {dp * 1000:.2f} mm / {np.degrees(da):.2f} deg from the operation point"
        return ""

    def _gate_closed(self, why: str) -> bool:
        """The gate refused: let a pending trip or command take the state out of Execute, or treat
        the refusal itself as the fault."""
        deadline = time.monotonic() + 5 * self.config.interlocks.stale_after + 0.05
        while time.monotonic() < deadline:
            if self.machine.state != State.EXECUTE:
                return False
            time.sleep(0.002)
        if why.startswith("robot"):
            raise _Fault("move_timeout", f"emission refused: {why}")
        raise _Fault("stale_reading", f"emission refused: {why}")

    def _await_tile(self, seq: int, tile) -> None:
        d = self.devices
        lim = self.config.limits
        fire_t0 = time.monotonic()
        deadline = fire_t0 + self.config.laser.fire_timeout
        while True:
            if self._trip.is_set() or self.machine.state not in (State.EXECUTE, State.HOLDING, State.STOPPING):
                self.laser_off()
                self._in_doubt(seq, "the tile was interrupted while firing")
                raise _Interrupted("trip while firing")
            try:
                ls = d.laser.read_state()
            except CellError as exc:
                self.laser_off()
                self._in_doubt(seq, f"lost the laser while firing: {exc}")
                raise _Fault("laser_timeout" if isinstance(exc, DeviceTimeout) else "device_link", str(exc)) from None
            if ls.fault:
                self.laser_off()
                self._in_doubt(seq, f"laser fault while firing: {ls.fault}")
                raise _Fault("laser_fault", f"laser fault while firing: {ls.fault}")
            if ls.tile_done and not ls.busy:
                return
            if not ls.busy:
                self.laser_off()
                self._in_doubt(seq, "the laser stopped before the tile completed")
                if self._await_trip():  # the hardwired chain cut it: the monitor names the cause
                    raise _Interrupted("laser cut by a trip")
                raise _Fault("laser_enable", "the laser stopped before the tile completed")
            ok, why = self.monitor.fresh_ok()
            rs = self.monitor.robot_state
            if not ok:
                self.laser_off()
                self._in_doubt(seq, why)
                raise _Fault("stale_reading", f"while firing: {why}")
            if rs is not None and rs.timestamp >= fire_t0:
                dp, _ = geometry.pose_distance(rs.tcp_pose, tile.pose)
                if dp > 4 * lim.settle_tolerance:
                    self.laser_off()
                    self._in_doubt(seq, f"robot moved {dp * 1000:.1f} mm while firing")
                    raise _Fault("move_timeout", f"robot moved {dp * 1000:.1f} mm while firing")
            if time.monotonic() > deadline:
                self.laser_off()
                self._in_doubt(seq, "the laser did not report the tile complete in time")
                raise _Fault("laser_timeout", f"tile not complete after {self.config.laser.fire_timeout:g} s")
            time.sleep(0.001)

    def _await_trip(self) -> bool:
        """Give the interlock monitor a few of its periods to report what the job thread saw."""
        deadline = time.monotonic() + 3.0 / self.config.interlocks.rate + self.config.interlocks.stale_after
        while time.monotonic() < deadline:
            if self._trip.is_set() or self.machine.state != State.EXECUTE:
                return True
            time.sleep(0.001)
        return False

    def _move_and_settle(self, pose: Sequence[float]) -> None:
        d = self.devices
        lim = self.config.limits
        why = d.robot.check_reachable(pose)
        if why:
            raise _Fault("move_timeout", f"pose unreachable: {why}")
        if self._trip.is_set() or self._shutdown.is_set() or self.machine.state != State.EXECUTE:
            raise _Interrupted("no move: the job is stopping")
        self.current_target = pose
        d.robot.move_linear(pose, lim.speed, lim.acceleration)
        rs = d.robot.read_state()
        dist, _ = geometry.pose_distance(rs.tcp_pose, pose)
        deadline = time.monotonic() + (2 * dist / lim.speed + 2.0) * max(self.time_scale, 0.01) + lim.move_timeout
        settle_tol, angle_tol = lim.settle_tolerance, np.radians(lim.settle_angle)
        while True:
            state = self.machine.state
            if self._trip.is_set() or state != State.EXECUTE:
                _quiet(d.robot.stop)
                raise _Interrupted(f"move interrupted ({state.label})")
            if rs.protective_stop or rs.emergency_stop:
                raise _Interrupted("robot stopped")
            if not rs.moving:
                dp, da = geometry.pose_distance(rs.tcp_pose, pose)
                if dp <= settle_tol and da <= angle_tol:
                    return
            if time.monotonic() > deadline:
                _quiet(d.robot.stop)
                raise _Fault("move_timeout", f"robot did not reach the pose within {lim.move_timeout:g} s")
            time.sleep(0.001)
            rs = d.robot.read_state()

    # --- status ----------------------------------------------------------------------------------
    def progress(self) -> dict:
        job = self.job
        if job is None:
            return {"job": None, "phase": "idle", "state": self.machine.state.label}
        counts = self.journal.tile_counts(job.id)
        total = sum(counts.values())
        done = counts.get("done", 0) + counts.get("skipped", 0)
        remaining = total - done
        per_tile = (float(np.median(job.tile_seconds)) if job.tile_seconds
                    else (self.config.laser.tile_time + 0.5) * self.time_scale)
        return {
            "job": job.id, "name": job.spec.name, "phase": job.phase, "state": self.machine.state.label,
            "tile": done, "tiles": total, "in_doubt": counts.get("in_doubt", 0), "counts": counts,
            "eta_s": round(remaining * per_tile, 1),
        }

    def status(self) -> dict:
        reading = self.monitor.latest
        return {
            "cell": self.config.cell.id, "name": self.config.cell.name, "state": self.machine.state.label,
            "state_id": int(self.machine.state), "mode": self.machine.mode.label, "progress": self.progress(),
            "interlocks": dict(reading.inputs) if reading else None,
            "laser_enable": reading.laser_enable if reading else None,
            "last_fault": self.last_fault,
            "plan_files": self.job.plan_files if self.job else {},
        }

    def report(self) -> dict:
        job = self.job
        if job is None:
            return {}
        counts = self.journal.tile_counts(job.id)
        return {
            "job": job.id, "name": job.spec.name, "cell": self.config.cell.id, "state": self.machine.state.label,
            "tiles": counts, "tiles_planned": sum(counts.values()),
            "phase_seconds": {k: round(v, 3) for k, v in job.phase_times.items()},
            "faults": [{k: v for k, v in f.items() if k != "detected"} for f in self.faults],
            "plan_metrics": job.plan.metrics if job.plan else None,
            "plan_files": job.plan_files,
        }

    def wait_until(self, predicate: Callable[[State], bool], timeout: float) -> bool:
        return self.machine.wait_for(predicate, timeout)
