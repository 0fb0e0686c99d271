"""Cell configuration: one TOML file per cell, validated by pydantic, with --set overrides.

Errors name the file, the dotted key path and what was expected, on one line, because the person
reading them is commissioning a cell, not debugging Python.
"""

from __future__ import annotations

import copy
import os
import re
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from cellctl.core import geometry
from cellctl.core.errors import ConfigError, DeviceUnavailable
from cellctl.core.types import LaserRecipe
from cellctl.core.vocab import DEFAULT_REACTIONS, Cause, Reaction


def _unit_vector(v: Vec3) -> Vec3:
    """A direction, normalised; a zero vector is no direction."""
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise ValueError("must be a non-zero direction")
    return tuple(float(x) / n for x in v)  # type: ignore[return-value]


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Transform = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]
Vec3 = tuple[float, float, float]
IDENTITY: Transform = tuple(tuple(float(v) for v in row) for row in np.eye(4))  # type: ignore[assignment]


def _transform(value: Any) -> Any:
    """Accept a 4x4 row-major matrix or a UR pose [x, y, z, rx, ry, rz]; keep a rigid 4x4."""
    if isinstance(value, (list, tuple)) and len(value) == 6 and all(
        isinstance(v, (int, float)) for v in value
    ):
        value = geometry.pose_to_matrix([float(v) for v in value]).tolist()
    try:
        T = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("must be a 4x4 matrix (nested lists) or a UR pose [x, y, z, rx, ry, rz]") from None
    if T.shape != (4, 4):
        raise ValueError(f"must be a 4x4 matrix or a 6-element UR pose, got shape {T.shape}")
    if not geometry.is_rigid(T):
        raise ValueError("must be a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    return T.tolist()


class CellSection(Section):
    id: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$", description="used in Zenoh keys")
    name: str = ""


class DevicesSection(Section):
    robot: str
    laser: str
    laser_source: str = "none://"
    enclosure: str
    camera: str
    distance_sensors: str = "none://"  # the end effector's standoff sensors (docs/calibration.md)

    @field_validator("*")
    @classmethod
    def _has_scheme(cls, v: str) -> str:
        if "://" not in v:
            raise ValueError(f"must be a driver URL like 'fake://' or 'ur-rtde://10.0.0.2', got {v!r}")
        return v


class ScanView(Section):
    eye: Vec3  # camera position in the base frame
    target: Vec3  # the point it looks at


class CameraSection(Section):
    width: int = Field(1024, gt=0)
    height: int = Field(768, gt=0)
    capture_timeout: float = Field(5.0, gt=0)
    settle_time: float = Field(0.2, ge=0)
    prompt: tuple[int, int] | None = None  # pixel (u, v); default the image centre
    views: tuple[ScanView, ...] = Field(min_length=1)
    min_depth: float = Field(0.25, gt=0)  # metres: the camera's rated depth range (L515: 0.25-9 m)
    max_depth: float = Field(9.0, gt=0)

    @model_validator(mode="after")
    def _depth_range(self) -> "CameraSection":
        if self.min_depth >= self.max_depth:
            raise ValueError(f"min_depth ({self.min_depth:g} m) must be below max_depth ({self.max_depth:g} m)")
        return self


class LaserSection(Section):
    focal_length: float = Field(gt=0)
    depth_of_field: float = Field(gt=0)
    tile_size: float = Field(gt=0)
    power: float = Field(1.0, gt=0, le=1.0)
    tile_time: float = Field(2.0, gt=0)  # seconds one full tile takes, for estimates and the fakes
    fire_timeout: float = Field(30.0, gt=0)  # a tile not reported complete by then is a laser timeout
    # the scan head's largest square field at the focal plane (a hardware limit, metres); the
    # planner sizes tiles up to it where a tile's region needs it
    max_field: float = Field(0.1, gt=0)
    # m^2 the head rasters per second per pass; unset: tile_size^2 / tile_time
    raster_rate: float | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _timeout_covers_tile(self) -> "LaserSection":
        if self.fire_timeout <= self.tile_time:
            raise ValueError(f"fire_timeout ({self.fire_timeout:g} s) must exceed tile_time ({self.tile_time:g} s), "
                             "or every tile ends as a laser timeout")
        return self

    @model_validator(mode="after")
    def _tile_fits_field(self) -> "LaserSection":
        if self.tile_size > self.max_field:
            raise ValueError(f"tile_size ({self.tile_size:g} m) is larger than max_field ({self.max_field:g} m), the "
                             "scan head's field: laser.tile_size and laser.max_field are metres (0.05 = 50 mm)")
        return self


class PerceptionSection(Section):
    segmentation: Literal["depth", "kdtree", "sam"] = "depth"
    depth_jump: float = Field(0.004, gt=0)  # metres between neighbouring pixels that make an edge
    normal_angle: float = Field(25.0, gt=0, le=90)  # degrees between neighbouring normals
    background_plane: bool = True  # drop the dominant plane seen at the image border
    kdtree_radius: float = Field(0.003, gt=0)
    sam_checkpoint: str | None = None
    sam_model: str = "vit_h"
    outlier_std_ratio: float = Field(2.0, gt=0)
    voxel_size: float = Field(0.002, ge=0)
    surface_model: Literal["auto", "spline", "sheet", "poly3"] = "auto"
    knot_spacing: float = Field(0.025, gt=0)
    sheet_knot_spacing: float = Field(0.018, gt=0)  # metres along the surface, for surface_model sheet
    smoothing: float = Field(1e-4, ge=0)
    fit_tolerance: float = Field(0.0005, gt=0)  # systematic misfit (RMS, metres) above which planning refuses
    max_residual: float = Field(0.01, gt=0)
    icp_max_distance: float = Field(0.01, gt=0)
    icp_min_fitness: float = Field(0.5, gt=0, le=1)
    # what the scan must see (#18.2): past this angle between a surface's normal and the ray to
    # the camera it is seen only at grazing incidence; more unseen or grazing area than
    # max_unseen_area asks for further views (up to max_extra_views a round) or is refused
    grazing_angle: float = Field(70.0, gt=0, lt=90)  # degrees
    max_unseen_area: float = Field(0.0005, ge=0)  # m^2
    max_extra_views: int = Field(4, ge=0, le=12)
    view_distance: float = Field(0.5, gt=0)  # metres from the surface a proposed view stands off


class PlanSection(Section):
    overlap: float = Field(ge=0)
    order: Literal["serpentine", "raster"] = "serpentine"
    passes: int = Field(1, ge=1)
    clip: bool = True  # per-tile clip polygons; false for heads with one fixed pattern
    max_split_depth: int = Field(3, ge=0, le=6)
    edge_margin: float = Field(0.0005, ge=0, le=0.005)  # metres ablated past the outline
    approval: Literal["operator", "auto"] = "operator"
    exposure: Literal["exact", "legacy"] = "exact"  # exact: each tile rasters its share + the overlap
    keepout_margin: float = Field(0.002, ge=0, le=0.05)  # metres kept clear around every keep-out zone
    max_tiles: int = Field(20000, ge=1)  # refuse a part that needs more tiles (a unit slip), before planning
    max_view_angle: float = Field(70.0, gt=0, le=90)  # degrees: a beam this far from the camera's line of sight is refused


class ExportSection(Section):
    fire_output: int = Field(0, ge=0, le=7)  # robot standard digital output that fires a tile
    done_input: int | None = Field(None, ge=0, le=7)  # input the laser raises when the tile is done


class FramesSection(Section):
    T_flange_camera: Transform
    T_flange_laser: Transform
    up: Vec3 = (0.0, 0.0, 1.0)
    # calibration files (cellctl calibrate ...) whose results replace T_flange_camera, T_flange_laser
    # and laser.focal_length above; relative to the config file, later files win (docs/calibration.md)
    calibration: tuple[str, ...] = ()

    _t = field_validator("T_flange_camera", "T_flange_laser", mode="before")(_transform)

    @field_validator("calibration", mode="before")
    @classmethod
    def _one_or_more(cls, v: Any) -> Any:
        return (v,) if isinstance(v, str) else v

    _unit = field_validator("up")(lambda v: _unit_vector(v))


class TouchUpLimits(Section):
    """How far the distance sensors may correct a tile's pose before it fires; beyond, it does not fire."""

    standoff: float = Field(0.0015, gt=0)  # metres along the beam
    angle: float = Field(1.5, gt=0, le=10)  # degrees of tilt


class LimitsSection(Section):
    workspace_min: Vec3
    workspace_max: Vec3
    speed: float = Field(0.25, gt=0)
    acceleration: float = Field(1.2, gt=0)
    max_speed: float = Field(1.0, gt=0)
    max_acceleration: float = Field(3.0, gt=0)
    settle_tolerance: float = Field(0.0005, gt=0)  # metres
    settle_angle: float = Field(0.5, gt=0)  # degrees
    move_timeout: float = Field(30.0, gt=0)
    payload: float = Field(2.0, ge=0)  # kg of the end effector
    touch_up: TouchUpLimits = TouchUpLimits()
    # metres: no operation point and no camera pose within this of the robot base's z axis (the
    # column over the base, where a UR arm is singular and cannot work)
    keep_clear_radius: float = Field(0.15, ge=0)

    @model_validator(mode="after")
    def _consistent(self) -> "LimitsSection":
        if any(a >= b for a, b in zip(self.workspace_min, self.workspace_max)):
            raise ValueError("workspace_min must be below workspace_max on every axis")
        if self.speed > self.max_speed:
            raise ValueError(f"speed {self.speed} exceeds max_speed {self.max_speed}")
        if self.acceleration > self.max_acceleration:
            raise ValueError(f"acceleration {self.acceleration} exceeds max_acceleration {self.max_acceleration}")
        return self


class InterlocksSection(Section):
    rate: float = Field(100.0, gt=0, le=2000)  # readings per second
    stale_after: float = Field(0.1, gt=0)  # seconds before a reading no longer counts as OK
    heartbeat_rate: float = Field(10.0, gt=0)
    reactions: dict[Cause, Reaction] = Field(default_factory=lambda: dict(DEFAULT_REACTIONS))

    @field_validator("reactions", mode="before")
    @classmethod
    def _merge(cls, v: Any) -> Any:
        if not isinstance(v, dict):
            return v
        unknown = sorted(set(v) - set(DEFAULT_REACTIONS))
        if unknown:
            raise ValueError(f"unknown trip {unknown[0]!r}; known: {', '.join(sorted(DEFAULT_REACTIONS))}")
        bad = sorted(k for k, r in v.items() if r not in set(Reaction))
        if bad:
            raise ValueError(f"{bad[0]}: reaction must be one of {', '.join(Reaction)}, got {v[bad[0]]!r}")
        return {**DEFAULT_REACTIONS, **{Cause(k): Reaction(r) for k, r in v.items()}}


class JournalSection(Section):
    path: str = "journal.sqlite"  # relative paths live in the state directory


Pose6 = tuple[float, float, float, float, float, float]


class SimTruthSection(Section):
    """What is physically so in the simulated cell where it differs from the config's nominal values:
    the fakes render and fire from these, so calibration and standoff checks can be proven."""

    # true = nominal @ error, each a UR pose [x, y, z, rx, ry, rz] (metres, rotation vector in radians)
    camera_error: Pose6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    laser_error: Pose6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    focal_length_error: float = Field(0.0, ge=-0.02, le=0.02)  # true focal length - laser.focal_length
    board: bool = False  # the ChArUco board stands at calibration.board.pose
    spot_width: float = Field(0.00015, gt=0)  # beam diameter on the part at focus (mark line width added)
    rayleigh_length: float = Field(0.002, gt=0)  # defocus at which the spot is sqrt(2) wider
    mark_contrast: float = Field(0.55, gt=0, le=1)  # brightness lost where the beam took the paint off
    record_marks: bool = False  # keep every shot's footprint on the part and render it
    distance_noise: float = Field(0.00002, ge=0)  # distance sensors, metres, standard deviation
    part_shift: Pose6 = (0.0, 0.0, -0.003, 0.0, 0.0, 0.0)  # what part_shifted does, in the part frame


class JobSection(Section):
    # job spec fields a load must carry on this cell, for its quality records (cellctl report)
    require: tuple[Literal["work_order", "part_serial", "notes"], ...] = ()


class SimCoatingSection(Section):
    """How the simulated part's paint varies (fakes/coating.py): seeded, so a run can be repeated."""

    thickness_variation: float = Field(0.08, ge=0, le=0.5)  # relative standard deviation, smooth over the part
    correlation: float = Field(0.03, gt=0)  # metres: length scale of that variation
    patches: int = Field(5, ge=0, le=200)  # thicker spots per layer (repairs, runs)
    patch_extra: float = Field(0.6, ge=0, le=5)  # relative extra thickness at a patch's centre
    patch_radius: float = Field(0.012, gt=0)  # metres (Gaussian sigma)
    edge_extra: float = Field(0.3, ge=0, le=5)  # relative extra thickness along the part's edges
    edge_width: float = Field(0.004, gt=0)  # metres
    weak_spots: int = Field(4, ge=0, le=200)  # under-ablated patches per layer (harder paint)
    weak_efficiency: float = Field(0.65, gt=0, le=1)  # ablation efficiency at a weak spot's centre
    seed: int | None = None  # default: sim.seed


class SimSection(Section):
    time_scale: float = Field(1.0, ge=0)  # 0 = no waiting at all, 0.1 = ten times faster
    scene: str = "bent_coupon"
    depth_noise: float = Field(0.0005, ge=0)  # metres, standard deviation
    seed: int = 0
    # protocol simulators `cellctl sim` starts
    servers: tuple[Literal["plc", "laser", "robot", "distance"], ...] = ()
    truth: SimTruthSection = SimTruthSection()
    coating: SimCoatingSection = SimCoatingSection()  # the paint on scenes that carry a coating


class BoardSection(Section):
    """The ChArUco board of the hand-eye calibration, as OpenCV's CharucoBoard takes it."""

    squares: tuple[int, int] = (7, 5)  # chessboard squares as [columns, rows]
    square_size: float = Field(0.03, gt=0)  # metres
    marker_size: float = Field(0.022, gt=0)  # metres, the ArUco marker inside a white square
    dictionary: str = Field("DICT_5X5_100", pattern=r"^DICT_(\d+X\d+_\d+|ARUCO_ORIGINAL|APRILTAG_\w+)$")
    pose: Transform | None = None  # where it stands in the cell (base frame, within a centimetre or so)

    _t = field_validator("pose", mode="before")(lambda v: None if v is None else _transform(v))

    @model_validator(mode="after")
    def _fits(self) -> "BoardSection":
        cols, rows = self.squares
        if cols < 3 or rows < 3:
            raise ValueError(f"squares must be at least [3, 3], got {list(self.squares)}")
        if self.marker_size >= self.square_size:
            raise ValueError(f"marker_size ({self.marker_size}) must be smaller than square_size ({self.square_size})")
        size = self.dictionary.rsplit("_", 1)[-1]
        if size.isdigit() and cols * rows // 2 > int(size):
            raise ValueError(f"a {cols}x{rows} board needs {cols * rows // 2} markers, {self.dictionary} has {size}")
        return self


class CameraCalibrationSection(Section):
    poses: int = Field(15, ge=6, le=40)  # robot poses generated around the board
    distance: tuple[float, float] = (0.30, 0.50)  # metres from the camera to the board's centre
    cone: float = Field(35.0, gt=0, le=70)  # degrees: most a view may lean from the board's normal
    roll: float = Field(40.0, ge=0, le=180)  # degrees: spread of turns about the optical axis
    min_poses: int = Field(10, ge=3)  # poses with the board found, or the run is refused
    min_corners: int = Field(10, ge=4)  # ChArUco corners a view must show to count
    refine_with_depth: bool = True  # the board's plane from the aligned depth, not from PnP alone
    max_residual: float = Field(0.001, gt=0)  # metres: worst pose's board-in-base position, or refused
    max_residual_angle: float = Field(0.2, gt=0)  # degrees: worst pose's board-in-base rotation


class LaserCalibrationSection(Section):
    marks: int = Field(11, ge=5, le=41)  # crosses, one per standoff, centred on laser.focal_length
    standoff_step: float = Field(0.001, gt=0)  # metres between consecutive marks' standoffs
    mark_size: float = Field(0.008, gt=0)  # metres, each arm of the cross end to end
    line_width: float = Field(0.0002, gt=0)  # metres, the arms' programmed width (the spot adds to it)
    spacing: float = Field(0.016, gt=0)  # metres between crosses on the coupon
    power: float = Field(0.1, gt=0, le=1)  # fraction of nominal: a mark, not an ablation
    coupon: Transform | None = None  # the flat test coupon (base frame, z out of its face)
    view_distance: float = Field(0.28, gt=0)  # metres from the camera to the coupon for the rescans
    max_focus_change: float = Field(0.004, gt=0)  # refuse a focal length further than this from nominal
    max_tcp_change: float = Field(0.003, gt=0)  # refuse a TCP correction larger than this (metres)

    _t = field_validator("coupon", mode="before")(lambda v: None if v is None else _transform(v))


class CalibrationSection(Section):
    out_dir: str = "calib"  # where calibrate writes, relative to the config file
    board: BoardSection = BoardSection()
    camera: CameraCalibrationSection = CameraCalibrationSection()
    laser: LaserCalibrationSection = LaserCalibrationSection()


class DistanceSensor(Section):
    name: str = Field(pattern=r"^[A-Za-z0-9_-]{1,32}$")
    position: Vec3  # where the beam leaves the sensor, flange frame, metres
    direction: Vec3  # the beam, flange frame (normalised here)

    _unit = field_validator("direction")(lambda v: _unit_vector(v))


class DistanceSensorsSection(Section):
    """The end effector's distance sensors (standoff checks before each tile fires)."""

    sensors: tuple[DistanceSensor, ...] = ()
    min_range: float = Field(0.05, gt=0)  # metres: the sensors' measuring range
    max_range: float = Field(0.40, gt=0)
    read_timeout: float = Field(0.5, gt=0)
    stuck_readings: int = Field(4, ge=2)  # settled readings with one sensor unchanged while the arm moved

    @model_validator(mode="after")
    def _three(self) -> "DistanceSensorsSection":
        if self.sensors and len(self.sensors) != 3:
            raise ValueError(f"sensors: the standoff check needs exactly 3 sensors, got {len(self.sensors)}")
        names = [s.name for s in self.sensors]
        if len(set(names)) != len(names):
            raise ValueError("sensors: names must be distinct")
        if self.min_range >= self.max_range:
            raise ValueError("min_range must be below max_range")
        return self


class LogSection(Section):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "console", "json"] = "auto"


