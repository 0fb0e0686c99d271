"""Protocol-level simulators that real drivers talk to, started by `cellctl sim` when the config
lists them in ``sim.servers`` and standalone by `cellctl fake NAME`.

Each entry names a class with the constructor ``(config: CellConfig, world: SimWorld)``, methods
``start()`` and ``stop()`` (idempotent, joins every thread and closes every socket it opened), and a
``faults: Faults`` attribute plus ``inject(kind, at=0.0, duration=None)`` for fault runs; and a
module-level ``main(argv) -> int`` that runs it in the foreground until SIGINT or SIGTERM.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cellctl.runtime.config import CellConfig
    from fakes.world import SimWorld

SIM_SERVERS: dict[str, str] = {
    "plc": "fakes.modbus_sim:ModbusCellSimulator",  # enclosure PLC and scan-head controller, Modbus TCP
    "laser": "fakes.serial_laser_sim:SerialLaserSimulator",  # laser source on a pty
    "robot": "fakes.ur_controller:URControllerEmulator",  # RTDE, dashboard and script ports
    "distance": "fakes.modbus_distance_sim:ModbusDistanceSimulator",  # distance sensors' analog input module
}


# tools that are not servers but belong with the simulated cell
FAKE_TOOLS: dict[str, str] = {
    "capture": "fakes.capture_tool",  # synthetic captures of a scene
    "calibration-captures": "fakes.calibration_tool",  # a hand-eye session from the true camera pose
    "laser-marks": "fakes.laser_marks_tool",  # a laser focus/TCP session: coupon before, marks, after
}


def _load(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def start_servers(config: "CellConfig", world: "SimWorld", *, place: bool = False) -> list[Any]:
    """Start the simulators the config lists; on failure stop those already started.

    ``place=False``: each listens where the config's device URLs say. ``place=True`` (a simulated
    cell: `cellctl sim`, `cellctl run`): each listens where it is free (fakes/placement.py): the UR
    emulator on a loopback address of its own, the Modbus simulator on a free port of that address,
    the laser source's pty in a private folder; ``device_urls(servers)`` says where."""
    started: list[Any] = []
    try:
        names = list(config.sim.servers)
        if place:
            names.sort(key=lambda n: n != "robot")  # the robot first: its address is the cell's
        host = "127.0.0.1"
        for name in names:
            placed = _placed(config, name, host, started) if place else config
            kw = {"host": _url_host(config.devices.robot)} if name == "robot" and not place else {}
            server = _load(SIM_SERVERS[name])(placed, world, **kw)
            server.start()
            world.register(f"server:{name}", server)
            started.append(server)
            if place and name == "robot":
                host = server.host
    except BaseException:
        stop_servers(started)
        raise
    return started


def _url_host(url: str) -> str:
    from urllib.parse import urlsplit

    if not str(url).startswith("ur-rtde://"):
        return "127.0.0.1"
    return urlsplit(str(url)).hostname or "127.0.0.1"


def _placed(config: "CellConfig", name: str, host: str, started: list[Any]) -> "CellConfig":
    """``config`` with the URLs of simulator ``name``'s devices pointing where it is to listen."""
    from fakes.placement import PrivateFolder, with_host, with_path

    d = config.devices
    if name == "robot":
        return config  # its settings say host "auto"; the URL is read back once it listens
    if name == "plc":
        update = {k: with_host(str(getattr(d, k)), host, 0) for k in ("enclosure", "laser")
                  if str(getattr(d, k)).startswith("modbus-tcp://")}
    else:  # "laser": the source's pty, linked in a folder of this cell's own
        folder = PrivateFolder()
        started.insert(0, folder)  # stopped last
        url = str(d.laser_source) if str(d.laser_source).startswith("serial://") else "serial:///laser?baud=57600"
        update = {"laser_source": with_path(url, folder.path / "laser")}
    return config.model_copy(update={"devices": d.model_copy(update=update)})


def stop_servers(servers: list[Any]) -> None:
    for server in reversed(servers):
        server.stop()


def device_urls(servers: list[Any]) -> dict[str, str]:
    """Device kind -> the driver URL that reaches its simulator."""
    from fakes.placement import device_urls as urls

    return urls(servers)


def run_standalone(name: str, argv: list[str]) -> int:
    module = FAKE_TOOLS.get(name) or SIM_SERVERS[name].partition(":")[0]
    return int(importlib.import_module(module).main(argv) or 0)
