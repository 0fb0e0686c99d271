"""`cellctl run`: the cell's daemon, as systemd runs it (Type=notify).

It opens the journal in the state directory, starts the supervisor (and, for a simulated cell, the
protocol simulators its config lists) and the Zenoh HMI, then tells systemd READY=1. Its main loop
sends WATCHDOG=1 only while the supervisor's threads are alive and the interlock monitor's loop
turns, so a hung or half-dead cellctl stops pinging and systemd restarts it; a dead thread is
caught here first and ends the daemon after a safe stop. STATUS= follows the PackML state.

SIGTERM (systemctl stop) or SIGINT: STOPPING=1, commands refused, laser off, robot stop, a
journal record of what the devices then report, threads joined, devices closed, journal
checkpointed, exit 0. An unfinished job stays in the journal and is reopened at the next start.
"""

from __future__ import annotations

import faulthandler
import signal
import threading
import time
from typing import Any, Protocol

from cellctl.core.clock import REAL_CLOCK, Clock
from cellctl.core.errors import CellError
from cellctl.runtime import log
from cellctl.runtime.config import LoadedConfig
from cellctl.runtime.journal import Journal
from cellctl.runtime.notify import Notifier, watchdog_interval

_log = log.get(__name__)

EXIT_OK, EXIT_START_FAILED, EXIT_UNHEALTHY = 0, 1, 3


class CellParts(Protocol):
    """What the composer of a cell hands the daemon besides the config: what the devices' drivers
    share, the cell's clock, and anything to start before the devices connect and stop after they
    close (a simulated cell's protocol simulators, say). A real cell has none of that to add."""

    shared: dict
    clock: Clock

    def start(self, loaded: LoadedConfig) -> LoadedConfig:
        """Before the drivers open; returns the config to run with (a simulator's device URLs)."""

    def stop(self) -> None: ...


class RealParts:
    shared: dict
    clock: Clock = REAL_CLOCK

    def __init__(self) -> None:
        self.shared = {}

    def start(self, loaded: LoadedConfig) -> LoadedConfig:
        return loaded

    def stop(self) -> None:
        pass


