"""The laser source on a serial line: a line-based ASCII command set of the kind fibre lasers use.

``serial:///dev/ttyUSB0?baud=57600``. The command strings, the reply patterns, the terminators,
the line settings and the status-word bits are the ``[driver.laser_source]`` table
(``SerialLaserSource.Options``); the defaults are in the style of IPG's YLR sources (EMON, EMOFF,
SDC, STA, ABN, ABF, ROP), so another source maps onto the driver by config alone.

One command is on the line at a time: each sends one line and reads one reply line within
``timeout``. A reply that matches neither the command's pattern nor the error pattern is a
ProtocolError quoting it; the error pattern is a DeviceFault quoting it.

Safe state: on every (re)open the first command out is emission off, and after any failed
exchange the next one is too; a garbled reply, where the source is evidently listening, is
followed at once by emission off. A failed exchange never leaves a stale reading behind.

Recipes: ``write_recipe`` sets the power, the pulse repetition frequency and the pulse duration,
then reads all three back with their own read commands; a value that differs (or an echo that
differs from what was sent) is a RecipeMismatch, and emission on is refused until a recipe reads
back right.
"""

from __future__ import annotations

import re
import string
import termios
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Literal

import structlog
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from cellctl.core.errors import (
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    DeviceUnavailable,
    ProtocolError,
    RecipeMismatch,
)
from cellctl.core.types import LaserRecipe, RecipeReadback, SourceState, check_readback
from drivers.link import Reconnect
from drivers.registry import require

_log = structlog.get_logger(__name__)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SerialCommand(_Model):
    """One exchange: the line sent, the pattern its reply must match, an example reply."""

    send: str  # without the terminator; "{value}" (with an optional format, "{value:.1f}") is the argument
    reply: str  # regular expression the whole reply line must match; a group named "value" is the answer
    example: str  # a reply with "{value}" for the answer: the simulator sends it, the config check matches it

    @model_validator(mode="after")
    def _consistent(self) -> "SerialCommand":
        try:
            pattern = re.compile(self.reply)
        except re.error as exc:
            raise ValueError(f"reply {self.reply!r} is not a regular expression: {exc}") from None
        fields = {f for _, f, _, _ in string.Formatter().parse(self.send) if f is not None}
        if fields - {"value"}:
            raise ValueError(f"send {self.send!r}: the only placeholder is {{value}}")
        sample = self.example.format(value=1)
        if not pattern.fullmatch(sample):
            raise ValueError(f"reply pattern {self.reply!r} does not match its own example {sample!r}")
        return self

    @property
    def takes_value(self) -> bool:
        return "{value" in self.send

    def line(self, value: float | None = None) -> str:
        return self.send.format(value=value) if self.takes_value else self.send


def _cmd(send: str, reply: str, example: str | None = None) -> SerialCommand:
    return SerialCommand(send=send, reply=reply, example=example if example is not None else send)


_NUMBER = r"(?P<value>[0-9]+(?:\.[0-9]+)?)"
SETTERS = ("set_power", "set_prf", "set_pulse_duration")  # the commands that take a {value}
ANSWERS = ("status", "read_setpoint", "output_power", "read_prf", "read_pulse_duration")  # replies carrying one