class HmiSection(Section):
    enabled: bool = True
    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    # a Zenoh JSON5 file for auth, TLS and ACL (absolute paths inside it); the keys above that this
    # table sets explicitly override the file's, the others are left as the file has them
    zenoh_config: str | None = None
    progress_rate: float = Field(4.0, gt=0, le=50)  # Hz, progress publications while a job runs
    max_payload: int = Field(65536, ge=1024, le=16 * 1024 * 1024)  # bytes a command may carry
    # refuse to start unless zenoh_config authenticates every peer and denies by default
    require_access_control: bool = False

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for e in v:
            if not isinstance(e, str) or "/" not in e or not e.split("/", 1)[0].replace("-", "").isalpha():
                raise ValueError(f"must be Zenoh endpoints like 'tcp/127.0.0.1:7447' or 'tls/10.0.0.5:7447', got {e!r}")
        return v

    @model_validator(mode="after")
    def _locked_needs_file(self) -> "HmiSection":
        if self.require_access_control and not self.zenoh_config:
            raise ValueError("require_access_control needs zenoh_config: a Zenoh JSON5 file with "
                             "transport/auth and access_control (see config/zenoh-cell.example.json5)")
        return self


# --- laser process: limits, recipes, coating stacks, inspection -----------------------------------

RGB = tuple[int, int, int]
_NAME = r"^[A-Za-z0-9_.-]{1,64}$"


