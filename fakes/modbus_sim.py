"""A Modbus TCP simulator of the enclosure PLC and the scan-head controller, for the real drivers.

It serves the PLC map and the scan-head map that the config gives the drivers (``[driver.enclosure]``
and ``[driver.laser]``; the defaults when a device is not on ``modbus-tcp://``), each as its own unit
id, on the host and port of the devices' URLs, so driver and simulator agree by construction. The
behaviour behind both maps is the models the in-process fakes use (``fakes.models.plc.EnclosurePLC``
and ``fakes.models.scanhead.ScanHead``); this module is only their register maps and the network:

- laser enable = cellctl's permit AND a fresh heartbeat AND every interlock input OK; the
  heartbeat watchdog runs in real seconds (``watchdog_timeout``), because the heartbeat crosses a
  real link at a real rate whatever the simulated time scale;
- a fired tile takes ``passes * area / laser.raster_rate`` simulated seconds with
  busy set, and laser enable dropping mid-tile interrupts it (tile_done stays false);
- faults: the enclosure's input faults flip inputs; ``plc_link_down`` closes the PLC's port and its
  connections and refuses new ones until the fault ends; ``laser_fault`` latches a fault code;
  ``laser_no_reply`` makes the scan-head unit ignore requests; ``head_recipe_mismatch`` makes the
  controller take (and report active) a scan speed 10 % below the one written;
- recipes: ``set_recipe`` takes the recipe registers as the active parameter set, reported in the
  active registers; a non-positive speed or pitch or zero passes is refused (bad_recipe).

The simulator is the simulated cell's enclosure: it registers as ``enclosure`` in the SimWorld
unless an enclosure fake already did, so other fakes and the serial laser simulator see its laser
enable. Run standalone with ``cellctl fake plc --port 5020``.
"""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import Callable, Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from typing import Any

from pydantic import ValidationError

from cellctl.core.errors import CellError, ConfigError
from cellctl.core.types import INTERLOCK_INPUTS, TilePattern
from cellctl.runtime import log
from drivers.link import start_loop
from drivers.modbus_enclosure import EnclosureOutputs, ModbusEnclosureOptions
from drivers.modbus_map import BIT_TABLES, Number, Signal, from_registers, to_registers
from drivers.modbus_scanhead import ModbusScanHeadOptions
from drivers.registry import parse_url
from fakes import standalone
from fakes.models.plc import PLC_FAULTS, EnclosurePLC
from fakes.models.scanhead import SCANHEAD_FAULTS, ScanHead
from fakes.world import Faults, SimWorld

_log = log.get(__name__)

SIM_FAULTS: tuple[str, ...] = tuple(PLC_FAULTS) + tuple(SCANHEAD_FAULTS)
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 5020

_FC_TABLE = {1: "coil", 5: "coil", 15: "coil", 2: "discrete_input", 3: "holding_register", 6: "holding_register",
             16: "holding_register", 22: "holding_register", 23: "holding_register", 4: "input_register"}
_TABLE_INDEX = {"coil": 0, "discrete_input": 1, "holding_register": 2, "input_register": 3}


class PlcUnit:
    """The enclosure PLC model (``fakes.models.plc.EnclosurePLC``) on its Modbus register map:
    inputs as the map places them, outputs and the heartbeat counter as cellctl writes them."""

    def __init__(self, options: ModbusEnclosureOptions, model: EnclosurePLC, lock: threading.RLock) -> None:
        self.options = options
        self.model = model
        self._lock = lock
        self.coils: dict[int, bool] = {}
        self.holding: dict[int, int] = {}
        self.signals: dict[str, Signal] = {n: getattr(options.inputs, n) for n in INTERLOCK_INPUTS}
        self.signals["laser_enable"] = options.laser_enable

    # the model's state, by the names tests and tools use
    @property
    def outputs(self) -> dict[str, bool]:
        return self.model.outputs

    @property
    def heartbeats(self) -> int:
        return self.model.heartbeats

    @property
    def forced(self) -> dict[str, bool]:
        return self.model.forced

    def inputs(self) -> dict[str, bool]:
        return self.model.inputs()

    def heartbeat_ok(self) -> bool:
        return self.model.heartbeat_ok()

    def laser_enable(self) -> bool:
        return self.model.laser_enable()

    def items(self) -> list[tuple[str, int, int]]:
        o = self.options
        outs = [getattr(o.outputs, n) for n in EnclosureOutputs.model_fields]
        return [(s.table, s.address, 1) for s in (*self.signals.values(), *outs)] + [
            (o.heartbeat.table, o.heartbeat.address, o.heartbeat.width)
        ]

    def write(self, table: str, address: int, values: Sequence[Any]) -> None:
        with self._lock:
            store = self.coils if table == "coil" else self.holding
            for i, v in enumerate(values):
                store[address + i] = bool(v) if table == "coil" else int(v) & 0xFFFF
            for name in EnclosureOutputs.model_fields:
                out = getattr(self.options.outputs, name)
                if out.table == table and address <= out.address < address + len(values):
                    self.model.set_output(name, out.decode(store[out.address]))
            hb = self.options.heartbeat
            if table == "holding_register" and address < hb.address + hb.width and hb.address < address + len(values):
                value = from_registers([self.holding.get(hb.address + i, 0) for i in range(hb.width)], hb.type, self.options.word_order)
                self.model.heartbeat(value)

    def image(self) -> dict[tuple[str, int], bool | int]:
        with self._lock:
            out: dict[tuple[str, int], bool | int] = {("coil", a): v for a, v in self.coils.items()}
            out.update({("holding_register", a): v for a, v in self.holding.items()})
            values = {**self.model.inputs(), "laser_enable": self.model.laser_enable()}
            for name, s in self.signals.items():
                _put_signal(out, s, values[name])
            return out


