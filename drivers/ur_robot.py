"""Universal Robots arm over RTDE, through the ur-rtde client (``rtde_control``, ``rtde_receive``,
``rtde_io``), plus a small dashboard-server client of its own for remote-control checks, unlocking
protective stops and stopping the program when the RTDE path is busy or gone.

Behaviour of ur-rtde 1.6.5 this driver works around, each checked against the emulator in
``fakes/ur_controller`` (docs/ur-emulator.md):
- its constructors hold the GIL while they wait for the controller, and have no timeout: connect()
  first probes the dashboard and RTDE ports from Python with ``connect_timeout``;
- every command is a register handshake with the control script (~2 control ticks), so moves are
  always asynchronous and progress comes from the async-progress register;
- ``isProgramRunning()`` and the other cached readings go stale when the link drops; freshness is
  judged by the controller timestamp;
- ``rtde_io`` has no receive thread, so a dropped link leaves it "connected"; its ``disconnect()``
  then throws and its destructor calls ``std::terminate``. It is created only when an output is
  used, reconnected before reuse or disposal, and never destroyed while its link is dead;
- a digital output write can vanish into a dead socket while reporting success: outputs are
  confirmed from ``actual_digital_output_bits``;
- a command in flight when the controller drops the connection waits in ``sendCommand`` on cached
  state for up to 300 s: every rtde_control / rtde_io call runs on one executor thread with a
  deadline (``command_timeout``), so callers never wait longer; the session then counts as wedged
  and calls fail fast until ur-rtde gives up;
- nothing in ur-rtde reconnects after its one immediate attempt: the driver reconnects in the
  background with back-off (``auto_reconnect``), as the Modbus links do.

Threads: the interlock monitor's calls (``read_state``, ``kick_watchdog``, ``stop``) never queue
behind a command; ``stop`` falls back to the dashboard's ``stop`` when the RTDE path is busy.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import ctypes
import math
import queue
import re
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from structlog import get_logger

from cellctl.core import geometry
from cellctl.core.errors import (
    CellError,
    ConfigError,
    DeviceFault,
    DeviceTimeout,
    DeviceUnavailable,
    Unreachable,
)
from cellctl.core.types import Pose, RobotState
from drivers.registry import DriverContext, DriverURL, require

log = get_logger(__name__)

DEVICE = "robot"
DASHBOARD_PORT = 29999
RTDE_PORT = 30004

ROBOT_MODES = {
    -1: "no_controller", 0: "disconnected", 1: "confirm_safety", 2: "booting", 3: "power_off",
    4: "power_on", 5: "idle", 6: "backdrive", 7: "running", 8: "updating_firmware",
}
# both UR emergency-stop modes report as "emergency_stop", the name the rest of cellctl uses
SAFETY_MODES = {
    1: "normal", 2: "reduced", 3: "protective_stop", 4: "recovery", 5: "safeguard_stop",
    6: "emergency_stop", 7: "emergency_stop", 8: "violation", 9: "fault", 10: "validate_joint_id",
    11: "undefined_safety_mode", 12: "automatic_mode_safeguard_stop", 13: "system_three_position_enabling_stop",
}
MODE_RUNNING, MODE_POWER_OFF, MODE_IDLE = 7, 3, 5
RUNTIME_PLAYING = 2
BIT_PROTECTIVE_STOPPED, BIT_EMERGENCY_STOPPED = 2, 7  # safety_status_bits

RECEIVE_VARIABLES = [
    "timestamp", "actual_q", "actual_TCP_pose", "actual_TCP_speed", "robot_mode", "safety_mode",
    "runtime_state", "robot_status_bits", "safety_status_bits", "actual_digital_output_bits", "speed_scaling",
]

FlagName = Literal[
    "upload_script", "use_ext_ur_cap", "verbose", "upper_range_registers", "no_wait", "custom_script",
    "no_ext_ft", "disable_remote_control_check",
]
_FLAG_ATTR = {name: f"FLAG_{name.upper()}" for name in FlagName.__args__}  # type: ignore[attr-defined]


class URRobotOptions(BaseModel):
    """``[driver.robot]`` for ``ur-rtde://HOST``; TCP, payload and speeds come from ``[frames]``
    and ``[limits]`` (config/cell.example.toml documents every key)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    connect_timeout: float = Field(5.0, gt=0)
    dashboard_timeout: float = Field(2.5, gt=0)
    frequency: float = Field(-1.0)
    receive_frequency: float = Field(125.0)
    flags: tuple[FlagName, ...] = ("upload_script",)
    watchdog_min_frequency: float = Field(2.0, ge=0)
    watchdog_rearm_every: int = Field(20, ge=1)
    stop_deceleration: float = Field(4.0, gt=0, le=40.0)
    stop_timeout: float = Field(0.2, gt=0)
    command_timeout: float = Field(2.0, gt=0)
    stale_after: float = Field(0.2, gt=0)
    moving_speed: float = Field(1e-4, gt=0)
    settle_grace: float = Field(0.1, gt=0)
    start_timeout: float = Field(0.5, gt=0)
    script_start_timeout: float = Field(6.0, gt=0)
    recover_timeout: float = Field(10.0, gt=0)
    reconnect_timeout: float = Field(10.0, gt=0)
    auto_reconnect: bool = True
    relink_grace: float = Field(2.5, ge=0)
    backoff_min: float = Field(0.5, gt=0)
    backoff_max: float = Field(5.0, gt=0)
    require_remote_control: bool = True
    check_remote_each_move: bool = True
    power_on_after_estop: bool = False
    max_joint_change: float = Field(3.1416, gt=0)  # about half a turn
    payload_cog: tuple[float, float, float] | None = None
    laser_output: int | None = Field(None, ge=0, le=7)
    output_confirm_timeout: float = Field(0.1, gt=0)

    @model_validator(mode="after")
    def _backoff_order(self) -> "URRobotOptions":
        if self.backoff_min > self.backoff_max:
            raise ValueError(f"backoff_min ({self.backoff_min}) must not exceed backoff_max ({self.backoff_max})")
        return self

    @field_validator("frequency", "receive_frequency")
    @classmethod
    def _rate(cls, v: float) -> float:
        if v != -1.0 and not 0 < v <= 500:
            raise ValueError("must be -1 (ur-rtde picks 500 Hz on e-Series, 125 Hz on CB3) or a rate in (0, 500] Hz")
        return v