def _rgb(v: Any) -> Any:
    if not (isinstance(v, (list, tuple)) and len(v) == 3):
        raise ValueError(f"must be an sRGB colour [r, g, b] with 0-255 integers, got {v!r}")
    for c in v:
        if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= 255:
            raise ValueError(f"must be an sRGB colour [r, g, b] with 0-255 integers, got {list(v)!r}")
    return tuple(v)


class LaserLimitsSection(Section):
    """What the laser source and the scan head accept, from their data sheets: every recipe is
    checked against these at load, so a recipe the hardware cannot run is refused before a job."""

    nominal_power: float = Field(100.0, gt=0)  # W at power = 1 (the source's rating)
    power_min: float = Field(0.05, ge=0, le=1)  # fraction of nominal; below it the source is not stable
    power_max: float = Field(1.0, gt=0, le=1)
    prf_min: float = Field(1.0e3, gt=0)  # Hz, pulse repetition frequency
    prf_max: float = Field(4.0e6, gt=0)
    pulse_duration_min: float = Field(2e-9, gt=0)  # s
    pulse_duration_max: float = Field(500e-9, gt=0)
    pulse_energy_max: float = Field(1.5e-3, gt=0)  # J: power * nominal_power / prf may not exceed it
    scan_speed_min: float = Field(0.01, gt=0)  # m/s on the part, the scan head's
    scan_speed_max: float = Field(10.0, gt=0)
    line_pitch_min: float = Field(5e-6, gt=0)  # m, hatch
    line_pitch_max: float = Field(0.001, gt=0)
    passes_max: int = Field(20, ge=1)  # raster passes per tile

    @model_validator(mode="after")
    def _ordered(self) -> "LaserLimitsSection":
        for lo, hi in (("power_min", "power_max"), ("prf_min", "prf_max"), ("pulse_duration_min", "pulse_duration_max"),
                       ("scan_speed_min", "scan_speed_max"), ("line_pitch_min", "line_pitch_max")):
            if getattr(self, lo) > getattr(self, hi):
                raise ValueError(f"{lo} ({getattr(self, lo):g}) exceeds {hi} ({getattr(self, hi):g})")
        return self

    def problem(self, name: str, r: "Recipe") -> str | None:
        """Why recipe ``name`` is past a limit (naming the recipe and the field), or None."""
        rid = f"recipes.{name} (version {r.version})"
        for fld, unit in (("power", "of nominal"), ("prf", "Hz"), ("pulse_duration", "s"), ("scan_speed", "m/s"),
                          ("line_pitch", "m")):
            v, lo, hi = getattr(r, fld), getattr(self, f"{fld}_min"), getattr(self, f"{fld}_max")
            if v < lo:
                return f"{rid}: {fld} {v:g} {unit} is below laser_limits.{fld}_min {lo:g} {unit}"
            if v > hi:
                return f"{rid}: {fld} {v:g} {unit} is above laser_limits.{fld}_max {hi:g} {unit}"
        if r.passes > self.passes_max:
            return f"{rid}: passes {r.passes} is above laser_limits.passes_max {self.passes_max}"
        energy = r.power * self.nominal_power / r.prf
        if energy > self.pulse_energy_max:
            return (f"{rid}: prf {r.prf:g} Hz at power {r.power:g} makes {energy * 1e3:.3g} mJ pulses, above "
                    f"laser_limits.pulse_energy_max {self.pulse_energy_max * 1e3:g} mJ")
        return None


