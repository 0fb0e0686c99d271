"""The end effector's distance sensors through the robot's analog inputs, over RTDE.

``rtde://HOST`` for ``devices.distance_sensors``: the sensors' analog outputs wired to the UR
controller's standard analog inputs (control box) and tool analog inputs (tool flange connector),
read from an RTDE output stream of their own. ur-rtde 1.6.5's ``RTDEReceiveInterface`` offers only
``getStandardAnalogInput0/1`` (no tool analog inputs: checked against librtde.so.1.6.5's symbols),
so this driver speaks RTDE itself for the four inputs: protocol version 2, one output recipe
(``timestamp``, the inputs, ``analog_io_types``, ``tool_analog_input_types``), a reader thread that
keeps the latest package. A UR controller serves several RTDE clients; this one leaves ur-rtde's
streams to the robot driver.

``[driver.distance_sensors]``: ``channels`` (one per sensor, in ``[distance_sensors]`` order), each
the input's RTDE name, whether it is set to volts or amperes on the robot (refused when the robot
says otherwise), the signal at ``min_range`` and at ``max_range`` (linear between) and the
no-target thresholds, as for the Modbus module.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from typing import Literal

import structlog
from pydantic import BaseModel, ConfigDict, Field, model_validator

from cellctl.core.errors import DeviceFault, DeviceTimeout, DeviceUnavailable, ProtocolError
from cellctl.core.types import DistanceReading
from drivers.distance import DistanceOptions

_log = structlog.get_logger(__name__)
DEVICE = "distance_sensors"
RTDE_PORT = 30004
# RTDE commands (UR's RTDE guide)
REQUEST_PROTOCOL_VERSION, SETUP_OUTPUTS, START, PAUSE, DATA = ord("V"), ord("O"), ord("S"), ord("P"), ord("U")
TEXT_MESSAGE = ord("M")

Input = Literal["standard_analog_input0", "standard_analog_input1", "tool_analog_input0", "tool_analog_input1"]
# bit of each input in analog_io_types / tool_analog_input_types (1 = voltage, 0 = current)
_DOMAIN_BIT = {"standard_analog_input0": ("analog_io_types", 0), "standard_analog_input1": ("analog_io_types", 1),
               "tool_analog_input0": ("tool_analog_input_types", 0), "tool_analog_input1": ("tool_analog_input_types", 1)}
_FORMAT = {"DOUBLE": "d", "UINT32": "I", "INT32": "i", "UINT64": "Q", "UINT8": "B", "BOOL": "?"}


class RTDEChannel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    input: Input
    domain: Literal["voltage", "current"] = "voltage"
    signal_at_min: float = 0.5  # volts (or amperes) at the sensors' min_range
    signal_at_max: float = 9.5
    no_target_below: float = 0.25
    no_target_above: float = 9.75

    @model_validator(mode="after")
    def _ordered(self) -> "RTDEChannel":
        lo, hi = sorted((self.signal_at_min, self.signal_at_max))
        if self.signal_at_min == self.signal_at_max:
            raise ValueError("signal_at_min and signal_at_max must differ")
        if not (self.no_target_below <= lo and hi <= self.no_target_above):
            raise ValueError("no_target_below .. no_target_above must contain signal_at_min .. signal_at_max")
        return self

    def distance(self, signal: float, min_range: float, max_range: float) -> float | None:
        if not (self.no_target_below <= signal <= self.no_target_above):
            return None
        f = (signal - self.signal_at_min) / (self.signal_at_max - self.signal_at_min)
        return min_range + f * (max_range - min_range)

    def signal(self, distance: float | None, min_range: float, max_range: float) -> float:
        """The input's value for ``distance`` (None: no target): what an emulator serves."""
        if distance is None:
            return max(self.no_target_below - 0.2 * abs(self.no_target_below) - 1e-3, 0.0)
        f = (distance - min_range) / (max_range - min_range)
        return self.signal_at_min + f * (self.signal_at_max - self.signal_at_min)


