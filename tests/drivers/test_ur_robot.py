"""The ur-rtde robot driver, through the real ur-rtde client, against the emulated UR controller."""

from __future__ import annotations

import math
import sys
import threading
import time

import numpy as np
import pytest

from cellctl.core import geometry
from cellctl.core.errors import (
    ConfigError,
    DeviceFault,
    DeviceTimeout,
    DeviceUnavailable,
)
from cellctl.runtime.config import load_config
from drivers import ur_robot
from drivers.registry import DriverContext, parse_url
from fakes.compose import open_configured
from fakes.ur_cell import TIME_SCALE, link_held, move_to, offset, settle_error, ur_cells
from fakes.ur_cell import wait_for as wait_until


@pytest.fixture
def ur_cell():
    """``ur_cell(*config_overrides, host=, connect=, **emulator_settings) -> (robot, emulator)``."""
    pytest.importorskip("rtde_control")
    with ur_cells() as make:
        yield make


CELL = load_config(None).config  # the simulated cell: the laser TCP and the limits the driver is given


def emu_pose(emu) -> np.ndarray:
    return np.asarray(emu.state()["tcp_pose"])


# --- configuration ----------------------------------------------------------------------------------


def test_options_come_from_the_driver_table_and_are_checked():
    loaded = load_config(None, ['devices.robot="ur-rtde://10.0.0.2"', "driver.robot.watchdog_min_frequency=5",
                                'driver.robot.flags=["upload_script", "verbose"]'])
    robot = open_configured("robot", loaded.config)
    assert robot.host == "10.0.0.2"
    assert robot.options.watchdog_min_frequency == 5 and robot.options.flags == ("upload_script", "verbose")
    assert robot.payload == loaded.config.limits.payload
    assert np.allclose(robot.T_flange_tool, loaded.config.T_flange_laser)
    for bad, message in (("driver.robot.nope=1", "unknown key"), ('driver.robot.flags=["fast"]', "flags"),
                         ("driver.robot.frequency=900", "frequency")):
        with pytest.raises(ConfigError, match=message):
            load_config(None, ['devices.robot="ur-rtde://10.0.0.2"', bad])


def test_a_url_without_host_is_a_config_error():
    with pytest.raises(ConfigError, match="address"):
        ur_robot.URRobot(parse_url("ur-rtde://"), None, DriverContext())


def test_a_missing_sdk_names_the_package(monkeypatch):
    loaded = load_config(None, ['devices.robot="ur-rtde://127.0.0.1"'])
    robot = open_configured("robot", loaded.config)
    monkeypatch.setitem(sys.modules, "rtde_control", None)
    with pytest.raises(DeviceUnavailable, match="ur-rtde"):
        robot.connect()


def test_connect_fails_fast_when_no_controller_answers():
    loaded = load_config(None, ['devices.robot="ur-rtde://127.0.0.5"', "driver.robot.connect_timeout=1.0"])
    robot = open_configured("robot", loaded.config)
    t0 = time.monotonic()
    with pytest.raises(DeviceUnavailable, match="dashboard"):
        robot.connect()
    assert time.monotonic() - t0 < 2.0
    robot.close()


# --- connect, tool, moves ---------------------------------------------------------------------------------


def test_connect_starts_the_control_script_with_the_laser_tcp_and_close_releases_it(ur_cell):
    robot, emu = ur_cell()
    state = emu.state()
    assert state["program"] == "rtde_control" and state["runtime_state"] == "PLAYING"
    assert state["connections"]["rtde"] == 2 and state["connections"]["script"] == 1
    assert state["tcp_offset"] == pytest.approx(geometry.matrix_to_pose(CELL.T_flange_laser), abs=1e-9)
    assert state["payload"] == pytest.approx(robot.limits.payload)
    robot.close()
    robot.close()
    state = wait_until(lambda: (lambda s: s if s["connections"]["rtde"] == 0 else None)(emu.state()), 5,
                       what="the RTDE sessions to close")
    assert state["runtime_state"] == "STOPPED", "closing stops the control script, so the arm cannot move on"
    with pytest.raises(DeviceUnavailable):
        robot.read_state()


