"""The Robot Protocol contract, run against the in-memory fake and against the real ur-rtde driver
on the emulated UR controller: the same assertions, so the supervisor can rely on either."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest

from cellctl.core import geometry
from cellctl.core.errors import CellError, DeviceFault, DeviceUnavailable
from cellctl.core.types import RobotState
from cellctl.runtime.config import load_config
from drivers.base import Robot
from fakes.compose import open_configured, sim_context
from fakes.ur_cell import TIME_SCALE, offset, ur_cells
from fakes.ur_cell import wait_for as wait_until


@dataclass
class Cell:
    name: str
    robot: Any
    inject: Callable[..., None]
    limits: Any
    wait_until: Callable[..., Any]
    time_scale: float

    def state(self) -> RobotState:
        return self.robot.read_state()

    def wait_still(self, timeout: float = 10.0) -> RobotState:
        return self.wait_until(lambda: (lambda s: s if not s.moving else None)(self.state()), timeout,
                               what="the arm to stand still")

    def settled_at(self, target) -> bool:
        s = self.state()
        dp, angle = geometry.pose_distance(s.tcp_pose, target)
        return not s.moving and dp <= self.limits.settle_tolerance and math.degrees(angle) <= self.limits.settle_angle


@pytest.fixture(params=["fake", "ur-rtde"])
def cell(request) -> Any:
    if request.param == "fake":
        loaded = load_config(None, [f"sim.time_scale={TIME_SCALE}", 'devices.robot="fake://"'])
        robot = open_configured("robot", loaded.config, sim_context(loaded.config, loaded.base_dir))
        robot.connect()
        yield Cell("fake", robot, robot.inject, loaded.config.limits, wait_until, TIME_SCALE)
        robot.close()
        return
    pytest.importorskip("rtde_control")
    with ur_cells() as make:
        robot, emu = make("driver.robot.power_on_after_estop=true")
        yield Cell("ur-rtde", robot, emu.inject, robot.limits, wait_until, TIME_SCALE)


def test_satisfies_the_protocol_and_reports_a_ready_arm(cell):
    assert isinstance(cell.robot, Robot)
    s = cell.state()
    assert isinstance(s, RobotState) and len(s.tcp_pose) == 6
    assert (s.moving, s.mode, s.safety, s.protective_stop, s.emergency_stop) == (False, "running", "normal", False, False)
    assert abs(s.timestamp - time.monotonic()) < 1.0


def test_linear_moves_reach_and_settle_at_their_targets(cell):
    start = cell.state().tcp_pose
    for target in (offset(start, dy=0.03), offset(start, dy=0.03, dz=-0.02), start):
        cell.robot.move_linear(target, cell.limits.speed, cell.limits.acceleration)
        assert cell.state().moving, "a started move reports moving at once"
        cell.wait_until(lambda target=target: cell.settled_at(target), 10, what="settled at the target")


def test_stop_mid_move_halts_short_of_the_target_and_is_idempotent(cell):
    start = cell.state().tcp_pose
    target = offset(start, dy=0.3)
    cell.robot.move_linear(target, 0.1, cell.limits.acceleration)
    time.sleep(0.2)
    cell.robot.stop()
    cell.robot.stop()
    s = cell.wait_still()
    travelled, _ = geometry.pose_distance(start, s.tcp_pose)
    assert 0.0 < travelled < 0.2, "stopped part way"
    cell.robot.stop()  # stopping a standing arm is fine too
    assert not cell.state().moving


def test_unreachable_poses_are_reported_and_refused_before_any_motion(cell):
    start = cell.state().tcp_pose
    assert cell.robot.check_reachable(offset(start, dz=-0.05)) is None
    far = (3.0, 0.0, 0.5, 0.0, math.pi, 0.0)
    reason = cell.robot.check_reachable(far)
    assert isinstance(reason, str) and reason
    with pytest.raises(DeviceFault, match="refused") as refused:
        cell.robot.move_linear(far, cell.limits.speed, cell.limits.acceleration)
    assert type(refused.value) is DeviceFault, "the same error from every Robot: the supervisor handles DeviceFault"
    time.sleep(0.1)
    s = cell.state()
    assert not s.moving and geometry.pose_distance(start, s.tcp_pose)[0] < 1e-6


def test_protective_stop_mid_move_is_reported_refuses_moves_and_recovers(cell):
    start = cell.state().tcp_pose
    target = offset(start, dy=0.3)
    cell.robot.move_linear(target, 0.1, cell.limits.acceleration)
    cell.inject("robot_protective_stop", at=0.4)
    s = cell.wait_until(lambda: (lambda s: s if s.protective_stop else None)(cell.state()), 5, what="the protective stop")
    assert s.safety == "protective_stop" and not s.emergency_stop
    s = cell.wait_still()
    assert geometry.pose_distance(s.tcp_pose, target)[0] > 0.1, "the arm froze short of the target"
    with pytest.raises(DeviceFault):
        cell.robot.move_linear(start, cell.limits.speed, cell.limits.acceleration)
    cell.robot.recover()
    s = cell.state()
    assert (s.safety, s.protective_stop) == ("normal", False)
    cell.robot.move_linear(start, cell.limits.speed, cell.limits.acceleration)
    cell.wait_until(lambda: cell.settled_at(start), 10, what="moving again after recovery")


def test_emergency_stop_blocks_recovery_until_released(cell):
    cell.inject("robot_estop", duration=1.0)  # simulated seconds: released after 1.0 * cell.time_scale s
    s = cell.wait_until(lambda: (lambda s: s if s.emergency_stop else None)(cell.state()), 5, what="the e-stop")
    assert s.safety == "emergency_stop"
    with pytest.raises(DeviceFault):
        cell.robot.move_linear(offset(s.tcp_pose, dz=-0.02), cell.limits.speed, cell.limits.acceleration)
    with pytest.raises(DeviceFault):
        cell.robot.recover()
    time.sleep(1.0 * cell.time_scale + 0.2)  # released; the fake latches the stop until recover()
    cell.robot.recover()
    s = cell.state()
    assert (s.mode, s.safety, s.emergency_stop) == ("running", "normal", False)
    target = offset(s.tcp_pose, dz=-0.02)
    cell.robot.move_linear(target, cell.limits.speed, cell.limits.acceleration)
    cell.wait_until(lambda: cell.settled_at(target), 10, what="moving after the e-stop")


def test_a_dropped_link_is_reported_and_recover_restores_it(cell):
    cell.inject("robot_link_down", duration=0.5)
    cell.wait_until(lambda: _raises(cell.state, DeviceUnavailable), 5, what="the link drop to be reported")
    with pytest.raises(DeviceUnavailable):
        cell.robot.move_linear((0.5, 0.0, 0.5, 0.0, math.pi, 0.0), cell.limits.speed, cell.limits.acceleration)
    time.sleep(0.6)
    cell.robot.recover()
    s = cell.state()
    target = offset(s.tcp_pose, dz=-0.02)
    cell.robot.move_linear(target, cell.limits.speed, cell.limits.acceleration)
    cell.wait_until(lambda: cell.settled_at(target), 10, what="moving after the link returned")


def test_the_arm_stops_when_watchdog_kicks_stop(cell):
    start = cell.state().tcp_pose
    target = offset(start, dy=0.5)
    cell.robot.kick_watchdog()
    cell.robot.move_linear(target, 0.1, cell.limits.acceleration)
    cell.robot.kick_watchdog()
    s = cell.wait_until(lambda: (lambda s: s if not s.moving else None)(cell.state()), 10, what="the watchdog stop")
    assert geometry.pose_distance(s.tcp_pose, target)[0] > 0.2, "stopped well before the target"
    # after a watchdog stop, recover() makes the arm usable again (on a UR it restarts the script)
    cell.robot.recover()
    back = offset(s.tcp_pose, dz=-0.02)
    cell.robot.move_linear(back, cell.limits.speed, cell.limits.acceleration)
    cell.wait_until(lambda: cell.settled_at(back), 10, what="moving after the watchdog stop")


def test_moves_are_refused_without_remote_control(cell):
    cell.inject("not_remote", duration=5.0)
    s = cell.state()
    with pytest.raises(DeviceFault, match="remote control"):
        cell.robot.move_linear(offset(s.tcp_pose, dz=-0.02), cell.limits.speed, cell.limits.acceleration)


def test_a_stalled_move_keeps_moving_until_stopped(cell):
    start = cell.state().tcp_pose
    cell.inject("move_stall", duration=30.0)
    cell.robot.move_linear(offset(start, dz=-0.03), cell.limits.speed, cell.limits.acceleration)
    time.sleep(0.3)
    s = cell.state()
    assert s.moving and geometry.pose_distance(start, s.tcp_pose)[0] < 1e-3
    cell.robot.stop()
    cell.wait_still()


def _raises(fn: Callable[[], Any], exc: type[BaseException]) -> bool:
    try:
        fn()
    except exc:
        return True
    except CellError:
        return False
    return False
