"""Safety supervision on the all-fake cell, checked against the fakes' ground truth: the trip path
and its order, staleness (the monitor itself included), heartbeats, reactions from the config,
resume and clear rules, the journal of commands, and that no exception leaves the laser on."""

import threading
import time

import pytest

from cellctl.core.errors import DeviceUnavailable
from cellctl.core.vocab import Operator, State
from fakes.plans import nearest_tile, write_grid_plan
from fakes.testing import monitor_turns, wait_for


@pytest.fixture
def sim_cell(sim_cell):
    """The simulated cell with the real cell's staleness limit (0.1 s, config/cell.example.toml;
    config/sim.toml allows 0.3 s for simulators sharing the cores): these tests reason about the
    supervisor's timing on a real cell."""
    return lambda *overrides, **kw: sim_cell("interlocks.stale_after=0.1", *overrides, **kw)


@pytest.fixture
def grid(tmp_path):
    return str(write_grid_plan(tmp_path / "grid.json", 2, 4))


def start_job(cell, plan_path, name="safety"):
    cell.command("reset")
    assert cell.wait(lambda s: s == State.IDLE, 5)
    cell.command("load", job={"name": name, "plan": plan_path})
    cell.command("start")


def firing(cell, n=1, timeout=10.0):
    """Wait until the n-th emission is on (ground truth)."""
    laser = cell.world().devices["laser"]
    sup = cell.supervisor
    assert wait_for(lambda: len(laser.shots) >= n and laser.emitting(), timeout), (
        len(laser.shots), sup.machine.state, [(f["cause"], f["detail"]) for f in sup.faults], sup.internal_errors)
    return laser


# slow enough that a tile's emission lasts 20 ms
SLOW = "sim.time_scale=0.01"