def test_set_tool_moves_the_reported_tcp_along_the_flange_z(ur_cell):
    robot, emu = ur_cell()
    before = np.asarray(robot.read_state().tcp_pose)
    T = np.eye(4)
    T[2, 3] = 0.20
    robot.set_tool(T, 3.5)
    state = emu.state()
    assert state["tcp_offset"] == pytest.approx([0, 0, 0.2, 0, 0, 0]) and state["payload"] == pytest.approx(3.5)
    old_z = CELL.T_flange_laser[2, 3]
    tool_z = geometry.pose_to_matrix(before)[:3, 2]
    expected = before[:3] + (0.20 - old_z) * tool_z
    wait_until(lambda: np.allclose(robot.read_state().tcp_pose[:3], expected, atol=1e-6), 2, what="the new TCP in RTDE data")


def test_a_sequence_of_moves_settles_at_each_target(ur_cell):
    robot, emu = ur_cell()
    start = robot.read_state().tcp_pose
    square = [offset(start, dy=0.04), offset(start, dy=0.04, dz=-0.04), offset(start, dz=-0.04), start]
    for target in square:
        robot.move_linear(target, robot.limits.speed, robot.limits.acceleration)
        assert settle_error(robot, target) == "still moving", "no firing while the arm moves"
        state = move_to(robot, target)  # blocks until still, then checks the settle tolerance
        assert settle_error(robot, target, state) is None
        assert emu_pose(emu)[:3] == pytest.approx(target[:3], abs=robot.limits.settle_tolerance)
    assert emu.state()["counters"]["moves"] == 8


def test_async_progress_counts_operations(ur_cell):
    robot, _ = ur_cell()
    start = robot.read_state().tcp_pose
    before = robot.move_progress()
    robot.move_linear(offset(start, dz=-0.03), robot.limits.speed, robot.limits.acceleration)
    p = robot.move_progress()
    assert p.running and p.operation_id == (before.operation_id + 1) % 128
    wait_until(lambda: not robot.read_state().moving, 5)
    assert not robot.move_progress().running


def test_a_pose_checked_just_before_the_move_is_not_checked_twice(ur_cell):
    robot, emu = ur_cell()
    start = robot.read_state().tcp_pose
    target = offset(start, dz=-0.02)
    commands = emu.state()["counters"]["commands"]
    assert robot.check_reachable(target) is None
    assert emu.state()["counters"]["commands"] == commands + 3  # safety limits, has-solution, IK
    move_to(robot, target)
    assert emu.state()["counters"]["commands"] == commands + 4, "only the moveL itself"
    move_to(robot, start)  # not checked beforehand: checked by move_linear itself
    assert emu.state()["counters"]["commands"] == commands + 8
    robot.check_reachable(target)
    move_to(robot, offset(start, dz=-0.01))  # another pose than the one checked
    assert emu.state()["counters"]["commands"] == commands + 15


def test_unreachable_poses_are_refused_before_any_motion(ur_cell):
    robot, emu = ur_cell("driver.robot.max_joint_change=1.0")
    start = robot.read_state().tcp_pose
    moves = emu.state()["counters"]["moves"]
    cases = {
        "out of reach": (3.0, 0.0, 0.5, 0.0, math.pi, 0.0),
        "below the safety plane": offset(start, dz=-(start[2] - CELL.limits.workspace_min[2]) - 0.05),
        # same point, tool turned 90 degrees about its axis: wrist 3 must swing more than 1 rad
        "joint swing": tuple(start[:3]) + tuple(geometry.matrix_to_rotvec(
            geometry.pose_to_matrix(start)[:3, :3] @ geometry.rotvec_to_matrix([0, 0, math.pi / 2]))),
    }
    reasons = {name: robot.check_reachable(pose) for name, pose in cases.items()}
    assert "safety limits" in reasons["out of reach"]
    assert "safety limits" in reasons["below the safety plane"]
    assert "joint 6" in reasons["joint swing"]
    for pose in cases.values():
        with pytest.raises(DeviceFault, match="refused"):
            robot.move_linear(pose, robot.limits.speed, robot.limits.acceleration)
    state = emu.state()
    assert state["counters"]["moves"] == moves and not state["moving"]
    assert state["runtime_state"] == "PLAYING", "get_inverse_kin never ran on a pose without a solution"
    assert emu_pose(emu)[:3] == pytest.approx(start[:3], abs=1e-9)


# --- faults --------------------------------------------------------------------------------------------