class Recipe(Section):
    """A named, versioned laser parameter set (the table's key is its name)."""

    version: int = Field(ge=1)  # raise it whenever a value changes: the journal records name@version
    description: str = ""
    power: float = Field(gt=0, le=1)  # fraction of the source's nominal power
    prf: float = Field(gt=0)  # pulse repetition frequency, Hz
    pulse_duration: float = Field(gt=0)  # s
    scan_speed: float = Field(gt=0)  # m/s on the part
    line_pitch: float = Field(gt=0)  # hatch: metres between raster lines
    hatch_angle: float = Field(0.0, ge=-180, le=180)  # degrees from the tile's x axis
    passes: int = Field(1, ge=1)  # raster passes per tile

    def laser_recipe(self, name: str) -> LaserRecipe:
        return LaserRecipe(name=name, version=self.version, power=self.power, prf=self.prf,
                           pulse_duration=self.pulse_duration, scan_speed=self.scan_speed,
                           line_pitch=self.line_pitch, hatch_angle=self.hatch_angle, passes=self.passes)


class StackLayer(Section):
    name: str = Field(pattern=_NAME)
    recipe: str  # a key of [recipes]
    color: RGB  # sRGB 0-255 as the cell's camera sees the layer head-on under the cell's light

    _c = field_validator("color", mode="before")(_rgb)


