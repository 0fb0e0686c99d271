"""A serial laser-source simulator on a pseudo-terminal, for the real serial driver.

It opens a pty with ``os.openpty()`` and puts a symlink to its terminal at the device path of the
config's ``devices.laser_source`` URL (``serial:///tmp/cellctl-sim/laser``), so the driver opens it
by path as it would ``/dev/ttyUSB0``. It speaks the command set of ``[driver.laser_source]``: it
recognises each command's ``send`` line and answers with the command's ``example`` reply, so the
driver and the simulator agree by construction, for the default set and any other.

The behaviour is ``fakes.models.source.LaserSourceModel``, the model the in-process
``fakes.laser.FakeLaserSource`` uses: emission shows in the status word and the output power only
while the hardwired laser enable of the simulated cell is on (``SimWorld.laser_enable``);
``source_fault`` sets a fault bit and latches emission off (emission on is refused while it lasts).
The line's own faults are this module's: ``source_no_reply`` ignores every line, ``source_garbled``
carries out commands but garbles the replies, ``source_unplugged`` closes the pty and removes the
link until the fault ends. ``recipe_mismatch`` (the model's) makes the source take, echo and read
back a power set-point and a pulse repetition frequency 10 % below those sent.
"""

from __future__ import annotations

import os
import re
import select
import threading
import tty
from collections.abc import Callable
from pathlib import Path

from pydantic import ValidationError

from cellctl.core.errors import CellError, ConfigError
from cellctl.runtime import log
from drivers.registry import parse_url
from drivers.serial_laser import SerialCommand, SerialLaserOptions
from fakes import standalone
from fakes.models.source import NOMINAL_POWER, SOURCE_FAULTS, LaserSourceModel
from fakes.world import Faults, SimWorld

_log = log.get(__name__)

SERIAL_FAULTS: tuple[str, ...] = tuple(SOURCE_FAULTS)
DEFAULT_LINK = "/tmp/cellctl-sim/laser"


def _matcher(cmd: SerialCommand) -> re.Pattern[str]:
    """A pattern for the line the driver sends: the template, with {value...} as a number."""
    if not cmd.takes_value:
        return re.compile(re.escape(cmd.send))
    head, _, rest = cmd.send.partition("{value")
    _, _, tail = rest.partition("}")
    return re.compile(re.escape(head) + r"(?P<value>[-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)" + re.escape(tail))