def test_a_protective_stop_mid_move_is_reported_and_recover_waits_out_the_unlock_delay(ur_cell):
    robot, emu = ur_cell(unlock_delay=2.0)  # simulated seconds: 0.5 s here
    start = robot.read_state().tcp_pose
    target = offset(start, dy=0.3)
    stop_mid_move = threading.Thread(target=lambda: (  # on the event, not on a time: holds on a busy host
        wait_until(lambda: emu.state()["moving"], 10, what="the move to start"), emu.inject("robot_protective_stop")))
    stop_mid_move.start()
    try:
        with pytest.raises(DeviceFault, match="protective stop"):
            move_to(robot, target, speed=0.1)
    finally:
        stop_mid_move.join()
    s = wait_until(lambda: (lambda s: s if not s.moving else None)(robot.read_state()), 2, what="the arm to stop")
    assert s.protective_stop and s.safety == "protective_stop"
    assert emu.state()["runtime_state"] == "STOPPED"
    with pytest.raises(DeviceFault, match="protective stop"):
        robot.move_linear(start, robot.limits.speed, robot.limits.acceleration)
    with pytest.raises(DeviceFault, match="protective stop"):
        robot.check_reachable(start)
    t0 = time.monotonic()
    robot.recover()
    assert time.monotonic() - t0 > 0.2, "UR refuses the unlock until the delay has passed"
    state = emu.state()
    assert state["safety_mode"] == "NORMAL" and state["runtime_state"] == "PLAYING"
    assert state["tcp_offset"] == pytest.approx(geometry.matrix_to_pose(CELL.T_flange_laser), abs=1e-9)
    move_to(robot, start)


def test_a_dropped_link_is_reported_and_reconnect_restores_the_session(ur_cell):
    robot, emu = ur_cell()
    robot.set_digital_output(1, True)  # an rtde_io session too: it must survive the drop
    started = emu.state()["program_log"].count("started rtde_control")
    emu.inject("robot_link_down", duration=1.0)
    wait_until(lambda: emu.state()["connections"]["rtde"] == 0, 2)
    t_drop = time.monotonic()
    wait_until(lambda: _raises(robot.read_state), 2, what="the drop to be reported")
    assert time.monotonic() - t_drop <= robot.options.stale_after + 0.3, "reported within about stale_after"
    with pytest.raises(DeviceUnavailable, match="link|no RTDE data"):
        robot.read_state()
    with pytest.raises(DeviceUnavailable):
        robot.kick_watchdog()
    with pytest.raises(DeviceUnavailable):
        robot.move_linear(offset(emu_pose(emu), dz=-0.01), robot.limits.speed, robot.limits.acceleration)
    time.sleep(1.0 * TIME_SCALE + 0.1)
    robot.reconnect()
    state = emu.state()
    assert state["program_log"].count("started rtde_control") == started + 1
    assert state["tcp_offset"] == pytest.approx(geometry.matrix_to_pose(CELL.T_flange_laser), abs=1e-9)
    start = robot.read_state().tcp_pose
    move_to(robot, offset(start, dz=-0.02))
    robot.set_digital_output(2, True)
    assert emu.state()["digital_out"] & 0b100


def test_after_a_drop_the_driver_reconnects_by_itself(ur_cell):
    robot, emu = ur_cell("driver.robot.relink_grace=0.3", "driver.robot.backoff_min=0.2")
    started = emu.state()["program_log"].count("started rtde_control")
    emu.inject("robot_link_down", duration=2.0)  # 0.5 s real
    wait_until(lambda: _raises(robot.read_state), 2, what="the drop to be reported")
    assert any(t.name == "ur-reconnect" for t in threading.enumerate())
    wait_until(lambda: not any(t.name == "ur-reconnect" for t in threading.enumerate()), 6,
               poll=0.05, what="the background reconnect to finish")
    state = robot.read_state()  # nobody called recover() or reconnect()
    assert state.mode == "running"
    emu_state = emu.state()
    assert emu_state["program_log"].count("started rtde_control") == started + 1
    assert emu_state["tcp_offset"] == pytest.approx(geometry.matrix_to_pose(CELL.T_flange_laser), abs=1e-9)
    move_to(robot, offset(state.tcp_pose, dz=-0.02))


def test_a_silent_link_is_reported_as_stale_data_and_recovers_by_itself(ur_cell):
    robot, emu = ur_cell()
    emu.inject("robot_link_silent", duration=2.0)  # 0.5 s real: sessions open, nothing flows
    t0 = time.monotonic()
    with pytest.raises(DeviceUnavailable, match="no RTDE data"):
        wait_until(lambda: robot.read_state() and False, 1.0)
    assert time.monotonic() - t0 < robot.options.stale_after + 0.3
    assert emu.state()["connections"]["rtde"] == 2, "nothing was closed"
    time.sleep(0.6)
    start = robot.read_state().tcp_pose  # data flows again on the same sessions
    move_to(robot, offset(start, dz=-0.02))


