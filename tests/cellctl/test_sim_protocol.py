"""The simulated cell through the real drivers: Modbus TCP and serial against protocol simulators."""

import socket

from cellctl.machine import State
from cellctl.sim import run_job


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_whole_job_through_the_real_drivers(sim_cell, repo_root, tmp_path):
    port = free_port()
    link = tmp_path / "laser-tty"
    overrides = [
        f"devices.enclosure='modbus-tcp://127.0.0.1:{port}?unit=1'",
        f"devices.laser='modbus-tcp://127.0.0.1:{port}?unit=2'",
        f"devices.laser_source='serial://{link}?baud=57600'",
    ]
    with sim_cell(*overrides, config=repo_root / "config" / "sim-protocol.toml") as cell:
        from drivers.modbus_enclosure import ModbusEnclosure
        from drivers.modbus_scanhead import ModbusScanHead
        from drivers.serial_laser import SerialLaserSource

        d = cell.supervisor.devices
        assert isinstance(d.enclosure, ModbusEnclosure) and isinstance(d.laser, ModbusScanHead)
        assert isinstance(d.laser_source, SerialLaserSource)
        final = run_job(cell, timeout=180)
        assert final == State.COMPLETE
        counts = cell.journal.tile_counts(cell.supervisor.job.id)
        assert counts == {"done": len(cell.supervisor.job.plan.tiles)}
        assert not d.laser.read_state().emitting