class SerialCommandSet(_Model):
    emission_on: SerialCommand = _cmd("EMON", "EMON")
    emission_off: SerialCommand = _cmd("EMOFF", "EMOFF")
    set_power: SerialCommand = _cmd("SDC {value:.1f}", rf"SDC: ?{_NUMBER}", "SDC: {value}")  # set-point, % of nominal
    read_setpoint: SerialCommand = _cmd("RCS", rf"RCS: ?{_NUMBER}", "RCS: {value}")
    status: SerialCommand = _cmd("STA", r"STA: ?(?P<value>[0-9]+)", "STA: {value}")  # status word, decimal
    aiming_on: SerialCommand = _cmd("ABN", "ABN")
    aiming_off: SerialCommand = _cmd("ABF", "ABF")
    output_power: SerialCommand = _cmd("ROP", r"ROP: ?(?P<value>[0-9]+(?:\.[0-9]+)?|Off|Low)", "ROP: {value}")  # watts
    # the recipe's pulse settings, in prf_unit and pulse_duration_unit
    set_prf: SerialCommand = _cmd("SPRR {value:.3f}", rf"SPRR: ?{_NUMBER}", "SPRR: {value}")
    read_prf: SerialCommand = _cmd("RPRR", rf"RPRR: ?{_NUMBER}", "RPRR: {value}")
    set_pulse_duration: SerialCommand = _cmd("SPW {value:.1f}", rf"SPW: ?{_NUMBER}", "SPW: {value}")
    read_pulse_duration: SerialCommand = _cmd("RPW", rf"RPW: ?{_NUMBER}", "RPW: {value}")

    @model_validator(mode="after")
    def _arguments(self) -> "SerialCommandSet":
        for name, cmd in self:
            if cmd.takes_value != (name in SETTERS):
                raise ValueError(f"commands.{name}: only {', '.join(SETTERS)} take a {{value}}")
            if name in ANSWERS and "value" not in re.compile(cmd.reply).groupindex:
                raise ValueError(f"commands.{name}: the reply pattern needs a group named value, (?P<value>...)")
        return self


DEFAULT_FAULT_BITS: dict[int, str] = {
    1: "overheat",
    3: "high back reflection",
    9: "external shutdown",
    19: "power supply failure",
    29: "ground leakage",
}


class SerialLaserOptions(_Model):
    baud: int = Field(57600, gt=0)  # used when the URL has no ?baud=
    bytesize: Literal[7, 8] = 8
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    terminator: str = Field("\r", min_length=1)  # appended to every command line
    reply_terminator: str = Field("\r", min_length=1)  # ends every reply line
    encoding: str = "ascii"
    timeout: float = Field(0.25, gt=0, le=10)  # seconds for one reply
    connect_timeout: float = Field(1.0, gt=0, le=30)  # seconds for the first reply after opening the port
    backoff_min: float = Field(0.2, gt=0)  # seconds before the first reopen after the port failed
    backoff_max: float = Field(5.0, gt=0)
    max_reply: int = Field(256, ge=8)  # bytes; a longer reply line is garbage
    error_reply: str = r"(?:ERR|BCMD)(?::? ?(?P<value>.*))?"  # a reply that reports a refused command
    error_example: str = "ERR: {value}"
    power_full_scale: float = Field(100.0, gt=0)  # set-point value for full nominal power (100 = percent)
    power_tolerance: float = Field(0.01, ge=0)  # the echoed set-point may differ by this fraction of full scale
    prf_unit: float = Field(1000.0, gt=0)  # Hz per unit of set_prf / read_prf (1000 = kHz)
    pulse_duration_unit: float = Field(1e-9, gt=0)  # seconds per unit of set_pulse_duration / read_pulse_duration (ns)
    recipe_tolerance: float = Field(0.005, ge=0, le=0.1)  # a read-back prf or pulse duration may differ by this fraction
    off_words: tuple[str, ...] = ("Off", "Low")  # output power replies that mean no emission (0 W)
    emission_bit: int = Field(2, ge=0, le=63)  # status-word bit: emission on
    aiming_bit: int = Field(8, ge=0, le=63)  # status-word bit: aiming beam on
    fault_bits: dict[int, str] = Field(default_factory=lambda: dict(DEFAULT_FAULT_BITS))  # bit -> what it means
    commands: SerialCommandSet = SerialCommandSet()

    @field_validator("encoding")
    @classmethod
    def _codec(cls, v: str) -> str:
        try:
            "EMON".encode(v)
        except LookupError:
            raise ValueError(f"unknown text encoding {v!r}") from None
        return v

    @model_validator(mode="after")
    def _consistent(self) -> "SerialLaserOptions":
        try:
            pattern = re.compile(self.error_reply)
        except re.error as exc:
            raise ValueError(f"error_reply {self.error_reply!r} is not a regular expression: {exc}") from None
        if not pattern.fullmatch(self.error_example.format(value="refused")):
            raise ValueError("error_reply does not match its own error_example")
        if self.backoff_min > self.backoff_max:
            raise ValueError("backoff_min must not exceed backoff_max")
        used = {self.emission_bit: "emission_bit", self.aiming_bit: "aiming_bit"}
        if len(used) < 2 or set(used) & set(self.fault_bits):
            raise ValueError("emission_bit, aiming_bit and fault_bits must be distinct bits")
        return self