def test_a_command_caught_by_a_lost_link_gives_up_at_its_deadline_and_the_rest_fail_fast(ur_cell):
    robot, emu = ur_cell("driver.robot.command_timeout=0.3")
    start = robot.read_state().tcp_pose
    emu.inject("robot_link_silent", duration=6.0)  # 1.5 s real: ur-rtde's sendCommand would wait 300 s
    time.sleep(0.02)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="did not return within 0.3"):
        robot.session.lock.acquire()
        try:
            robot._reach_reason_locked(offset(start, dz=-0.01), robot.session.sample())
        finally:
            robot.session.lock.release()
    assert time.monotonic() - t0 < 1.0
    t0 = time.monotonic()
    with pytest.raises(DeviceUnavailable):
        robot.move_linear(offset(start, dz=-0.01), robot.limits.speed, robot.limits.acceleration)
    with pytest.raises(DeviceUnavailable):
        robot.stop()  # dashboard fallback: the controller is silent too
    with pytest.raises(DeviceUnavailable):
        robot.kick_watchdog()  # reported to the interlock monitor, not blocked
    assert time.monotonic() - t0 < 2.0, "nothing queues behind the stuck call"
    wait_until(lambda: not _raises(robot.read_state), 5, poll=0.05, what="the link to return")
    wait_until(lambda: robot.session.calls is not None and robot.session.calls.wedged_since is None, 5, poll=0.05,
               what="the stuck call to return")
    move_to(robot, offset(start, dz=-0.01))


def test_reconnect_gives_up_within_its_timeout_while_the_link_stays_down(ur_cell):
    robot, emu = ur_cell("driver.robot.reconnect_timeout=0.5")
    emu.inject("robot_link_down", duration=40.0)
    wait_until(lambda: _raises(robot.read_state), 2)
    t0 = time.monotonic()
    with pytest.raises(DeviceUnavailable, match="reconnect"):
        robot.reconnect()
    assert time.monotonic() - t0 < 3.0
    emu.faults.clear("robot_link_down")
    robot.reconnect()
    assert robot.read_state().mode == "running"


def test_closing_while_the_link_is_down_keeps_rtde_io_alive_until_it_can_reconnect(ur_cell):
    robot, emu = ur_cell()
    robot.set_digital_output(0, True)
    emu.inject("robot_link_down", duration=40.0)
    wait_until(lambda: _raises(robot.read_state), 2)
    robot.close()  # rtde_io's destructor would throw (std::terminate) here: it is quarantined instead
    assert ur_robot.release_quarantined() == 1
    emu.faults.clear("robot_link_down")
    wait_until(lambda: ur_robot.release_quarantined() == 0, 5, poll=0.1, what="the quarantined rtde_io to reconnect")


def test_the_watchdog_stops_the_arm_when_kicks_stop_and_recover_restarts_the_script(ur_cell):
    robot, emu = ur_cell("driver.robot.watchdog_min_frequency=4")
    start = robot.read_state().tcp_pose
    target = offset(start, dy=0.4)
    robot.move_linear(target, 0.1, robot.limits.acceleration)
    for _ in range(5):
        robot.kick_watchdog()
        time.sleep(0.1)
    assert emu.state()["runtime_state"] == "PLAYING", "kicks at 10 Hz keep a 4 Hz watchdog happy"
    state = wait_until(lambda: (lambda s: s if s["runtime_state"] == "STOPPED" else None)(emu.state()), 2)
    assert "watchdog" in state["last_stop_reason"]
    wait_until(lambda: not emu.state()["moving"], 2)
    assert emu_pose(emu)[1] < target[1] - 0.1, "stopped well short of the target"
    with pytest.raises(DeviceFault, match="control script is not running"):
        robot.move_linear(start, robot.limits.speed, robot.limits.acceleration)
    robot.recover()
    assert emu.state()["runtime_state"] == "PLAYING" and emu.state()["watchdog"] is None
    move_to(robot, start)
    robot.kick_watchdog()
    assert emu.state()["watchdog"] == ["input_int_register_0", 4.0], "armed again on the first kick"


def test_after_an_emergency_stop_the_arm_must_be_powered_on(ur_cell):
    robot, emu = ur_cell()
    emu.inject("robot_estop", duration=1.0)
    wait_until(lambda: robot.read_state().emergency_stop, 2)
    with pytest.raises(DeviceFault, match="emergency stop is still engaged"):
        robot.recover()
    wait_until(lambda: not robot.read_state().emergency_stop, 2)
    assert robot.read_state().mode == "power_off"
    with pytest.raises(DeviceFault, match="power it on"):
        robot.recover()
    # with power_on_after_estop the driver powers on and releases the brakes itself
    robot.options = robot.options.model_copy(update={"power_on_after_estop": True})
    robot.recover()
    assert (robot.read_state().mode, emu.state()["runtime_state"]) == ("running", "PLAYING")


