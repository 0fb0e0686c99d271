"""A Modbus TCP simulator of the analog input module the distance sensors are wired to.

It serves the channel map of ``[driver.distance_sensors]`` (the defaults when the device is not on
``modbus-tcp://``) at the device URL's host, port and unit, each register computed at the moment it
is read from the simulated sensors (fakes/distance.py: the part's true surface from where the
robot's flange truly is). Faults: the sensors' own (``distance_no_reading`` serves the no-target
counts, ``distance_stuck`` freezes one), the fixture's ``part_shifted``, and ``distance_link_down``
(the module stops answering: the listener and its connections close until the fault ends).
Run standalone with ``cellctl fake distance --port 5021`` (it needs a robot in the same world, so
standalone it serves the sensors as seen from the fake robot's home pose).
"""

from __future__ import annotations

import asyncio
import threading
from contextlib import suppress
from typing import Any

from pydantic import ValidationError

from cellctl.core.errors import CellError, ConfigError
from cellctl.runtime import log
from drivers.link import start_loop
from drivers.modbus_distance import ModbusDistanceOptions
from drivers.registry import parse_url
from fakes import standalone
from fakes.distance import DISTANCE_FAULTS, DistanceModel
from fakes.modbus_sim import _blocks, _fill, _put_number, _put_signal, require_pymodbus
from fakes.world import Faults, SimWorld

_log = log.get(__name__)

SIM_FAULTS = DISTANCE_FAULTS + ("distance_link_down",)
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 5021


def _endpoint(config) -> tuple[str, int, int, ModbusDistanceOptions]:
    url = parse_url(config.devices.distance_sensors)
    if url.scheme != "modbus-tcp":
        return DEFAULT_HOST, DEFAULT_PORT, 1, ModbusDistanceOptions()
    try:
        options = ModbusDistanceOptions.model_validate(config.driver.get("distance_sensors", {}))
    except ValidationError as exc:
        raise ConfigError(f"sim distance: driver.distance_sensors: {exc.errors()[0]['msg']}") from None
    return url.host or DEFAULT_HOST, 502 if url.port is None else url.port, url.param("unit", 1, int), options


class ModbusDistanceSimulator:
    """``start()`` binds (port 0: any free port, see ``port``), ``stop()`` releases everything."""

    def __init__(self, config, world: SimWorld, *, host: str | None = None, port: int | None = None) -> None:
        self.config = config
        self.world = world
        self.faults = Faults(world.clock, "distance_sensors", SIM_FAULTS)
        self.model = DistanceModel(world, config.distance_sensors, self.faults)
        h, p, self.unit, self.options = _endpoint(config)
        self.host = host or h
        self._port = p if port is None else port
        self.min_range = config.distance_sensors.min_range
        self.max_range = config.distance_sensors.max_range
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._ticker: asyncio.Task | None = None
        self.reads = 0

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    @property
    def port(self) -> int:
        return self._port

    def url(self) -> str:
        return f"modbus-tcp://{self.host}:{self._port}?unit={self.unit}"

    # --- the register image ------------------------------------------------------------------------
    def items(self) -> list[tuple[str, int, int]]:
        out = []
        for c in self.options.channels:
            out.append((c.value.table, c.value.address, c.value.width))
            if c.valid is not None:
                out.append((c.valid.table, c.valid.address, 1))
        return out

    def image(self) -> dict[tuple[str, int], bool | int]:
        values = self.model.read()
        self.reads += 1
        out: dict[tuple[str, int], bool | int] = {}
        for c, d in zip(self.options.channels, values):
            raw = c.raw(d, self.min_range, self.max_range)
            if c.value.type in ("uint16", "uint32"):
                raw = max(raw, 0.0)
            _put_number(out, c.value, raw, self.options.word_order)
            if c.valid is not None:
                _put_signal(out, c.valid, d is not None)
        return out

    # --- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        if self._loop is not None:
            return
        require_pymodbus()

        async def boot() -> None:
            await self._listen()
            self._ticker = asyncio.ensure_future(self._tick())

        self._loop, self._thread, error = start_loop(boot, "sim-modbus-distance")
        if error is not None:
            self.stop()
            raise CellError(f"sim distance: cannot start: {error}")
        _log.info("modbus distance simulator listening", url=self.url())

    def stop(self) -> None:
        loop, thread = self._loop, self._thread
        self._loop = self._thread = None
        if loop is None or thread is None:
            return
        with suppress(Exception):
            asyncio.run_coroutine_threadsafe(self._shutdown(), loop).result(5.0)
        with suppress(RuntimeError):
            loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)

    async def _listen(self) -> None:
        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import SimDevice

        async def action(fc: int, start: int, address: int, count: int, registers: list[int], values: Any) -> None:
            table = {2: "discrete_input", 4: "input_register", 1: "coil", 3: "holding_register"}.get(fc)
            if table is not None and values is None:
                _fill(registers, start, table, self.image())
            return None

        device = SimDevice(id=self.unit, simdata=_blocks(self.items()), action=action)
        server = ModbusTcpServer([device], address=(self.host, self._port))
        try:
            await server.serve_forever(background=True)
        except RuntimeError:
            await server.shutdown()
            raise CellError(f"cannot listen on {self.host}:{self._port} (in use, or not allowed)") from None
        if self._port == 0:
            self._port = server.transport.sockets[0].getsockname()[1]
        self._server = server

    async def _close(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            # the connections first: a client mid-request must see the link go, whatever the
            # listener's own shutdown does (bounded, so a slow one cannot keep the link up)
            for conn in list(server.active_connections.values()):
                conn.close()
            with suppress(Exception):
                await asyncio.wait_for(server.shutdown(), 2.0)
            for conn in list(server.active_connections.values()):
                conn.close()
            server.active_connections = {}
            await asyncio.sleep(0)

    async def _shutdown(self) -> None:
        if self._ticker is not None:
            self._ticker.cancel()
            with suppress(asyncio.CancelledError):
                await self._ticker
        await self._close()
        for _ in range(3):
            await asyncio.sleep(0)
        from pymodbus.server import ModbusTcpServer

        ModbusTcpServer.active_server = None

    async def _tick(self) -> None:
        """Cut and restore the link as distance_link_down comes and goes."""
        while True:
            down = self.faults.active("distance_link_down")
            if down and self._server is not None:
                await self._close()
            elif not down and self._server is None:
                try:
                    await self._listen()
                except CellError as exc:
                    _log.warning("sim distance: cannot restore the link yet", error=str(exc))
            await asyncio.sleep(0.005)


def main(argv: list[str] | None = None) -> int:
    """`cellctl fake distance`: serve the simulated analog input module until SIGINT or SIGTERM."""
    from fakes.compose import open_fake, sim_context

    p = standalone.parser("cellctl fake distance",
                          "Modbus TCP simulator of the distance sensors' analog input module, with the channel map "
                          "of the config's [driver.distance_sensors] table.", SIM_FAULTS)
    p.add_argument("--host", default=None, help=f"address to listen on (default: from the config's URL, else {DEFAULT_HOST})")
    p.add_argument("--port", type=int, default=None, help=f"TCP port (default: from the config's URL, else {DEFAULT_PORT})")
    args = p.parse_args(argv)
    config, world = standalone.cell(args)
    open_fake("robot", config, sim_context(config, world=world))  # the sensors hang on its flange
    sim = ModbusDistanceSimulator(config, world, host=args.host, port=args.port)
    return standalone.serve(sim, args, lambda: [f"distance sensors  {sim.url()}"])