@dataclass(frozen=True)
class MoveProgress:
    """The control script's async-progress register (``write_async_progress_register``)."""

    running: bool
    operation_id: int
    progress: int

    @classmethod
    def decode(cls, value: int) -> "MoveProgress":
        v = int(value) & 0xFFFFFFFF
        return cls(running=bool(v & 0x8000), operation_id=(v >> 24) & 0x7F, progress=v & 0x7FFF)


@dataclass(frozen=True)
class _Raw:
    pose: Pose
    speed: tuple[float, ...]
    q: tuple[float, ...]
    robot_mode: int
    safety_mode: int
    safety_bits: int
    runtime: int
    digital_out: int
    timestamp: float

    @property
    def protective_stop(self) -> bool:
        return bool(self.safety_bits >> BIT_PROTECTIVE_STOPPED & 1) or self.safety_mode == 3

    @property
    def emergency_stop(self) -> bool:
        return bool(self.safety_bits >> BIT_EMERGENCY_STOPPED & 1) or self.safety_mode in (6, 7)

    @property
    def program_running(self) -> bool:
        return self.runtime == RUNTIME_PLAYING


_QUARANTINE: list[Any] = []
_QUARANTINE_LOCK = threading.Lock()


def _quarantine(obj: Any) -> None:
    """Keep an rtde_io object whose link is dead alive: destroying it would throw inside its C++
    destructor and abort the process (``std::terminate``). The extra reference keeps interpreter
    shutdown from freeing it too; ``release_quarantined`` frees it once its link works again."""
    with _QUARANTINE_LOCK:
        _QUARANTINE.append(obj)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
    log.error("ur_robot.io_quarantined", note="rtde_io object with a dead link kept alive until it can reconnect")


def release_quarantined() -> int:
    """Reconnect and then free quarantined rtde_io objects whose controller answers again; returns
    how many are left. Called on every connect and at interpreter exit."""
    with _QUARANTINE_LOCK:
        for obj in list(_QUARANTINE):
            try:
                obj.reconnect()
                obj.disconnect()
            except RuntimeError:
                continue
            _QUARANTINE.remove(obj)
            ctypes.pythonapi.Py_DecRef(ctypes.py_object(obj))
        return len(_QUARANTINE)


atexit.register(release_quarantined)


class _Dashboard:
    """Line protocol on port 29999 with timeouts under our control (ur-rtde's own client cannot
    be reached from Python)."""

    def __init__(self, host: str, port: int, timeout: float):
        self.host, self.port, self.timeout = host, port, timeout
        self._sock: socket.socket | None = None
        self._buf = b""
        self._lock = threading.Lock()
        self.version: tuple[int, ...] = ()

    def _connect_locked(self) -> None:
        self._close_locked()
        sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        sock.settimeout(self.timeout)
        self._sock, self._buf = sock, b""
        greeting = self._readline_locked()
        if "dashboard" not in greeting.lower():
            raise OSError(f"unexpected dashboard greeting {greeting!r}")

    def _readline_locked(self) -> str:
        assert self._sock is not None
        while b"\n" not in self._buf:
            chunk = self._sock.recv(4096)
            if not chunk:
                raise OSError("dashboard server closed the connection")
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode("utf-8", errors="replace").strip()

    def _close_locked(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._sock = None

    def connect(self) -> None:
        with self._lock:
            self._connect_locked()
        reply = self.ask("PolyscopeVersion")
        m = re.search(r"(\d+)\.(\d+)\.(\d+)", reply)
        self.version = tuple(int(g) for g in m.groups()) if m else ()

    def ask(self, command: str) -> str:
        """One command, one reply line; reconnects once if the connection went away."""
        with self._lock:
            for attempt in (0, 1):
                try:
                    if self._sock is None:
                        self._connect_locked()
                    assert self._sock is not None
                    self._sock.sendall(command.encode() + b"\n")
                    return self._readline_locked()
                except OSError as exc:
                    self._close_locked()
                    if attempt:
                        raise DeviceUnavailable(f"dashboard server {self.host}:{self.port}: {exc}", device=DEVICE) from None
        raise AssertionError("unreachable")

    def remote_control(self) -> bool | None:
        """None where the dashboard cannot tell (PolyScope before 5.6)."""
        if self.version and self.version < (5, 6):
            return None
        return self.ask("is in remote control").strip().lower() == "true"

    def close(self) -> None:
        with self._lock:
            self._close_locked()


class _Wedged(Exception):
    """An earlier ur-rtde call is still running past its deadline."""


class _Executor:
    """The one thread that calls into rtde_control and rtde_io, so a caller waits at most its
    deadline. ur-rtde 1.6.5's sendCommand, in flight when the controller drops the connection,
    waits on cached state that no new data will change, for up to its 300 s execution timeout:
    that call is left to finish here while the session counts as wedged and every other call
    fails fast (main's Modbus links keep the same promise with their event-loop thread)."""

    def __init__(self, name: str):
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.wedged_since: float | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, args, future = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn(*args))
            except BaseException as exc:
                future.set_exception(exc)
            if self.wedged_since is not None:
                log.warning("ur_robot.stuck_call_returned", after_s=round(time.monotonic() - self.wedged_since, 1))
                self.wedged_since = None

    def call(self, fn: Any, args: tuple[Any, ...], budget: float) -> Any:
        if self.wedged_since is not None:
            raise _Wedged(f"an earlier ur-rtde call has been stuck for {time.monotonic() - self.wedged_since:.0f} s on a "
                          "lost link (ur-rtde gives up after at most 300 s)")
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        self._q.put((fn, args, future))
        try:
            return future.result(budget)
        except concurrent.futures.TimeoutError:
            if not future.cancel():  # it is running: leave it, and refuse calls until it returns
                self.wedged_since = time.monotonic()
            raise

    def then(self, fn: Any, *args: Any) -> None:
        """Run ``fn`` after whatever is in flight (disposal of a wedged session), then stop."""
        self._q.put((fn, args, concurrent.futures.Future()))
        self._q.put(None)

    def stop(self) -> bool:
        """Stop the thread; False if a stuck call keeps it (it stops once that call returns)."""
        self._q.put(None)
        if self.wedged_since is not None:
            return False
        self._thread.join(5.0)
        return not self._thread.is_alive()