class CoatingStack(Section):
    """The layers a job strips, top first, and what is under the last of them."""

    description: str = ""
    layers: tuple[StackLayer, ...] = Field(min_length=1)
    substrate_color: RGB | None = None  # default inspect.substrate_color (e.g. a conversion coat to keep)

    _c = field_validator("substrate_color", mode="before")(lambda v: None if v is None else _rgb(v))

    @field_validator("layers")
    @classmethod
    def _unique(cls, v: tuple[StackLayer, ...]) -> tuple[StackLayer, ...]:
        names = [layer.name for layer in v]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"layer {dup[0]!r} appears twice")
        return v


class InspectSection(Section):
    """After each pass: rescan, classify every surface point by colour, rework what remains."""

    enabled: bool = True  # false: each layer gets one pass over the whole plan and no inspection
    substrate_color: RGB = (172, 175, 180)  # sRGB of what is under the last layer (bare aluminium)
    color_margin: float = Field(6.0, ge=0, le=50)  # CIELAB delta E: a point counts as paint unless it is
                                                    # this much nearer the layer below
    max_delta_e: float = Field(35.0, gt=0)  # farther than this from every reference: unknown (counts as paint)
    min_area: float = Field(4e-6, ge=0)  # m^2: residue regions smaller than this are ignored
    margin: float = Field(0.002, ge=0, le=0.05)  # m: the band around residue the rework also rasters
    substrate_margin: float = Field(0.001, ge=0, le=0.05)  # m: how far that band reaches onto bare substrate
    seam_overlap: float = Field(0.002, ge=0, le=0.05)  # m rework tiles share at their seams (at most plan.overlap)
    max_rework_passes: int = Field(3, ge=0, le=20)  # rework passes per layer after its first pass
    texel: float = Field(0.001, ge=0.0002, le=0.01)  # m: the residue map's cell on the surface
    max_view_angle: float = Field(70.0, gt=0, lt=90)  # degrees: points seen more obliquely are not judged
    depth_tolerance: float = Field(0.004, gt=0)  # m: a pixel this far off the surface model sees something else
    learn_from_before: bool = True  # refine the references and shading from the part's own first scan

    _c = field_validator("substrate_color", mode="before")(_rgb)