def _default_channels() -> tuple[RTDEChannel, ...]:
    return (RTDEChannel(input="tool_analog_input0"), RTDEChannel(input="tool_analog_input1"),
            RTDEChannel(input="standard_analog_input0"))


class RTDEDistanceOptions(DistanceOptions):
    channels: tuple[RTDEChannel, ...] = Field(default_factory=_default_channels)
    frequency: float = Field(125.0, gt=0, le=500)  # packages per second asked of the controller
    connect_timeout: float = Field(2.0, gt=0, le=30)
    port: int = Field(RTDE_PORT, ge=1, le=65535)

    @model_validator(mode="after")
    def _distinct(self) -> "RTDEDistanceOptions":
        names = [c.input for c in self.channels]
        if len(set(names)) != len(names):
            raise ValueError("channels: two sensors on the same analog input")
        return self


def _frame(command: int, body: bytes = b"") -> bytes:
    return struct.pack(">HB", len(body) + 3, command) + body


class RTDEDistanceSensors:
    """DistanceSensors on the robot's analog inputs; ``read()`` waits for a package newer than the call."""

    Options = RTDEDistanceOptions

    def __init__(self, url, options: RTDEDistanceOptions | None, ctx) -> None:
        self.options = options or RTDEDistanceOptions()
        self.options.check_channels(len(self.options.channels))
        self.host = url.host or "127.0.0.1"
        self.port = url.port or self.options.port
        setup = self.options.setup
        self.min_range, self.max_range = setup.min_range, setup.max_range
        self.read_timeout = setup.read_timeout
        self._names = ["timestamp", *(c.input for c in self.options.channels), "analog_io_types",
                       "tool_analog_input_types"]
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._latest: tuple[float, dict[str, float]] | None = None  # (monotonic arrival, values)
        self._error: str | None = None
        self._lock = threading.Lock()

    # --- Device ----------------------------------------------------------------------------------
    def connect(self) -> None:
        with self._lock:
            if self._sock is not None:
                return
            o = self.options
            try:
                sock = socket.create_connection((self.host, self.port), timeout=o.connect_timeout)
            except OSError as exc:
                raise DeviceUnavailable(f"no RTDE server at {self.host}:{self.port}: {exc}", device=DEVICE) from None
            try:
                sock.settimeout(o.connect_timeout)
                self._buf = bytearray()
                sock.sendall(_frame(REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)))
                cmd, body = self._recv(sock, REQUEST_PROTOCOL_VERSION)
                if not body or body[0] != 1:
                    raise ProtocolError(f"RTDE server at {self.host} refused protocol version 2", device=DEVICE)
                sock.sendall(_frame(SETUP_OUTPUTS, struct.pack(">d", o.frequency) + ",".join(self._names).encode()))
                cmd, body = self._recv(sock, SETUP_OUTPUTS)
                types = body[1:].decode(errors="replace").split(",")
                bad = [n for n, t in zip(self._names, types) if t not in _FORMAT]
                if not body or body[0] == 0 or bad or len(types) != len(self._names):
                    raise ProtocolError(f"RTDE server at {self.host} refused the recipe ({', '.join(bad) or body!r})",
                                        device=DEVICE)
                self._recipe = body[0]
                self._struct = struct.Struct(">" + "".join(_FORMAT[t] for t in types))
                sock.sendall(_frame(START))
                cmd, body = self._recv(sock, START)
                if not body or body[0] != 1:
                    raise ProtocolError(f"RTDE server at {self.host} did not start the stream", device=DEVICE)
                sock.settimeout(0.2)
            except (OSError, ProtocolError, DeviceTimeout) as exc:
                sock.close()
                if isinstance(exc, (ProtocolError, DeviceTimeout)):
                    raise
                raise DeviceUnavailable(f"RTDE link to {self.host}:{self.port} failed: {exc}", device=DEVICE) from None
            self._sock = sock
            self._stop.clear()
            self._error = None
            self._latest = None
            self._thread = threading.Thread(target=self._reader, name="rtde-distance", daemon=True)
            self._thread.start()
        self._wait_package(time.monotonic(), self.options.connect_timeout)
        self._check_domains()

    def close(self) -> None:
        with self._lock:
            sock, thread = self._sock, self._thread
            self._sock = self._thread = None
            self._stop.set()
        if sock is not None:
            try:
                sock.sendall(_frame(PAUSE))
            except OSError:
                pass
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
        if thread is not None:
            thread.join(2.0)

    def read(self) -> DistanceReading:
        since = time.monotonic()
        values = self._wait_package(since, self.read_timeout)
        out = []
        for c in self.options.channels:
            out.append(c.distance(float(values[c.input]), self.min_range, self.max_range))
        return DistanceReading(tuple(out), time.monotonic())

    # --- the stream ------------------------------------------------------------------------------
    def _recv(self, sock: socket.socket, want: int) -> tuple[int, bytes]:
        """The next frame of command ``want`` (text messages and stray data packages skipped)."""
        deadline = time.monotonic() + self.options.connect_timeout
        while time.monotonic() < deadline:
            frame = self._next_frame(sock)
            if frame is None:
                continue
            cmd, body = frame
            if cmd == want:
                return cmd, body
        raise DeviceTimeout(f"RTDE server at {self.host} sent no reply {chr(want)!r}", device=DEVICE)

    def _next_frame(self, sock: socket.socket) -> tuple[int, bytes] | None:
        buf = self._buf
        while len(buf) < 3 or len(buf) < struct.unpack(">H", bytes(buf[:2]))[0]:
            try:
                chunk = sock.recv(4096)
            except TimeoutError:
                return None
            if not chunk:
                raise OSError("connection closed by the controller")
            buf.extend(chunk)
        size, cmd = struct.unpack(">HB", bytes(buf[:3]))
        if size < 3:
            raise ProtocolError(f"RTDE frame of size {size}", device=DEVICE)
        body = bytes(buf[3:size])
        del buf[:size]
        return cmd, body

    def _reader(self) -> None:
        sock = self._sock
        try:
            while not self._stop.is_set() and sock is not None:
                frame = self._next_frame(sock)
                if frame is None:
                    continue
                cmd, body = frame
                if cmd != DATA or not body or body[0] != self._recipe:
                    continue
                vals = self._struct.unpack(body[1:1 + self._struct.size])
                with self._cond:
                    self._latest = (time.monotonic(), dict(zip(self._names, vals)))
                    self._cond.notify_all()
        except (OSError, ProtocolError, struct.error) as exc:
            if not self._stop.is_set():
                _log.warning("rtde distance stream lost", host=self.host, error=str(exc))
                with self._cond:
                    self._error = str(exc)
                    self._cond.notify_all()

    def _wait_package(self, since: float, timeout: float) -> dict[str, float]:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if self._sock is None:
                    raise DeviceUnavailable("not connected (connect() first)", device=DEVICE)
                if self._error is not None:
                    raise DeviceUnavailable(f"RTDE stream from {self.host} lost: {self._error}", device=DEVICE)
                if self._latest is not None and self._latest[0] >= since:
                    return self._latest[1]
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DeviceTimeout(f"no RTDE package from {self.host} within {timeout:g} s", device=DEVICE)
                self._cond.wait(left)

    def _check_domains(self) -> None:
        values = self._wait_package(0.0, self.read_timeout)
        for c in self.options.channels:
            field, bit = _DOMAIN_BIT[c.input]
            voltage = bool((int(values[field]) >> bit) & 1)
            if voltage != (c.domain == "voltage"):
                robot = "voltage" if voltage else "current"
                raise DeviceFault(f"{c.input} is set to {robot} on the robot, driver.distance_sensors says {c.domain}",
                                  device=DEVICE)