class ScanHeadUnit:
    """The scan-head model (``fakes.models.scanhead.ScanHead``) on its Modbus register map:
    pattern registers, the command handshake with result codes, the status word."""

    def __init__(self, options: ModbusScanHeadOptions, model: ScanHead, lock: threading.RLock) -> None:
        self.options = options
        self.model = model
        self._lock = lock
        self.holding: dict[int, int] = {}
        self.result = options.results.ok
        self.result_sequence = 0
        c = options.commands
        self._command_names = {c.load: "load", c.arm: "arm", c.fire: "fire", c.stop: "stop", c.reset_fault: "reset_fault",
                               c.set_recipe: "set_recipe"}
        self._result_codes = options.results.model_dump()

    # the model's state, by the names tests and tools use
    pattern = property(lambda self: self.model.pattern)
    armed = property(lambda self: self.model.armed)
    fired = property(lambda self: self.model.fired)
    emission_log = property(lambda self: self.model.emission_log)
    commands = property(lambda self: self.model.commands)

    @property
    def command_latency(self) -> float:
        return self.model.command_latency

    @command_latency.setter
    def command_latency(self, seconds: float) -> None:
        self.model.command_latency = seconds

    def emitting(self) -> bool:
        return self.model.emitting()

    def items(self) -> list[tuple[str, int, int]]:
        r, o = self.options.registers, self.options
        numbers = [r.command, r.sequence, r.size, r.passes, r.vertex_count, r.status, r.fault_code, r.result, r.result_sequence,
                   r.recipe_scan_speed, r.recipe_line_pitch, r.recipe_hatch_angle, r.recipe_passes,
                   r.active_scan_speed, r.active_line_pitch, r.active_hatch_angle, r.active_passes]
        corners = ("holding_register", r.vertices, 2 * r.size.width * o.max_vertices)
        return [(n.table, n.address, n.width) for n in numbers] + [corners]

    def write(self, table: str, address: int, values: Sequence[Any]) -> None:
        r = self.options.registers
        with self._lock:
            for i, v in enumerate(values):
                self.holding[address + i] = int(v) & 0xFFFF
            if address <= r.command.address < address + len(values):
                code, seq = int(self._number(r.command)), int(self._number(r.sequence))
                name = self._command_names.get(code, "unknown")
                pattern = self._pattern() if name == "load" else self._recipe() if name == "set_recipe" else None

                def done(result: str, seq: int = seq) -> None:
                    self.result, self.result_sequence = self._result_codes[result], seq

                self.model.request(name, pattern, done)

    def image(self) -> dict[tuple[str, int], bool | int]:
        r, b, o = self.options.registers, self.options.status_bits, self.options
        m = self.model
        with self._lock:
            m.update()
            out: dict[tuple[str, int], bool | int] = {("holding_register", a): v for a, v in self.holding.items()}
            bits = {
                b.enabled: m.enabled(),
                b.armed: m.armed,
                b.emitting: m.emitting_now,
                b.busy: m.emitting_now,
                b.tile_done: m.tile_done,
                b.fault: m.fault_code != 0,
            }
            word = sum(1 << n for n, on in bits.items() if on)
            lu = o.length_unit
            for n, value in ((r.status, word), (r.fault_code, m.fault_code), (r.result, self.result),
                             (r.result_sequence, self.result_sequence),
                             (r.active_scan_speed, m.recipe["scan_speed"] / lu),
                             (r.active_line_pitch, m.recipe["line_pitch"] / lu),
                             (r.active_hatch_angle, m.recipe["hatch_angle"]),
                             (r.active_passes, m.recipe["passes"])):
                _put_number(out, n, value, o.word_order)
            return out

    # --- the pattern registers ---------------------------------------------------------------------
    def _number(self, n: Number) -> float | int:
        return from_registers([self.holding.get(n.address + i, 0) for i in range(n.width)], n.type, self.options.word_order)

    def _recipe(self) -> dict[str, float]:
        """The recipe the recipe registers hold, in SI units (the model checks it)."""
        r, o = self.options.registers, self.options
        return {"scan_speed": float(self._number(r.recipe_scan_speed)) * o.length_unit,
                "line_pitch": float(self._number(r.recipe_line_pitch)) * o.length_unit,
                "hatch_angle": float(self._number(r.recipe_hatch_angle)), "passes": float(self._number(r.recipe_passes))}

    def _pattern(self) -> TilePattern | None:
        """The tile the pattern registers hold, or None where they hold no valid one."""
        r, o = self.options.registers, self.options
        size = float(self._number(r.size)) * o.length_unit
        passes = int(self._number(r.passes))
        count = int(self._number(r.vertex_count))
        if not (math.isfinite(size) and size > 0) or passes < 1 or count > o.max_vertices or 0 < count < 3:
            return None
        clip = None
        if count:
            width = r.size.width
            corners = []
            for i in range(count):
                base = r.vertices + 2 * width * i
                x = self._number(Number(table="holding_register", address=base, type=r.size.type))
                y = self._number(Number(table="holding_register", address=base + width, type=r.size.type))
                corners.append((float(x) * o.length_unit, float(y) * o.length_unit))
            clip = tuple(corners)
        return TilePattern(size=size, clip=clip, passes=passes)