def test_remote_control_is_checked_at_connect_and_before_moves(ur_cell):
    robot, emu = ur_cell(connect=False)
    emu.inject("not_remote", duration=4.0)  # 1 s real
    with pytest.raises(DeviceFault, match="remote control"):
        robot.connect()
    time.sleep(1.1)
    robot.connect()
    emu.inject("not_remote", duration=40.0)
    with pytest.raises(DeviceFault, match="remote control"):
        robot.move_linear(offset(robot.read_state().tcp_pose, dz=-0.01), robot.limits.speed, robot.limits.acceleration)
    assert not emu.state()["moving"]


def test_urrtde_itself_refuses_a_non_loopback_controller_in_local_control(ur_cell):
    # the emulator's own address (127.0.0.x, x >= 10) is loopback to the kernel but not to ur-rtde,
    # which only skips its remote-control check for "localhost", "127.0.0.1" and its CI address
    robot, emu = ur_cell("driver.robot.require_remote_control=false", connect=False)
    assert emu.host != "127.0.0.1"
    emu.inject("not_remote", duration=40.0)
    with pytest.raises(DeviceFault, match="ur-rtde: ur_rtde: Please enable remote control"):
        robot.connect()
    emu.faults.clear("not_remote")
    robot.connect()
    assert robot.read_state().mode == "running"


# --- stopping from other threads ---------------------------------------------------------------------------


def test_stop_from_another_thread_ends_a_blocking_move(ur_cell):
    robot, emu = ur_cell()
    start = robot.read_state().tcp_pose
    errors: list[BaseException] = []

    def job():
        try:
            move_to(robot, offset(start, dy=0.4), speed=0.1)
        except BaseException as exc:
            errors.append(exc)

    t = threading.Thread(target=job, name="job")
    t.start()
    time.sleep(0.3)
    t0 = time.monotonic()
    robot.stop()
    assert time.monotonic() - t0 < 0.5, "stop() does not wait for the move"
    t.join(5)
    assert not t.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], DeviceFault) and "from the target" in str(errors[0])
    assert not emu.state()["moving"]


def test_stop_uses_the_dashboard_when_another_call_holds_the_rtde_link(ur_cell):
    robot, emu = ur_cell()
    start = robot.read_state().tcp_pose
    robot.move_linear(offset(start, dy=0.4), 0.1, robot.limits.acceleration)
    with link_held(robot):
        t0 = time.monotonic()
        robot.stop()
        assert time.monotonic() - t0 < 0.5
    state = wait_until(lambda: (lambda s: s if not s["moving"] else None)(emu.state()), 2)
    assert state["last_stop_reason"] == "dashboard stop"


def test_the_interlock_monitors_calls_do_not_queue_behind_a_busy_link(ur_cell):
    robot, emu = ur_cell()
    robot.kick_watchdog()
    with link_held(robot):
        t0 = time.monotonic()
        robot.kick_watchdog()
        state = robot.read_state()
        assert time.monotonic() - t0 < 0.2
        assert state.mode == "running"


def test_a_stalled_move_times_out_and_is_stopped(ur_cell):
    robot, emu = ur_cell()
    emu.inject("move_stall", duration=400.0)
    with pytest.raises(DeviceTimeout, match="did not finish"):
        move_to(robot, offset(robot.read_state().tcp_pose, dz=-0.02), timeout=0.4)
    wait_until(lambda: not emu.state()["moving"], 2)


# --- digital outputs -------------------------------------------------------------------------------------------


def test_digital_outputs_are_set_and_confirmed(ur_cell):
    robot, emu = ur_cell("driver.robot.laser_output=5", "export.fire_output=5")
    robot.set_digital_output(3, True)
    assert robot.digital_output(3) and emu.state()["digital_out"] == 0b1000
    robot.set_laser_output(True)
    assert emu.state()["digital_out"] == 0b101000
    robot.set_digital_output(3, False)
    robot.set_laser_output(False)
    assert emu.state()["digital_out"] == 0 and not robot.digital_output(5)
    with pytest.raises(ValueError):
        robot.set_digital_output(8, True)


def _raises(fn) -> bool:
    try:
        fn()
    except DeviceUnavailable:
        return True
    return False