class Daemon:
    def __init__(self, loaded: LoadedConfig, *, parts: CellParts | None = None, notifier: Notifier | None = None,
                 environ: dict[str, str] | None = None):
        self.loaded = loaded
        self.parts = parts or RealParts()
        self.config = loaded.config
        self.notifier = notifier or Notifier.from_env(environ)
        self.watchdog = watchdog_interval(environ)
        self.stop_reason: str | None = None
        self._stop = threading.Event()
        self._status_dirty = threading.Event()
        self.supervisor = None
        self.hmi = None
        self.journal: Journal | None = None
        self._parts_started = False
        self.records = None  # cellctl.runtime.quality.write.RecordWriter: a job's record when it ends
        self._devices_up = False

    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop.set()

    def _on_signal(self, signum: int, _frame) -> None:
        self.request_stop(signal.Signals(signum).name)

    # --- the run -----------------------------------------------------------------------------------
    def run(self, install_signals: bool = True) -> int:
        if install_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, self._on_signal)
            faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1: every thread's stack to the log
        t0 = time.monotonic()
        try:
            self._start()
        except Exception as exc:  # whatever failed, what did start is stopped safely
            _log.error("cellctl did not start", error=str(exc), exc_info=not isinstance(exc, (CellError, OSError)))
            self.notifier.status(f"failed to start: {exc}")
            self._close(f"start failed: {exc}")
            return EXIT_START_FAILED
        self.notifier.ready(self._status_text())
        _log.info("cellctl ready", cell=self.config.cell.id, seconds=round(time.monotonic() - t0, 3),
                  journal=str(self.journal.path), watchdog_s=self.watchdog)
        try:
            why = self._loop()
        except Exception as exc:
            _log.exception("main loop failed")
            why = f"main loop failed: {exc}"
        if why:
            self.request_stop(why)
        self._close(self.stop_reason or "stopped")
        return EXIT_UNHEALTHY if why else EXIT_OK

    def _start(self) -> None:
        from cellctl.runtime.quality.write import RecordWriter, record_software
        from cellctl.runtime.supervisor import Supervisor

        path = self.loaded.journal_path()
        self.journal = Journal(path)
        record_software(self.journal, self.loaded)  # what ran the jobs from here on, for their records
        self._parts_started = True
        self.loaded = self.parts.start(self.loaded)  # before the drivers open: simulators may move their URLs
        self.config = self.loaded.config
        self.supervisor = Supervisor(self.loaded, self.journal, clock=self.parts.clock, shared=self.parts.shared)
        sup = self.supervisor
        self.records = RecordWriter(self.journal, lambda job: sup.jobs.out_dir if sup.jobs.flat_out else sup.jobs.out_dir / job)
        self.supervisor.subscribe(self._on_supervisor)
        self.supervisor.start()
        self.supervisor.planner.start()  # warm the planner worker while the cell waits for a job
        self._devices_up = True
        if self.config.hmi.enabled:
            from cellctl.runtime.hmi.server import HmiServer

            self.hmi = HmiServer.from_config(self.supervisor, self.loaded)
            self.hmi.start()

    def _on_supervisor(self, kind: str, data: dict) -> None:
        if kind in ("state", "progress") or (kind == "event" and data.get("command") == "mode"):
            self._status_dirty.set()  # sent from the main loop: no socket work on supervisor threads
        if kind == "state" and data.get("state") in ("Complete", "Stopped", "Aborted") and self.records is not None:
            job = self.supervisor.job if self.supervisor is not None else None
            if job is not None:
                self.records.job_ended(job.id)  # written on its own thread if the job has ended

    def _status_text(self) -> str:
        sup = self.supervisor
        text = f"{sup.machine.state.label}, mode {sup.machine.mode.label}"
        job = sup.job
        if job is not None:
            p = sup.progress()
            text += f", job {job.id} {job.phase}"
            if p.get("tiles"):
                text += f", tile {p['tile']}/{p['tiles']}"
        return text

    def _loop(self) -> str:
        """Until asked to stop; returns why the daemon is unhealthy, or '' on a stop request."""
        tick = min(0.1, self.watchdog) if self.watchdog else 0.1
        next_ping = 0.0
        monitor = self.supervisor.monitor
        loops, loops_at = monitor.loops, time.monotonic()
        stuck_after = max(1.0, 50.0 / self.config.interlocks.rate)
        while not self._stop.wait(tick):
            now = time.monotonic()
            if monitor.loops != loops:
                loops, loops_at = monitor.loops, now
            why = self._health(now - loops_at, stuck_after)
            if why:
                _log.error("cellctl is not healthy: stopping", reason=why)
                self.notifier.status(f"unhealthy: {why}")
                return why
            if self.watchdog and now >= next_ping:
                self.notifier.watchdog()
                next_ping = now + self.watchdog
            if self._status_dirty.is_set():
                self._status_dirty.clear()
                self.notifier.status(self._status_text())
        return ""

    def _health(self, monitor_idle: float, stuck_after: float) -> str:
        dead = [name for name, ok in self.supervisor.threads_alive().items() if not ok]
        if dead:
            return f"{' and '.join(dead)} thread not running"
        if monitor_idle > stuck_after:
            return f"interlock monitor loop has not turned for {monitor_idle:.1f} s"
        if self.hmi is not None:
            why = self.hmi.health()
            if why:
                return why
        return ""

    # --- stopping ----------------------------------------------------------------------------------
    def _close(self, reason: str) -> None:
        """Everything that was started, in the safe order; each step tried whatever the others do."""
        self.notifier.stopping(f"stopping: {reason}")
        sup, hmi = self.supervisor, self.hmi
        _log.info("cellctl stopping", reason=reason)
        if hmi is not None:
            _step("refuse commands", hmi.stop_commands)
        if sup is not None:
            if self._devices_up:
                _step("safe stop", sup.safe_stop, reason)
                _step("record the stop", self._record_stop, reason)
            _step("supervisor shutdown", sup.shutdown, reason)
        if hmi is not None:
            _step("HMI close", hmi.close)  # after the supervisor: its last state and events still go out
            self.hmi = None
        if self._parts_started:
            _step("cell parts stop", self.parts.stop)
            self._parts_started = False
        if self.records is not None:
            _step("quality records", self.records.close)
            self.records = None
        if self.journal is not None:
            _step("journal close", self.journal.close)
        _log.info("cellctl stopped", reason=reason)

    def _record_stop(self, reason: str) -> None:
        """Journal what the devices report right after the safe stop, so the record shows emission
        off and the robot stopped, not only that they were commanded."""
        sup = self.supervisor
        d = sup.devices
        data: dict[str, Any] = {"reason": reason, "state": sup.machine.state.label}
        for name, read, field in (("laser_emitting", d.laser.read_state, "emitting"),
                                  ("source_emission", d.laser_source.read_state, "emission"),
                                  ("robot_moving", d.robot.read_state, "moving")):
            try:
                data[name] = bool(getattr(read(), field))
            except Exception as exc:  # a device that does not answer is recorded as unknown
                data[name] = None
                data.setdefault("errors", []).append(f"{name}: {exc}")
        off = data["laser_emitting"] is False and data["source_emission"] is False
        message = (f"cellctl stopping ({reason}): "
                   + ("emission off" if off else "EMISSION NOT CONFIRMED OFF") + ", robot "
                   + ("stopped" if data["robot_moving"] is False else "motion not confirmed stopped"))
        job_id = sup.job.id if sup.job else None
        try:
            self.journal.event(job_id, "stop", message, data, durable=True)
        except CellError as exc:
            _log.error("could not journal the stop", error=str(exc))
        (_log.info if off else _log.error)("safe stop checked", **data)


def _step(what: str, fn, *args) -> None:
    try:
        fn(*args)
    except Exception:
        _log.exception("stopping: step failed", step=what)
