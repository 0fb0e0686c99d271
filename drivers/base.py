"""Device interfaces of the cell: one Protocol per kind of device.

Real drivers and fakes both satisfy these Protocols; the supervisor only ever sees the Protocol.
Every method may be called from any thread; ``emission_off`` and ``stop`` in particular are called
by the interlock monitor while the job thread is inside another call, so drivers guard their links.
The values they exchange and the errors they raise live in ``cellctl.core``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from cellctl.core.types import (
    Capture,
    DistanceReading,
    InterlockReading,
    LaserRecipe,
    LaserState,
    RecipeReadback,
    RobotState,
    SourceState,
    TilePattern,
)

# --- device protocols ---------------------------------------------------------------------------


@runtime_checkable
class Device(Protocol):
    def connect(self) -> None:
        """Open the link within the driver's connect timeout, or raise DeviceUnavailable."""

    def close(self) -> None:
        """Release the link; safe to call twice."""


@runtime_checkable
class Robot(Device, Protocol):
    def set_tool(self, T_flange_tool: np.ndarray, payload: float) -> None:
        """Tool centre point (4x4, flange frame) and payload in kg for every later move."""

    def move_linear(self, pose: Sequence[float], speed: float, acceleration: float) -> None:
        """Start a linear move of the TCP to ``pose``; returns at once, progress via read_state."""

    def stop(self) -> None:
        """Decelerate to standstill now. Idempotent; never waits on a move in progress."""

    def read_state(self) -> RobotState: ...

    def check_reachable(self, pose: Sequence[float]) -> str | None:
        """None when the robot can reach ``pose`` within its safety limits, else the reason."""

    def recover(self) -> None:
        """Clear a protective stop once its cause is gone; raise DeviceFault if it cannot."""

    def kick_watchdog(self) -> None:
        """Tell the robot controller cellctl is alive; it stops the robot when kicks stop."""


@runtime_checkable
class Laser(Device, Protocol):
    """The scan head / laser controller: takes one tile pattern at a time and fires it."""

    def load_pattern(self, pattern: TilePattern) -> None: ...

    def arm(self) -> None: ...

    def fire(self) -> None:
        """Start rastering the loaded pattern; returns at once, completion via read_state."""

    def emission_off(self) -> None:
        """Stop emission and disarm now. Idempotent; callable while fire() is in progress."""

    def read_state(self) -> LaserState: ...

    def reset_fault(self) -> None: ...

    def write_recipe(self, recipe: LaserRecipe) -> RecipeReadback:
        """Write the scan-head fields of ``recipe`` (HEAD_RECIPE_FIELDS), read back what the head
        holds, and return it. A read-back that differs raises RecipeMismatch, and ``arm`` then
        refuses until a recipe reads back right; never called while a tile fires."""


@runtime_checkable
class LaserSource(Device, Protocol):
    """The laser source behind the scan head (a fibre laser on a serial line, say)."""

    def set_power(self, fraction: float) -> None: ...

    def emission_on(self) -> None: ...

    def emission_off(self) -> None:
        """Idempotent; callable from any thread."""

    def aiming_beam(self, on: bool) -> None: ...

    def read_state(self) -> SourceState: ...

    def write_recipe(self, recipe: LaserRecipe) -> RecipeReadback:
        """Write the source fields of ``recipe`` (SOURCE_RECIPE_FIELDS), read them back and return
        them. A read-back that differs raises RecipeMismatch, and ``emission_on`` then refuses
        until a recipe reads back right."""


@runtime_checkable
class Enclosure(Device, Protocol):
    """The enclosure PLC: interlock inputs, stack light, door lock, cellctl's heartbeat."""

    def read_interlocks(self) -> InterlockReading: ...

    def set_stack_light(self, red: bool, amber: bool, green: bool) -> None: ...

    def lock_door(self, locked: bool) -> None: ...

    def set_laser_permit(self, on: bool) -> None:
        """cellctl's own request for laser enable; the PLC ANDs it into the hardwired chain."""

    def write_heartbeat(self) -> None:
        """Called at a fixed rate; the PLC drops laser enable when the heartbeat stops."""


@runtime_checkable
class DepthCamera(Device, Protocol):
    def capture(self, T_base_camera: np.ndarray | None, timeout: float) -> Capture:
        """One RGBD frame. ``T_base_camera`` is where the robot holds the camera; a recording
        or capture folder that carries its own pose ignores it."""


@runtime_checkable
class DistanceSensors(Device, Protocol):
    """The standoff sensors next to the scan head (positions and beams in ``[distance_sensors]``)."""

    def read(self) -> DistanceReading:
        """One reading of every sensor, taken now (the robot settled), within the driver's timeout."""
