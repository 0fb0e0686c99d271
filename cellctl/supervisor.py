"""The supervisor: owns the devices, the PackML machine and the journal, and sequences a job.

One sequencer thread does the acting states' work (Resetting, Starting, Holding, ...) and runs the
job's phases inside Execute: interlock check, scan (or a plan file), plan, operator approval, tiles.
The interlock monitor runs on its own thread and cuts the laser the moment anything trips; a third
thread, the reporter, journals and publishes what the monitor found, so the monitor never waits on
a disk sync. Operator commands arrive from any thread (CLI, HMI) and are answered at once; long
work happens on the sequencer.

Emission is commanded only inside ``_execute_tile``: ``_gate`` reads the devices and must find the
machine in Execute, every interlock fresh and OK, the laser healthy and the robot settled at the
tile's pose; the tile is then journaled as ``firing`` (durably); then, under the emission lock and
the machine's lock, so that no transition can slip in between, ``_last_check`` looks again (state,
pending trip, the monitor's fresh readings) and only then is the laser told to fire. A trip in
between is seen by that last check; a firing record for a tile that was never fired is taken back.

Safety actions come before bookkeeping everywhere: on any trip or fault the order is laser off
(scan head, source, PLC permit), robot stop, state reaction, then journal and report. No exception
leaves the supervisor's threads: the sequencer turns one into a fault (laser off first), the
monitor into a device_link trip, and ``run_command`` into a refusal.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellctl import log
from cellctl.config import CellConfig, LoadedConfig, driver_options
from cellctl.core import geometry
from cellctl.core.clock import REAL_CLOCK
from cellctl.core.errors import (
    CaptureError,
    CellError,
    CommandRefused,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    PlanError,
)
from cellctl.interlocks import LINK_CAUSES, SEVERITY, InterlockMonitor, Trip
from cellctl.journal import Journal
from cellctl.machine import Command, Mode, PackMLMachine, State
from cellctl.planning.plan import Plan, load_plan, plan_from_json
from drivers.registry import DriverContext, open_device

_log = log.get(__name__)

DEVICE_KINDS = ("enclosure", "laser_source", "laser", "robot", "camera")

REACTION_COMMANDS = {"suspend": Command.SUSPEND, "hold": Command.HOLD, "abort": Command.ABORT, "stop": Command.STOP}

# acting states that complete into Execute: a suspend or hold reaction that arrives here waits for it
TO_EXECUTE = frozenset({State.STARTING, State.UNHOLDING, State.UNSUSPENDING})
# states already on their way to a stand-still: a suspend or hold reaction refused here is satisfied
# by the safe stop itself (the machine is holding, suspending or stopping anyway)
STANDING_DOWN = frozenset({State.HOLDING, State.HELD, State.SUSPENDING, State.SUSPENDED, State.STOPPING,
                           State.STOPPED, State.COMPLETING, State.COMPLETE, State.IDLE, State.RESETTING})


class Devices:
    """The cell's devices, opened from the config's driver URLs with their options."""

    def __init__(self, config: CellConfig, ctx: DriverContext):
        self.ctx = ctx
        options = driver_options(config)
        for kind in DEVICE_KINDS:
            setattr(self, kind, open_device(kind, getattr(config.devices, kind), options[kind], ctx))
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
    plan: str | None = None  # a plan.json to execute instead of scanning and planning

    def to_dict(self) -> dict:
        d = {"name": self.name, "captures": list(self.captures),
             "prompts": [list(p) for p in self.prompts] if self.prompts else None}
        if self.plan is not None:
            d["plan"] = self.plan
        return d

    @classmethod
    def from_dict(cls, d: Any) -> "JobSpec":
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise CommandRefused("job: must be an object with name, captures, prompts, plan")
        unknown = set(d) - {"name", "captures", "prompts", "plan"}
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
        plan = d.get("plan")
        if plan is not None and (not isinstance(plan, str) or not plan):
            raise CommandRefused("job.plan: must be the path of a plan.json")
        if plan is not None and caps:
            raise CommandRefused("job: give either captures or a plan, not both")
        return cls(name=name, captures=tuple(caps), prompts=prompts, plan=plan)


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
    tile_states: list[str] = field(default_factory=list)  # mirror of the journal's tile states
    counts: dict[str, int] = field(default_factory=dict)


class _Interrupted(Exception):
    """The job cannot go on in the current state (stopping, aborting): leave the phase."""


class _Fault(CellError):
    def __init__(self, cause: str, detail: str, detected: float | None = None):
        super().__init__(detail)
        self.cause = cause
        self.detected = detected  # time.monotonic() the job thread first saw it, when not just now


Listener = Callable[[str, dict], None]


class _Reporter:
    """A FIFO of slow work (durable journal records, listeners) done off the monitor thread."""

    def __init__(self, on_error: Callable[[str, BaseException], None]):
        self._q: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._on_error = on_error

    @property
    def thread(self) -> threading.Thread | None:
        return self._thread

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="safety-reporter", daemon=True)
            self._thread.start()

    def submit(self, fn: Callable, *args) -> None:
        if self._thread is None:  # not running (before start, after stop): do it here
            self._call(fn, args)
        else:
            self._q.put((fn, args))

    def flush(self, timeout: float = 5.0) -> bool:
        if self._thread is None:
            return True
        done = threading.Event()
        self._q.put((done.set, ()))
        return done.wait(timeout)

    def stop(self) -> None:
        if self._thread is not None:
            self._q.put(None)
            self._thread.join(timeout=5.0)
            self._thread = None
        while True:  # whatever is left, in this thread
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                self._call(*item)

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            self._call(*item)

    def _call(self, fn: Callable, args: tuple) -> None:
        try:
            fn(*args)
        except Exception as exc:
            self._on_error("reporter", exc)


class Supervisor:
    def __init__(self, loaded: LoadedConfig, journal: Journal, *, out_dir: Path | None = None,
                 flat_out: bool = False, time_scale: float = 1.0, shared: dict | None = None,
                 devices: Any = None):
        self.loaded = loaded
        self.config = loaded.config
        self.journal = journal
        self.out_dir = Path(out_dir) if out_dir else journal.path.parent / "jobs"
        self.flat_out = flat_out
        self.time_scale = time_scale
        self.ctx = DriverContext(loaded.base_dir, REAL_CLOCK, shared if shared is not None else {})
        self.devices = devices or Devices(self.config, self.ctx)
        self.machine = PackMLMachine()
        self.machine.add_listener(self._on_state)
        self.monitor = InterlockMonitor(self.devices, self.config.interlocks, lambda: self.machine.state,
                                        lambda: self._permit_since, self._on_trip,
                                        door_lock_expected=lambda: self._door_lock_expected,
                                        on_error=self._internal_error,
                                        hazard=lambda: self._permit or self._motion)
        self.job: JobRun | None = None
        from cellctl.planning.worker import PlanWorker

        self.planner = PlanWorker()
        self._listeners: list[Listener] = []
        self._cv = threading.Condition()
        self._trip = threading.Event()
        self._emission_lock = threading.RLock()
        self._permit = False
        self._permit_since: float | None = None  # when the PLC was last given cellctl's permit
        self._motion = False  # the job thread has commanded a move that has not settled or been stopped
        self._door_lock_expected = False
        # a suspend/hold reaction (reaction, cause, detail) waiting for the acting state to reach Execute
        self._deferred: tuple[str, str, str] | None = None
        self._cut_at: float | None = None  # when the job thread last cut the laser on something it saw
        self._firing_seq: int | None = None  # the tile the laser was told to fire, while it fires
        self._current_seq: int | None = None  # the tile being moved to, fired or finished
        self._tiles_lock = threading.Lock()
        self._shutdown = threading.Event()
        self._thread: threading.Thread | None = None
        self._reporter = _Reporter(self._internal_error)
        self.faults: list[dict] = []
        self.last_fault: str | None = None
        self.internal_errors: list[str] = []  # bugs caught (and made safe); a test wants this empty
        self.current_target: Sequence[float] | None = None

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        """Connect the devices, start the monitor and the sequencer, reopen an unfinished job."""
        self.devices.connect()
        try:
            self.devices.robot.set_tool(self.config.T_flange_laser, self.config.limits.payload)
            _quiet(self.devices.enclosure.set_laser_permit, False)
            self._reporter.start()
            self.monitor.start()
            self._thread = threading.Thread(target=self._sequencer, name="sequencer", daemon=True)
            self._thread.start()
            self._recover_jobs()
        except BaseException:
            self.shutdown("start failed")
            raise

    def shutdown(self, reason: str = "shutdown") -> None:
        """Laser off, robot stop, threads joined, devices closed. Safe to call twice."""
        self._shutdown.set()  # first: the sequencer must not start another move or tile
        self.safe_stop(reason)
        with self._cv:
            self._cv.notify_all()
        self.machine.wake()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            if self._thread.is_alive():
                _log.error("sequencer did not stop within 10 s")
            self._thread = None
        self.monitor.stop()
        self.planner.close()
        self.laser_off()
        self._reporter.stop()
        if self.job is not None and self.machine.state not in (State.COMPLETE, State.STOPPED, State.ABORTED, State.IDLE):
            _quiet(self.journal.event, self.job.id, "note", f"cellctl stopped during {self.machine.state.label}",
                   None, True)
        self.devices.close()

    def threads_alive(self) -> dict[str, bool]:
        """Whether the sequencer, the interlock monitor and the reporter threads run (the daemon's
        watchdog)."""
        monitor, reporter = self.monitor.thread, self._reporter.thread
        return {"sequencer": self._thread is not None and self._thread.is_alive(),
                "interlock-monitor": monitor is not None and monitor.is_alive(),
                "safety-reporter": reporter is not None and reporter.is_alive()}

    def subscribe(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until what the monitor reported is journaled and published (tests, reports)."""
        return self._reporter.flush(timeout)

    def _emit(self, kind: str, data: dict) -> None:
        for listener in list(self._listeners):
            try:
                listener(kind, data)
            except Exception as exc:  # (no traceback: a listener that always fails must stay cheap)
                _log.error("listener failed", kind=kind, error=f"{type(exc).__name__}: {exc}")

    def _internal_error(self, where: str, exc: BaseException) -> None:
        """A bug, caught: keep it where tests and the journal see it. Never raises."""
        try:
            text = f"{where}: {type(exc).__name__}: {exc}"
            self.internal_errors.append(text)
            _log.error("internal error", where=where, error=str(exc),
                       trace="".join(traceback.format_exception(exc))[-2000:])
            _quiet(self.journal.event, self.job.id if self.job else None, "error", text, None, True)
        except Exception:
            pass

    def _on_monitor_thread(self) -> bool:
        return threading.current_thread() is self.monitor.thread

    # --- safety ----------------------------------------------------------------------------------
    def laser_off(self) -> float:
        """Every path that can stop emission, scan head first; returns when it was first commanded."""
        t = time.monotonic()
        d = self.devices
        self._permit = False
        self._permit_since = None
        _quiet(d.laser.emission_off)
        _quiet(d.laser_source.emission_off)
        _quiet(d.enclosure.set_laser_permit, False)
        return t

    def safe_stop(self, reason: str) -> dict:
        """Laser off first, then robot stop. Returns the instants, for the fault report."""
        self._trip.set()
        t_laser = self.laser_off()
        t_robot = time.monotonic()
        _quiet(self.devices.robot.stop)
        # a job thread inside the emission section may be between its last check and fire(): once it
        # leaves, off again (it checks for the trip after fire() and cuts the laser itself as well)
        if self._emission_lock.acquire(timeout=0.1):
            self._emission_lock.release()
        else:
            _log.error("emission section still busy 100 ms after a safe stop", reason=reason)
        self.laser_off()
        return {"emission_off": t_laser, "robot_stop": t_robot, "reason": reason}

    def _reaction(self, cause: str) -> str:
        return self.config.interlocks.reactions.get(cause, "abort")

    def _defer(self, reaction: str, cause: str, detail: str) -> None:
        with self.machine.lock:
            if self._deferred is None or SEVERITY[reaction] > SEVERITY[self._deferred[0]]:
                self._deferred = (reaction, cause, detail)

    def _apply_reaction(self, reaction: str, cause: str = "", detail: str = "") -> State:
        """Command the PackML reaction, after the safe stop. A Suspend or Hold the machine refuses in
        Starting, Unholding or Unsuspending waits and is applied as the state reaches Execute; in a
        state already standing down the safe stop is the reaction; anywhere else it becomes Abort."""
        cmd = REACTION_COMMANDS[reaction]
        with self.machine.lock:
            state = self.machine.state
            try:
                self.machine.command(cmd)
            except CommandRefused:
                if reaction == "abort":
                    pass  # Aborting or Aborted already
                elif state in TO_EXECUTE:
                    self._defer(reaction, cause, detail)
                elif state not in STANDING_DOWN and state not in (State.ABORTING, State.ABORTED):
                    _quiet(self.machine.command, Command.ABORT)
            return self.machine.state

    def _on_trip(self, trip: Trip) -> None:
        """Called on the monitor thread: act first, report after (on the reporter thread)."""
        try:
            tile = self._current_seq
            times = self.safe_stop(trip.detail)
            before = self.machine.state
            after = self._apply_reaction(trip.reaction, trip.cause, trip.detail)
            record = self._fault_record(trip.cause, trip.detail, trip.reaction, before, after, trip.detected, times,
                                        "monitor", trip.causes, tile)
        except Exception as exc:
            self._internal_error("trip", exc)
            self.laser_off()
            _quiet(self.devices.robot.stop)
            return
        self._reporter.submit(self._report_fault, record)

    def _fault_record(self, cause: str, detail: str, reaction: str, before: State, after: State, detected: float,
                      times: dict, source: str, causes: tuple[str, ...] = (), tile: int | None = None) -> dict:
        record = {
            "cause": cause, "causes": list(causes or (cause,)), "detail": detail, "reaction": reaction,
            "state_before": before.label, "state_after": after.label, "source": source,
            "to_emission_off_s": times["emission_off"] - detected, "to_robot_stop_s": times["robot_stop"] - detected,
            "tile": tile, "t_detected": detected, "t_emission_off": times["emission_off"],
            "t_robot_stop": times["robot_stop"], "ts": time.time(),
        }
        self.faults.append(record)
        self.last_fault = detail
        return record

    def _report_fault(self, record: dict) -> None:
        job_id = self.job.id if self.job else None
        public = {k: v for k, v in record.items() if not k.startswith("t_")}
        _quiet(self.journal.event, job_id, "fault", f"{record['cause']}: {record['detail']} -> {record['reaction']}",
               public, True, record["ts"])
        _log.warning("trip", **{k: v for k, v in public.items() if k != "ts"})
        self._emit("event", {"kind": "fault", **public})
        with self._cv:
            self._cv.notify_all()

    def _fault(self, cause: str, detail: str, source: str = "job", detected: float | None = None) -> None:
        """A fault the job thread found: safe stop, then the configured reaction. Never raises."""
        try:
            t0 = time.monotonic() if detected is None else detected
            tile = self._current_seq
            cut, self._cut_at = self._cut_at, None
            times = self.safe_stop(detail)
            if cut is not None and cut >= t0:  # the job thread already cut the laser when it saw it
                times["emission_off"] = min(times["emission_off"], cut)
            reaction = self._reaction(cause)
            before = self.machine.state
            after = self._apply_reaction(reaction, cause, detail)
            record = self._fault_record(cause, detail, reaction, before, after, t0, times, source, (), tile)
            self._report_fault(record)
        except Exception as exc:
            self._internal_error("fault handling", exc)
            self.laser_off()
            _quiet(self.devices.robot.stop)
            _quiet(self.machine.command, Command.ABORT)

    # --- operator commands (any thread) --------------------------------------------------------
    def _log_command(self, operator: str, name: str, args: Any, ok: bool, message: str, received: float) -> None:
        job_id = self.job.id if self.job else None
        answered = time.time()
        _quiet(self.journal.event, job_id, "command", f"{operator}: {name} -> {'ok' if ok else 'refused'}: {message}",
               {"operator": operator, "command": name, "args": args, "ok": ok, "message": message,
                "received": received, "answered": answered, "state": self.machine.state.label}, True, received)
        self._emit("event", {"kind": "command", "operator": operator, "command": name, "ok": ok, "message": message})

    def run_command(self, name: str, args: dict | None = None, operator: str = "local") -> dict:
        """One entry point for every operator command; the answer is a dict with ``ok``. Every command,
        accepted or refused, is journaled with the time it arrived and the time it was answered."""
        received = time.time()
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
        handler = handlers.get(name) if isinstance(name, str) else None
        if handler is None:
            msg = f"unknown command {name!r}; known: {', '.join(sorted(handlers))}"
            self._log_command(operator, str(name), args, False, msg, received)
            return {"ok": False, "error": msg}
        if not isinstance(args, dict):
            msg = f"{name}: arguments must be an object"
            self._log_command(operator, name, args, False, msg, received)
            return {"ok": False, "error": msg, "state": self.machine.state.label}
        try:
            message = handler(args)
        except CellError as exc:
            self._log_command(operator, name, args, False, str(exc), received)
            return {"ok": False, "error": str(exc), "state": self.machine.state.label}
        except Exception as exc:  # a bug: refuse the command, and never leave a stop half done
            self._internal_error(f"command {name}", exc)
            if name in ("abort", "stop", "suspend", "hold"):
                self.safe_stop(f"{name} command failed")
                _quiet(self.machine.command, Command.ABORT)
            msg = f"internal error: {type(exc).__name__}: {exc}"
            self._log_command(operator, name, args, False, msg, received)
            return {"ok": False, "error": msg, "state": self.machine.state.label}
        self._log_command(operator, name, args, True, message, received)
        return {"ok": True, "message": message, "state": self.machine.state.label,
                "job": self.job.id if self.job else None}

    def _pack(self, cmd: Command) -> str:
        state = self.machine.state
        label = cmd.label
        if cmd == Command.START:
            refused = self._no_job_to_start()
            if refused:
                raise CommandRefused(f"{label} refused: {refused}")
            if self.machine.mode == Mode.MANUAL:
                raise CommandRefused(f"{label} refused: unit mode is Manual")
        if cmd in (Command.START, Command.UNHOLD, Command.UNSUSPEND) and state in (
                State.IDLE, State.HELD, State.SUSPENDED):
            blocked = self._after_fresh_reading(self._command_block)
            if blocked:
                raise CommandRefused(f"{label} refused: {blocked[1]}")
        if cmd == Command.CLEAR and state == State.ABORTED:
            blocked = self._after_fresh_reading(self._clear_block)
            if blocked:
                raise CommandRefused(f"{label} refused: {blocked[1]} (clear the cause first)")
        if cmd in (Command.ABORT, Command.SUSPEND) and state not in (State.ABORTING, State.ABORTED):
            if cmd == Command.ABORT or state == State.EXECUTE:
                self.safe_stop(f"{label} command")
        new = self.machine.command(cmd)
        with self._cv:
            self._cv.notify_all()
        return f"{label} accepted: state is {new.label}"

    def _no_job_to_start(self) -> str | None:
        """Why Start has no job to run, in words that say what to do next; None when it has one."""
        job = self.job
        if job is not None and job.phase == "rejected":
            return (f"job {job.id} ({job.spec.name!r}) was rejected ({job.rejected}); load a job again "
                    "(`cellctl ctl load ...`)")
        if job is not None and job.phase == "complete":
            return f"job {job.id} ({job.spec.name!r}) is complete; load the next job (`cellctl ctl load ...`)"
        if job is None:
            last = self.journal.jobs(limit=1)
            if last and last[0].status == "aborted":
                # an aborted job goes on only by an operator's explicit choice after a restart
                return (f"no job loaded: job {last[0].id} ({last[0].name!r}) was aborted and cellctl has restarted "
                        f"since; `cellctl ctl resume job={last[0].id}` reopens it, or load a new job")
            return "no job loaded (load a job first)"
        return None

    def _after_fresh_reading(self, check: Callable[[], tuple[str, str] | None]) -> tuple[str, str] | None:
        """``check()``; when it refuses, once more on a reading taken after the command arrived (the
        operator saw the cause go away a moment before the monitor did)."""
        blocked = check()
        if blocked is None:
            return None
        self._await_readings()
        return check()

    def _await_readings(self) -> None:
        """Until the monitor has completed a whole loop that began after now (bounded)."""
        loops = self.monitor.loops
        deadline = time.monotonic() + 3.0 / self.config.interlocks.rate + 0.05
        while self.monitor.loops < loops + 2 and time.monotonic() < deadline:
            time.sleep(0.001)

    def _command_block(self) -> tuple[str, str] | None:
        """Why Start, Unhold or Unsuspend must be refused now: interlocks not OK (the door lock is
        taken by the acting state itself), no fresh reading, a lost link or a laser fault."""
        reading = self.monitor.latest
        if reading is None or time.monotonic() - self.monitor.latest_at > self.config.interlocks.stale_after * 5:
            return "stale_reading", "no fresh interlock reading"
        failed = [n for n in reading.failed() if n != "door_locked"]
        if failed:
            return failed[0], f"interlock not OK: {', '.join(failed)}"
        if self.monitor.laser_fault:
            return "laser_fault", f"laser fault: {self.monitor.laser_fault}"
        links = sorted(c for c in self.monitor.conditions if c in LINK_CAUSES)
        if links:
            return links[0], self.monitor.conditions[links[0]]
        return None

    def _clear_block(self) -> tuple[str, str] | None:
        """Why Clear must be refused: an abort cause that clearing cannot remove is still present (an
        e-stop pressed, the key off, a link down). Laser faults and robot stops are reset by Clearing."""
        conditions = dict(self.monitor.conditions)
        for cause, detail in sorted(conditions.items()):
            if cause in ("laser_fault", "robot_protective_stop", "robot_emergency_stop", "laser_enable"):
                continue
            if self._reaction(cause) == "abort" or cause in LINK_CAUSES:
                return cause, detail
        return None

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
        spec = JobSpec.from_dict(args.get("job", {k: v for k, v in args.items()
                                                  if k in ("name", "captures", "prompts", "plan")}))
        for c in spec.captures:
            if not self.ctx.resolve(c).exists():
                raise CommandRefused(f"Load refused: capture {c!r} does not exist")
        if spec.plan is not None:
            self._check_plan_file(spec.plan, reach=False)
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
            raise CommandRefused("decide: 'tile' must be the tile's number as plan.png and status show it (an integer)")
        if decision not in ("refire", "skip"):
            raise CommandRefused("decide: 'decision' must be 'refire' or 'skip'")
        rec = {t.seq: t for t in self.journal.tiles(self.job.id)}.get(seq)
        if rec is None:
            raise CommandRefused(f"decide refused: job has no tile #{seq}")
        if rec.state != "in_doubt":
            raise CommandRefused(f"decide refused: tile #{seq} is {rec.state}, not in doubt")
        new = "planned" if decision == "refire" else "skipped"
        self._tile(seq, new, f"tile #{seq} ({rec.tile_id}) in doubt: operator chose {decision}", durable=True)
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
        self._load_tile_states()
        self.journal.event(job_id, "job", f"job reopened ({len(doubt)} tile(s) in doubt)", {"in_doubt": doubt},
                           durable=True)
        _log.info("job reopened", job=job_id, in_doubt=doubt, phase=run.phase)
        self._emit("event", {"kind": "job", "job": job_id, "message": "job reopened", "in_doubt": doubt})

    # --- tile bookkeeping --------------------------------------------------------------------------
    def _load_tile_states(self) -> None:
        job = self.job
        assert job is not None
        states = [t.state for t in self.journal.tiles(job.id)]
        counts: dict[str, int] = {}
        for s in states:
            counts[s] = counts.get(s, 0) + 1
        with self._tiles_lock:
            job.tile_states, job.counts = states, counts

    def _tile(self, seq: int, state: str, message: str | None = None, durable: bool = False) -> None:
        """Journal a tile's new state, then mirror it for progress reports."""
        job = self.job
        assert job is not None
        self.journal.tile(job.id, seq, state, message, durable)
        self._mirror(seq, state)

    def _mirror(self, seq: int, state: str) -> None:
        job = self.job
        if job is None or not 1 <= seq <= len(job.tile_states):
            return
        with self._tiles_lock:
            old = job.tile_states[seq - 1]
            job.tile_states[seq - 1] = state
            job.counts[old] = job.counts.get(old, 1) - 1
            if job.counts[old] <= 0:
                del job.counts[old]
            job.counts[state] = job.counts.get(state, 0) + 1

    def _unfire(self, seq: int, why: str) -> None:
        assert self.job is not None
        self.journal.unfire(self.job.id, seq, why)
        self._mirror(seq, "planned")

    def _in_doubt(self, seq: int, why: str) -> None:
        assert self.job is not None
        if _quiet(self._tile, seq, "in_doubt", f"tile #{seq} in doubt: {why}", True) is None:
            self._emit("event", {"kind": "in_doubt", "job": self.job.id, "tiles": [seq], "message": why})

    # --- state machine reactions ------------------------------------------------------------------
    def _on_state(self, before: State, after: State, cause: str) -> None:
        job_id = self.job.id if self.job else None
        ts = time.time()
        _quiet(self.journal.event, job_id, "state", f"{before.label} -> {after.label} ({cause})",
               {"from": before.label, "to": after.label, "cause": cause}, False, ts)
        light = {State.EXECUTE: (False, False, True), State.ABORTED: (True, False, False),
                 State.ABORTING: (True, False, False)}.get(after, (False, True, False))
        event = {"state": after.label, "state_id": int(after), "previous": before.label,
                 "mode": self.machine.mode.label, "cause": cause}

        def tell() -> None:
            _quiet(self.devices.enclosure.set_stack_light, *light)
            self._emit("state", event)

        if self._on_monitor_thread():
            self._reporter.submit(tell)  # the monitor goes back to reading; the light can wait a moment
        else:
            tell()
        with self._cv:
            self._cv.notify_all()

    def _sequencer(self) -> None:
        while not self._shutdown.is_set():
            state = self.machine.state
            try:
                self._step(state)
            except _Interrupted:
                continue
            except _Fault as exc:
                self._fault(exc.cause, str(exc), detected=exc.detected)
            except Exception as exc:  # no exception may leave the laser on or kill the sequencer
                if not isinstance(exc, DeviceError):
                    self._internal_error(f"sequencer in {state.label}", exc)
                _log.warning("sequencer error", state=state.label, error=str(exc))
                self._fault("device_link" if isinstance(exc, DeviceError) else "internal_error",
                            f"{type(exc).__name__}: {exc}")
                self._shutdown.wait(0.005)
            except BaseException as exc:  # not even this: laser off, then let it go
                self.laser_off()
                _quiet(self.devices.robot.stop)
                self._internal_error("sequencer", exc)
                raise

    def _step(self, state: State) -> None:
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
            self.machine.wait_for(lambda s, s0=state: s != s0 or self._shutdown.is_set(), timeout=0.2)

    def _sleep(self, seconds: float) -> None:
        """A dwell in the cell's time (scaled in simulation)."""
        if seconds * self.time_scale > 0:
            self._shutdown.wait(seconds * self.time_scale)

    def _scaled(self, seconds: float) -> float:
        """A deadline in the cell's time: as given on a real cell, scaled (but never to nothing) in
        simulation, so a stalled move or a laser that never finishes is found as fast as the rest."""
        return seconds * max(self.time_scale, 0.01)

    def _wait_state(self, timeout: float) -> None:
        with self._cv:
            self._cv.wait(timeout)

    def _grace(self) -> float:
        """How long the monitor may take to notice and react to what the job thread saw first."""
        s = self.config.interlocks
        return s.stale_after + 3.0 / s.rate + 0.02

    def _monitor_stalled(self) -> bool:
        return self.monitor.stalled_for() > self.config.interlocks.stale_after

    def _await_reaction(self, cause: str, why: str, seen: float | None = None) -> None:
        """The job thread found a condition the monitor owns (an interlock, a robot stop, a lost
        reading): let the monitor trip on it, so that one fault record with the right reaction comes
        of it; if the state has not left Execute within the grace, fault here with ``cause``. A
        stalled monitor will not trip on anything: that is a fault at once."""
        seen = time.monotonic() if seen is None else seen
        if self._monitor_stalled():
            raise _Fault("stale_reading", why, seen)
        deadline = time.monotonic() + self._grace()
        while time.monotonic() < deadline:
            if self.machine.state != State.EXECUTE or self._shutdown.is_set():
                raise _Interrupted(why)
            time.sleep(0.001)
        raise _Fault(cause, why, seen)

    # acting states ---------------------------------------------------------------------------------
    def _clear_trip(self) -> None:
        """A new start from a stand-still: forget the trip, and have the monitor report anything
        still present afresh (so a condition that arrived during the acting state is not lost)."""
        self._trip.clear()
        self.monitor.rearm()

    def _reset_faults(self, what: str) -> None:
        d = self.devices
        try:
            if self.monitor.laser_fault:
                d.laser.reset_fault()
            rs = d.robot.read_state()
            if rs.protective_stop or rs.emergency_stop:
                d.robot.recover()
        except CellError as exc:
            raise _Fault("device_link", f"{what} failed: {exc}") from None

    def _do_reset(self) -> None:
        self._reset_faults("reset")
        self._deferred = None
        self._clear_trip()
        self.machine.state_complete(State.RESETTING)

    def _lock_door(self, what: str) -> tuple[str, str] | None:
        """Ask the PLC to lock the door and wait until it reads locked; (cause, why) if it will not."""
        self.devices.enclosure.lock_door(True)
        deadline = time.monotonic() + max(2.0, 10 * self.config.interlocks.stale_after)
        while time.monotonic() < deadline:
            r, at = self.monitor.latest, self.monitor.latest_at
            if r is not None and time.monotonic() - at < 0.5:
                if r.inputs.get("door_locked"):
                    self._door_lock_expected = True
                    return None
                if not r.inputs.get("door_closed"):
                    return "door_closed", f"{what}: the door is open, it cannot be locked"
            time.sleep(0.002)
        return "door_locked", f"{what}: the door did not lock"

    def _unlock_door(self) -> None:
        self._door_lock_expected = False  # first, so the monitor does not take the release for a trip
        _quiet(self.devices.enclosure.lock_door, False)

    def _finish_acting(self, state: State, blocked: tuple[str, str] | None) -> None:
        """Complete an acting state that leads to Execute. Anything that forbids emission gets its
        configured reaction: abort from here, or suspend/hold once in Execute (PackML knows Suspend and
        Hold only from Execute), so a door opened during Unsuspending ends Suspended again."""
        self._clear_trip()
        if blocked is None:
            self._await_readings()  # readings taken after what this state did (a robot recovered, say)
            blocked = self.monitor.check()
        if blocked is not None:
            cause, why = blocked
            reaction = self._reaction(cause)
            if reaction == "abort":
                raise _Fault(cause, why)
            self._defer(reaction, cause, why)
        record = None
        with self.machine.lock:
            deferred, self._deferred = self._deferred, None
            if not self.machine.state_complete(state):
                return
            if deferred is not None and self.machine.state == State.EXECUTE:
                reaction, cause, why = deferred
                t0 = time.monotonic()
                times = self.safe_stop(why)
                after = self._apply_reaction(reaction)
                record = self._fault_record(cause, f"{why} (during {state.label})", reaction, State.EXECUTE, after,
                                            t0, times, "sequencer")
        if record is not None:
            self._report_fault(record)

    def _do_start(self) -> None:
        blocked = self._lock_door("Starting")
        if self.job and self.job.started is None:
            self.job.started = time.monotonic()
        self._finish_acting(State.STARTING, blocked)

    def _do_hold_like(self, state: State) -> None:
        self._permit, self._permit_since = False, None
        _quiet(self.devices.enclosure.set_laser_permit, False)
        if state == State.SUSPENDING:
            _quiet(self.devices.robot.stop)
        self._unlock_door()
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
        blocked = self._lock_door(state.label)
        if self.job:
            self.journal.set_status(self.job.id, "running")
        self._finish_acting(state, blocked)

    def _checkpoint_outside_job(self) -> None:
        state = self.machine.state
        if state in (State.HOLDING, State.SUSPENDING):
            self._do_hold_like(state)
        elif state in (State.UNHOLDING, State.UNSUSPENDING):
            self._do_unhold_like(state)

    def _do_complete(self) -> None:
        self.laser_off()
        self._unlock_door()
        if self.job:
            self.journal.set_status(self.job.id, "complete")
            self.job.phase = "complete"
            self.journal.store_report(self.job.id, self.report())
        self.machine.state_complete(State.COMPLETING)

    def _do_stop(self) -> None:
        self.safe_stop("Stop")
        self._unlock_door()
        if self.job and self.job.phase not in ("complete", "rejected"):
            self.journal.set_status(self.job.id, "stopped")
        self.machine.state_complete(State.STOPPING)

    def _do_abort(self) -> None:
        self.safe_stop("Abort")
        self._unlock_door()
        self._deferred = None
        if self.job and self.job.phase not in ("complete", "rejected"):
            _quiet(self.journal.set_status, self.job.id, "aborted")
        self.machine.state_complete(State.ABORTING)

    def _do_clear(self) -> None:
        """Clearing resets what a reset can (a latched laser fault, a robot stop) and completes only
        if no abort cause is left; otherwise back to Aborting, with the cause in the fault record."""
        self._reset_faults("Clearing")
        self._await_readings()  # readings after the resets
        blocked = self._clear_block()
        if blocked is None and self.monitor.laser_fault:
            blocked = ("laser_fault", f"laser fault: {self.monitor.laser_fault}")
        if blocked is not None:
            raise _Fault(blocked[0], f"Clearing: {blocked[1]}")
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
                if self.job and self.job.phase == "tiles" and self.machine.state == State.EXECUTE:
                    self._set_permit(True)
            elif state in (State.HELD, State.SUSPENDED):
                self.machine.wait_for(lambda s, s0=state: s != s0 or self._shutdown.is_set(), timeout=0.2)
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
            raise _Fault("internal_error", "Execute without a job")
        self._checkpoint()
        self.journal.set_status(job.id, "running" if job.approved else "scanning")
        if job.plan is None:
            self._timed("interlocks", self._check_interlocks)
            if job.spec.plan is not None:
                self._timed("plan", self._load_plan_file)
            else:
                captures = self._timed("scan", self._scan)
                self._timed("plan", lambda: self._plan(captures))
        if not job.approved:
            self._timed("approval", self._await_approval)
        self._timed("tiles", self._run_tiles)
        self._checkpoint()
        self.machine.state_complete(State.EXECUTE)

    def _check_interlocks(self) -> None:
        self._checkpoint()
        blocked = self.monitor.check()
        if blocked is not None:
            self._await_reaction(blocked[0], f"interlock check: {blocked[1]}")
        self.journal.event(self.job.id if self.job else None, "note", "interlocks OK")

    def _check_plan_file(self, name: str, reach: bool) -> Plan:
        """A plan file, checked as a fresh plan is: schema, this cell's laser, the workspace and, with
        ``reach``, the robot's own reach check for every pose. Raises CommandRefused naming the tile."""
        from cellctl.planning.checks import check_plan_for

        path = self.ctx.resolve(name)
        if not path.is_file():
            raise CommandRefused(f"Load refused: plan {name!r} does not exist")
        try:
            plan = load_plan(path)
            check_plan_for(plan, self.config, self.devices.robot.check_reachable if reach else None, str(path))
        except PlanError as exc:
            raise CommandRefused(f"Load refused: {exc}") from None
        return plan

    def _load_plan_file(self) -> None:
        """A plan made earlier (``cellctl plan``) instead of scanning: checked as a fresh plan is,
        the robot's reach included, before any tile fires."""
        job = self.job
        assert job is not None and job.spec.plan is not None
        self._checkpoint()
        self._robot_ok(self.devices.robot.read_state())  # a stopped robot calls every pose unreachable
        try:
            plan = self._check_plan_file(job.spec.plan, reach=True)
        except CommandRefused as exc:
            self._refuse_plan(str(exc).removeprefix("Load refused: "))
        from cellctl.planning.outputs import write_plan_files

        # the operator approves it on its picture, numbered as the journal will number its tiles
        files = write_plan_files(plan, self.job_dir(), self.config, title=f"Plan file {Path(job.spec.plan).name} "
                                 f"for job {job.spec.name} ({job.id})")
        self._store_plan(plan, {"source": str(self.ctx.resolve(job.spec.plan)), **{k: str(v) for k, v in files.items()}})

    def _refuse_plan(self, why: str) -> None:
        job = self.job
        assert job is not None
        job.rejected = why
        job.phase = "rejected"
        self.journal.set_status(job.id, "rejected", f"plan refused: {why}")
        self._emit("event", {"kind": "plan_refused", "job": job.id, "message": why})
        _log.error("plan refused", job=job.id, reason=why)
        self.laser_off()
        _quiet(self.machine.command, Command.STOP)
        raise _Interrupted("plan refused")

    def _store_plan(self, plan: Plan, files: dict[str, str]) -> None:
        job = self.job
        assert job is not None
        job.plan = plan
        job.plan_files = files
        self.journal.store_plan(job.id, plan.to_json(), [(t.id, t.pass_) for t in plan.tiles])
        self._load_tile_states()
        self.journal.set_status(job.id, "awaiting_approval")
        self._emit("plan", {"job": job.id, "plan": plan.to_json(), "files": job.plan_files})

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
        going = lambda: not self._shutdown.is_set() and self.machine.state not in (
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
            self._refuse_plan(str(exc))
        self._store_plan(plan, result.files)
        _log.info("plan stored", job=job.id, tiles=len(plan.tiles), seconds=round(result.seconds, 2))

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
        if not on:
            self._permit, self._permit_since = False, None
            self.devices.enclosure.set_laser_permit(False)
            return
        self.devices.enclosure.set_laser_permit(True)
        self._permit_since = time.monotonic()  # readings from before now may not show the enable yet
        self._permit = True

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
                if state == "firing":  # a firing record with no outcome: never fire it again unasked
                    self._in_doubt(rec.seq, "found firing with no outcome recorded")
                    continue
                if state in ("moving", "settled"):
                    self._tile(rec.seq, "planned")
                if state == "in_doubt":
                    self._await_decisions()
                    continue
                t0 = time.perf_counter()
                if self._execute_tile(rec.seq, tiles[rec.seq - 1]):
                    job.tile_seconds.append(time.perf_counter() - t0)
                    self._emit("progress", self.progress())
                    break
        self._current_seq = None
        self._set_permit(False)

    def _execute_tile(self, seq: int, tile) -> bool:
        """Move, settle, fire one tile. False when it must be tried again (after a hold, say)."""
        d = self.devices
        self._current_seq = seq
        self._tile(seq, "moving")
        try:
            self._move_and_settle(tile.pose)
            self._tile(seq, "settled")
            d.laser.load_pattern(tile.pattern())
            d.laser_source.set_power(self.config.laser.power)
            blocked = self._gate(tile.pose)  # reads devices: a lost link raises here
        except BaseException:
            _quiet(self._tile, seq, "planned")
            raise
        if blocked is not None:
            self._tile(seq, "planned")
            return self._gate_closed(*blocked, tile.pose)
        gate_t = time.monotonic()
        self._tile(seq, "firing", f"tile #{seq} ({tile.id}) firing")  # durable, before arming
        fired = False
        try:
            with self._emission_lock:
                blocked = self._last_check(tile.pose, gate_t)
                if blocked is None:
                    d.laser_source.emission_on()
                    d.laser.arm()
                    with self.machine.lock:  # no transition between this look and the beam coming on
                        blocked = self._last_check(tile.pose, gate_t)
                        if blocked is None:
                            self._firing_seq = seq
                            fired = True  # from here on, whatever happens, the tile may have been fired
                            d.laser.fire()
                if blocked is not None:
                    self.laser_off()
        except BaseException as exc:
            self.laser_off()
            self._firing_seq = None
            if fired:
                self._in_doubt(seq, f"the laser did not start the tile cleanly: {exc}")
            else:
                _quiet(self._unfire, seq, f"{type(exc).__name__}: {exc}")
            if isinstance(exc, CellError):
                self._await_reaction("laser_timeout" if isinstance(exc, DeviceTimeout) else "laser_fault", f"laser: {exc}")
            raise
        if blocked is not None:
            self._unfire(seq, f"the last check before emission refused: {blocked[1]}")
            return self._gate_closed(*blocked, tile.pose)
        try:
            if self._trip.is_set():
                self.laser_off()
                self._in_doubt(seq, "a trip arrived as the tile started")
                raise _Interrupted("trip at the start of the tile")
            self._await_tile(seq, tile)
        except BaseException as exc:  # whatever it was, the laser is off and the tile is not left firing
            self.laser_off()
            if self._tile_state(seq) == "firing":
                self._in_doubt(seq, f"the tile did not finish: {type(exc).__name__}: {exc}")
            raise
        finally:
            self._firing_seq = None
        self._tile(seq, "done", f"tile #{seq} ({tile.id}) done")
        d.laser.emission_off()
        d.laser_source.emission_off()
        return True

    def _tile_state(self, seq: int) -> str | None:
        job = self.job
        if job is None or not 1 <= seq <= len(job.tile_states):
            return None
        return job.tile_states[seq - 1]

    def _gate(self, pose: Sequence[float]) -> tuple[str, str] | None:
        """(cause, why) emission must not start now, from fresh device readings, or None."""
        blocked = self._last_check(pose, None)
        if blocked is not None:
            return blocked
        ls = self.devices.laser.read_state()
        if ls.fault:
            return "laser_fault", f"laser not ready: fault {ls.fault}"
        if not ls.enabled:
            return "laser_enable", "laser not ready: laser enable is off"
        rs = self.devices.robot.read_state()
        if rs.protective_stop:
            return "robot_protective_stop", "robot protective stop"
        if rs.emergency_stop:
            return "robot_emergency_stop", "robot emergency stop"
        if rs.moving:
            return "move_timeout", "robot is not settled"
        return self._at_pose(rs, pose)

    def _at_pose(self, rs, pose: Sequence[float]) -> tuple[str, str] | None:
        dp, da = geometry.pose_distance(rs.tcp_pose, pose)
        lim = self.config.limits
        if dp > lim.settle_tolerance or np.degrees(da) > lim.settle_angle:
            return "move_timeout", f"robot is {dp * 1000:.2f} mm / {np.degrees(da):.2f} deg from the operation point"
        return None

    def _last_check(self, pose: Sequence[float], since: float | None) -> tuple[str, str] | None:
        """The checks that need no device I/O: state, pending trip, mode, the monitor's fresh
        readings, and (with ``since``) any robot reading newer than the gate's own."""
        state = self.machine.state
        if state != State.EXECUTE:
            return "state", f"state is {state.label}"
        if self._trip.is_set():
            return "trip", "a trip is pending"
        if self.machine.mode == Mode.MANUAL:
            return "state", "unit mode is Manual"
        blocked = self.monitor.check()
        if blocked is not None:
            return blocked
        rs = self.monitor.robot_state
        if since is not None and rs is not None and rs.timestamp >= since:
            if rs.moving:
                return "move_timeout", "robot is moving"
            return self._at_pose(rs, pose)
        return None

    def _gate_closed(self, cause: str, why: str, pose: Sequence[float]) -> bool:
        """The gate refused: let a pending trip or command take the state out of Execute, or let the
        gate open (a late reading, a PLC granting enable a cycle later): False, the tile is tried
        again. When neither happens within the grace, the refusal is the fault of its cause."""
        if cause == "state":
            return False
        if self._monitor_stalled():
            raise _Fault("stale_reading", f"emission refused: {why}")
        deadline = time.monotonic() + self._grace() + 0.05
        while time.monotonic() < deadline:
            if self.machine.state != State.EXECUTE or self._shutdown.is_set():
                return False
            time.sleep(0.002)
            if self._gate(pose) is None:
                return False
        if cause == "trip":
            raise _Fault("internal_error", "emission refused: a trip is pending but the state is still Execute")
        raise _Fault(cause, f"emission refused: {why}")

    def _await_tile(self, seq: int, tile) -> None:
        d = self.devices
        lim = self.config.limits
        fire_t0 = time.monotonic()
        deadline = fire_t0 + self._scaled(self.config.laser.fire_timeout)

        def cut(why: str) -> None:
            self._cut_at = self.laser_off()
            self._in_doubt(seq, why)

        while True:
            if self._trip.is_set() or self.machine.state not in (State.EXECUTE, State.HOLDING, State.STOPPING):
                cut("the tile was interrupted while firing")
                raise _Interrupted("trip while firing")
            try:
                ls = d.laser.read_state()
            except CellError as exc:
                cut(f"lost the laser while firing: {exc}")
                self._await_reaction("laser_timeout" if isinstance(exc, DeviceTimeout) else "device_link", str(exc))
            if ls.fault:
                cut(f"laser fault while firing: {ls.fault}")
                self._await_reaction("laser_fault", f"laser fault while firing: {ls.fault}")
            if ls.tile_done and not ls.busy:
                return
            if not ls.busy:
                cut("the laser stopped before the tile completed")
                self._await_reaction("laser_enable", "the laser stopped before the tile completed")
            blocked = self.monitor.check()
            if blocked is not None:
                seen = time.monotonic()
                cut(f"while firing: {blocked[1]}")
                self._await_reaction(blocked[0], f"while firing: {blocked[1]}", seen)
            rs = self.monitor.robot_state
            if rs is not None and rs.timestamp >= fire_t0:
                dp, _ = geometry.pose_distance(rs.tcp_pose, tile.pose)
                if dp > 4 * lim.settle_tolerance:
                    cut(f"robot moved {dp * 1000:.1f} mm while firing")
                    raise _Fault("move_timeout", f"robot moved {dp * 1000:.1f} mm while firing")
            if time.monotonic() > deadline:
                cut("the laser did not report the tile complete in time")
                raise _Fault("laser_timeout", f"tile not complete after {self.config.laser.fire_timeout:g} s")
            time.sleep(0.001)

    def _move_and_settle(self, pose: Sequence[float]) -> None:
        try:
            self._move_and_settle_once(pose)
        except (_Fault, _Interrupted):
            raise
        except CellError as exc:
            # a robot call failed mid-move: a protective stop, say, that the monitor is about to
            # hold on; let it decide, and make a lost link the fault only if it does not
            try:
                self._robot_ok(self.devices.robot.read_state())
            except (_Fault, _Interrupted):
                raise
            except CellError:
                pass
            self._await_reaction("device_link", f"robot: {exc}")

    def _move_and_settle_once(self, pose: Sequence[float]) -> None:
        d = self.devices
        lim = self.config.limits
        why = d.robot.check_reachable(pose)
        if why:
            self._robot_ok(d.robot.read_state())  # a stopped robot answers "unreachable" to anything
            raise _Fault("move_timeout", f"pose unreachable: {why}")
        self._await_fresh("before a move")
        rs = d.robot.read_state()
        self._robot_ok(rs)
        if self._trip.is_set() or self._shutdown.is_set() or self.machine.state != State.EXECUTE:
            raise _Interrupted("no move: the job is stopping")
        self.current_target = pose
        self._motion = True
        try:
            try:
                d.robot.move_linear(pose, lim.speed, lim.acceleration)
            except DeviceFault as exc:
                self._robot_ok(d.robot.read_state())
                raise _Fault("move_timeout", f"move refused: {exc}") from None
            rs = d.robot.read_state()
            dist, _ = geometry.pose_distance(rs.tcp_pose, pose)
            deadline = time.monotonic() + self._scaled(2 * dist / lim.speed + 2.0 + lim.move_timeout)
            settle_tol, angle_tol = lim.settle_tolerance, np.radians(lim.settle_angle)
            stale = self.config.interlocks.stale_after
            while True:
                state = self.machine.state
                if self._trip.is_set() or state != State.EXECUTE:
                    _quiet(d.robot.stop)
                    raise _Interrupted(f"move interrupted ({state.label})")
                self._robot_ok(rs)
                if not rs.moving:
                    dp, da = geometry.pose_distance(rs.tcp_pose, pose)
                    if dp <= settle_tol and da <= angle_tol:
                        return
                stalled = self.monitor.stalled_for()
                if stalled > stale:  # nobody watches the interlocks: no motion either
                    _quiet(d.robot.stop)
                    raise _Fault("stale_reading", f"the interlock monitor last completed a reading "
                                                  f"{stalled * 1000:.0f} ms ago: robot stopped")
                if time.monotonic() > deadline:
                    _quiet(d.robot.stop)
                    raise _Fault("move_timeout", f"robot did not reach the pose within {lim.move_timeout:g} s")
                time.sleep(0.001)
                rs = d.robot.read_state()
        except BaseException:
            _quiet(d.robot.stop)
            raise
        finally:
            self._motion = False

    def _await_fresh(self, what: str) -> None:
        """Before anything moves: every reading fresh and OK. A late reading (the monitor was starved
        by planning, say) is waited for; anything else is the monitor's to trip on."""
        deadline = time.monotonic() + self._grace()
        while True:
            blocked = self.monitor.check()
            if blocked is None:
                return
            if self.machine.state != State.EXECUTE or self._shutdown.is_set():
                raise _Interrupted(f"{what}: {blocked[1]}")
            if time.monotonic() > deadline:
                raise _Fault(blocked[0], f"{what}: {blocked[1]}")
            time.sleep(0.001)

    def _robot_ok(self, rs) -> None:
        if rs.emergency_stop:
            _quiet(self.devices.robot.stop)
            self._await_reaction("robot_emergency_stop", "robot emergency stop")
        if rs.protective_stop:
            _quiet(self.devices.robot.stop)
            self._await_reaction("robot_protective_stop", "robot protective stop")

    # --- status ----------------------------------------------------------------------------------
    def progress(self) -> dict:
        job = self.job
        if job is None:
            return {"job": None, "phase": "idle", "state": self.machine.state.label}
        with self._tiles_lock:
            counts = dict(job.counts)
        total = sum(counts.values())
        done = counts.get("done", 0) + counts.get("skipped", 0)
        remaining = total - done
        recent = job.tile_seconds[-50:]
        per_tile = (float(np.median(recent)) if recent else (self.config.laser.tile_time + 0.5) * self.time_scale)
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
            "faults": [{k: v for k, v in f.items() if not k.startswith("t_")} for f in self.faults],
            "plan_metrics": job.plan.metrics if job.plan else None,
            "plan_files": job.plan_files,
        }

    def wait_until(self, predicate: Callable[[State], bool], timeout: float) -> bool:
        return self.machine.wait_for(predicate, timeout)
