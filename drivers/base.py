"""Device interfaces of the cell: one Protocol per kind of device, the data they exchange, and errors.

Real drivers and fakes both satisfy these Protocols; the supervisor only ever sees the Protocol.
Every method may be called from any thread; ``emission_off`` and ``stop`` in particular are called
by the interlock monitor while the job thread is inside another call, so drivers guard their links.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

# --- errors -------------------------------------------------------------------------------------


class CellError(Exception):
    """Anything cellctl reports to an operator: the message names what is wrong."""


class ConfigError(CellError):
    """A config file or override that does not validate."""


class DeviceError(CellError):
    """A device did not do what was asked. ``device`` names which one (robot, laser, ...)."""

    def __init__(self, message: str, *, device: str = ""):
        super().__init__(f"{device}: {message}" if device else message)
        self.device = device


class DeviceUnavailable(DeviceError):
    """No link to the device: cannot connect, the link dropped, or its SDK is not installed."""


class DeviceTimeout(DeviceError):
    """The device did not answer within its deadline."""


class DeviceFault(DeviceError):
    """The device answered and reports a fault (laser fault bit, protective stop, ...)."""


class ProtocolError(DeviceError):
    """The device answered something the driver did not expect; the message quotes it."""


class RecipeMismatch(DeviceFault):
    """A device reported back a laser parameter other than the one written: it must not arm.
    ``field`` names the recipe field, ``written`` and ``read_back`` its two values (SI units)."""

    def __init__(self, message: str, *, device: str = "", recipe: str = "", field: str = "",
                 written: float | None = None, read_back: float | None = None):
        super().__init__(message, device=device)
        self.recipe = recipe
        self.field = field
        self.written = written
        self.read_back = read_back


class Unreachable(CellError):
    """A pose the robot cannot or must not reach."""


class CaptureError(CellError):
    """A capture that cannot be used: missing or corrupt file, no valid depth where needed."""


class PlanError(CellError):
    """No acceptable plan: surface fit over tolerance, nothing plannable, ..."""


class CommandRefused(CellError):
    """An operator command that is not allowed now; the message says why."""


# --- data ---------------------------------------------------------------------------------------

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