def test_trip_cuts_emission_first_then_stops_the_robot(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        world = cell.world()
        start_job(cell, grid)
        laser = firing(cell, 2)
        robot, enclosure = world.devices["robot"], world.devices["enclosure"]
        t_fault = world.devices["enclosure"].faults.inject("door_open")
        assert cell.wait(lambda s: s == State.SUSPENDED, 5)
        off = min(t for t in laser.off_commands if t >= t_fault)
        permit_off = min(t for t, on in enclosure.permit_commands if t >= t_fault and not on)
        stop = min(t for t in robot.stop_commands if t >= t_fault)
        assert off < permit_off < stop, "scan head off, then the PLC permit, then the robot"
        assert off - t_fault < 0.05
        assert not laser.emitting()
        assert laser.shots[-1].end is not None and not laser.shots[-1].completed
        cell.supervisor.flush()
        f = cell.supervisor.faults[0]
        assert f["cause"] == "door_closed" and set(f["causes"]) == {"door_closed", "door_locked"}
        assert 0 <= f["to_emission_off_s"] <= f["to_robot_stop_s"] < 0.05
        assert f["tile"] == 2, "the second tile (numbered from 1, as plan.png shows) was firing"
        faults = [e for e in cell.journal.events(cell.supervisor.job.id) if e.kind == "fault"]
        assert len(faults) == 1 and faults[0].data["reaction"] == "suspend"


def test_resume_only_by_operator_command_with_interlocks_ok(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        sup, world = cell.supervisor, cell.world()
        start_job(cell, grid)
        firing(cell, 1)
        world.inject("fume_fail")
        assert cell.wait(lambda s: s == State.SUSPENDED, 5)
        reply = sup.run_command("unsuspend")
        assert not reply["ok"] and "fume_extraction_ok" in reply["error"]
        world.devices["enclosure"].faults.clear("fume_fail")
        monitor_turns(sup.monitor, 120)
        assert sup.machine.state == State.SUSPENDED, "nothing resumes by itself"
        doubt = [t.seq for t in cell.journal.tiles(sup.job.id) if t.state == "in_doubt"]
        assert doubt == [1]
        cell.command("unsuspend")
        assert wait_for(lambda: sup.job.phase == "decisions", 5)
        monitor_turns(sup.monitor, 40)
        assert sup.machine.state == State.EXECUTE and len(world.devices["laser"].shots) == 1, \
            "no tile fires while one is in doubt"
        cell.command("decide", tile=1, decision="skip")
        assert cell.wait(lambda s: s == State.COMPLETE, 10)
        assert cell.journal.tile_counts(sup.job.id) == {"done": 7, "skipped": 1}


def test_reactions_come_from_the_config(sim_cell, grid):
    with sim_cell(SLOW, "interlocks.reactions.fume_extraction_ok=abort",
                  "interlocks.reactions.estop_ok=suspend") as cell:
        world = cell.world()
        start_job(cell, grid)
        firing(cell, 1)
        world.inject("fume_fail", duration=5)
        assert cell.wait(lambda s: s == State.ABORTED, 5)
        assert not world.devices["laser"].emitting()
        assert wait_for(lambda: not world.devices["enclosure"].faults.active("fume_fail"), 5)
        cell.command("clear")
        assert cell.wait(lambda s: s == State.STOPPED, 5)
        for t in cell.journal.tiles(cell.supervisor.job.id):  # the tile the fault cut short
            if t.state == "in_doubt":
                cell.command("decide", tile=t.seq, decision="skip")
        start_job_again(cell)
        firing(cell, 2)
        world.inject("estop")
        assert cell.wait(lambda s: s == State.SUSPENDED, 5)


def start_job_again(cell):
    cell.command("reset")
    assert cell.wait(lambda s: s == State.IDLE, 5)
    cell.command("start")


def test_estop_aborts_clear_is_refused_while_pressed_then_clear_reset_start_resumes(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        sup, world = cell.supervisor, cell.world()
        start_job(cell, grid)
        laser = firing(cell, 2)
        world.inject("estop")
        assert cell.wait(lambda s: s == State.ABORTED, 5)
        assert not laser.emitting()
        for cmd in ("reset", "start", "unsuspend"):
            assert not sup.run_command(cmd)["ok"]
        reply = sup.run_command("clear")
        assert not reply["ok"] and "estop_ok" in reply["error"]
        world.devices["enclosure"].faults.clear("estop")
        cell.command("clear")
        assert cell.wait(lambda s: s == State.STOPPED, 5)
        cell.command("decide", tile=2, decision="refire")
        start_job_again(cell)
        assert cell.wait(lambda s: s == State.COMPLETE, 10)
        per_tile = {}
        for s in laser.shots:
            seq = nearest_tile(sup.job.plan, s.pose)
            per_tile[seq] = per_tile.get(seq, 0) + 1
        assert per_tile == {1: 1, 2: 2, **{k: 1 for k in range(3, 9)}}
        assert cell.journal.tile_counts(sup.job.id) == {"done": 8}
        assert {t.seq: t.fired for t in cell.journal.tiles(sup.job.id)} == per_tile


def test_laser_fault_is_reset_by_clearing(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        start_job(cell, grid)
        laser = firing(cell, 1)
        laser.inject("laser_fault", duration=20)  # 0.2 s real
        assert cell.wait(lambda s: s == State.ABORTED, 5)
        assert not laser.emitting()
        assert wait_for(lambda: not laser.faults.active("laser_fault"), 5)
        cell.command("clear")  # the fault is still latched in the scan head: Clearing resets it
        assert cell.wait(lambda s: s == State.STOPPED, 5)
        assert laser.read_state().fault is None


def test_a_hung_monitor_is_noticed_by_the_job_thread(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        sup = cell.supervisor
        start_job(cell, grid)
        laser = firing(cell, 2)
        gate = threading.Event()
        original = sup.monitor._loop

        def hang(conditions, beat):
            gate.wait(10)
            return original(conditions, beat)

        sup.monitor._loop = hang
        t_hang = time.monotonic()
        try:
            assert cell.wait(lambda s: s == State.ABORTED, 5)
            assert not laser.emitting()
            sup.flush()
            f = sup.faults[-1]
            assert f["cause"] == "stale_reading"  # the monitor's loop, or its last reading, too old
            # tiles go on while the last reading is younger than stale_after, then the job thread
            # stops: at once while firing; before a move it first waits a moment for the monitor
            if "while firing" in f["detail"]:
                assert f["t_emission_off"] - t_hang < sup.config.interlocks.stale_after + 0.1
                assert cell.journal.tile_state(sup.job.id, f["tile"]) == "in_doubt"
            else:
                assert cell.journal.tile_state(sup.job.id, f["tile"]) == "planned"
            assert all(s.start < t_hang + sup.config.interlocks.stale_after + 0.01 for s in laser.shots)
        finally:
            gate.set()
        assert wait_for(lambda: sup.monitor.stalled_for() < 0.05)


def test_hung_cellctl_leaves_the_laser_disabled_and_the_robot_stopped(sim_cell, grid):
    """The fakes honour the heartbeat and the watchdog: with cellctl frozen (no heartbeat, no kicks,
    none of its own safety actions) the PLC drops laser enable and the robot stops by themselves."""
    with sim_cell("sim.time_scale=1", "laser.tile_time=30", "laser.fire_timeout=60") as cell:
        sup, world = cell.supervisor, cell.world()
        start_job(cell, grid)
        laser = firing(cell, 1, timeout=20)
        frozen = threading.Event()
        original = sup.monitor._loop

        def freeze(conditions, beat):
            frozen.wait(10)
            return original(conditions, beat)

        sup.monitor._loop = freeze
        sup.monitor.check = lambda: None  # the job thread sees nothing wrong either
        sup.laser_off = lambda: time.monotonic()  # and cannot act
        t0 = time.monotonic()
        try:
            assert wait_for(lambda: not laser.emitting(), 2.0)
            t_off = laser.shots[-1].end
            timeout = world.devices["enclosure"].options.heartbeat_timeout
            assert t_off - t0 <= timeout + 0.15
            assert not laser.shots[-1].completed
            assert not world.devices["enclosure"].laser_enable()
        finally:
            frozen.set()


def test_watchdog_stops_a_moving_robot_when_kicks_stop(sim_cell, tmp_path):
    far = str(write_grid_plan(tmp_path / "far.json", 1, 2, overlap=-0.25))  # tiles 0.3 m apart
    with sim_cell("sim.time_scale=1", "limits.speed=0.1") as cell:
        sup, world = cell.supervisor, cell.world()
        robot = world.devices["robot"]
        start_job(cell, far)
        assert wait_for(lambda: robot.truth()[1], 10)  # the first move is under way (several seconds)
        frozen = threading.Event()
        original = sup.monitor._loop
        sup.monitor._loop = lambda c, b: (frozen.wait(10), original(c, b))
        sup.devices.robot.stop = lambda: None  # cellctl cannot stop it either
        t0 = time.monotonic()
        try:
            assert wait_for(lambda: not robot.truth()[1], 2.0)
            assert robot.watchdog_stops and robot.watchdog_stops[-1] - t0 <= robot.options.watchdog_timeout + 0.15
        finally:
            frozen.set()


def test_every_operator_command_is_journaled_with_timestamps(sim_cell, grid):
    with sim_cell() as cell:
        sup = cell.supervisor
        t0 = time.time()
        sup.run_command("reset", operator="alice")
        sup.run_command("fire", operator="mallory")
        sup.run_command("unhold", operator="bob")
        sup.run_command("load", {"job": {"name": "x", "plan": grid}}, operator="alice")
        sup.run_command("decide", {"tile": 0, "decision": "skip"}, operator="bob")
        sup.run_command("mode", {"mode": "Maintenance"}, operator="alice")
        events = [e for e in cell.journal.events() if e.kind == "command"]
        assert [(e.data["operator"], e.data["command"], e.data["ok"]) for e in events] == [
            ("alice", "reset", True), ("mallory", "fire", False), ("bob", "unhold", False), ("alice", "load", True),
            ("bob", "decide", False), ("alice", "mode", True)]
        for e in events:
            assert t0 <= e.data["received"] <= e.data["answered"] <= time.time()
            assert e.ts == e.data["received"] and e.data["message"]


def test_no_exception_escapes_and_the_laser_goes_off(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        sup, world = cell.supervisor, cell.world()
        laser = world.devices["laser"]
        start_job(cell, grid)
        firing(cell, 2)
        original = sup.devices.laser.read_state
        calls = {"n": 0}

        def buggy():
            if threading.current_thread() is sup.sequencer_thread:  # only the job thread's reads
                calls["n"] += 1
                raise KeyError("a bug in a driver")
            return original()

        sup.devices.laser.read_state = buggy
        assert cell.wait(lambda s: s == State.ABORTED, 5)
        sup.devices.laser.read_state = original
        assert not laser.emitting()
        assert sup.sequencer_thread.is_alive() and sup.monitor.thread.is_alive()
        assert any("KeyError" in e for e in sup.internal_errors)
        assert cell.journal.tile_state(sup.job.id, 2) == "in_doubt"
        # a listener that raises, and a command handler that raises, are contained too
        sup.subscribe(lambda kind, data: 1 / 0)
        sup.commands._handlers[Operator.MODE] = lambda args: {}["nope"]
        reply = sup.run_command("mode", {"mode": "Manual"})
        assert not reply["ok"] and "internal error" in reply["error"]
        assert sup.run_command("clear")["ok"]
        assert cell.wait(lambda s: s == State.STOPPED, 5)


def test_a_firing_record_the_last_check_refused_is_taken_back(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        sup, world = cell.supervisor, cell.world()
        laser = world.devices["laser"]
        original = sup.tiles.last_check
        refused = {"n": 0}

        def once(pose, since):
            if since is not None and threading.current_thread() is sup.sequencer_thread and refused["n"] == 0 \
                    and sup.machine.lock._is_owned():
                refused["n"] += 1
                return "state", "test: refused at the last moment"
            return original(pose, since)

        sup.tiles.last_check = once
        start_job(cell, grid)
        assert cell.wait(lambda s: s == State.COMPLETE, 10)
        assert refused["n"] == 1
        tiles = cell.journal.tiles(sup.job.id)
        assert [t.fired for t in tiles] == [1] * 8, "the refused attempt is not counted as fired"
        assert len(laser.shots) == 8
        assert any("not fired" in e.message for e in cell.journal.events(sup.job.id))


def test_a_link_lost_at_the_gate_leaves_the_tile_planned_not_settled(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        sup = cell.supervisor
        original = sup.tiles.gate
        lost = {"seq": None}

        def link_lost(pose):
            if threading.current_thread() is sup.sequencer_thread and lost["seq"] is None and sup.tiles.current == 2:
                lost["seq"] = sup.tiles.current
                raise DeviceUnavailable("robot: no RTDE link to the robot controller (test)")
            return original(pose)

        sup.tiles.gate = link_lost
        start_job(cell, grid)
        assert cell.wait(lambda s: s == State.ABORTED, 10)
        sup.flush()
        assert lost["seq"] == 2
        assert cell.journal.tile_state(sup.job.id, 2) == "planned", "a resting job has no tile settled"
        assert sup.faults[-1]["cause"] == "device_link"


def test_a_tile_left_firing_is_never_fired_again_unasked(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        sup, world = cell.supervisor, cell.world()
        laser = world.devices["laser"]
        start_job(cell, grid)
        firing(cell, 1)
        cell.command("hold")
        assert cell.wait(lambda s: s == State.HELD, 5)
        cell.journal.tile(sup.job.id, 5, "firing")  # as if an outcome had been lost
        cell.command("unhold")
        assert wait_for(lambda: sup.job.phase == "decisions", 5)
        assert cell.journal.tile_state(sup.job.id, 5) == "in_doubt"
        cell.command("decide", tile=5, decision="skip")
        assert cell.wait(lambda s: s == State.COMPLETE, 10)
        assert all(nearest_tile(sup.job.plan, s.pose) != 5 for s in laser.shots)


def test_door_opened_while_unsuspending_ends_suspended_again(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        sup, world = cell.supervisor, cell.world()
        start_job(cell, grid)
        firing(cell, 1)
        world.inject("air_low", duration=10)
        assert cell.wait(lambda s: s == State.SUSPENDED, 5)
        assert wait_for(lambda: not world.devices["enclosure"].faults.active("air_low"), 5)

        def open_door(kind, data):
            if kind == "state" and data["state"] == "Unsuspending":
                world.inject("door_open")

        sup.subscribe(open_door)
        monitor_turns(sup.monitor, 20)
        cell.command("unsuspend")
        assert cell.wait(lambda s: s == State.SUSPENDED, 5)
        monitor_turns(sup.monitor, 40)
        assert sup.machine.state == State.SUSPENDED
        assert not world.devices["laser"].emitting()


def test_protective_stop_holds_and_unhold_recovers(sim_cell, grid):
    with sim_cell(SLOW) as cell:
        sup, world = cell.supervisor, cell.world()
        start_job(cell, grid)
        firing(cell, 2)
        world.inject("robot_protective_stop")
        assert cell.wait(lambda s: s == State.HELD, 5)
        assert not world.devices["laser"].emitting()
        for t in cell.journal.tiles(sup.job.id):
            if t.state == "in_doubt":
                cell.command("decide", tile=t.seq, decision="skip")
        cell.command("unhold")
        assert cell.wait(lambda s: s == State.COMPLETE, 10), (sup.machine.state, sup.faults, sup.internal_errors)
        sup.flush()
        assert [f["cause"] for f in sup.faults] == ["robot_protective_stop"]


def test_a_stalled_move_times_out_in_scaled_time(sim_cell, grid):
    with sim_cell(SLOW, "limits.move_timeout=10") as cell:
        sup, world = cell.supervisor, cell.world()
        start_job(cell, grid)
        firing(cell, 1)
        world.inject("move_stall")
        t0 = time.monotonic()
        assert cell.wait(lambda s: s == State.ABORTED, 5)
        assert time.monotonic() - t0 < 1.0  # (2 d/v + 2 + 10 s) x 0.01
        sup.flush()
        assert sup.faults[-1]["cause"] == "move_timeout"


def test_a_whole_job_has_no_fault_at_all(sim_cell, grid):
    with sim_cell() as cell:
        start_job(cell, grid)
        assert cell.wait(lambda s: s == State.COMPLETE, 10)
        cell.supervisor.flush()
        assert cell.supervisor.faults == [], "no spurious trip at Start or Complete (the door lock)"
        assert cell.supervisor.internal_errors == []