def _put_signal(out: dict[tuple[str, int], bool | int], s: Signal, on: bool) -> None:
    level = s.level(on)
    key = (s.table, s.address)
    if s.table in BIT_TABLES:
        out[key] = level
    elif s.bit is None:
        out[key] = int(level)
    else:
        word = int(out.get(key, 0)) & ~(1 << s.bit)
        out[key] = word | (int(level) << s.bit)


def _put_number(out: dict[tuple[str, int], bool | int], n: Number, value: float, word_order: str) -> None:
    for i, reg in enumerate(to_registers(value, n.type, word_order)):  # type: ignore[arg-type]
        out[(n.table, n.address + i)] = reg


@dataclass
class _Unit:
    name: str  # "enclosure" | "laser"
    host: str
    port: int
    unit: int
    model: Any


@dataclass
class _Listener:
    host: str
    port: int  # 0 until bound
    units: list[_Unit] = field(default_factory=list)
    server: Any = None
    cut: bool = False
    closed: list[Any] = field(default_factory=list)  # servers shut down by a cut, swept for late connections


class ModbusCellSimulator:
    """The PLC and the scan head on Modbus TCP; ``start()`` binds, ``stop()`` releases everything."""

    def __init__(self, config, world: SimWorld, *, host: str | None = None, port: int | None = None) -> None:
        self.config = config
        self.world = world
        self.faults = Faults(world.clock, "plc", SIM_FAULTS)
        self._lock = threading.RLock()
        enc_host, enc_port, enc_unit, enc_opts = _endpoint(config, "enclosure", 1, ModbusEnclosureOptions)
        las_host, las_port, las_unit, las_opts = _endpoint(config, "laser", 2, ModbusScanHeadOptions)
        if host is not None:
            enc_host = las_host = host
        if port is not None:
            enc_port = las_port = port
        plc = EnclosurePLC(self.faults, watchdog_timeout=enc_opts.watchdog_timeout, lock=self._lock)
        head = ScanHead(self.faults, world.clock, world.laser_enable, config.laser.tile_time, config.laser.tile_size, self._lock,
                        raster_rate=config.laser.raster_rate)
        self.plc = PlcUnit(enc_opts, plc, self._lock)
        self.scanhead = ScanHeadUnit(las_opts, head, self._lock)
        units = [_Unit("enclosure", enc_host, enc_port, enc_unit, self.plc),
                 _Unit("laser", las_host, las_port, las_unit, self.scanhead)]
        self._listeners: list[_Listener] = []
        for u in units:
            lst = next((x for x in self._listeners if (x.host, x.port) == (u.host, u.port)), None)
            if lst is None:
                lst = _Listener(u.host, u.port)
                self._listeners.append(lst)
            if any(other.unit == u.unit for other in lst.units):
                raise ConfigError(f"sim plc: enclosure and laser both at unit {u.unit} on {u.host}:{u.port}")
            lst.units.append(u)
        self._units = {u.name: u for u in units}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ticker: asyncio.Task | None = None
        self._registered = False

    # --- what tests and tools use --------------------------------------------------------------------
    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    # ground truth, as the in-process enclosure gives it (the world asks whichever is the enclosure)
    def laser_enable(self) -> bool:
        return self.plc.model.laser_enable()

    def inputs(self) -> dict[str, bool]:
        return self.plc.model.inputs()

    def inputs_bad_since(self) -> float | None:
        return self.plc.model.inputs_bad_since()

    @property
    def permit(self) -> bool:
        return self.plc.model.outputs["laser_permit"]

    @property
    def door_lock_requested(self) -> bool:
        return self.plc.model.outputs["door_lock"]

    @property
    def port(self) -> int:
        """The PLC's bound port (the scan head's too, unless the config puts it elsewhere)."""
        return self._listener_of("enclosure").port

    def url(self, kind: str) -> str:
        """The driver URL that reaches ``kind`` ("enclosure" or "laser") on this simulator."""
        u = self._units[kind]
        return f"modbus-tcp://{u.host}:{self._listener_of(kind).port}?unit={u.unit}"

    def urls(self) -> dict[str, str]:
        """Device kind -> driver URL, for the kinds this simulator serves (after ``start()``)."""
        return {kind: self.url(kind) for kind in self._units}

    def _listener_of(self, kind: str) -> _Listener:
        return next(x for x in self._listeners if self._units[kind] in x.units)

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> None:
        if self._loop is not None:
            return
        require_pymodbus()

        async def boot() -> None:
            for lst in self._listeners:
                await self._listen(lst)
            self._ticker = asyncio.ensure_future(self._tick())

        self._loop, self._thread, error = start_loop(boot, "sim-modbus")
        if error is not None:
            self.stop()
            raise CellError(f"sim plc: cannot start: {error}")
        if "enclosure" not in self.world.devices:
            self.world.register("enclosure", self)
            self._registered = True
        _log.info("modbus simulator listening", enclosure=self.url("enclosure"), laser=self.url("laser"))

    def stop(self) -> None:
        loop, thread = self._loop, self._thread
        self._loop = self._thread = None
        if self._registered and self.world.devices.get("enclosure") is self:
            del self.world.devices["enclosure"]
        self._registered = False
        if loop is None or thread is None:
            return
        with suppress(Exception):
            asyncio.run_coroutine_threadsafe(self._shutdown(), loop).result(5.0)
        with suppress(RuntimeError):
            loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)

    # --- on the loop ---------------------------------------------------------------------------------
    async def _listen(self, lst: _Listener) -> None:
        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import SimDevice

        devices = [SimDevice(id=u.unit, simdata=_blocks(u.model.items()), action=self._action(u)) for u in lst.units]
        server = ModbusTcpServer(devices, address=(lst.host, lst.port), trace_pdu=self._trace(lst))
        try:
            await server.serve_forever(background=True)
        except RuntimeError:
            await server.shutdown()
            raise CellError(f"cannot listen on {lst.host}:{lst.port} (in use, or not allowed)") from None
        if lst.port == 0:
            lst.port = server.transport.sockets[0].getsockname()[1]
        lst.server, lst.cut = server, False

    async def _close(self, lst: _Listener) -> None:
        server, lst.server = lst.server, None
        if server is not None:
            await server.shutdown()
            lst.closed.append(server)
            await asyncio.sleep(0)

    @staticmethod
    def _sweep(lst: _Listener) -> None:
        """Close connections that asyncio finished accepting after their listener was shut down."""
        for server in lst.closed:
            for conn in list(server.active_connections.values()):
                conn.close()
            server.active_connections = {}

    async def _shutdown(self) -> None:
        if self._ticker is not None:
            self._ticker.cancel()
            with suppress(asyncio.CancelledError):
                await self._ticker
        for lst in self._listeners:
            await self._close(lst)
            self._sweep(lst)
            lst.closed.clear()
        for _ in range(3):
            await asyncio.sleep(0)
        from pymodbus.server import ModbusTcpServer

        ModbusTcpServer.active_server = None

    async def _tick(self) -> None:
        """Cut and restore the PLC's link as the plc_link_down fault comes and goes."""
        plc = self._listener_of("enclosure")
        while True:
            down = self.faults.active("plc_link_down")
            if down and not plc.cut:
                _log.info("plc simulator link cut", port=plc.port)
                plc.cut = True
                await self._close(plc)
            elif not down and plc.cut:
                try:
                    await self._listen(plc)
                    _log.info("plc simulator link restored", port=plc.port)
                except CellError as exc:  # the port may be briefly unavailable; try again next tick
                    _log.warning("plc simulator link restore failed", error=str(exc))
            for lst in self._listeners:
                self._sweep(lst)
            await asyncio.sleep(0.005)

    def _trace(self, lst: _Listener) -> Callable[[bool, Any], Any]:
        laser = self._units["laser"]

        def trace(sending: bool, pdu: Any) -> Any:
            if sending:
                return pdu
            if lst.cut:
                return None  # a connection asyncio accepted just before the cut: as dead as the rest
            if laser in lst.units and pdu.dev_id == laser.unit and self.faults.active("laser_no_reply"):
                return None  # dropped: no reply at all, as from a controller that hung
            return pdu

        return trace

    def _action(self, unit: _Unit) -> Callable[..., Any]:
        async def action(fc: int, start: int, address: int, count: int, registers: list[int], values: Any) -> None:
            table = _FC_TABLE[fc]
            if values is not None:
                unit.model.write(table, address, list(values))
            _fill(registers, start, table, unit.model.image())
            return None

        return action


