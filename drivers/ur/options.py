"""``[driver.robot]`` for ``ur-rtde://HOST``, and the cell-wide settings the driver is given."""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

FlagName = Literal[
    "upload_script", "use_ext_ur_cap", "verbose", "upper_range_registers", "no_wait", "custom_script",
    "no_ext_ft", "disable_remote_control_check",
]
FLAG_ATTRIBUTES = {name: f"FLAG_{name.upper()}" for name in FlagName.__args__}  # type: ignore[attr-defined]

Matrix4 = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]
IDENTITY: Matrix4 = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


class RobotLimits(BaseModel):
    """The part of the config's ``[limits]`` the driver enforces and waits by."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    speed: float = Field(0.25, gt=0)  # m/s of move_to without a speed
    acceleration: float = Field(1.2, gt=0)
    max_speed: float = Field(1.0, gt=0)  # a move_linear above it is refused
    max_acceleration: float = Field(3.0, gt=0)
    settle_tolerance: float = Field(0.0005, gt=0)  # metres
    settle_angle: float = Field(0.5, gt=0)  # degrees
    move_timeout: float = Field(30.0, gt=0)
    payload: float = Field(2.0, ge=0)  # kg of the end effector


class URRobotOptions(BaseModel):
    """``[driver.robot]`` for ``ur-rtde://HOST`` (config/cell.example.toml documents every key).
    ``limits`` and ``T_flange_tool`` are the cell's ``[limits]`` and laser TCP, filled in by
    whoever composes the cell (``CELL_SETTINGS``), never set in the driver table."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    CELL_SETTINGS: ClassVar[Mapping[str, str]] = {"limits": "limits", "T_flange_tool": "T_flange_laser"}

    limits: RobotLimits = RobotLimits()
    T_flange_tool: Matrix4 = IDENTITY  # the laser TCP in the flange frame, applied on connect
    connect_timeout: float = Field(5.0, gt=0)
    dashboard_timeout: float = Field(2.5, gt=0)
    frequency: float = Field(-1.0)
    receive_frequency: float = Field(125.0)
    flags: tuple[FlagName, ...] = ("upload_script",)
    watchdog_min_frequency: float = Field(2.0, ge=0)
    watchdog_rearm_every: int = Field(20, ge=1)
    stop_deceleration: float = Field(4.0, gt=0, le=40.0)
    stop_timeout: float = Field(0.2, gt=0)
    command_timeout: float = Field(2.0, gt=0)
    stale_after: float = Field(0.2, gt=0)
    moving_speed: float = Field(1e-4, gt=0)
    settle_grace: float = Field(0.1, gt=0)
    start_timeout: float = Field(0.5, gt=0)
    script_start_timeout: float = Field(6.0, gt=0)
    recover_timeout: float = Field(10.0, gt=0)
    reconnect_timeout: float = Field(10.0, gt=0)
    auto_reconnect: bool = True
    relink_grace: float = Field(2.5, ge=0)
    backoff_min: float = Field(0.5, gt=0)
    backoff_max: float = Field(5.0, gt=0)
    require_remote_control: bool = True
    check_remote_each_move: bool = True
    power_on_after_estop: bool = False
    max_joint_change: float = Field(3.1416, gt=0)  # about half a turn
    payload_cog: tuple[float, float, float] | None = None
    laser_output: int | None = Field(None, ge=0, le=7)
    output_confirm_timeout: float = Field(0.1, gt=0)

    @model_validator(mode="after")
    def _backoff_order(self) -> "URRobotOptions":
        if self.backoff_min > self.backoff_max:
            raise ValueError(f"backoff_min ({self.backoff_min}) must not exceed backoff_max ({self.backoff_max})")
        return self

    @field_validator("frequency", "receive_frequency")
    @classmethod
    def _rate(cls, v: float) -> float:
        if v != -1.0 and not 0 < v <= 500:
            raise ValueError("must be -1 (ur-rtde picks 500 Hz on e-Series, 125 Hz on CB3) or a rate in (0, 500] Hz")
        return v

    @property
    def receive_rate(self) -> float:
        """Packages per second on the rtde_receive stream (-1 in the options: the robot's own rate)."""
        return self.receive_frequency if self.receive_frequency > 0 else 500.0