class SerialLaserSource:
    """The laser source as cellctl's LaserSource; every method may be called from any thread."""

    Options = SerialLaserOptions

    def __init__(self, url, options: SerialLaserOptions | None, ctx) -> None:
        self.options = o = options or SerialLaserOptions()
        if not url.target:
            raise DeviceUnavailable(f"{url.raw}: a serial URL needs a device path, e.g. serial:///dev/ttyUSB0", device="laser_source")
        self.path = str(ctx.resolve(url.target))
        self.baud = url.param("baud", o.baud, int)
        self._patterns = {name: re.compile(cmd.reply) for name, cmd in o.commands}
        self._error = re.compile(o.error_reply)
        self._term = o.terminator.encode(o.encoding)
        self._reply_term = o.reply_terminator.encode(o.encoding)
        self._lock = threading.Lock()
        self._serial: Any = None
        self._port: Any = None
        self._open_once = False
        self._safe_pending = True  # emission off goes out before anything else at the next contact
        self._reconnect = Reconnect(o.backoff_min, o.backoff_max)
        self._bad: dict[str, str] = {}  # why the last recipe (or power) write read back wrong

    # --- Device ------------------------------------------------------------------------------------
    def connect(self) -> None:
        self._serial = require("serial")
        with self._locked("connect"):
            self._reconnect.try_now()
            self._open()
            try:
                self._exchange("emission_off", None, self.options.connect_timeout)
                self._safe_pending = False
                self._exchange("status", None, self.options.connect_timeout)
            except DeviceError as exc:
                self._drop(str(exc))
                raise DeviceUnavailable(f"no usable answer from the laser source on {self.path}: {exc}", device="laser_source") from None
            self._open_once = True

    def close(self) -> None:
        try:
            with self._locked("close"):
                if self._open_once:
                    self._reconnect.try_now()  # the last chance to leave the source safe: no back-off
                    try:
                        self._open()
                        self._exchange("emission_off", None, self.options.timeout)
                    except DeviceError as exc:
                        _log.warning("laser source emission off on close failed", error=str(exc))
                self._drop(None)
                self._open_once = False
        except DeviceTimeout:
            _log.warning("laser source busy at close", note="closing the port anyway")
            port, self._port = self._port, None
            if port is not None:
                port.close()

    # --- LaserSource -------------------------------------------------------------------------------
    def set_power(self, fraction: float) -> None:
        if not 0.0 <= fraction <= 1.0:
            raise DeviceFault(f"power set-point {fraction} outside 0..1", device="laser_source")
        with self._locked("set power"):
            self._set("set_power", "power", fraction, fraction * self.options.power_full_scale)
            self._bad.pop("power", None)

    def write_recipe(self, recipe: LaserRecipe) -> RecipeReadback:
        o = self.options
        if not 0.0 <= recipe.power <= 1.0:
            raise DeviceFault(f"recipe {recipe.id}: power {recipe.power} outside 0..1", device="laser_source")
        with self._locked("write recipe"):
            self._bad["recipe"] = f"recipe {recipe.id} was not confirmed by the source"
            self._set("set_power", "power", recipe.power, recipe.power * o.power_full_scale)
            self._set("set_prf", "prf", recipe.prf, recipe.prf / o.prf_unit)
            self._set("set_pulse_duration", "pulse_duration", recipe.pulse_duration,
                      recipe.pulse_duration / o.pulse_duration_unit)
            held = {
                "power": self._number("read_setpoint", self._transact("read_setpoint"), float) / o.power_full_scale,
                "prf": self._number("read_prf", self._transact("read_prf"), float) * o.prf_unit,
                "pulse_duration": self._number("read_pulse_duration", self._transact("read_pulse_duration"), float)
                * o.pulse_duration_unit,
            }
            try:
                rb = check_readback(recipe, held, device="laser_source", rel_tol=o.recipe_tolerance,
                                    abs_tol={"power": o.power_tolerance})
            except RecipeMismatch as exc:
                self._bad = {"recipe": str(exc)}
                raise
            self._bad = {}
            return rb

    def _set(self, command: str, field: str, value: float, sent: float) -> None:
        """One set command whose reply echoes the value it took; an echo that differs is a mismatch."""
        o = self.options
        m = self._transact(command, sent)
        echoed = float(m.group("value")) if "value" in m.groupdict() and m.group("value") is not None else sent
        tol = o.power_tolerance * o.power_full_scale if field == "power" else o.recipe_tolerance * abs(sent)
        if abs(echoed - sent) > tol + 1e-9:
            why = f"{field} set to {sent:g} was answered as {echoed:g} (command {command})"
            self._bad[field] = why
            raise RecipeMismatch(why, device="laser_source", field=field, written=sent, read_back=echoed)

    def emission_on(self) -> None:
        with self._locked("emission on"):
            if self._bad:
                raise RecipeMismatch(f"cannot switch emission on: {next(iter(self._bad.values()))}", device="laser_source")
            self._transact("emission_on")

    def emission_off(self) -> None:
        self._command("emission_off")

    def aiming_beam(self, on: bool) -> None:
        self._command("aiming_on" if on else "aiming_off")

    def read_state(self) -> SourceState:
        o = self.options
        with self._locked("read state"):
            word = self._number("status", self._transact("status"), int)
            setpoint = self._number("read_setpoint", self._transact("read_setpoint"), float)
            rop = self._transact("output_power")
        watts = 0.0 if rop.group("value") in o.off_words else self._number("output_power", rop, float)
        faults = [name for bit, name in sorted(o.fault_bits.items()) if (word >> bit) & 1]
        return SourceState(
            emission=bool((word >> o.emission_bit) & 1),
            power_setpoint=setpoint / o.power_full_scale,
            output_power=watts,
            aiming_beam=bool((word >> o.aiming_bit) & 1),
            fault=", ".join(faults) if faults else None,
            timestamp=time.monotonic(),
        )

    # --- the line ----------------------------------------------------------------------------------
    @contextmanager
    def _locked(self, what: str) -> Iterator[None]:
        budget = self.options.connect_timeout + 6 * self.options.timeout + 1.0
        if not self._lock.acquire(timeout=budget):
            raise DeviceTimeout(f"{what}: the serial line stayed busy for {budget:.1f} s", device="laser_source")
        try:
            yield
        finally:
            self._lock.release()

    def _command(self, name: str, value: float | None = None) -> re.Match[str]:
        with self._locked(name.replace("_", " ")):
            return self._transact(name, value)

    def _transact(self, name: str, value: float | None = None) -> re.Match[str]:
        """One command with the safe-state rule applied; the lock is held."""
        if not self._open_once:
            raise DeviceUnavailable(f"{name.replace('_', ' ')}: not connected (connect() first)", device="laser_source")
        self._open()
        if self._safe_pending and name != "emission_off":
            self._exchange("emission_off", None, self.options.timeout)
            self._safe_pending = False
        m = self._exchange(name, value, self.options.timeout)
        if name == "emission_off":
            self._safe_pending = False
        return m

    def _open(self) -> None:
        if self._port is not None:
            return
        wait = self._reconnect.wait_left()
        if wait > 0:
            raise DeviceUnavailable(f"no link to {self.path} ({self._reconnect.why_down}); next attempt in {wait:.2f} s",
                                    device="laser_source")
        s, o = self._serial, self.options
        try:
            self._port = s.Serial(
                self.path,
                baudrate=self.baud,
                bytesize=o.bytesize,
                parity=o.parity,
                stopbits=o.stopbits,
                timeout=o.timeout,
                write_timeout=o.timeout,
                exclusive=True,
            )
        except (s.SerialException, OSError, ValueError, termios.error) as exc:
            self._drop(str(exc))
            raise DeviceUnavailable(f"cannot open the serial line: {exc}", device="laser_source") from None
        self._safe_pending = True
        if self._reconnect.succeeded():
            _log.info("serial link up", device="laser_source", path=self.path)

    def _drop(self, why: str | None) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:
                pass
        if why is not None and self._reconnect.failed(why):
            _log.warning("serial link down", device="laser_source", path=self.path, why=why)

    def _exchange(self, name: str, value: float | None, timeout: float) -> re.Match[str]:
        """Send one command and parse its reply; on failure apply the safe-state rule and raise."""
        o, s = self.options, self._serial
        cmd: SerialCommand = getattr(o.commands, name)
        line = cmd.line(value)
        try:
            self._port.reset_input_buffer()  # a late reply to an earlier command is not this one's answer
            self._port.write(line.encode(o.encoding) + self._term)
            raw = self._read_line(line, timeout)
        except s.SerialTimeoutException:
            self._safe_pending = True
            raise DeviceTimeout(f"could not send {line!r} within {timeout * 1000:.0f} ms", device="laser_source") from None
        except (s.SerialException, OSError, termios.error) as exc:
            self._drop(f"{exc}")
            self._safe_pending = True
            raise DeviceUnavailable(f"serial link to {self.path} failed during {line!r}: {exc}", device="laser_source") from None
        except DeviceTimeout:
            self._safe_pending = True
            raise
        reply = raw.decode(o.encoding, errors="backslashreplace").strip()
        m = self._patterns[name].fullmatch(reply)
        if m is not None:
            return m
        err = self._error.fullmatch(reply)
        if err is not None:
            self._safe_pending = True
            raise DeviceFault(f"the source refused {line!r}: {reply!r}", device="laser_source")
        self._safe_pending = True
        self._after_garbled(name)
        raise ProtocolError(f"unexpected reply to {line!r}: {raw!r}", device="laser_source")

    def _after_garbled(self, name: str) -> None:
        """The source is listening but its answer made no sense: switch emission off now."""
        if name == "emission_off" or self._port is None:
            return
        try:
            self._exchange("emission_off", None, self.options.timeout)
            self._safe_pending = False
        except DeviceError as exc:
            _log.warning("laser source emission off after garbled reply failed", error=str(exc))

    def _read_line(self, line: str, timeout: float) -> bytes:
        deadline = time.monotonic() + timeout
        buf = bytearray()
        while True:
            end = buf.find(self._reply_term)
            if end >= 0:
                return bytes(buf[:end])
            if len(buf) > self.options.max_reply:
                return bytes(buf)  # no terminator in sight: let the parser quote it
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                got = f" (got {bytes(buf)!r} so far)" if buf else ""
                raise DeviceTimeout(f"no reply to {line!r} within {timeout * 1000:.0f} ms{got}", device="laser_source")
            self._port.timeout = remaining
            buf += self._port.read(max(1, self._port.in_waiting))

    @staticmethod
    def _number(name: str, m: re.Match[str], cast: type) -> Any:
        text = m.groupdict().get("value")
        try:
            return cast(text)
        except (TypeError, ValueError):
            raise ProtocolError(f"reply to {name} carries no number: {m.group(0)!r}", device="laser_source") from None
