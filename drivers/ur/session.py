"""One session with a UR controller: ur-rtde's receive, control and io interfaces, the dashboard
links, the call executor, and getting the session back after the link drops.

Behaviour of ur-rtde 1.6.5 worked around here, each checked against the emulator in
``fakes/ur_controller`` (docs/ur-emulator.md):
- its constructors hold the GIL while they wait for the controller, and have no timeout: ``open``
  first probes the dashboard and RTDE ports from Python within ``connect_timeout``;
- ``isProgramRunning()`` and the other cached readings go stale when the link drops; freshness is
  judged by the controller timestamp (``sample``);
- ``rtde_io`` has no receive thread, so a dropped link leaves it "connected"; its ``disconnect()``
  then throws and its destructor calls ``std::terminate``. It is created only when an output is
  used, reconnected before reuse or disposal, and never destroyed while its link is dead;
- nothing in ur-rtde reconnects after its one immediate attempt: the session reconnects in the
  background with back-off (``auto_reconnect``, ``drivers.link.Backoff``), as the Modbus links do.

The robot (``drivers.ur.robot``) is told through ``on_restored`` whenever a fresh or restored
session needs its tool and motion state again, and through ``on_closed`` when it is gone.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import structlog

from cellctl.core.errors import CellError, DeviceFault, DeviceTimeout, DeviceUnavailable
from cellctl.core.types import Pose
from drivers.link import Backoff
from drivers.registry import require
from drivers.ur.calls import CallExecutor, quarantine, quarantined, release_quarantined
from drivers.ur.codes import DASHBOARD_PORT, DEVICE, RECEIVE_VARIABLES, RTDE_PORT, RobotSample
from drivers.ur.dashboard import DashboardClient
from drivers.ur.options import FLAG_ATTRIBUTES, URRobotOptions

_log = structlog.get_logger(__name__)


class URSession:
    def __init__(self, host: str, options: URRobotOptions, on_restored: Callable[[], None],
                 on_closed: Callable[[], None]):
        self.host = host
        self.options = options
        self._on_restored = on_restored  # called with the lock held: re-apply the tool, forget motion state
        self._on_closed = on_closed
        self.lock = threading.RLock()  # rtde_control, rtde_io and every reconnect
        self._receive_lock = threading.Lock()  # rtde_receive
        self.control: Any = None  # rtde_control.RTDEControlInterface
        self.receive: Any = None  # rtde_receive.RTDEReceiveInterface
        self.io: Any = None  # rtde_io.RTDEIOInterface, made on first use
        self.calls: CallExecutor | None = None  # runs every rtde_control / rtde_io call
        self._io_suspect = False  # its link may have died unseen: reconnect before use or disposal
        self._dashboard: DashboardClient | None = None
        self._stop_dashboard: DashboardClient | None = None  # separate link so stop() never queues behind a command
        self._sdk: dict[str, Any] = {}
        self._last_timestamp = -1.0
        self._last_timestamp_at = 0.0
        self._reconnecting = False
        self._relink_stop = threading.Event()
        self._relink_lock = threading.Lock()
        self._relink_thread: threading.Thread | None = None

    # --- open and close ------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self.control is not None

    def open(self) -> None:
        """Probe the dashboard and RTDE ports within ``connect_timeout``, then start ur-rtde's
        receive and control interfaces (which upload and start the control script)."""
        with self.lock:
            if self.control is not None:
                return
            for name in ("rtde_control", "rtde_receive", "rtde_io"):
                self._sdk[name] = require(name)
            if quarantined():
                release_quarantined()
            o = self.options
            self._dashboard = DashboardClient(self.host, DASHBOARD_PORT, min(o.dashboard_timeout, o.connect_timeout))
            try:
                self._dashboard.connect()
            except (OSError, DeviceUnavailable) as exc:
                self._close_dashboards()
                raise DeviceUnavailable(f"no dashboard server at {self.host}:{DASHBOARD_PORT}: {exc}", device=DEVICE) from None
            if o.require_remote_control and self._dashboard.remote_control() is False:
                self._close_dashboards()
                raise DeviceFault("robot is not in remote control: switch it to Remote Control on the teach pendant", device=DEVICE)
            self._probe_rtde(o.connect_timeout)
            try:
                self._start_interfaces()
            except BaseException:
                self._teardown()
                raise
            _log.info("robot connected", host=self.host, polyscope=".".join(map(str, self._dashboard.version)))

    def _probe_rtde(self, timeout: float) -> None:
        """Ask for the RTDE protocol version ourselves: ur-rtde would block (GIL held) forever on a
        controller that accepts but never answers."""
        try:
            with socket.create_connection((self.host, RTDE_PORT), timeout=timeout) as s:
                s.settimeout(timeout)
                s.sendall(b"\x00\x05V\x00\x02")
                reply = b""
                while len(reply) < 4:
                    chunk = s.recv(4 - len(reply))
                    if not chunk:
                        raise OSError("connection closed")
                    reply += chunk
        except OSError as exc:
            self._close_dashboards()
            raise DeviceUnavailable(f"no RTDE server at {self.host}:{RTDE_PORT}: {exc}", device=DEVICE) from None
        if reply[2:3] != b"V" or reply[3] != 1:
            self._close_dashboards()
            raise DeviceUnavailable(f"RTDE server at {self.host} refused protocol version 2 (reply {reply!r})", device=DEVICE)

    def _start_interfaces(self) -> None:
        o = self.options
        rtde_control, rtde_receive = self._sdk["rtde_control"], self._sdk["rtde_receive"]
        flags = 0
        for name in o.flags:
            flags |= int(getattr(rtde_control.RTDEControlInterface, FLAG_ATTRIBUTES[name]))
        try:
            self.receive = rtde_receive.RTDEReceiveInterface(self.host, o.receive_frequency, list(RECEIVE_VARIABLES))
            self.control = rtde_control.RTDEControlInterface(self.host, o.frequency, flags)
        except RuntimeError as exc:
            raise self._connect_error(exc) from None
        self.calls = CallExecutor(o.command_timeout, self.start_relink, self.command_failed)
        self._last_timestamp, self._last_timestamp_at = -1.0, time.monotonic()
        deadline = time.monotonic() + o.connect_timeout
        while self.receive.getTimestamp() <= 0.0:
            if time.monotonic() > deadline:
                raise DeviceUnavailable("RTDE connected but no data arrived", device=DEVICE)
            time.sleep(0.005)
        self._on_restored()

    def _connect_error(self, exc: Exception) -> Exception:
        text = str(exc)
        if "remote control" in text:
            return DeviceFault(f"robot is not in remote control: switch it to Remote Control on the teach pendant "
                               f"(ur-rtde: {text})", device=DEVICE)
        if "control script" in text or "program is not running" in text:
            return DeviceFault(f"the RTDE control script did not start ({text}); check for a protective stop or "
                               "brakes not released", device=DEVICE)
        return DeviceUnavailable(f"ur-rtde could not connect to {self.host}: {text}", device=DEVICE)

    def close(self) -> None:
        """Stop the control script (the arm stops), then release every link. Safe to call twice.
        Takes about a second: ur-rtde's disconnect() and destructors each sleep 0.5 s."""
        self._relink_stop.set()
        try:
            self._stop_script_and_teardown()
        finally:
            self._relink_join()
            self._relink_stop.clear()

    def _stop_script_and_teardown(self) -> None:
        with self.lock:
            control = self.control
            if control is not None:
                try:
                    # only over a live link: stopScript waits (up to ur-rtde's 300 s execution
                    # timeout) for a runtime state that a dead link never updates
                    if self.sample().program_running and self.control_connected() and \
                            self.cached(control.isProgramRunning, False):
                        self.command("stop the control script", control.stopScript, budget=self.options.script_start_timeout)
                except (DeviceUnavailable, DeviceTimeout) as exc:
                    _log.warning("robot closed without link", error=str(exc),
                                 note="the control script stays with the controller; its watchdog stops the arm")
                except DeviceFault as exc:
                    _log.warning("robot script stop failed", error=str(exc))
            self._teardown()

    def _teardown(self) -> None:
        control, receive, io, calls = self.control, self.receive, self.io, self.calls
        self.control = self.receive = self.io = self.calls = None
        if calls is not None and calls.wedged_since is not None:
            # a stuck call still uses these objects: they are released after it returns
            _log.warning("robot teardown deferred", note="a ur-rtde call is stuck on the lost link")
            calls.then(self._dispose, control, receive, io)
            self._close_dashboards()
            return
        self._dispose(control, receive, io)
        if calls is not None:
            calls.stop()
        self._close_dashboards()
        self._on_closed()

    def _dispose(self, control: Any, receive: Any, io: Any) -> None:
        jobs = []
        for name, obj in (("control", control), ("receive", receive)):
            if obj is not None:
                jobs.append(threading.Thread(target=self._disconnect_quietly, args=(name, obj), name=f"ur-{name}-disconnect"))
        for t in jobs:
            t.start()
        for t in jobs:
            t.join()
        if io is not None:
            self._dispose_io(io)
        del control, receive, io  # destructors run here (each sleeps 0.5 s with the GIL held)

    @staticmethod
    def _disconnect_quietly(name: str, obj: Any) -> None:
        try:
            obj.disconnect()
        except RuntimeError as exc:
            _log.warning("robot disconnect failed", interface=name, error=str(exc))

    def _dispose_io(self, io: Any) -> None:
        try:
            if self._io_suspect:
                io.reconnect()
            io.disconnect()
        except RuntimeError:
            try:
                io.reconnect()
                io.disconnect()
            except RuntimeError:
                quarantine(io)
        self._io_suspect = False

    def _close_dashboards(self) -> None:
        for d in (self._dashboard, self._stop_dashboard):
            if d is not None:
                d.close()
        self._dashboard = self._stop_dashboard = None

    # --- reconnect -----------------------------------------------------------------------------
    def reconnect(self) -> None:
        """After a dropped link: ur-rtde's own ``reconnect()`` for each interface that lost it (the
        control interface re-uploads its script), retried until ``reconnect_timeout``; then the
        robot's tool and payload (``on_restored``)."""
        o = self.options
        deadline = time.monotonic() + o.reconnect_timeout
        with self.lock:
            self.require()
            while True:
                try:
                    self._reconnect_attempt()
                    break
                except (RuntimeError, DeviceUnavailable) as exc:
                    if time.monotonic() > deadline:
                        raise DeviceUnavailable(f"could not reconnect to {self.host} within {o.reconnect_timeout:g} s: {exc}",
                                                device=DEVICE) from None
                    time.sleep(0.2)
            self._after_reconnect()

    def _reconnect_attempt(self) -> None:
        o = self.options
        self._probe_rtde(min(1.0, o.connect_timeout))
        if self._dashboard is None:
            self._dashboard = DashboardClient(self.host, DASHBOARD_PORT, o.dashboard_timeout)
            self._dashboard.connect()
        if not self.receive.isConnected():
            self._reconnecting = True  # readers fail fast instead of waiting for the lock
            try:
                with self._receive_lock:
                    self.receive.reconnect()
            finally:
                self._reconnecting = False
        if not self.control_connected():
            self.command("reconnect rtde_control", self.control.reconnect, budget=o.reconnect_timeout)
        if self.io is not None:
            self.command("reconnect rtde_io", self.io.reconnect, budget=o.reconnect_timeout)
            self._io_suspect = False

    def _after_reconnect(self) -> None:
        self._last_timestamp, self._last_timestamp_at = -1.0, time.monotonic()
        self.wait_script(time.monotonic() + self.options.script_start_timeout)
        self._on_restored()
        _log.info("robot reconnected", host=self.host)

    def link_ok(self) -> bool:
        return self.control is not None and self.control_connected() and self.receive.isConnected() and not self._stale()

    def start_relink(self) -> None:
        """The link is down: reconnect in the background with back-off, as the Modbus links do,
        so calls fail fast meanwhile and work again once the controller answers."""
        if not self.options.auto_reconnect or self.control is None or self._relink_stop.is_set():
            return
        with self._relink_lock:
            t = self._relink_thread
            if t is not None and t.is_alive():
                return
            self._relink_thread = threading.Thread(target=self._relink_loop, name="ur-reconnect", daemon=True)
            self._relink_thread.start()

    def _relink_loop(self) -> None:
        o = self.options
        backoff = Backoff(o.backoff_min, o.backoff_max)
        # ur-rtde's control interface makes one reconnect attempt of its own when its stream
        # breaks (its dashboard connect may take 2 s): ours must not overlap it
        delay = backoff.next(at_least=o.relink_grace)
        while not self._relink_stop.wait(delay):
            delay = backoff.next()
            if not self.lock.acquire(timeout=0.1):
                continue
            try:
                if self.control is None or self.link_ok():
                    return
                self._reconnect_attempt()
                self._after_reconnect()
                return
            except (RuntimeError, CellError) as exc:
                _log.debug("robot reconnect attempt failed", error=str(exc))
            finally:
                self.lock.release()

    def _relink_join(self) -> None:
        t = self._relink_thread
        if t is not None:
            t.join(10.0)
        self._relink_thread = None

    # --- what the robot uses -------------------------------------------------------------------
    def require(self) -> Any:
        """The control interface, or DeviceUnavailable when not connected."""
        if self.control is None:
            raise DeviceUnavailable("not connected", device=DEVICE)
        return self.control

    def dashboard(self) -> DashboardClient:
        if self._dashboard is None:
            self._dashboard = DashboardClient(self.host, DASHBOARD_PORT, self.options.dashboard_timeout)
            self._dashboard.connect()
        return self._dashboard

    def dashboard_stop(self) -> str:
        """``stop`` through a dashboard link of its own (never queued behind another command)."""
        try:
            if self._stop_dashboard is None:
                self._stop_dashboard = DashboardClient(self.host, DASHBOARD_PORT, 0.5)
            return self._stop_dashboard.ask("stop")
        except DeviceUnavailable:
            raise DeviceUnavailable("cannot reach the robot controller to stop it; its RTDE watchdog stops the arm "
                                    "once kicks stop", device=DEVICE) from None

    def io_interface(self) -> Any:
        self.require()
        if self.io is None:
            try:
                self.io = self._sdk["rtde_io"].RTDEIOInterface(self.host)
            except RuntimeError as exc:
                raise DeviceUnavailable(f"rtde_io could not connect: {exc}", device=DEVICE) from None
        elif self._io_suspect:
            self.command("reconnect rtde_io", self.io.reconnect, budget=self.options.reconnect_timeout)
            self._io_suspect = False
        return self.io

    def io_failed(self) -> None:
        """An io call failed or did not show: reconnect rtde_io before its next use."""
        self._io_suspect = True

    def command(self, what: str, fn: Any, *args: Any, budget: float | None = None) -> Any:
        """One rtde_control / rtde_io call within ``budget`` (default ``command_timeout``)."""
        calls = self.calls
        if calls is None:
            raise DeviceUnavailable(f"could not {what}: not connected", device=DEVICE)
        return calls.command(what, fn, *args, budget=budget)

    def cached(self, fn: Any, default: Any) -> Any:
        """A cached-state read of rtde_control (no command); ``default`` while the session is
        wedged or the read fails."""
        calls = self.calls
        return default if calls is None else calls.cached(fn, default)

    def control_connected(self) -> bool:
        return self.control is not None and bool(self.cached(self.control.isConnected, False))

    def _stale(self) -> bool:
        return self.receive is not None and self.receive.getTimestamp() == self._last_timestamp and \
            time.monotonic() - self._last_timestamp_at > self.options.stale_after

    def sample(self) -> RobotSample:
        """The latest rtde_receive package; DeviceUnavailable when the link is down or the data
        stopped changing (which starts a background reconnect)."""
        if self._reconnecting:
            raise DeviceUnavailable("reconnecting to the robot", device=DEVICE)
        with self._receive_lock:
            r = self.receive
            if r is None:
                raise DeviceUnavailable("not connected", device=DEVICE)
            if not r.isConnected():
                self._io_suspect = self.io is not None
                self.start_relink()
                raise DeviceUnavailable("RTDE link to the robot is down", device=DEVICE)
            ts = r.getTimestamp()
            now = time.monotonic()
            if ts != self._last_timestamp:
                self._last_timestamp, self._last_timestamp_at = ts, now
            elif now - self._last_timestamp_at > self.options.stale_after:
                self.start_relink()
                raise DeviceUnavailable(f"no RTDE data from the robot for {now - self._last_timestamp_at:.2f} s", device=DEVICE)
            return RobotSample(
                pose=as_pose(r.getActualTCPPose()),
                speed=tuple(r.getActualTCPSpeed()),
                q=tuple(r.getActualQ()),
                robot_mode=int(r.getRobotMode()),
                safety_mode=int(r.getSafetyMode()),
                safety_bits=int(r.getSafetyStatusBits()),
                runtime=int(r.getRuntimeState()),
                digital_out=int(r.getActualDigitalOutputBits()),
                timestamp=ts,
            )

    def sync_receive(self) -> None:
        """Wait for an rtde_receive package sent after the last command completed, so the next
        read_state() reflects it (the two interfaces are separate RTDE streams)."""
        rate = self.options.receive_rate
        ts0 = self.receive.getTimestamp()
        deadline = time.monotonic() + self.options.stale_after
        while self.receive.getTimestamp() < ts0 + 2.0 / rate and time.monotonic() < deadline:
            time.sleep(0.001)

    def check_script(self, what: str) -> None:
        """A command answered False: tell a refusal from a script that is not there to answer. A
        stop that ended the script may not be in the RTDE data yet, so wait for two fresh packages
        before calling it a refusal."""
        rate = self.options.receive_rate
        deadline = time.monotonic() + max(0.05, 3.0 / rate)
        sample = self.sample()
        seen = {sample.timestamp}
        while True:
            if sample.protective_stop or sample.emergency_stop or not sample.program_running:
                raise self.command_failed(what, sample)
            if len(seen) > 2 or time.monotonic() > deadline:
                return
            time.sleep(0.5 / rate)
            sample = self.sample()
            seen.add(sample.timestamp)

    def command_failed(self, what: str, sample: RobotSample | None = None) -> Exception:
        """Why ``what`` failed, as the error to raise: a stop, a script that is not running, or a refusal."""
        try:
            sample = sample or self.sample()
        except DeviceUnavailable as exc:
            return DeviceUnavailable(f"could not {what}: {exc}", device=DEVICE)
        if sample.emergency_stop:
            why = "emergency stop"
        elif sample.protective_stop:
            why = "protective stop"
        elif not sample.program_running:
            why = "the RTDE control script is not running; recover() restarts it"
        else:
            why = "the control script did not complete the command"
        return DeviceFault(f"could not {what}: {why}", device=DEVICE)

    def wait_for(self, ok: Callable[[RobotSample], bool], deadline: float, what: str) -> RobotSample:
        while True:
            sample = self.sample()
            if ok(sample):
                return sample
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"timed out waiting for {what}", device=DEVICE)
            time.sleep(0.01)

    def wait_script(self, deadline: float) -> None:
        """Until both streams show the control script running: ur-rtde's sendCommand refuses at
        once while its own (control-stream) copy of runtime_state still says STOPPED."""
        self.wait_for(lambda s: s.program_running and self.cached(self.control.isProgramRunning, False), deadline,
                      "the control script to start")

    def dashboard_until(self, command: str, ok: Callable[[RobotSample], bool], deadline: float, what: str) -> None:
        """A dashboard command, then wait until the RTDE data shows it took effect."""
        reply = self.dashboard().ask(command)
        try:
            self.wait_for(ok, min(deadline, time.monotonic() + 5.0), what)
        except DeviceTimeout:
            raise DeviceFault(f"could not {what}: dashboard replied {reply!r}", device=DEVICE) from None


def as_pose(values: Sequence[float]) -> Pose:
    p = tuple(float(v) for v in values)
    if len(p) != 6 or not all(math.isfinite(v) for v in p):
        raise ValueError(f"a UR pose is six finite numbers [x, y, z, rx, ry, rz], got {values!r}")
    return p  # type: ignore[return-value]
