"""The robot of a simulated cell as the real ur-rtde driver on the emulated UR controller.

For tests and benchmarks: one call starts the emulator (a child process, see
``fakes/ur_controller/emulator.py``) and opens the ``ur-rtde://`` driver on it through the registry,
as `cellctl sim` would; one call closes both again.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from cellctl.core import geometry
from cellctl.core.errors import DeviceFault, DeviceTimeout
from cellctl.runtime.config import LoadedConfig, load_config
from fakes.compose import open_configured, sim_context

TIME_SCALE = 0.25  # simulated motion four times faster than real time: short tests, real handshakes
UNLOCK_DELAY = 0.4  # simulated seconds before a protective stop may be unlocked (UR: 5)


def ur_config(overrides: tuple[str, ...] | list[str] = (), host: str = "127.0.0.1",
              time_scale: float = TIME_SCALE) -> LoadedConfig:
    """The simulated cell with its robot on ``ur-rtde://host``."""
    return load_config(None, [f"sim.time_scale={time_scale}", f'devices.robot="ur-rtde://{host}"', *overrides])


class URCell:
    """Emulator started and the driver constructed (and, unless ``connect=False``, connected);
    ``close()`` closes the driver and stops the emulator. The emulator takes a free loopback
    address of its own unless ``host`` names one; the driver's URL is set to it. Keyword arguments
    are emulator ``Settings`` (``unlock_delay``, ``home_q``, ...)."""

    def __init__(self, *overrides: str, host: str = "auto", connect: bool = True,
                 time_scale: float = TIME_SCALE, **emulator: Any) -> None:
        self._overrides = overrides
        self._time_scale = time_scale
        self.loaded = ur_config(overrides, "127.0.0.1" if host == "auto" else host, time_scale)
        self.config = self.loaded.config
        self.ctx = sim_context(self.config, self.loaded.base_dir)
        self.world = self.ctx.shared["sim_world"]
        self.host = host
        self._connect = connect
        self._emulator_settings = {"unlock_delay": UNLOCK_DELAY, **emulator}
        self.emulator: Any = None
        self.robot: Any = None

    def start(self) -> "URCell":
        from fakes.ur_controller import URControllerEmulator

        try:
            self.emulator = URControllerEmulator(self.config, self.world, host=self.host, **self._emulator_settings)
            self.emulator.start()
            if self.emulator.host != self.host:  # chosen free: the driver is told where
                self.host = self.emulator.host
                self.loaded = ur_config(self._overrides, self.host, self._time_scale)
                self.config = self.loaded.config
            self.robot = open_configured("robot", self.config, self.ctx)
            if self._connect:
                self.robot.connect()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        if self.robot is not None:
            self.robot.close()
        if self.emulator is not None:
            self.emulator.stop()

    def __enter__(self) -> "URCell":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextmanager
def ur_cells() -> Iterator[Callable[..., tuple[Any, Any]]]:
    """``make(*overrides, host=, connect=, **emulator_settings) -> (robot, emulator)``, as often
    as needed; every cell made is closed on exit (a pytest fixture is one ``with`` around it)."""
    made: list[URCell] = []

    def make(*overrides: str, **kw: Any) -> tuple[Any, Any]:
        cell = URCell(*overrides, **kw).start()
        made.append(cell)
        return cell.robot, cell.emulator

    try:
        yield make
    finally:
        for cell in reversed(made):
            cell.close()


def offset(pose: Any, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> tuple[float, ...]:
    """``pose`` moved by (dx, dy, dz) in the base frame, orientation kept."""
    p = list(pose)
    p[0] += dx
    p[1] += dy
    p[2] += dz
    return tuple(p)


@contextmanager
def link_held(robot: Any) -> Iterator[None]:
    """Another thread holds the driver's RTDE link (as a long command would) for the block."""
    import threading

    held, release = threading.Event(), threading.Event()

    def hold() -> None:
        with robot.session.lock:
            held.set()
            release.wait(10)

    t = threading.Thread(target=hold, name="link-held")
    t.start()
    held.wait(5)
    try:
        yield
    finally:
        release.set()
        t.join()


def move_to(robot: Any, pose: Any, speed: float | None = None, acceleration: float | None = None,
            timeout: float | None = None, settle: bool = True) -> Any:
    """Blocking linear move, as the supervisor's tile loop moves: start it, wait until the arm
    stands still within ``timeout`` (default ``limits.move_timeout``), then (``settle``) require
    the settle tolerance; returns the RobotState it settled in."""
    limits = robot.limits
    robot.move_linear(pose, limits.speed if speed is None else speed, limits.acceleration if acceleration is None else acceleration)
    deadline = time.monotonic() + (limits.move_timeout if timeout is None else timeout)
    still_since: float | None = None
    while True:
        state = robot.read_state()
        now = time.monotonic()
        if state.protective_stop or state.emergency_stop:
            raise DeviceFault(f"move interrupted: {state.safety.replace('_', ' ')}", device="robot")
        if not state.moving:
            error = settle_error(robot, pose, state) if settle else None
            if error is None:
                return state
            # rtde_receive and rtde_control are separate streams: the pose may lag the "done"
            # of the move by a package or two, so "stopped short" needs to persist a moment
            still_since = now if still_since is None else still_since
            if now - still_since > robot.options.settle_grace:
                raise DeviceFault(f"arm stopped {error} from the target", device="robot")
        else:
            still_since = None
        if now > deadline:
            robot.stop()
            raise DeviceTimeout(f"move to {list(pose)} did not finish within its deadline; stopped", device="robot")
        time.sleep(0.002)


def settle_error(robot: Any, target: Any = None, state: Any = None) -> str | None:
    """None when the arm stands still within ``limits.settle_tolerance`` and ``settle_angle`` of
    ``target`` (default: the last pose commanded), else what is off."""
    target = robot.target if target is None else tuple(target)
    if target is None:
        return "no target commanded"
    state = robot.read_state() if state is None else state
    if state.moving:
        return "still moving"
    dp, angle = geometry.pose_distance(state.tcp_pose, target)
    if dp > robot.limits.settle_tolerance or math.degrees(angle) > robot.limits.settle_angle:
        return f"{dp * 1000:.2f} mm / {math.degrees(angle):.3f} deg"
    return None


def wait_for(pred: Callable[[], Any], timeout: float = 5.0, poll: float = 0.01, what: str = "condition") -> Any:
    """Poll until ``pred()`` is truthy and return its value; AssertionError naming ``what`` on timeout."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)
