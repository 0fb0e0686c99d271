"""The simulated cell through the real drivers: Modbus TCP and serial against protocol simulators."""

import json
import subprocess
import sys
import time

import pytest

from cellctl.core.vocab import State
from cellctl.sim.cell import run_job


@pytest.mark.timeout(600)  # about 40 s; minutes on a machine busy with other work
def test_whole_job_through_the_real_drivers(sim_cell, repo_root):
    # the simulators listen where they are free; the drivers are pointed there (cellctl/sim.py)
    with sim_cell(config=repo_root / "config" / "sim-protocol.toml") as cell:
        from drivers.modbus_enclosure import ModbusEnclosure
        from drivers.modbus_scanhead import ModbusScanHead
        from drivers.serial_laser import SerialLaserSource

        d = cell.supervisor.devices
        assert isinstance(d.enclosure, ModbusEnclosure) and isinstance(d.laser, ModbusScanHead)
        assert isinstance(d.laser_source, SerialLaserSource)
        final = run_job(cell, timeout=500)
        assert final == State.COMPLETE
        counts = cell.journal.tile_counts(cell.supervisor.job.id)
        assert counts == {"done": len(cell.supervisor.job.plan.tiles)}
        assert not d.laser.read_state().emitting


@pytest.mark.timeout(600)
@pytest.mark.slow  # 17 s; the protective stop is also held and decided in tests/drivers/test_ur_robot.py
def test_protective_stop_through_ur_rtde_holds_the_job_and_unhold_finishes_it(sim_cell, repo_root):
    with sim_cell("sim.time_scale=0.01", config=repo_root / "config" / "sim-protocol.toml") as cell:
        sup = cell.supervisor
        cell.command("reset")
        assert cell.wait(lambda s: s == State.IDLE, 20)
        cell.command("load", job={"name": "protective stop"})
        cell.command("start")
        deadline = time.monotonic() + 400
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


def test_two_simulated_cells_take_addresses_of_their_own(repo_root, tmp_path):
    """Each simulated cell's UR emulator, Modbus simulator and pty are its own (issue 12, item 13)."""
    from cellctl.runtime.config import load_config
    from cellctl.sim.parts import SimulatedParts
    from drivers.registry import DriverContext
    from fakes.compose import open_configured

    loaded = load_config(repo_root / "config" / "sim-protocol.toml")
    cells = []
    try:
        for _ in range(2):
            parts = SimulatedParts(loaded)
            placed = parts.start(loaded)
            cells.append((parts, placed, parts.shared))
        (_, a, _), (_, b, _) = cells
        for kind in ("robot", "enclosure", "laser", "laser_source"):
            ua, ub = getattr(a.config.devices, kind), getattr(b.config.devices, kind)
            assert ua != ub, kind
            assert ua.split(":")[0] == getattr(loaded.config.devices, kind).split(":")[0], "scheme kept"
        assert a.config.devices.enclosure.endswith("?unit=1") and a.config.devices.laser_source.endswith("?baud=57600")
        for parts, placed, shared in cells:  # each cell's drivers reach their own simulators
            enclosure = open_configured("enclosure", placed.config, DriverContext(placed.base_dir, parts.clock, shared))
            enclosure.connect()
            try:
                assert enclosure.read_interlocks().inputs["door_closed"]
            finally:
                enclosure.close()
    finally:
        for parts, _, _ in cells:
            parts.stop()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_two_protocol_level_sim_jobs_side_by_side_both_complete(repo_root, tmp_path):
    """Two `cellctl sim --config config/sim-protocol.toml` at once (about a minute each on a
    busy 2-core machine, so slow)."""
    procs = [subprocess.Popen([sys.executable, "-m", "cellctl", "sim", "--config", str(repo_root / "config" / "sim-protocol.toml"),
                               "--out", str(tmp_path / name), "--timeout", "600"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for name in ("a", "b")]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    for name, p, out in zip(("a", "b"), procs, outs):
        report = json.loads((tmp_path / name / "report.json").read_text())
        assert (p.returncode, report["final_state"]) == (0, "Complete"), out[-2000:]
    robots = [next(line for line in out.splitlines() if line.startswith("simulators:")) for out in outs]
    assert robots[0] != robots[1]