class URRobot:
    """The cell's robot on a UR controller. Construct with the ``ur-rtde://HOST`` URL; nothing is
    opened until ``connect()``."""

    Options = URRobotOptions

    def __init__(self, url: DriverURL, options: URRobotOptions | None, ctx: DriverContext):
        if not url.host:
            raise ConfigError(f"{url.raw!r}: ur-rtde:// needs the controller's address, e.g. ur-rtde://10.0.0.2")
        self.host = url.host
        self.options = options or URRobotOptions()
        self.ctx = ctx
        self.limits = ctx.config.limits
        self.T_flange_tool = np.asarray(ctx.config.T_flange_laser, dtype=float)
        self.payload = float(self.limits.payload)
        self._lock = threading.RLock()  # rtde_control, rtde_io and every reconnect
        self._rlock = threading.Lock()  # rtde_receive
        self._c: Any = None
        self._r: Any = None
        self._io: Any = None
        self._x: _Executor | None = None  # runs every rtde_control / rtde_io call
        self._io_suspect = False
        self._dash: _Dashboard | None = None
        self._stop_dash: _Dashboard | None = None  # separate link so stop() never queues behind a command
        self._mods: dict[str, Any] = {}
        self._target: Pose | None = None
        self._pending_op: tuple[int, float] | None = None  # (operation id before the move, give-up time)
        self._progress = MoveProgress(False, 0, 0)
        self._reach_ok: tuple[Pose, tuple[float, ...]] | None = None  # last pose found reachable, and q then
        self._watchdog_armed = False
        self._kicks = 0
        self._last_ts = -1.0
        self._last_ts_at = 0.0
        self._reconnecting = False
        self._relink_stop = threading.Event()
        self._relink_lock = threading.Lock()
        self._relink_thread: threading.Thread | None = None

    # --- Device --------------------------------------------------------------------------------
    def connect(self) -> None:
        """Probe the dashboard and RTDE ports within ``connect_timeout``, then start ur-rtde's
        receive and control interfaces (which upload and start the control script)."""
        with self._lock:
            if self._c is not None:
                return
            for name in ("rtde_control", "rtde_receive", "rtde_io"):
                self._mods[name] = require(name)
            if _QUARANTINE:
                release_quarantined()
            o = self.options
            self._dash = _Dashboard(self.host, DASHBOARD_PORT, min(o.dashboard_timeout, o.connect_timeout))
            try:
                self._dash.connect()
            except (OSError, DeviceUnavailable) as exc:
                self._close_dashboards()
                raise DeviceUnavailable(f"no dashboard server at {self.host}:{DASHBOARD_PORT}: {exc}", device=DEVICE) from None
            if o.require_remote_control and self._dash.remote_control() is False:
                self._close_dashboards()
                raise DeviceFault("robot is not in remote control: switch it to Remote Control on the teach pendant", device=DEVICE)
            self._probe_rtde(o.connect_timeout)
            try:
                self._start_interfaces()
            except BaseException:
                self._teardown()
                raise
            log.info("ur_robot.connected", host=self.host, polyscope=".".join(map(str, self._dash.version)))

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
        rc, rr = self._mods["rtde_control"], self._mods["rtde_receive"]
        flags = 0
        for name in o.flags:
            flags |= int(getattr(rc.RTDEControlInterface, _FLAG_ATTR[name]))
        try:
            self._r = rr.RTDEReceiveInterface(self.host, o.receive_frequency, list(RECEIVE_VARIABLES))
            self._c = rc.RTDEControlInterface(self.host, o.frequency, flags)
        except RuntimeError as exc:
            raise self._connect_error(exc) from None
        self._x = _Executor("ur-rtde-calls")
        self._last_ts, self._last_ts_at = -1.0, time.monotonic()
        deadline = time.monotonic() + o.connect_timeout
        while self._r.getTimestamp() <= 0.0:
            if time.monotonic() > deadline:
                raise DeviceUnavailable("RTDE connected but no data arrived", device=DEVICE)
            time.sleep(0.005)
        self._watchdog_armed = False
        self._apply_tool_locked()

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
            self._close_locked_section()
        finally:
            self._relink_join()
            self._relink_stop.clear()

    def _close_locked_section(self) -> None:
        with self._lock:
            c = self._c
            if c is not None:
                try:
                    # only over a live link: stopScript waits (up to ur-rtde's 300 s execution
                    # timeout) for a runtime state that a dead link never updates
                    if self._raw().program_running and self._c_connected() and self._xs(c.isProgramRunning, False):
                        self._xc("stop the control script", c.stopScript, budget=self.options.script_start_timeout)
                except (DeviceUnavailable, DeviceTimeout) as exc:
                    log.warning("ur_robot.close_without_link", error=str(exc),
                                note="the control script stays with the controller; its watchdog stops the arm")
                except RuntimeError as exc:
                    log.warning("ur_robot.stop_script_failed", error=str(exc))
            self._teardown()

    def _teardown(self) -> None:
        c, r, io, x = self._c, self._r, self._io, self._x
        self._c = self._r = self._io = self._x = None
        if x is not None and x.wedged_since is not None:
            # a stuck call still uses these objects: they are released after it returns
            log.warning("ur_robot.teardown_deferred", note="a ur-rtde call is stuck on the lost link")
            x.then(self._dispose_session, c, r, io)
            self._close_dashboards()
            return
        self._dispose_session(c, r, io)
        if x is not None:
            x.stop()
        self._close_dashboards()
        self._target = None
        self._pending_op = None
        self._reach_ok = None
        self._watchdog_armed = False

    def _dispose_session(self, c: Any, r: Any, io: Any) -> None:
        jobs = []
        for name, obj in (("control", c), ("receive", r)):
            if obj is not None:
                jobs.append(threading.Thread(target=self._disconnect_quietly, args=(name, obj), name=f"ur-{name}-disconnect"))
        for t in jobs:
            t.start()
        for t in jobs:
            t.join()
        if io is not None:
            self._dispose_io(io)
        del c, r, io  # destructors run here (each sleeps 0.5 s with the GIL held)

    @staticmethod
    def _disconnect_quietly(name: str, obj: Any) -> None:
        try:
            obj.disconnect()
        except RuntimeError as exc:
            log.warning("ur_robot.disconnect_failed", interface=name, error=str(exc))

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
                _quarantine(io)
        self._io_suspect = False

    def _close_dashboards(self) -> None:
        for d in (self._dash, self._stop_dash):
            if d is not None:
                d.close()
        self._dash = self._stop_dash = None

    # --- Robot -----------------------------------------------------------------------------------
    def set_tool(self, T_flange_tool: np.ndarray, payload: float) -> None:
        T = np.asarray(T_flange_tool, dtype=float)
        if T.shape != (4, 4) or not geometry.is_rigid(T):
            raise ValueError("T_flange_tool must be a rigid 4x4 transform")
        if payload < 0:
            raise ValueError("payload must be >= 0 kg")
        with self._lock:
            self.T_flange_tool, self.payload = T, float(payload)
            self._require()
            self._raw()  # a live link first: commands over a dead one block inside ur-rtde
            self._apply_tool_locked()

    def _apply_tool_locked(self) -> None:
        c = self._c
        tcp = list(geometry.matrix_to_pose(self.T_flange_tool))
        cog = list(self.options.payload_cog) if self.options.payload_cog is not None else []
        if not self._call("set the TCP", c.setTcp, tcp) or not self._call("set the payload", c.setPayload, self.payload, cog):
            raise self._command_failed("set the TCP and payload")
        self._sync_receive()
        self._reach_ok = None
        log.info("ur_robot.tool_set", tcp=[round(v, 5) for v in tcp], payload=self.payload)

    @property
    def _receive_rate(self) -> float:
        """Packages per second on the rtde_receive stream (-1 in the options: the robot's own rate)."""
        return self.options.receive_frequency if self.options.receive_frequency > 0 else 500.0

    def _sync_receive(self) -> None:
        """Wait for an rtde_receive package sent after the last command completed, so the next
        read_state() reflects it (the two interfaces are separate RTDE streams)."""
        rate = self._receive_rate
        ts0 = self._r.getTimestamp()
        deadline = time.monotonic() + self.options.stale_after
        while self._r.getTimestamp() < ts0 + 2.0 / rate and time.monotonic() < deadline:
            time.sleep(0.001)

    def move_linear(self, pose: Sequence[float], speed: float, acceleration: float) -> None:
        target = _pose(pose)
        if not 0 < speed <= self.limits.max_speed:
            raise DeviceFault(f"move refused: speed {speed} m/s is outside (0, limits.max_speed={self.limits.max_speed}]", device=DEVICE)
        if not 0 < acceleration <= self.limits.max_acceleration:
            raise DeviceFault(f"move refused: acceleration {acceleration} m/s^2 is outside "
                              f"(0, limits.max_acceleration={self.limits.max_acceleration}]", device=DEVICE)
        with self._lock:
            raw = self._ready_for_motion()
            reason = None if self._reach_cached(target, raw) else self._reach_reason_locked(target, raw)
            if reason:
                raise Unreachable(f"robot: move to {_fmt(target)} refused: {reason}")
            before = self._read_progress_locked()
            if not self._call("start the linear move", self._c.moveL, list(target), float(speed), float(acceleration), True):
                raise self._command_failed("start the linear move")
            self._target = target
            self._pending_op = (before.operation_id, time.monotonic() + self.options.start_timeout)
            self._read_progress_locked()

    def stop(self) -> None:
        """stopL through the control script within ``stop_timeout``; if another call holds the
        RTDE link, or the link is gone, wedged or slow, stop the program through the dashboard
        instead. The arm stops either way; stop() never waits on a move or a stuck call."""
        self._pending_op = None
        if self._c is None:
            return
        if not self._stop_via_rtde():
            self._dashboard_stop()

    def _stop_via_rtde(self) -> bool:
        if not self._lock.acquire(timeout=0.02):
            return False  # another call holds the link: do not queue behind it
        try:
            c = self._c
            if c is None:
                return True
            raw = self._raw()
            if not raw.program_running:
                return True  # no program, no motion of ours: the controller already stopped it
            if not self._c_connected():
                return False
            self._xc("stop the arm", c.stopL, self.options.stop_deceleration, True, budget=self.options.stop_timeout)
            log.info("ur_robot.stop", via="stopL")
            return True
        except CellError as exc:
            log.warning("ur_robot.stopl_failed", error=str(exc))
            return False
        finally:
            self._lock.release()

    def _dashboard_stop(self) -> None:
        try:
            if self._stop_dash is None:
                self._stop_dash = _Dashboard(self.host, DASHBOARD_PORT, 0.5)
            reply = self._stop_dash.ask("stop")
            log.warning("ur_robot.stop", via="dashboard", reply=reply)
        except DeviceUnavailable:
            raise DeviceUnavailable("cannot reach the robot controller to stop it; its RTDE watchdog stops the arm "
                                    "once kicks stop", device=DEVICE) from None

    def read_state(self) -> RobotState:
        raw = self._raw()
        progress = self._progress
        if self._lock.acquire(timeout=0.002):
            try:
                progress = self._read_progress_locked()
            finally:
                self._lock.release()
        moving = bool(np.linalg.norm(raw.speed[:3]) > self.options.moving_speed or np.linalg.norm(raw.speed[3:]) > 1e-3)
        if raw.program_running:
            moving = moving or progress.running
            pending = self._pending_op
            if pending is not None:
                if progress.operation_id != pending[0] or time.monotonic() > pending[1]:
                    self._pending_op = None
                else:
                    moving = True
        return RobotState(
            tcp_pose=raw.pose,
            moving=moving,
            mode=ROBOT_MODES.get(raw.robot_mode, f"mode_{raw.robot_mode}"),
            safety=SAFETY_MODES.get(raw.safety_mode, f"safety_{raw.safety_mode}"),
            protective_stop=raw.protective_stop,
            emergency_stop=raw.emergency_stop,
            timestamp=time.monotonic(),
        )

    def check_reachable(self, pose: Sequence[float]) -> str | None:
        target = _pose(pose)
        with self._lock:
            raw = self._raw()
            if raw.protective_stop or raw.emergency_stop or not raw.program_running:
                raise self._command_failed("check reachability", raw)
            reason = self._reach_reason_locked(target, raw)
            self._reach_ok = (target, raw.q) if reason is None else None
            return reason

    def _reach_cached(self, target: Pose, raw: _Raw) -> bool:
        """The supervisor checks a pose and then moves to it: the answer stands while the arm and
        the TCP have not changed, which saves three handshakes per tile."""
        ok = self._reach_ok
        self._reach_ok = None
        return ok is not None and ok[0] == target and max(abs(a - b) for a, b in zip(ok[1], raw.q, strict=True)) < 1e-6

    def _reach_reason_locked(self, target: Pose, raw: _Raw) -> str | None:
        """isPoseWithinSafetyLimits, then whether IK has a solution (get_inverse_kin raises inside
        the control script and stops it when there is none), then how far the joints must turn."""
        c = self._c
        if not self._call("check the pose against the safety limits", c.isPoseWithinSafetyLimits, list(target)):
            self._check_script("check the pose against the safety limits")
            return "outside the robot's safety limits or out of reach"
        qnear = list(raw.q)
        if not self._call("check for an inverse kinematics solution", c.getInverseKinematicsHasSolution, list(target), qnear):
            self._check_script("check for an inverse kinematics solution")
            return "no inverse kinematics solution"
        q = self._call("solve inverse kinematics", c.getInverseKinematics, list(target), qnear)
        if len(q) != 6:
            raise self._command_failed("solve inverse kinematics")
        dq = np.abs(np.asarray(q) - np.asarray(qnear))
        joint = int(np.argmax(dq))
        if dq[joint] > self.options.max_joint_change:
            return (f"joint {joint + 1} would turn {math.degrees(dq[joint]):.0f} degrees "
                    f"(> max_joint_change {math.degrees(self.options.max_joint_change):.0f}): "
                    "a linear move there passes a singularity or flips the arm")
        return None

    def recover(self) -> None:
        """After a stop: reconnect if the link dropped, power on after a released e-stop (only with
        ``power_on_after_estop``), unlock a protective stop (waiting out UR's 5 s rule), then
        restart the control script and re-apply the TCP and payload."""
        o = self.options
        deadline = time.monotonic() + o.recover_timeout
        with self._lock:
            if self._c is None:
                raise DeviceUnavailable("not connected", device=DEVICE)
            if not self._link_ok():
                self.reconnect()
            raw = self._raw()
            if raw.emergency_stop:
                raise DeviceFault("emergency stop is still engaged: release it first", device=DEVICE)
            dash = self._dashboard()
            if raw.robot_mode != MODE_RUNNING:
                if not o.power_on_after_estop:
                    raise DeviceFault(f"robot is in mode {ROBOT_MODES.get(raw.robot_mode)}: power it on and release the "
                                      "brakes at the teach pendant (or set power_on_after_estop)", device=DEVICE)
                dash.ask("close safety popup")
                self._dash_until(dash, "power on", lambda r: r.robot_mode in (MODE_IDLE, MODE_RUNNING), deadline, "power on")
                self._dash_until(dash, "brake release", lambda r: r.robot_mode == MODE_RUNNING, deadline, "release the brakes")
            if self._raw().protective_stop:
                while True:
                    reply = dash.ask("unlock protective stop")
                    if reply.startswith("Protective stop releasing"):
                        break
                    if time.monotonic() > deadline:
                        raise DeviceFault(f"protective stop not unlocked within {o.recover_timeout:g} s: {reply}", device=DEVICE)
                    time.sleep(0.2)
                self._wait(lambda r: not r.protective_stop, deadline, "the protective stop to clear")
            if not self._raw().program_running:
                if not self._xc("re-upload the control script", self._c.reuploadScript, budget=o.script_start_timeout):
                    raise self._command_failed("re-upload the control script")
                self._wait_script(time.monotonic() + o.script_start_timeout)
                self._watchdog_armed = False
                self._apply_tool_locked()
            self._target = None
            log.info("ur_robot.recovered")

    def kick_watchdog(self) -> None:
        """Arms the control script's RTDE watchdog on the first kick (and re-arms it every
        ``watchdog_rearm_every`` kicks, so a restarted script is covered again); without kicks
        for 1/``watchdog_min_frequency`` s the controller stops the program and the arm."""
        if self.options.watchdog_min_frequency <= 0:
            return
        # the interlock monitor kicks: it must never queue behind a command. A command in flight
        # writes input_int_register_0 itself, which feeds the watchdog just as a kick does; one
        # stuck on a dead link is exactly when the controller's watchdog should fire.
        if not self._lock.acquire(timeout=0.05):
            log.debug("ur_robot.kick_skipped", reason="RTDE link busy")
            return
        try:
            c = self._require()
            if not self._c_connected():
                raise DeviceUnavailable("RTDE link to the robot is down", device=DEVICE)
            if not self._raw().program_running:
                self._watchdog_armed = False
                return
            self._kicks += 1
            if not self._watchdog_armed or self._kicks % self.options.watchdog_rearm_every == 0:
                if not self._call("arm the RTDE watchdog", c.setWatchdog, self.options.watchdog_min_frequency):
                    raise self._command_failed("arm the RTDE watchdog")
                self._watchdog_armed = True
            self._call("kick the RTDE watchdog", c.kickWatchdog)
        finally:
            self._lock.release()

    # --- extras ----------------------------------------------------------------------------------
    def move_to(self, pose: Sequence[float], speed: float | None = None, acceleration: float | None = None,
                timeout: float | None = None, settle: bool = True) -> RobotState:
        """Blocking linear move: start it, wait until the arm stands still within ``timeout``
        (default ``limits.move_timeout``), then (``settle``) require the settle tolerance."""
        self.move_linear(pose, self.limits.speed if speed is None else speed,
                         self.limits.acceleration if acceleration is None else acceleration)
        deadline = time.monotonic() + (self.limits.move_timeout if timeout is None else timeout)
        still_since: float | None = None
        while True:
            state = self.read_state()
            now = time.monotonic()
            if state.protective_stop or state.emergency_stop:
                raise DeviceFault(f"move interrupted: {state.safety.replace('_', ' ')}", device=DEVICE)
            if not state.moving:
                error = self.settle_error(pose, state) if settle else None
                if error is None:
                    return state
                # rtde_receive and rtde_control are separate streams: the pose may lag the "done"
                # of the move by a package or two, so "stopped short" needs to persist a moment
                still_since = now if still_since is None else still_since
                if now - still_since > self.options.settle_grace:
                    raise DeviceFault(f"arm stopped {error} from the target", device=DEVICE)
            else:
                still_since = None
            if now > deadline:
                self.stop()
                raise DeviceTimeout(f"move to {_fmt(_pose(pose))} did not finish within its deadline; stopped", device=DEVICE)
            time.sleep(0.002)

    def move_progress(self) -> MoveProgress:
        """Async operation status of the control script (``getAsyncOperationProgressEx``)."""
        with self._lock:
            self._require()
            return self._read_progress_locked()

    def settle_error(self, target: Sequence[float] | None = None, state: RobotState | None = None) -> str | None:
        """None when the arm stands still within ``limits.settle_tolerance`` and ``settle_angle``
        of ``target`` (default: the last commanded pose), else what is off. The laser may fire
        only on None."""
        target = self._target if target is None else _pose(target)
        if target is None:
            return "no target commanded"
        state = self.read_state() if state is None else state
        if state.moving:
            return "still moving"
        dp, angle = geometry.pose_distance(state.tcp_pose, target)
        if dp > self.limits.settle_tolerance or math.degrees(angle) > self.limits.settle_angle:
            return f"{dp * 1000:.2f} mm / {math.degrees(angle):.3f} deg"
        return None

    def set_digital_output(self, n: int, on: bool) -> None:
        """Standard digital output ``n`` (0-7) through rtde_io, confirmed from the controller's
        reported output bits (a write into a dead socket reports success)."""
        if not 0 <= n <= 7:
            raise ValueError("standard digital outputs are 0-7")
        with self._lock:
            io = self._io_interface()
            try:
                ok = self._xc(f"set digital output {n}", io.setStandardDigitalOut, n, bool(on))
            except CellError:
                self._io_suspect = True
                raise
            if not ok:
                raise DeviceFault(f"digital output {n} was not set", device=DEVICE)
        deadline = time.monotonic() + self.options.output_confirm_timeout
        while self.digital_output(n) != bool(on):
            if time.monotonic() > deadline:
                self._io_suspect = True
                raise DeviceTimeout(f"digital output {n} did not read back {'on' if on else 'off'}", device=DEVICE)
            time.sleep(0.002)

    def digital_output(self, n: int) -> bool:
        return bool(self._raw().digital_out >> n & 1)

    def set_laser_output(self, on: bool) -> None:
        """The output configured as ``laser_output`` (for cells that fire the laser from the robot)."""
        if self.options.laser_output is None:
            raise DeviceFault("no laser_output is configured for this robot", device=DEVICE)
        self.set_digital_output(self.options.laser_output, on)

    def program_running(self) -> bool:
        return self._raw().program_running

    def reconnect(self) -> None:
        """After a dropped link: ur-rtde's own ``reconnect()`` for each interface that lost it (the
        control interface re-uploads its script), retried until ``reconnect_timeout``; then the TCP
        and payload. The driver also does this by itself in the background (``auto_reconnect``)."""
        o = self.options
        deadline = time.monotonic() + o.reconnect_timeout
        with self._lock:
            self._require()
            while True:
                try:
                    self._reconnect_attempt_locked()
                    break
                except (RuntimeError, DeviceUnavailable) as exc:
                    if time.monotonic() > deadline:
                        raise DeviceUnavailable(f"could not reconnect to {self.host} within {o.reconnect_timeout:g} s: {exc}",
                                                device=DEVICE) from None
                    time.sleep(0.2)
            self._after_reconnect_locked()

    def _reconnect_attempt_locked(self) -> None:
        o = self.options
        self._probe_rtde(min(1.0, o.connect_timeout))
        if self._dash is None:
            self._dash = _Dashboard(self.host, DASHBOARD_PORT, o.dashboard_timeout)
            self._dash.connect()
        if not self._r.isConnected():
            self._reconnecting = True  # readers fail fast instead of waiting for the lock
            try:
                with self._rlock:
                    self._r.reconnect()
            finally:
                self._reconnecting = False
        if not self._c_connected():
            self._xc("reconnect rtde_control", self._c.reconnect, budget=o.reconnect_timeout)
        if self._io is not None:
            self._xc("reconnect rtde_io", self._io.reconnect, budget=o.reconnect_timeout)
            self._io_suspect = False

    def _after_reconnect_locked(self) -> None:
        self._last_ts, self._last_ts_at = -1.0, time.monotonic()
        self._wait_script(time.monotonic() + self.options.script_start_timeout)
        self._watchdog_armed = False
        self._pending_op = None
        self._apply_tool_locked()
        log.info("ur_robot.reconnected", host=self.host)

    def _link_ok(self) -> bool:
        return self._c is not None and self._c_connected() and self._r.isConnected() and not self._stale()

    def _relink_start(self) -> None:
        """The link is down: reconnect in the background with back-off, as the Modbus links do,
        so calls fail fast meanwhile and work again once the controller answers."""
        if not self.options.auto_reconnect or self._c is None or self._relink_stop.is_set():
            return
        with self._relink_lock:
            t = self._relink_thread
            if t is not None and t.is_alive():
                return
            self._relink_thread = threading.Thread(target=self._relink_loop, name="ur-reconnect", daemon=True)
            self._relink_thread.start()

    def _relink_loop(self) -> None:
        o = self.options
        # ur-rtde's control interface makes one reconnect attempt of its own when its stream
        # breaks (its dashboard connect may take 2 s): ours must not overlap it
        delay = max(o.backoff_min, o.relink_grace)
        while not self._relink_stop.wait(delay):
            delay = min(max(delay, o.backoff_min) * 2, o.backoff_max)
            if not self._lock.acquire(timeout=0.1):
                continue
            try:
                if self._c is None or self._link_ok():
                    return
                self._reconnect_attempt_locked()
                self._after_reconnect_locked()
                return
            except (RuntimeError, CellError) as exc:
                log.debug("ur_robot.reconnect_attempt_failed", error=str(exc))
            finally:
                self._lock.release()

    def _relink_join(self) -> None:
        t = self._relink_thread
        if t is not None:
            t.join(10.0)
        self._relink_thread = None

    # --- internals ---------------------------------------------------------------------------------
    def _require(self) -> Any:
        if self._c is None:
            raise DeviceUnavailable("not connected", device=DEVICE)
        return self._c

    def _dashboard(self) -> _Dashboard:
        if self._dash is None:
            self._dash = _Dashboard(self.host, DASHBOARD_PORT, self.options.dashboard_timeout)
            self._dash.connect()
        return self._dash

    def _io_interface(self) -> Any:
        self._require()
        if self._io is None:
            try:
                self._io = self._mods["rtde_io"].RTDEIOInterface(self.host)
            except RuntimeError as exc:
                raise DeviceUnavailable(f"rtde_io could not connect: {exc}", device=DEVICE) from None
        elif self._io_suspect:
            self._xc("reconnect rtde_io", self._io.reconnect, budget=self.options.reconnect_timeout)
            self._io_suspect = False
        return self._io

    def _stale(self) -> bool:
        return self._r is not None and self._r.getTimestamp() == self._last_ts and \
            time.monotonic() - self._last_ts_at > self.options.stale_after

    def _raw(self) -> _Raw:
        if self._reconnecting:
            raise DeviceUnavailable("reconnecting to the robot", device=DEVICE)
        with self._rlock:
            r = self._r
            if r is None:
                raise DeviceUnavailable("not connected", device=DEVICE)
            if not r.isConnected():
                self._io_suspect = self._io is not None
                self._relink_start()
                raise DeviceUnavailable("RTDE link to the robot is down", device=DEVICE)
            ts = r.getTimestamp()
            now = time.monotonic()
            if ts != self._last_ts:
                self._last_ts, self._last_ts_at = ts, now
            elif now - self._last_ts_at > self.options.stale_after:
                self._relink_start()
                raise DeviceUnavailable(f"no RTDE data from the robot for {now - self._last_ts_at:.2f} s", device=DEVICE)
            return _Raw(
                pose=_pose(r.getActualTCPPose()),
                speed=tuple(r.getActualTCPSpeed()),
                q=tuple(r.getActualQ()),
                robot_mode=int(r.getRobotMode()),
                safety_mode=int(r.getSafetyMode()),
                safety_bits=int(r.getSafetyStatusBits()),
                runtime=int(r.getRuntimeState()),
                digital_out=int(r.getActualDigitalOutputBits()),
                timestamp=ts,
            )

    def _read_progress_locked(self) -> MoveProgress:
        c = self._c
        if c is not None:
            status = self._xs(c.getAsyncOperationProgressEx, None)
            if status is not None:
                self._progress = MoveProgress.decode(status.value())
        return self._progress

    def _ready_for_motion(self) -> _Raw:
        self._require()
        if not self._c_connected():
            raise DeviceUnavailable("RTDE link to the robot is down", device=DEVICE)
        raw = self._raw()
        if raw.emergency_stop:
            raise DeviceFault("move refused: emergency stop", device=DEVICE)
        if raw.protective_stop:
            raise DeviceFault("move refused: protective stop", device=DEVICE)
        if raw.robot_mode != MODE_RUNNING:
            raise DeviceFault(f"move refused: robot mode is {ROBOT_MODES.get(raw.robot_mode)}", device=DEVICE)
        if self.options.check_remote_each_move and self._dashboard().remote_control() is False:
            raise DeviceFault("robot is not in remote control", device=DEVICE)
        if not raw.program_running:
            raise DeviceFault("move refused: the RTDE control script is not running (stopped by the watchdog, the pendant "
                              "or a fault); recover() restarts it", device=DEVICE)
        return raw

    def _xc(self, what: str, fn: Any, *args: Any, budget: float | None = None) -> Any:
        """One rtde_control / rtde_io call on the executor, within ``budget`` (default
        ``command_timeout``). Some ur-rtde calls throw where others return False when sendCommand
        fails (a protective stop arriving mid-call, a dropped link): both become a diagnosed
        CellError; a call past its deadline becomes DeviceTimeout and starts a reconnect."""
        x = self._x
        if x is None:
            raise DeviceUnavailable(f"could not {what}: not connected", device=DEVICE)
        budget = self.options.command_timeout if budget is None else budget
        try:
            return x.call(fn, args, budget)
        except _Wedged as exc:
            raise DeviceUnavailable(f"could not {what}: {exc}", device=DEVICE) from None
        except concurrent.futures.TimeoutError:
            self._relink_start()
            raise DeviceTimeout(f"could not {what}: ur-rtde did not return within {budget:g} s; the RTDE link is "
                                "presumed lost", device=DEVICE) from None
        except RuntimeError as exc:
            log.warning("ur_robot.command_error", what=what, error=str(exc))
            raise self._command_failed(what) from None

    _call = _xc

    def _xs(self, fn: Any, default: Any) -> Any:
        """A cached-state read of rtde_control (no command), on the executor; ``default`` while
        the session is wedged or the read fails."""
        x = self._x
        if x is None:
            return default
        try:
            return x.call(fn, (), 0.5)
        except (_Wedged, concurrent.futures.TimeoutError, RuntimeError):
            return default

    def _c_connected(self) -> bool:
        return self._c is not None and bool(self._xs(self._c.isConnected, False))

    def _check_script(self, what: str) -> None:
        """A command answered False: tell a refusal from a script that is not there to answer. A
        stop that ended the script may not be in the RTDE data yet, so wait for two fresh packages
        before calling it a refusal."""
        rate = self._receive_rate
        deadline = time.monotonic() + max(0.05, 3.0 / rate)
        raw = self._raw()
        seen = {raw.timestamp}
        while True:
            if raw.protective_stop or raw.emergency_stop or not raw.program_running:
                raise self._command_failed(what, raw)
            if len(seen) > 2 or time.monotonic() > deadline:
                return
            time.sleep(0.5 / rate)
            raw = self._raw()
            seen.add(raw.timestamp)

    def _command_failed(self, what: str, raw: _Raw | None = None) -> Exception:
        try:
            raw = raw or self._raw()
        except DeviceUnavailable as exc:
            return DeviceUnavailable(f"could not {what}: {exc}", device=DEVICE)
        if raw.emergency_stop:
            why = "emergency stop"
        elif raw.protective_stop:
            why = "protective stop"
        elif not raw.program_running:
            why = "the RTDE control script is not running; recover() restarts it"
        else:
            why = "the control script did not complete the command"
        return DeviceFault(f"could not {what}: {why}", device=DEVICE)

    def _wait(self, ok: Any, deadline: float, what: str) -> _Raw:
        while True:
            raw = self._raw()
            if ok(raw):
                return raw
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"timed out waiting for {what}", device=DEVICE)
            time.sleep(0.01)

    def _wait_script(self, deadline: float) -> None:
        """Until both streams show the control script running: ur-rtde's sendCommand refuses at
        once while its own (control-stream) copy of runtime_state still says STOPPED."""
        self._wait(lambda r: r.program_running and self._xs(self._c.isProgramRunning, False), deadline,
                   "the control script to start")

    def _dash_until(self, dash: _Dashboard, command: str, ok: Any, deadline: float, what: str) -> None:
        reply = dash.ask(command)
        try:
            self._wait(ok, min(deadline, time.monotonic() + 5.0), what)
        except DeviceTimeout:
            raise DeviceFault(f"could not {what}: dashboard replied {reply!r}", device=DEVICE) from None


def _pose(values: Sequence[float]) -> Pose:
    p = tuple(float(v) for v in values)
    if len(p) != 6 or not all(math.isfinite(v) for v in p):
        raise ValueError(f"a UR pose is six finite numbers [x, y, z, rx, ry, rz], got {values!r}")
    return p  # type: ignore[return-value]


def _fmt(p: Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:.4f}" for v in p) + "]"
