"""Value types the cell's layers exchange: poses, device readings, tile patterns, captures.

Small frozen dataclasses over numpy arrays, with no behaviour beyond what their fields imply, so
that drivers, perception, planning and the runtime agree on one shape for each.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

Pose = tuple[float, float, float, float, float, float]
"""A UR pose: position in metres and an axis-angle rotation vector in radians, in the base frame."""

INTERLOCK_INPUTS: tuple[str, ...] = (
    "door_closed",
    "door_locked",
    "estop_ok",
    "light_curtain_ok",
    "fume_extraction_ok",
    "air_pressure_ok",
    "laser_key_on",
)
"""Interlock inputs every enclosure reports; True always means OK (the driver maps polarity)."""


@dataclass(frozen=True)
class RobotState:
    tcp_pose: Pose
    moving: bool
    mode: str  # "running", "idle", "power_off", ... (UR robot mode names, lower case)
    safety: str  # "normal", "protective_stop", "emergency_stop", ...
    protective_stop: bool
    emergency_stop: bool
    timestamp: float  # time.monotonic() of the reading


@dataclass(frozen=True)
class LaserState:
    """The scan head / laser controller as it reports itself."""

    enabled: bool  # laser enable from the hardwired chain (key, PLC)
    armed: bool
    emitting: bool
    busy: bool  # rastering a tile
    tile_done: bool  # the last fired tile completed its pattern
    fault: str | None
    timestamp: float


@dataclass(frozen=True)
class SourceState:
    """The laser source (fibre laser) as it reports itself."""

    emission: bool
    power_setpoint: float  # fraction of nominal power, 0..1
    output_power: float  # watts measured
    aiming_beam: bool
    fault: str | None
    timestamp: float


@dataclass(frozen=True)
class InterlockReading:
    inputs: Mapping[str, bool]  # INTERLOCK_INPUTS -> OK
    laser_enable: bool  # what the PLC grants the laser right now
    timestamp: float

    def all_ok(self) -> bool:
        return all(self.inputs.get(name, False) for name in INTERLOCK_INPUTS)

    def failed(self) -> tuple[str, ...]:
        return tuple(name for name in INTERLOCK_INPUTS if not self.inputs.get(name, False))


@dataclass(frozen=True)
class TilePattern:
    """What the scan head rasters for one tile: a square of side ``size`` centred on the beam axis,
    restricted to ``clip`` (a polygon in tile coordinates, metres) when given."""

    size: float
    clip: tuple[tuple[float, float], ...] | None = None
    passes: int = 1

    def area(self) -> float:
        if self.clip is None:
            return self.size * self.size
        xy = np.asarray(self.clip, dtype=float)
        x, y = xy[:, 0], xy[:, 1]
        return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)


@dataclass(frozen=True)
class DistanceReading:
    """The end effector's distance sensors, in the config's order: metres along each beam, None
    where a sensor sees nothing within its range (no return, or a fault it reports)."""

    distances: tuple[float | None, ...]
    timestamp: float


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float


@dataclass(frozen=True, eq=False)
class Capture:
    """One RGBD frame with depth aligned to colour, and where the camera was."""

    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) uint16, 0 = no data
    intrinsics: CameraIntrinsics
    depth_scale: float  # metres per depth unit
    T_base_camera: np.ndarray  # (4, 4) optical frame (x right, y down, z forward) in the base frame
    source: str = ""  # file or device it came from, for error messages
    meta: Mapping[str, object] = field(default_factory=dict)

    def depth_m(self) -> np.ndarray:
        return self.depth.astype(np.float32) * np.float32(self.depth_scale)
