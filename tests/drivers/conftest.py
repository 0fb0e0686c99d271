"""Fixtures for the robot drivers: an emulated UR controller (child process) with the real
ur-rtde driver connected to it, and the in-memory fake robot, on the same cell config."""

from __future__ import annotations

import time
from typing import Any, Callable

import pytest

from cellctl.config import load_config
from drivers.registry import DriverContext, open_device
from fakes.world import SimWorld

TIME_SCALE = 0.25  # simulated motion runs four times faster than real time


def wait_until(pred: Callable[[], Any], timeout: float = 5.0, poll: float = 0.01, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


@pytest.fixture(name="wait_until")
def wait_until_fixture() -> Callable[..., Any]:
    """``wait_until(pred, timeout, what=...)``: poll until ``pred()`` is truthy, return its value."""
    return wait_until


@pytest.fixture
def time_scale() -> float:
    return TIME_SCALE


@pytest.fixture
def ur_cell():
    """``ur_cell(*config_overrides, host=, connect=, **emulator_settings) -> (robot, emulator)``;
    everything it made is closed and stopped at the end of the test."""
    pytest.importorskip("rtde_control")
    from fakes.ur_controller import URControllerEmulator

    made: list[Any] = []

    def make(*overrides: str, host: str = "127.0.0.1", connect: bool = True, **emulator: Any):
        loaded = load_config(None, [f"sim.time_scale={TIME_SCALE}", f'devices.robot="ur-rtde://{host}"', *overrides])
        ctx = DriverContext(loaded.config, base_dir=loaded.base_dir)
        emu = URControllerEmulator(loaded.config, SimWorld.of(ctx), host=host, **{"unlock_delay": 0.4, **emulator})
        emu.start()
        made.append(emu)
        robot = open_device("robot", ctx)
        made.append(robot)
        if connect:
            robot.connect()
        return robot, emu

    yield make
    for obj in reversed(made):
        if hasattr(obj, "close"):
            obj.close()
        else:
            obj.stop()


@pytest.fixture
def fake_cell():
    def make(*overrides: str):
        loaded = load_config(None, [f"sim.time_scale={TIME_SCALE}", 'devices.robot="fake://"', *overrides])
        ctx = DriverContext(loaded.config, base_dir=loaded.base_dir)
        robot = open_device("robot", ctx)
        robot.connect()
        return robot, loaded.config

    return make