class SerialLaserSimulator:
    """A fibre-laser source behind a pty; ``start()`` opens it, ``stop()`` releases everything."""

    def __init__(self, config, world: SimWorld, *, link: str | None = None) -> None:
        self.world = world
        url = parse_url(config.devices.laser_source)
        if url.scheme == "serial":
            try:
                self.options = SerialLaserOptions.model_validate(config.driver.get("laser_source", {}))
            except ValidationError as exc:
                raise ConfigError(f"sim laser: driver.laser_source: {exc.errors()[0]['msg']}") from None
            path = url.target
        else:
            self.options = SerialLaserOptions()
            path = DEFAULT_LINK
        self.path = Path(link or path)
        self._url = str(config.devices.laser_source) if url.scheme == "serial" else f"serial://{DEFAULT_LINK}"
        self.faults = Faults(world.clock, "laser_source", SERIAL_FAULTS)
        self.source = LaserSourceModel(self.faults, world.laser_enable, NOMINAL_POWER)
        self._matchers = {name: _matcher(cmd) for name, cmd in self.options.commands}
        self.received: list[str] = []  # every line the driver sent, for tests
        self._master: int | None = None
        self._slave: int | None = None
        self._wake: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        fault_bits = sorted(self.options.fault_bits)
        self.fault_bit = 3 if 3 in fault_bits else fault_bits[0] if fault_bits else None

    # --- what tests and tools use --------------------------------------------------------------------
    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def emitting(self) -> bool:
        """Ground truth: is the source emitting right now."""
        return self.source.emitting()

    @property
    def emission_requested(self) -> bool:
        return self.source.emission_requested

    def urls(self) -> dict[str, str]:
        """The driver URL of the pty's link: the config's, with this path."""
        from fakes.placement import with_path

        return {"laser_source": with_path(self._url, self.path)}

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        self._wake = os.pipe()
        try:
            self._open_pty()
        except BaseException:
            self._close_fds()
            raise
        self._stopping.clear()
        self._thread = threading.Thread(target=self._serve, name="sim-serial-laser", daemon=True)
        self._thread.start()
        _log.info("serial laser simulator ready", link=str(self.path))

    def stop(self) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stopping.set()
            if self._wake is not None:
                os.write(self._wake[1], b"x")
            thread.join(5.0)
        self._close_pty()
        self._close_fds()

    def _open_pty(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_symlink():
            self.path.unlink()
        elif self.path.exists():
            raise CellError(f"sim laser: {self.path} exists and is not a link; refusing to replace it")
        master, slave = os.openpty()
        try:
            tty.setraw(slave)  # no echo, no line editing: the driver's own settings apply once it opens the port
            os.set_blocking(master, False)
            os.symlink(os.ttyname(slave), self.path)
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        self._master, self._slave = master, slave

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        if self.path.is_symlink():
            self.path.unlink()

    def _close_fds(self) -> None:
        if self._wake is not None:
            for fd in self._wake:
                os.close(fd)
            self._wake = None

    # --- the line ------------------------------------------------------------------------------------
    def _serve(self) -> None:
        term = self.options.terminator.encode(self.options.encoding)
        buf = bytearray()
        assert self._wake is not None
        while not self._stopping.is_set():
            unplugged = self.faults.active("source_unplugged")
            if unplugged and self._master is not None:
                _log.info("laser simulator unplugged")
                self._close_pty()
                buf.clear()
            elif not unplugged and self._master is None:
                try:
                    self._open_pty()
                    _log.info("laser simulator plugged in")
                except (OSError, CellError) as exc:
                    _log.warning("laser simulator pty restore failed", error=str(exc))
            fds = [self._wake[0]] + ([self._master] if self._master is not None else [])
            ready, _, _ = select.select(fds, [], [], 0.01)
            if self._master is None or self._master not in ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                continue
            buf += data
            while (end := buf.find(term)) >= 0:
                line = bytes(buf[:end]).decode(self.options.encoding, errors="replace").strip()
                del buf[: end + len(term)]
                if line:
                    self._answer(line)

    def _answer(self, line: str) -> None:
        self.received.append(line)
        if self.faults.active("source_no_reply"):
            return
        reply = self.handle(line)
        data = reply.encode(self.options.encoding, errors="replace")
        if self.faults.active("source_garbled"):
            data = _garble(data, self.options.reply_terminator.encode(self.options.encoding))
        try:
            if self._master is not None:
                os.write(self._master, data + self.options.reply_terminator.encode(self.options.encoding))
        except OSError as exc:
            _log.warning("laser simulator reply failed", error=str(exc))

    def handle(self, line: str) -> str:
        """The reply to one command line: the command set as a table of handlers."""
        o = self.options
        found = next(((n, m) for n, p in self._matchers.items() if (m := p.fullmatch(line))), None)
        if found is None:
            return o.error_example.format(value=f"unknown command {line}")
        name, m = found
        return self._handlers[name](self, m)

    # --- the command set: command name -> reply, from the model ----------------------------------
    def _emission_on(self, m: re.Match[str]) -> str:
        refused = self.source.emission_on()
        if refused:
            return self.options.error_example.format(value="emission not possible, fault present")
        return self.options.commands.emission_on.example.format(value="")

    def _emission_off(self, m: re.Match[str]) -> str:
        self.source.emission_off()
        return self.options.commands.emission_off.example.format(value="")

    def _set_power(self, m: re.Match[str]) -> str:
        o = self.options
        value = float(m.group("value"))
        if not 0.0 <= value <= o.power_full_scale:
            return o.error_example.format(value=f"set-point {value} out of range")
        self.source.set_power(value / o.power_full_scale)
        # the source echoes what it took (a recipe_mismatch fault: less than was sent)
        return o.commands.set_power.example.format(value=f"{self.source.setpoint * o.power_full_scale:.1f}")

    def _set_prf(self, m: re.Match[str]) -> str:
        o = self.options
        refused = self.source.set_pulse("prf", float(m.group("value")) * o.prf_unit)
        if refused:
            return o.error_example.format(value=refused)
        return o.commands.set_prf.example.format(value=f"{self.source.recipe['prf'] / o.prf_unit:.3f}")

    def _read_prf(self, m: re.Match[str]) -> str:
        o = self.options
        return o.commands.read_prf.example.format(value=f"{self.source.recipe['prf'] / o.prf_unit:.3f}")

    def _set_pulse_duration(self, m: re.Match[str]) -> str:
        o = self.options
        refused = self.source.set_pulse("pulse_duration", float(m.group("value")) * o.pulse_duration_unit)
        if refused:
            return o.error_example.format(value=refused)
        value = self.source.recipe["pulse_duration"] / o.pulse_duration_unit
        return o.commands.set_pulse_duration.example.format(value=f"{value:.1f}")

    def _read_pulse_duration(self, m: re.Match[str]) -> str:
        o = self.options
        value = self.source.recipe["pulse_duration"] / o.pulse_duration_unit
        return o.commands.read_pulse_duration.example.format(value=f"{value:.1f}")

    def _read_setpoint(self, m: re.Match[str]) -> str:
        o = self.options
        return o.commands.read_setpoint.example.format(value=f"{self.source.setpoint * o.power_full_scale:.1f}")

    def _aiming_on(self, m: re.Match[str]) -> str:
        self.source.set_aiming(True)
        return self.options.commands.aiming_on.example.format(value="")

    def _aiming_off(self, m: re.Match[str]) -> str:
        self.source.set_aiming(False)
        return self.options.commands.aiming_off.example.format(value="")

    def _status(self, m: re.Match[str]) -> str:
        o = self.options
        word = (int(self.source.emitting()) << o.emission_bit) | (int(self.source.aiming) << o.aiming_bit)
        if self.source.fault() is not None and self.fault_bit is not None:
            word |= 1 << self.fault_bit
        return o.commands.status.example.format(value=word)

    def _output_power(self, m: re.Match[str]) -> str:
        o = self.options
        watts = self.source.output_power()
        text = f"{watts:.1f}" if watts > 0 or not o.off_words else o.off_words[0]
        return o.commands.output_power.example.format(value=text)

    _handlers: dict[str, Callable[["SerialLaserSimulator", re.Match[str]], str]] = {
        "emission_on": _emission_on,
        "emission_off": _emission_off,
        "set_power": _set_power,
        "read_setpoint": _read_setpoint,
        "set_prf": _set_prf,
        "read_prf": _read_prf,
        "set_pulse_duration": _set_pulse_duration,
        "read_pulse_duration": _read_pulse_duration,
        "aiming_on": _aiming_on,
        "aiming_off": _aiming_off,
        "status": _status,
        "output_power": _output_power,
    }


def _garble(data: bytes, terminator: bytes) -> bytes:
    """What a reply looks like through a wrong baud rate or a bad cable: bytes flipped, never the terminator."""
    out = bytearray(b ^ 0x5A if i % 2 else b for i, b in enumerate(data))
    return bytes(ord("?") if b in terminator else b for b in out)


def main(argv: list[str] | None = None) -> int:
    """`cellctl fake laser`: serve the simulated laser source on a pty until SIGINT or SIGTERM."""
    p = standalone.parser(
        "cellctl fake laser",
        "Serial laser-source simulator on a pseudo-terminal, speaking the config's [driver.laser_source] "
        "command set; the link is the device path of devices.laser_source.",
        SERIAL_FAULTS,
    )
    p.add_argument("--link", default=None, help=f"path of the symlink to the pty (default: from the config, else {DEFAULT_LINK})")
    args = p.parse_args(argv)
    config, world = standalone.cell(args)
    sim = SerialLaserSimulator(config, world, link=args.link)
    return standalone.serve(sim, args, lambda: [f"laser source  serial://{sim.path}?baud={sim.options.baud}"])
