"""What a UR controller's numbers mean: robot and safety modes, runtime states, status bits, the
RTDE variables the driver reads, and the control script's async-progress register.

From UR's RTDE guide (the values ur-rtde's ``RobotState`` and ``SafetyStatus`` enums use) and
ur-rtde 1.6.5's control script (``write_async_progress_register``).
"""

from __future__ import annotations

from dataclasses import dataclass

from cellctl.core.types import Pose

DEVICE = "robot"
DASHBOARD_PORT = 29999
RTDE_PORT = 30004

ROBOT_MODES = {
    -1: "no_controller", 0: "disconnected", 1: "confirm_safety", 2: "booting", 3: "power_off",
    4: "power_on", 5: "idle", 6: "backdrive", 7: "running", 8: "updating_firmware",
}
# both UR emergency-stop modes report as "emergency_stop", the name the rest of cellctl uses
SAFETY_MODES = {
    1: "normal", 2: "reduced", 3: "protective_stop", 4: "recovery", 5: "safeguard_stop",
    6: "emergency_stop", 7: "emergency_stop", 8: "violation", 9: "fault", 10: "validate_joint_id",
    11: "undefined_safety_mode", 12: "automatic_mode_safeguard_stop", 13: "system_three_position_enabling_stop",
}
MODE_RUNNING, MODE_POWER_OFF, MODE_IDLE = 7, 3, 5
SAFETY_PROTECTIVE_STOP = 3
SAFETY_EMERGENCY_STOPS = (6, 7)
RUNTIME_PLAYING = 2
BIT_PROTECTIVE_STOPPED, BIT_EMERGENCY_STOPPED = 2, 7  # safety_status_bits

RECEIVE_VARIABLES = [
    "timestamp", "actual_q", "actual_TCP_pose", "actual_TCP_speed", "robot_mode", "safety_mode",
    "runtime_state", "robot_status_bits", "safety_status_bits", "actual_digital_output_bits", "speed_scaling",
]


@dataclass(frozen=True)
class MoveProgress:
    """The control script's async-progress register (``write_async_progress_register``)."""

    running: bool
    operation_id: int
    progress: int

    @classmethod
    def decode(cls, value: int) -> "MoveProgress":
        v = int(value) & 0xFFFFFFFF
        return cls(running=bool(v & 0x8000), operation_id=(v >> 24) & 0x7F, progress=v & 0x7FFF)


@dataclass(frozen=True)
class RobotSample:
    """One rtde_receive package, as the driver reads it."""

    pose: Pose
    speed: tuple[float, ...]
    q: tuple[float, ...]
    robot_mode: int
    safety_mode: int
    safety_bits: int
    runtime: int
    digital_out: int
    timestamp: float

    @property
    def protective_stop(self) -> bool:
        return bool(self.safety_bits >> BIT_PROTECTIVE_STOPPED & 1) or self.safety_mode == SAFETY_PROTECTIVE_STOP

    @property
    def emergency_stop(self) -> bool:
        return bool(self.safety_bits >> BIT_EMERGENCY_STOPPED & 1) or self.safety_mode in SAFETY_EMERGENCY_STOPS

    @property
    def program_running(self) -> bool:
        return self.runtime == RUNTIME_PLAYING

    @property
    def mode_name(self) -> str:
        return ROBOT_MODES.get(self.robot_mode, f"mode_{self.robot_mode}")

    @property
    def safety_name(self) -> str:
        return SAFETY_MODES.get(self.safety_mode, f"safety_{self.safety_mode}")