class ProcessSection(Section):
    stack: str | None = None  # the coating stack a job strips when it names none; unset: one pass at laser.power
    recipes_file: str | None = None  # more [recipes.*] and [stacks.*] tables, relative to this config file


class CellConfig(Section):
    cell: CellSection
    devices: DevicesSection
    driver: dict[str, dict[str, Any]] = Field(default_factory=dict)
    camera: CameraSection
    laser: LaserSection
    perception: PerceptionSection = PerceptionSection()
    plan: PlanSection
    export: ExportSection = ExportSection()
    frames: FramesSection
    limits: LimitsSection
    interlocks: InterlocksSection = InterlocksSection()
    journal: JournalSection = JournalSection()
    job: JobSection = JobSection()
    sim: SimSection = SimSection()
    log: LogSection = LogSection()
    hmi: HmiSection = HmiSection()
    calibration: CalibrationSection = CalibrationSection()
    distance_sensors: DistanceSensorsSection = DistanceSensorsSection()
    laser_limits: LaserLimitsSection = LaserLimitsSection()
    inspect: InspectSection = InspectSection()
    recipes: dict[str, Recipe] = Field(default_factory=dict)
    stacks: dict[str, CoatingStack] = Field(default_factory=dict)
    process: ProcessSection = ProcessSection()

    @field_validator("recipes")
    @classmethod
    def _recipes_within_limits(cls, v: dict[str, Recipe], info: ValidationInfo) -> dict[str, Recipe]:
        limits = info.data.get("laser_limits")
        for name, r in v.items():
            if not _name_ok(name):
                raise ValueError(f"recipe name {name!r} must be 1-64 letters, digits, '_', '-' or '.'")
            why = limits.problem(name, r) if limits is not None else None
            if why:
                raise ValueError(why)
        return v

    @field_validator("stacks")
    @classmethod
    def _stacks_resolve(cls, v: dict[str, CoatingStack], info: ValidationInfo) -> dict[str, CoatingStack]:
        recipes, inspect = info.data.get("recipes"), info.data.get("inspect")
        if recipes is None or inspect is None:
            return v
        from cellctl.inspection.color import delta_e, srgb_to_lab

        for name, st in v.items():
            if not _name_ok(name):
                raise ValueError(f"stack name {name!r} must be 1-64 letters, digits, '_', '-' or '.'")
            for i, layer in enumerate(st.layers):
                if layer.recipe not in recipes:
                    known = ", ".join(sorted(recipes)) or "none"
                    raise ValueError(f"stacks.{name}.layers[{i}] ({layer.name}): no recipe named {layer.recipe!r}; "
                                     f"known: {known}")
            named = [(layer.name, layer.color) for layer in st.layers]
            named.append(("substrate", st.substrate_color or inspect.substrate_color))
            need = 2.0 * inspect.color_margin
            for i in range(len(named)):
                for j in range(i + 1, len(named)):
                    d = float(delta_e(srgb_to_lab(named[i][1]), srgb_to_lab(named[j][1])))
                    if d < need:
                        raise ValueError(
                            f"stacks.{name}: {named[i][0]} {list(named[i][1])} and {named[j][0]} {list(named[j][1])} "
                            f"are only delta E {d:.1f} apart; inspection needs at least 2 x inspect.color_margin "
                            f"= {need:g} to tell them apart")
        return v

    @model_validator(mode="after")
    def _stack_known(self) -> "CellConfig":
        if self.process.stack is not None and self.process.stack not in self.stacks:
            known = ", ".join(sorted(self.stacks)) or "none"
            raise ValueError(f"process.stack: no stack named {self.process.stack!r}; known: {known}")
        return self

    def stack_recipes(self, stack: str) -> list[LaserRecipe]:
        """The recipe of each layer of ``stack``, top layer first."""
        st = self.stacks[stack]
        return [self.recipes[layer.recipe].laser_recipe(layer.recipe) for layer in st.layers]

    @field_validator("driver")
    @classmethod
    def _driver_kinds(cls, v: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(v) - set(DevicesSection.model_fields))
        if unknown:
            raise ValueError(f"unknown device {unknown[0]!r}; known: {', '.join(DevicesSection.model_fields)}")
        return v

    @model_validator(mode="after")
    def _tile_fits(self) -> "CellConfig":
        if self.plan.overlap >= self.laser.tile_size:
            raise ValueError(
                f"plan.overlap ({self.plan.overlap}) must be smaller than laser.tile_size ({self.laser.tile_size})"
            )
        return self

    @model_validator(mode="after")
    def _one_fire_output(self) -> "CellConfig":
        """A cell that fires the laser from the robot has one output for it: the URScript export
        must not pulse another one."""
        robot_output = self.driver.get("robot", {}).get("laser_output")
        # a value that is no output number is the driver's options to refuse, by name
        if isinstance(robot_output, int) and robot_output != self.export.fire_output:
            raise ValueError(
                f"export.fire_output ({self.export.fire_output}) and driver.robot.laser_output ({robot_output}) "
                "name different outputs for the same laser: set them equal"
            )
        return self

    # conveniences with frames named as the code uses them
    @property
    def T_flange_camera(self) -> np.ndarray:
        return np.asarray(self.frames.T_flange_camera, dtype=float)

    @property
    def T_flange_laser(self) -> np.ndarray:
        return np.asarray(self.frames.T_flange_laser, dtype=float)

    @property
    def up(self) -> np.ndarray:
        return np.asarray(self.frames.up, dtype=float)


