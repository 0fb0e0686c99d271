"""Value types the cell's layers exchange: poses, device readings, tile patterns, captures.

Small frozen dataclasses over numpy arrays, with no behaviour beyond what their fields imply, so
that drivers, perception, planning and the runtime agree on one shape for each.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from cellctl.core.errors import RecipeMismatch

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


SOURCE_RECIPE_FIELDS: tuple[str, ...] = ("power", "prf", "pulse_duration")
"""The recipe fields the laser source holds."""
HEAD_RECIPE_FIELDS: tuple[str, ...] = ("scan_speed", "line_pitch", "hatch_angle", "passes")
"""The recipe fields the scan head holds."""
RECIPE_UNITS: Mapping[str, str] = {"power": "of nominal", "prf": "Hz", "pulse_duration": "s", "scan_speed": "m/s",
                                   "line_pitch": "m", "hatch_angle": "deg", "passes": "passes"}


@dataclass(frozen=True)
class LaserRecipe:
    """One approved laser process: a named, versioned parameter set, written to the source and the
    scan head before a layer and read back before either may arm."""

    name: str
    version: int
    power: float  # fraction of the source's nominal power, 0..1
    prf: float  # pulse repetition frequency, Hz
    pulse_duration: float  # seconds
    scan_speed: float  # galvo marking speed on the part, m/s
    line_pitch: float  # hatch: distance between raster lines, m
    hatch_angle: float  # raster line direction from the tile's x axis, degrees
    passes: int = 1  # raster passes over each tile

    @property
    def id(self) -> str:
        """What the journal records per tile: name@version."""
        return f"{self.name}@{self.version}"

    def dose(self, nominal_power: float) -> float:
        """Energy per area one raster pass deposits, J/m^2 (power over speed times pitch)."""
        return self.power * nominal_power / (self.scan_speed * self.line_pitch)

    def values(self, fields: Sequence[str]) -> dict[str, float]:
        return {f: float(getattr(self, f)) for f in fields}


@dataclass(frozen=True)
class RecipeReadback:
    """What a device reported holding after a recipe was written to it (SI units, by field)."""

    device: str  # "laser" (scan head) or "laser_source"
    recipe: str  # the recipe's id, name@version
    values: Mapping[str, float]
    timestamp: float

    def to_dict(self) -> dict[str, object]:
        return {"device": self.device, "recipe": self.recipe, "values": dict(self.values)}


def check_readback(recipe: LaserRecipe, read_back: Mapping[str, float], *, device: str,
                   rel_tol: float = 0.001, abs_tol: Mapping[str, float] | None = None) -> RecipeReadback:
    """The read-back as a record, or RecipeMismatch naming the first field that differs from the
    recipe by more than ``rel_tol`` (a fraction of the value) plus the field's ``abs_tol``."""
    abs_tol = abs_tol or {}
    for name, got in read_back.items():
        want = float(getattr(recipe, name))
        tol = rel_tol * abs(want) + abs_tol.get(name, 0.0)
        if not np.isfinite(got) or abs(float(got) - want) > tol:
            unit = RECIPE_UNITS.get(name, "")
            raise RecipeMismatch(
                f"recipe {recipe.id}: {name} written as {want:g} {unit} was read back as {float(got):g} {unit}; "
                "refusing to arm", device=device, recipe=recipe.id, field=name, written=want, read_back=float(got))
    return RecipeReadback(device=device, recipe=recipe.id, values={k: float(v) for k, v in read_back.items()},
                          timestamp=time.monotonic())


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
