"""The laser, scan head and enclosure of a simulated cell as real drivers on protocol simulators.

For tests and benchmarks: one call starts the Modbus and serial simulators (through
``fakes.servers.start_servers``, as `cellctl sim` does) on a free port and a pty, then opens the
real drivers on them, and one call closes everything again.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from cellctl.core.errors import DeviceError
from cellctl.runtime.config import CellConfig, load_config
from fakes.compose import open_configured, sim_context
from fakes.servers import start_servers, stop_servers
from fakes.world import SimWorld

# short deadlines, so tests of failures stay fast; the defaults are for a real cell's network
QUICK: tuple[str, ...] = (
    "driver.enclosure.watchdog_timeout=0.3",
    "driver.enclosure.backoff_min=0.05",
    "driver.enclosure.backoff_max=0.2",
    "driver.laser.backoff_min=0.05",
    "driver.laser.backoff_max=0.2",
    "driver.laser.timeout=0.15",
    "driver.laser_source.backoff_min=0.05",
    "driver.laser_source.backoff_max=0.2",
    "driver.laser_source.timeout=0.15",
)


def protocol_config(link: str | Path, overrides: Iterable[str] = ()) -> CellConfig:
    """The simulated cell with its laser, source and enclosure on the protocol simulators: both
    Modbus units on one free port (port 0 binds one), the source on a pty linked at ``link``."""
    base = [
        'devices.enclosure="modbus-tcp://127.0.0.1:0?unit=1"',
        'devices.laser="modbus-tcp://127.0.0.1:0?unit=2"',
        f'devices.laser_source="serial://{link}?baud=57600"',
        'sim.servers=["plc", "laser"]',
    ]
    return load_config(None, [*base, *overrides]).config


class ProtocolCell:
    """Simulators started, drivers constructed on their URLs and (unless ``connect=False``) connected;
    ``close()`` closes every driver and stops the simulators."""

    def __init__(self, config: CellConfig, world: SimWorld | None = None, connect: bool = True) -> None:
        self.config = config
        self.world = world or SimWorld.build(config.sim)
        self.servers: list[Any] = []
        self.devices: list[Any] = []
        self._connect = connect

    def start(self) -> "ProtocolCell":
        try:
            self.servers = start_servers(self.config, self.world)
            self.plc_sim, self.serial_sim = self.servers
            ctx = sim_context(self.config, world=self.world)
            self.enclosure = open_configured("enclosure", self.config, ctx, url=self.plc_sim.url("enclosure"))
            self.laser = open_configured("laser", self.config, ctx, url=self.plc_sim.url("laser"))
            self.laser_source = open_configured("laser_source", self.config, ctx)
            self.devices = [self.enclosure, self.laser, self.laser_source]
            if self._connect:
                for device in self.devices:
                    device.connect()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        for device in reversed(self.devices):
            device.close()
        self.devices = []
        stop_servers(self.servers)
        self.servers = []

    def __enter__(self) -> "ProtocolCell":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def ready_for_laser(cell: ProtocolCell) -> None:
    """Door locked, permit on, heartbeat fresh: what the supervisor does before a tile."""
    cell.enclosure.lock_door(True)
    cell.enclosure.set_laser_permit(True)
    cell.enclosure.write_heartbeat()


@contextmanager
def heartbeat(enclosure: Any, rate: float = 25.0) -> Iterator[threading.Event]:
    """Write the heartbeat at ``rate`` as the supervisor does, riding out a link that is down."""
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            try:
                enclosure.write_heartbeat()
            except DeviceError:
                pass
            stop.wait(1.0 / rate)

    thread = threading.Thread(target=run, name="sim-heartbeat")
    thread.start()
    try:
        yield stop
    finally:
        stop.set()
        thread.join()


def wait_until(predicate: Callable[[], bool], timeout: float = 2.0, every: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(every)
    return predicate()