def _fill(registers: list[int], start: int, table: str, image: dict[tuple[str, int], bool | int]) -> None:
    """Copy the model's image of ``table`` into pymodbus's block (bits packed 16 to a register)."""
    bits = table in BIT_TABLES
    for (t, address), value in image.items():
        if t != table:
            continue
        if bits:
            i, b = address // 16 - start, address % 16
            if 0 <= i < len(registers):
                registers[i] = (registers[i] & ~(1 << b)) | (int(bool(value)) << b)
        else:
            i = address - start
            if 0 <= i < len(registers):
                registers[i] = int(value) & 0xFFFF


def _blocks(items: list[tuple[str, int, int]]) -> tuple[list, list, list, list]:
    """One contiguous block per table covering every mapped address (gaps read as 0, like a PLC)."""
    from pymodbus.simulator import DataType, SimData

    spans: dict[str, tuple[int, int]] = {}
    for table, address, width in items:
        lo, hi = spans.get(table, (address, address + width))
        spans[table] = (min(lo, address), max(hi, address + width))
    blocks: tuple[list, list, list, list] = ([], [], [], [])
    for table, index in _TABLE_INDEX.items():
        if table in spans:
            lo, hi = spans[table]
            if table in BIT_TABLES:
                blocks[index].append(SimData(lo, count=hi - lo, values=False, datatype=DataType.BITS))
            else:
                blocks[index].append(SimData(lo, count=hi - lo, values=0, datatype=DataType.REGISTERS))
        elif table in BIT_TABLES:  # pymodbus needs a block per table; an unmapped one holds one bit
            blocks[index].append(SimData(0, count=1, values=False, datatype=DataType.BITS))
        else:
            blocks[index].append(SimData(0, count=1, datatype=DataType.INVALID))
    return blocks


