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


def start_servers(config: "CellConfig", world: "SimWorld") -> list[Any]:
    """Start the simulators the config lists, in order; on failure stop those already started."""
    started: list[Any] = []
    try:
        for name in config.sim.servers:
            server = _load(SIM_SERVERS[name])(config, world)
            server.start()
            world.register(f"server:{name}", server)
            started.append(server)
    except BaseException:
        stop_servers(started)
        raise
    return started


def stop_servers(servers: list[Any]) -> None:
    for server in reversed(servers):
        server.stop()


def run_standalone(name: str, argv: list[str]) -> int:
    module = FAKE_TOOLS.get(name) or SIM_SERVERS[name].partition(":")[0]
    return int(importlib.import_module(module).main(argv) or 0)
