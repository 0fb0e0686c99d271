"""The supervisor: owns the devices, the PackML machine and the journal, and sequences a job.

It is built from parts along the cell's real seams:

- ``safety``: the safety state and the reactions to trips (permit, door lock, motion, the pending
  trip, the emission lock; laser off first, then robot stop, then the PackML reaction);
- ``commands``: operator commands and their refusals;
- ``acting``: PackML's acting states;
- ``job``: the job and its phases (scan, plan, approval);
- ``tiles``: tile execution and the emission gate, the one place emission is commanded.

Three threads: the sequencer does the acting states' work and runs the job's phases inside
Execute; the interlock monitor reads every device at a fixed rate and cuts the laser the moment
anything trips; the reporter journals and publishes what the monitor found, so the monitor never
waits on a disk sync. Operator commands arrive from any thread and are answered at once. No
exception leaves these threads: the sequencer turns one into a fault (laser off first), the
monitor into a device_link trip, and a command handler into a refusal.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog

from cellctl.core.clock import REAL_CLOCK, Clock
from cellctl.core.errors import DeviceError
from cellctl.core.vocab import Cause, Event, State
from cellctl.runtime.config import LoadedConfig
from cellctl.runtime.interlocks import InterlockMonitor
from cellctl.runtime.jobspec import JobSpec
from cellctl.runtime.journal import Journal
from cellctl.runtime.machine import PackMLMachine
from cellctl.runtime.supervisor.acting import ActingStates
from cellctl.runtime.supervisor.commands import Commands
from cellctl.runtime.supervisor.context import CellContext
from cellctl.runtime.supervisor.devices import DEVICE_KINDS, Devices, quiet
from cellctl.runtime.supervisor.job import JobRun, JobRunner
from cellctl.runtime.supervisor.reporting import Fault, FaultRecord, Interrupted, Listener, Reporter
from cellctl.runtime.supervisor.safety import SafetyState
from cellctl.runtime.supervisor.tiles import TileExecutor
from drivers.registry import DriverContext

_log = structlog.get_logger(__name__)

__all__ = ["DEVICE_KINDS", "Devices", "JobRun", "JobSpec", "Supervisor"]

STACK_LIGHT = {State.EXECUTE: (False, False, True), State.ABORTED: (True, False, False),
               State.ABORTING: (True, False, False)}  # (red, amber, green); amber anywhere else


class Supervisor:
    def __init__(self, loaded: LoadedConfig, journal: Journal, *, out_dir: Path | None = None,
                 flat_out: bool = False, clock: Clock = REAL_CLOCK, shared: dict | None = None,
                 devices: Any = None):
        from cellctl.runtime.plan_worker import PlanWorker

        self.loaded = loaded
        self.config = loaded.config
        self.journal = journal
        self.clock = clock
        self.ctx = DriverContext(loaded.base_dir, clock, shared if shared is not None else {})
        self.devices = devices or Devices(self.config, self.ctx)
        self.machine = PackMLMachine()
        self.machine.add_listener(self._on_state)
        self._listeners: list[Listener] = []
        self._reporter = Reporter(self._internal_error)
        self.internal_errors: list[str] = []  # bugs caught (and made safe); a test wants this empty
        self.cell = cell = CellContext(config=self.config, devices=self.devices, machine=self.machine,
                                       journal=journal, clock=clock, emit=self._emit)
        self.safety = cell.safety = SafetyState(self.devices, self.machine, self.config.interlocks.reactions,
                                                report=self._report_fault, submit=self._reporter.submit,
                                                on_error=self._internal_error, current_tile=lambda: self.tiles.current)
        self.monitor = cell.monitor = InterlockMonitor(self.devices, self.config.interlocks, self.machine, self.safety,
                                                       self.safety.on_trip, on_error=self._internal_error)
        self.planner = PlanWorker()
        self.acting = ActingStates(cell, self._report_fault)
        self.tiles = TileExecutor(cell, self.acting.checkpoint, lambda name: self.jobs.phase(name))
        self.jobs = JobRunner(cell, loaded, Path(out_dir) if out_dir else journal.path.parent / "jobs", flat_out,
                              self.acting.checkpoint, self.tiles, self.planner, self.ctx.resolve)
        self.acting.jobs = self.jobs
        self.commands = Commands(cell, self.jobs, self.acting, self._internal_error)
        self._thread: threading.Thread | None = None

    # --- what others read ----------------------------------------------------------------------------
    @property
    def job(self) -> JobRun | None:
        return self.jobs.job

    @property
    def fault_records(self) -> list[FaultRecord]:
        return self.safety.records

    @property
    def faults(self) -> list[dict]:
        """Every fault record so far, as dicts (monotonic instants included, as ``t_*``)."""
        return [r.as_dict() for r in self.safety.records]

    @property
    def last_fault(self) -> str | None:
        return self.safety.records[-1].detail if self.safety.records else None

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> None:
        """Connect the devices, start the monitor and the sequencer, reopen an unfinished job."""
        self.devices.connect()
        try:
            self.devices.robot.set_tool(self.config.T_flange_laser, self.config.limits.payload)
            quiet(self.devices.enclosure.set_laser_permit, False)
            self._reporter.start()
            self.monitor.start()
            self._thread = threading.Thread(target=self._sequencer, name="sequencer", daemon=True)
            self._thread.start()
            self.jobs.recover()
        except BaseException:
            self.shutdown("start failed")
            raise

    def shutdown(self, reason: str = "shutdown") -> None:
        """Laser off, robot stop, threads joined, devices closed. Safe to call twice."""
        self.cell.shutdown.set()  # first: the sequencer must not start another move or tile
        self.safety.safe_stop(reason)
        self.cell.notify()
        self.machine.wake()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            if self._thread.is_alive():
                _log.error("sequencer did not stop within 10 s")
            self._thread = None
        self.monitor.stop()
        self.planner.close()
        self.safety.laser_off()
        self._reporter.stop()
        if self.job is not None and self.machine.state not in (State.COMPLETE, State.STOPPED, State.ABORTED, State.IDLE):
            quiet(self.journal.event, self.job.id, Event.NOTE, f"cellctl stopped during {self.machine.state.label}",
                  None, True)
        self.devices.close()

    def threads_alive(self) -> dict[str, bool]:
        """Whether the sequencer, the interlock monitor and the reporter threads run (the daemon's
        watchdog)."""
        monitor, reporter = self.monitor.thread, self._reporter.thread
        return {"sequencer": self._thread is not None and self._thread.is_alive(),
                "interlock-monitor": monitor is not None and monitor.is_alive(),
                "safety-reporter": reporter is not None and reporter.is_alive()}

    @property
    def sequencer_thread(self) -> threading.Thread | None:
        return self._thread

    def subscribe(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until what the monitor reported is journaled and published (tests, reports)."""
        return self._reporter.flush(timeout)

    # --- the public operations --------------------------------------------------------------------------
    def run_command(self, name: str, args: dict | None = None, operator: str = "local") -> dict:
        return self.commands.run(name, args, operator)

    def safe_stop(self, reason: str) -> tuple[float, float]:
        return self.safety.safe_stop(reason)

    def laser_off(self) -> float:
        return self.safety.laser_off()

    def progress(self) -> dict:
        return self.jobs.progress()

    def report(self) -> dict:
        return self.jobs.report()

    def job_dir(self) -> Path:
        return self.jobs.job_dir()

    def status(self) -> dict:
        reading = self.monitor.latest
        return {
            "cell": self.config.cell.id, "name": self.config.cell.name, "state": self.machine.state.label,
            "state_id": int(self.machine.state), "mode": self.machine.mode.label, "progress": self.progress(),
            "interlocks": dict(reading.inputs) if reading else None,
            "laser_enable": reading.laser_enable if reading else None,
            "last_fault": self.last_fault,
            "plan_files": self.job.plan_files if self.job else {},
            "plan_revision": self.job.revision if self.job and self.job.plan else None,
            "keepouts": list(self.job.keepouts) if self.job else [],
            "job_kind": str(self.job.spec.kind) if self.job else None,
            "run": self.job.run if self.job else None,  # a calibration run's poses or marks, for approval
            "result": self.job.result if self.job else None,  # what a calibration run wrote
            "rejected": self.job.rejected if self.job else None,
        }

    def wait_until(self, predicate: Callable[[State], bool], timeout: float) -> bool:
        return self.machine.wait_for(predicate, timeout)

    # --- events, faults and bugs ------------------------------------------------------------------------
    def _emit(self, kind: str, data: dict) -> None:
        for listener in list(self._listeners):
            try:
                listener(kind, data)
            except Exception as exc:  # (no traceback: a listener that always fails must stay cheap)
                _log.error("listener failed", kind=kind, error=f"{type(exc).__name__}: {exc}")

    def _report_fault(self, record: FaultRecord) -> None:
        job_id = self.job.id if self.job else None
        public = record.public()
        quiet(self.journal.event, job_id, Event.FAULT, f"{record.cause}: {record.detail} -> {record.reaction}",
              public, True, record.ts)
        _log.warning("trip", **{k: v for k, v in public.items() if k != "ts"})
        self._emit("event", {"kind": Event.FAULT, **public})
        self.cell.notify()

    def _internal_error(self, where: str, exc: BaseException) -> None:
        """A bug, caught: keep it where tests and the journal see it. Never raises."""
        try:
            text = f"{where}: {type(exc).__name__}: {exc}"
            self.internal_errors.append(text)
            _log.error("internal error", where=where, error=str(exc),
                       trace="".join(traceback.format_exception(exc))[-2000:])
            quiet(self.journal.event, self.job.id if self.job else None, Event.ERROR, text, None, True)
        except Exception:
            pass

    # --- the sequencer ------------------------------------------------------------------------------------
    def _on_state(self, before: State, after: State, cause: str) -> None:
        job_id = self.job.id if self.job else None
        ts = time.time()
        quiet(self.journal.event, job_id, Event.STATE, f"{before.label} -> {after.label} ({cause})",
              {"from": before.label, "to": after.label, "cause": cause}, False, ts)
        light = STACK_LIGHT.get(after, (False, True, False))
        event = {"state": after.label, "state_id": int(after), "previous": before.label,
                 "mode": self.machine.mode.label, "cause": cause}

        def tell() -> None:
            quiet(self.devices.enclosure.set_stack_light, *light)
            self._emit("state", event)

        if threading.current_thread() is self.monitor.thread:
            self._reporter.submit(tell)  # the monitor goes back to reading; the light can wait a moment
        else:
            tell()
        self.cell.notify()

    def _sequencer(self) -> None:
        shutdown = self.cell.shutdown
        while not shutdown.is_set():
            state = self.machine.state
            try:
                self._step(state)
            except Interrupted:
                continue
            except Fault as exc:
                self.safety.fault(exc.cause, str(exc), detected=exc.detected)
            except Exception as exc:  # no exception may leave the laser on or kill the sequencer
                if not isinstance(exc, DeviceError):
                    self._internal_error(f"sequencer in {state.label}", exc)
                _log.warning("sequencer error", state=state.label, error=str(exc))
                self.safety.fault(Cause.DEVICE_LINK if isinstance(exc, DeviceError) else Cause.INTERNAL_ERROR,
                                  f"{type(exc).__name__}: {exc}")
                shutdown.wait(0.005)
            except BaseException as exc:  # not even this: laser off, then let it go
                self.safety.laser_off()
                quiet(self.devices.robot.stop)
                self._internal_error("sequencer", exc)
                raise

    def _step(self, state: State) -> None:
        if state == State.EXECUTE:
            self.jobs.execute()
        elif not self.acting.step(state):
            self.machine.wait_for(lambda s, s0=state: s != s0 or self.cell.shutdown.is_set(), timeout=0.2)