def _endpoint(config, kind: str, default_unit: int, options_model) -> tuple[str, int, int, Any]:
    url = parse_url(getattr(config.devices, kind))
    if url.scheme != "modbus-tcp":
        return DEFAULT_HOST, DEFAULT_PORT, default_unit, options_model()
    try:
        options = options_model.model_validate(config.driver.get(kind, {}))
    except ValidationError as exc:
        raise ConfigError(f"sim plc: driver.{kind}: {exc.errors()[0]['msg']}") from None
    return url.host or DEFAULT_HOST, 502 if url.port is None else url.port, url.param("unit", default_unit, int), options


def require_pymodbus() -> None:
    from drivers.registry import require

    require("pymodbus.server")
    require("pymodbus.simulator")


# --- standalone ------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """`cellctl fake plc`: serve the simulated PLC and scan head until SIGINT or SIGTERM."""
    p = standalone.parser(
        "cellctl fake plc",
        "Modbus TCP simulator of the enclosure PLC (unit 1) and the scan-head controller (unit 2), "
        "with the register maps of the config's [driver.enclosure] and [driver.laser] tables.",
        SIM_FAULTS,
    )
    p.add_argument("--host", default=None, help=f"address to listen on (default: from the config's URLs, else {DEFAULT_HOST})")
    p.add_argument("--port", type=int, default=None, help=f"TCP port (default: from the config's URLs, else {DEFAULT_PORT})")
    args = p.parse_args(argv)
    config, world = standalone.cell(args)
    sim = ModbusCellSimulator(config, world, host=args.host, port=args.port)
    return standalone.serve(sim, args, lambda: [f"enclosure PLC  {sim.url('enclosure')}", f"scan head      {sim.url('laser')}"])