def _name_ok(name: str) -> bool:
    return re.fullmatch(_NAME, name) is not None


# --- loading --------------------------------------------------------------------------------------

REPO_CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def default_config_path() -> Path:
    """The embedded simulated-cell config: config/sim.toml in a checkout, else the packaged copy."""
    repo = REPO_CONFIG_DIR / "sim.toml"
    if repo.is_file():
        return repo
    return Path(__file__).resolve().parents[1] / "data" / "sim.toml"


def parse_override(text: str, what: str = "--set", example: str = "laser.tile_size=0.04") -> tuple[list[str], Any]:
    """``laser.tile_size=0.04`` -> (["laser", "tile_size"], 0.04); values are TOML, else strings."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"{what} {text!r}: expected KEY=VALUE, e.g. {example}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: Iterable[str], what: str = "--set",
                    example: str = "laser.tile_size=0.04") -> dict[str, Any]:
    """``data`` with each KEY=VALUE set (dotted keys nest); ``what`` and ``example`` word the errors."""
    data = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text, what, example)
        node = data
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{what} {text!r}: {'.'.join(path[:-1])} is not a table")
            node = child
        node[path[-1]] = value
    return data


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_KEYED = re.compile(r"^[a-z_]+(\.[A-Za-z0-9_.\[\]-]+)+: ")


def format_error(err: dict[str, Any]) -> str:
    """One pydantic error as 'key.path: what was expected, got X'."""
    loc = ".".join(str(p) for p in err["loc"] if not str(p).startswith("function-")) or "(top level)"
    kind, ctx, got = err["type"], err.get("ctx") or {}, err.get("input")
    if kind == "missing":
        return f"{loc}: required key is missing"
    if kind == "extra_forbidden":
        return f"{loc}: unknown key"
    ops = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}
    if kind in ops:
        bound = next(iter(ctx.values()))
        bound = f"{bound:g}" if isinstance(bound, float) else bound
        return f"{loc}: must be {ops[kind]} {bound}, got {_describe(got)}"
    if kind in {"float_parsing", "float_type"}:
        return f"{loc}: must be a number, got {_describe(got)}"
    if kind in {"int_parsing", "int_type", "int_from_float"}:
        return f"{loc}: must be an integer, got {_describe(got)}"
    if kind in {"bool_parsing", "bool_type"}:
        return f"{loc}: must be true or false, got {_describe(got)}"
    if kind in {"string_type"}:
        return f"{loc}: must be a string, got {_describe(got)}"
    if kind == "literal_error":
        return f"{loc}: must be one of {ctx.get('expected')}, got {_describe(got)}"
    if kind == "string_pattern_mismatch":
        return f"{loc}: must match {ctx.get('pattern')}, got {_describe(got)}"
    if kind in {"string_too_short", "string_too_long"}:
        n = ctx.get("min_length", ctx.get("max_length"))
        bound = "at least" if kind == "string_too_short" else "at most"
        return f"{loc}: must be {bound} {n} character{'s' if n != 1 else ''} long, got {_describe(got)}"
    if kind in ("list_type", "tuple_type"):
        return f"{loc}: must be a list, got {_describe(got)}"
    if kind in {"too_short", "too_long"}:
        return f"{loc}: {err['msg'].lower()}"
    if kind == "value_error":
        msg = str(ctx.get("error", err["msg"]))
        # a validator over a whole table that names the deeper key itself (recipes.x: ..., process.stack: ...)
        if msg.startswith(f"{loc}.") or (loc == "(top level)" and _KEYED.match(msg)):
            return msg
        return f"{loc}: {msg}"
    return f"{loc}: {err['msg']}, got {_describe(got)}"


def validate(data: dict[str, Any], source: str) -> CellConfig:
    try:
        return CellConfig.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        first = format_error(errors[0])
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise ConfigError(f"{source}: {first}{more}") from None


def read_toml(path: Path, what: str = "config file") -> dict[str, Any]:
    """A TOML file's contents; ``what`` names the kind of file in the error (config file, fault schedule)."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a {what}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


class LoadedConfig:
    """A validated config and where it came from (relative paths resolve against ``base_dir``)."""

    def __init__(self, config: CellConfig, path: Path, raw: dict[str, Any]):
        self.config = config
        self.path = path
        self.raw = raw

    @property
    def base_dir(self) -> Path:
        return self.path.parent

    def resolve(self, path: str) -> Path:
        p = Path(os.path.expanduser(path))
        return p if p.is_absolute() else self.base_dir / p

    def named_files(self) -> list[tuple[str, Path, str]]:
        """(key, path, what) for every file or device this config names that must exist when the
        cell starts; the Zenoh config's own files are listed by ``cellctl.runtime.hmi.zconfig``."""
        c = self.config
        out: list[tuple[str, Path, str]] = []
        if c.hmi.zenoh_config:
            out.append(("hmi.zenoh_config", self.resolve(c.hmi.zenoh_config), "Zenoh config file"))
        if c.perception.segmentation == "sam" and c.perception.sam_checkpoint:
            out.append(("perception.sam_checkpoint", self.resolve(c.perception.sam_checkpoint), "SAM checkpoint"))
        for kind, url in c.devices.model_dump().items():
            scheme, _, rest = str(url).partition("://")
            target = rest.split("?", 1)[0]
            if scheme in ("realsense+file", "capture") and target:
                out.append((f"devices.{kind}", self.resolve(target), "recording" if "file" in scheme else "capture folder"))
            elif scheme == "serial" and target and "laser" not in c.sim.servers:  # a simulator makes its own pty
                out.append((f"devices.{kind}", self.resolve(target), "serial port"))
        return out

    def journal_path(self, state_dir: Path | None = None) -> Path:
        p = Path(os.path.expanduser(self.config.journal.path))
        if p.is_absolute():
            return p
        if state_dir is None:
            env = os.environ.get("STATE_DIRECTORY")
            if env:
                state_dir = Path(env.split(":")[0])
            else:
                xdg = os.environ.get("XDG_STATE_HOME", os.path.expanduser("~/.local/state"))
                state_dir = Path(xdg) / "cellctl"
        return state_dir / p


