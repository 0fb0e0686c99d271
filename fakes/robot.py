"""A simulated robot arm in process: linear moves that take distance / speed, a reach model,
the arm faults of ``fakes.models.arm`` (where its relation to the emulated UR controller is told).

The pose is computed from the clock when it is read, so a protective stop injected mid-move
freezes the arm where it was at that instant.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from cellctl.core import geometry
from cellctl.core.errors import DeviceFault, DeviceUnavailable
from cellctl.core.types import RobotState
from fakes.models.arm import ARM_FAULTS
from fakes.world import FakeOptions, Faults, SimWorld

ROBOT_FAULTS: tuple[str, ...] = tuple(ARM_FAULTS)


class FakeRobotOptions(FakeOptions):
    reach: float = Field(1.3, gt=0)  # metres from the shoulder (UR10e)
    min_reach: float = Field(0.2, ge=0)
    shoulder_height: float = 0.181
    home: tuple[float, float, float, float, float, float] = (0.4, 0.0, 0.6, 0.0, 3.14159, 0.0)
    watchdog_timeout: float = Field(0.5, gt=0)  # real seconds without a kick before the arm stops


@dataclass
class _Segment:
    start: np.ndarray  # 4x4
    target: np.ndarray  # 4x4
    t0: float  # real instant the move began
    duration: float  # simulated seconds
    stalled: bool = False


class FakeRobot:
    Options = FakeRobotOptions

    def __init__(self, url, options: FakeRobotOptions | None, ctx) -> None:
        self.options = options or FakeRobotOptions()
        self.world = SimWorld.of(ctx, self.options.world)
        self.clock = self.world.clock
        self.faults = Faults(self.clock, "robot", ROBOT_FAULTS)
        self._lock = threading.Lock()
        self._connected = False
        T = geometry.pose_to_matrix(self.options.home)
        self._seg = _Segment(T, T, self.clock.now(), 0.0)
        self._latched: str | None = None  # "protective_stop" | "emergency_stop"
        self._last_kick: float | None = None
        self.T_flange_tool = np.eye(4)
        self.payload = 0.0
        self.moves = 0
        self.stop_commands: list[float] = []  # ground truth: instants stop() was called
        self.watchdog_stops: list[float] = []  # instants the watchdog stopped the arm
        self.world.register("robot", self)

    # --- Device --------------------------------------------------------------------------------
    def connect(self) -> None:
        self._check_link()
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    # --- Robot ---------------------------------------------------------------------------------
    def set_tool(self, T_flange_tool: np.ndarray, payload: float) -> None:
        self._check_link()
        self.T_flange_tool = np.asarray(T_flange_tool, dtype=float)
        self.payload = payload

    def move_linear(self, pose: Sequence[float], speed: float, acceleration: float) -> None:
        self._check_link()
        if self.faults.active("not_remote"):
            raise DeviceFault("robot is not in remote control", device="robot")
        reason = self.check_reachable(pose)
        if reason:
            target = ", ".join(f"{v:.4f}" for v in pose)
            raise DeviceFault(f"move to [{target}] refused: {reason}", device="robot")
        with self._lock:
            self._update_locked()
            if self._latched:
                raise DeviceFault(f"move refused: {self._latched.replace('_', ' ')}", device="robot")
            now = self.clock.now()
            start = self._pose_locked(now)
            target = geometry.pose_to_matrix(pose)
            dist = float(np.linalg.norm(target[:3, 3] - start[:3, 3]))
            _, angle = geometry.pose_distance(geometry.matrix_to_pose(start), pose)
            # trapezoidal profile time, with rotation at 1 rad/s as the tool's angular limit
            duration = max(dist / speed + speed / acceleration if dist > 0 else 0.0, angle / 1.0)
            self._seg = _Segment(start, target, now, duration, stalled=self.faults.active("move_stall"))
            self.moves += 1

    def stop(self) -> None:
        self.stop_commands.append(self.clock.now())
        self._check_link()  # a command over a dead link does not arrive
        with self._lock:
            now = self.clock.now()
            T = self._pose_locked(now)
            self._seg = _Segment(T, T, now, 0.0)

    def read_state(self) -> RobotState:
        self._check_link()
        with self._lock:
            self._update_locked()
            now = self.clock.now()
            T = self._pose_locked(now)
            seg = self._seg
            moving = seg.stalled or (seg.duration > 0 and self.clock.elapsed(seg.t0) < seg.duration)
            latched = self._latched
        return RobotState(
            tcp_pose=geometry.matrix_to_pose(T),
            moving=bool(moving),
            mode="running" if not latched else "idle",
            safety=latched or "normal",
            protective_stop=latched == "protective_stop",
            emergency_stop=latched == "emergency_stop",
            timestamp=now,
        )

    def truth(self) -> tuple[tuple[float, ...], bool]:
        """Ground truth for checkers, ignoring the link: (TCP pose, moving)."""
        with self._lock:
            self._update_locked()
            seg = self._seg
            T = self._pose_locked(self.clock.now())
            moving = seg.stalled or (seg.duration > 0 and self.clock.elapsed(seg.t0) < seg.duration)
        return tuple(geometry.matrix_to_pose(T)), bool(moving)

    def check_reachable(self, pose: Sequence[float]) -> str | None:
        p = np.asarray(pose[:3], dtype=float) - np.array([0.0, 0.0, self.options.shoulder_height])
        r = float(np.linalg.norm(p))
        if r > self.options.reach:
            return f"position is {r:.3f} m from the shoulder, beyond the reach of {self.options.reach} m"
        if r < self.options.min_reach:
            return f"position is {r:.3f} m from the shoulder, inside the {self.options.min_reach} m keep-out"
        return None

    def recover(self) -> None:
        self._check_link()
        with self._lock:
            self._update_locked()
            if self._latched == "emergency_stop" and self.faults.active("robot_estop"):
                raise DeviceFault("emergency stop is still engaged", device="robot")
            if self._latched == "protective_stop" and self.faults.active("robot_protective_stop"):
                # the cause went away once the operator acknowledges: a one-shot fault
                self.faults.clear("robot_protective_stop")
            if self._latched == "emergency_stop":
                self.faults.clear("robot_estop")
            self._latched = None

    def kick_watchdog(self) -> None:
        self._check_link()
        self._last_kick = self.clock.now()

    # --- model -----------------------------------------------------------------------------------
    def _check_link(self) -> None:
        if self.faults.active("robot_link_down"):
            raise DeviceUnavailable("no RTDE link to the robot controller", device="robot")

    def _pose_locked(self, t: float) -> np.ndarray:
        seg = self._seg
        if seg.stalled or seg.duration <= 0:
            return seg.start if seg.stalled else seg.target
        s = min(max((t - seg.t0) / max(self.clock.real(seg.duration), 1e-12), 0.0), 1.0)
        if self.clock.scale <= 0:
            s = 1.0
        return _interpolate(seg.start, seg.target, s)

    def _update_locked(self) -> None:
        """Latch stops whose cause has started since the last look, freezing the arm then."""
        for fault, latch in (("robot_estop", "emergency_stop"), ("robot_protective_stop", "protective_stop")):
            since = self.faults.since(fault)
            if since is not None and self._latched != "emergency_stop":
                if self._latched != latch:
                    self._freeze_locked(since)
                self._latched = latch
        if self._last_kick is not None:
            deadline = self._last_kick + self.options.watchdog_timeout
            if self.clock.now() > deadline:
                self._freeze_locked(deadline)
                self._last_kick = None
                self.watchdog_stops.append(deadline)

    def _freeze_locked(self, t: float) -> None:
        T = self._pose_locked(min(t, self.clock.now()))
        self._seg = _Segment(T, T, t, 0.0)


def _interpolate(A: np.ndarray, B: np.ndarray, s: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = A[:3, 3] + s * (B[:3, 3] - A[:3, 3])
    R_rel = A[:3, :3].T @ B[:3, :3]
    T[:3, :3] = A[:3, :3] @ geometry.rotvec_to_matrix(s * geometry.matrix_to_rotvec(R_rel))
    return T
