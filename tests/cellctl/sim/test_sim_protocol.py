"""The simulated cell through the real drivers: Modbus TCP and serial against protocol simulators."""

import socket
import time

from cellctl.core.vocab import State
from cellctl.sim.cell import run_job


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


def test_protective_stop_through_ur_rtde_holds_the_job_and_unhold_finishes_it(sim_cell, repo_root, tmp_path):
    port = free_port()
    overrides = [
        f"devices.enclosure='modbus-tcp://127.0.0.1:{port}?unit=1'",
        f"devices.laser='modbus-tcp://127.0.0.1:{port}?unit=2'",
        f"devices.laser_source='serial://{tmp_path / 'tty'}?baud=57600'",
        "sim.time_scale=0.01",
    ]
    with sim_cell(*overrides, config=repo_root / "config" / "sim-protocol.toml") as cell:
        sup = cell.supervisor
        cell.command("reset")
        assert cell.wait(lambda s: s == State.IDLE, 20)
        cell.command("load", job={"name": "protective stop"})
        cell.command("start")
        deadline = time.monotonic() + 120
        while sup.progress().get("tile", 0) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sup.progress()["tile"] >= 3, sup.progress()
        cell.world().inject("robot_protective_stop", duration=50)  # simulated seconds: 0.5 s real
        assert cell.wait(lambda s: s == State.HELD, 20), sup.machine.state
        assert sup.faults[-1]["reaction"] == "hold"
        time.sleep(0.6)
        cell.command("unhold")
        # a tile stopped while firing is in doubt: the operator decides before the job goes on
        deadline = time.monotonic() + 180
        while sup.machine.state != State.COMPLETE and time.monotonic() < deadline:
            assert sup.machine.state in (State.UNHOLDING, State.EXECUTE, State.COMPLETING), (sup.machine.state, sup.last_fault)
            for tile in cell.journal.tiles(sup.job.id):
                if tile.state == "in_doubt":
                    cell.command("decide", tile=tile.seq, decision="skip")
            time.sleep(0.05)
        assert sup.machine.state == State.COMPLETE, sup.progress()
        counts = cell.journal.tile_counts(sup.job.id)
        assert counts.get("done", 0) + counts.get("skipped", 0) == len(sup.job.plan.tiles)