RECIPE_TABLES = ("recipes", "stacks")


def merge_recipes_file(raw: dict[str, Any], path: Path) -> tuple[dict[str, Any], str]:
    """``raw`` with the [recipes] and [stacks] of ``process.recipes_file`` added (a shop keeps its
    approved recipes in one file for every cell), and the source to name in errors."""
    name = (raw.get("process") or {}).get("recipes_file") if isinstance(raw.get("process"), dict) else None
    if not isinstance(name, str) or not name:
        return raw, str(path)
    f = Path(os.path.expanduser(name))
    if not f.is_absolute():
        f = path.resolve().parent / f
    extra = read_toml(f)
    unknown = sorted(set(extra) - set(RECIPE_TABLES))
    if unknown:
        raise ConfigError(f"{f}: {unknown[0]}: unknown table; a recipes file holds only [recipes.*] and [stacks.*]")
    merged = copy.deepcopy(raw)
    for table in RECIPE_TABLES:
        items = extra.get(table, {})
        if not isinstance(items, dict):
            raise ConfigError(f"{f}: {table}: must be a table of named tables")
        own = merged.setdefault(table, {})
        twice = sorted(set(own) & set(items))
        if twice:
            raise ConfigError(f"{path}: {table}.{twice[0]} is defined here and in {f}: keep one")
        own.update(copy.deepcopy(items))
    return merged, f"{path} (with {f})"


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> LoadedConfig:
    """Read, override and validate a cell config, including the chosen drivers' own options."""
    p = Path(path) if path is not None else default_config_path()
    raw = apply_overrides(read_toml(p), overrides)
    from cellctl.calibration.store import apply_calibration_files  # late: it imports nothing of the runtime

    raw = apply_calibration_files(raw, p.resolve().parent, str(p))
    raw, source = merge_recipes_file(raw, p)
    config = validate(raw, source)
    check_driver_options(config, source)
    return LoadedConfig(config, p.resolve(), raw)


# --- driver options: the one place config meets the driver registry ------------------------------


def driver_options(config: CellConfig) -> dict[str, dict[str, Any]]:
    """kind -> the options its driver is opened with: the user's ``[driver.<kind>]`` table plus
    the cell-wide settings that driver's Options declares (``CELL_SETTINGS``), so drivers never
    see the whole config. A cell-wide setting has one home: the driver table may not repeat it."""
    from drivers import registry

    out: dict[str, dict[str, Any]] = {}
    for kind in registry.DEVICE_KINDS:
        try:
            cls = registry.driver_class(kind, registry.parse_url(getattr(config.devices, kind)))
        except DeviceUnavailable:
            out[kind] = dict(config.driver.get(kind, {}))  # its SDK is missing: reported when the device is opened
            continue
        out[kind] = options_for(config, kind, cls)
    return out


def options_for(config: CellConfig, kind: str, cls: type, table: dict[str, Any] | None = None) -> dict[str, Any]:
    """The options driver ``cls`` is opened with as the ``kind`` device of this cell: ``table``
    (default: the config's ``[driver.<kind>]``) plus the cell-wide settings its Options declares."""
    from drivers import registry

    table = dict(config.driver.get(kind, {}) if table is None else table)
    for name, key in registry.cell_settings(cls).items():
        if name in table:
            raise ConfigError(f"driver.{kind}.{name}: set for the whole cell by {key}, not in [driver.{kind}]")
        table[name] = _cell_value(config, key, cls.Options.model_fields[name].annotation)
    return table


def _cell_value(config: CellConfig, key: str, annotation: Any) -> Any:
    """The config value at dotted ``key`` as plain data; a section going into a smaller model
    keeps only that model's fields."""
    value: Any = config
    for part in key.split("."):
        value = getattr(value, part)
    if isinstance(value, BaseModel):
        value = value.model_dump()
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            value = {k: v for k, v in value.items() if k in annotation.model_fields}
    elif isinstance(value, np.ndarray):
        value = value.tolist()
    return value


def check_driver_options(config: CellConfig, source: str) -> None:
    """Validate each chosen driver's options as it will be opened, so `config check` catches them."""
    from drivers import registry

    try:
        options = driver_options(config)
        for kind in registry.DEVICE_KINDS:
            url = registry.parse_url(getattr(config.devices, kind))
            try:
                cls = registry.driver_class(kind, url)
            except DeviceUnavailable:
                continue  # reported when the device is opened; the config itself may be fine
            registry.validate_options(kind, cls, options[kind])
    except registry.OptionsError as exc:
        raise ConfigError(f"{source}: {format_error(exc.error)}") from None
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None

