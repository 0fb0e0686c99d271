"""The plan: tiles in execution order with their laser tool poses, as data and as plan.json.

plan.json (schema ``cellctl.plan/2``; ``/1`` files still load) is what the robot executes and what an operator approves, so
loading one validates everything a bad file could get wrong and names the key that is wrong.

Tiles are numbered 1, 2, ... in execution order (every pass): that number is what plan.png labels,
what the journal, status and events call ``#n``, and what `decide tile=n` takes.

Tile convention: ``pose`` is the laser tool frame in the robot base frame as a UR pose (origin at
the operation point, z along the beam, x and y along the tile's edges); the tile is the square of
side ``size`` centred at ``origin + focal_length * z`` in the plane of x and y; ``clip``, where
present, is a polygon in tile coordinates (metres along x and y from the tile's centre) and only
its inside is rastered. ``raster_area`` is the area the head rasters for the tile per pass (the
clip polygon's, or the square's), which the laser-on time follows.

Schema 2 adds, compatibly: ``raster_area`` per tile and ``keepouts`` (the zones the beam must not
enter, as given and as rings in the base frame, for pictures and HMIs).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.core import geometry
from cellctl.core.errors import PlanError
from cellctl.core.types import TilePattern

SCHEMA = "cellctl.plan/2"
READABLE = ("cellctl.plan/1", "cellctl.plan/2")
KINDS = ("plan", "rework")


@dataclass(frozen=True)
class Tile:
    id: str
    row: int
    col: int
    pass_: int
    size: float
    waypoint: tuple[float, float, float]  # on the surface, base frame
    normal: tuple[float, float, float]  # out of the part, base frame
    pose: tuple[float, float, float, float, float, float]
    clip: tuple[tuple[float, float], ...] | None = None
    focus_offset: float = 0.0  # focal plane above the waypoint along the normal, metres
    focus_error: float = 0.0  # worst distance of the tile's part area from the focal plane
    area: float = 0.0  # part area the tile ablates, m^2
    raster_area: float = 0.0  # area the head rasters per pass, in the tile's plane, m^2 (0: not recorded)
    power: float | None = None  # fraction of the source's power for this tile (None: the job's setting)

    def pattern(self, passes: int = 1) -> TilePattern:
        """What the scan head rasters here; ``passes`` per tile, as the layer's recipe says."""
        return TilePattern(size=self.size, clip=self.clip, passes=passes)

    def T_base_tool(self) -> np.ndarray:
        return geometry.pose_to_matrix(self.pose)


@dataclass(frozen=True)
class Rejected:
    id: str
    reason: str
    waypoint: tuple[float, float, float]


@dataclass(frozen=True)
class PlanKeepOut:
    """A keep-out zone as the plan honours it: ``source`` as given (pixels of a capture or base-frame
    points), ``ring`` the zone cast onto the surface and ``grown`` it grown by ``margin`` (the area
    no tile rasters), both as rings in the base frame."""

    index: int
    source: dict[str, Any]
    ring: tuple[tuple[float, float, float], ...]
    grown: tuple[tuple[tuple[float, float, float], ...], ...]
    margin: float
    name: str = ""


@dataclass(frozen=True)
class Plan:
    focal_length: float
    depth_of_field: float
    tile_size: float
    overlap: float
    surface: dict[str, Any]
    tiles: tuple[Tile, ...]  # execution order, every pass
    rejected: tuple[Rejected, ...] = ()
    metrics: dict[str, Any] = field(default_factory=dict)
    outline: tuple[tuple[tuple[float, float, float], ...], ...] = ()  # rings in the base frame
    holes: tuple[tuple[tuple[float, float, float], ...], ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)
    keepouts: tuple[PlanKeepOut, ...] = ()
    kind: str = "plan"  # "plan" (the whole part) or "rework" (what an inspection found left)
    follows: dict[str, Any] | None = None  # a rework plan: the plan it follows (file, digest, layer, pass)

    def passes(self) -> int:
        return max((t.pass_ for t in self.tiles), default=0)

    @property
    def first_number(self) -> int:
        """The number of the first tile: 1, or where a job's later pass (a rework plan) goes on
        counting after the tiles its earlier passes fired, so a number names one tile in a job."""
        return int(self.meta.get("first_number", 1))

    def numbered(self) -> list[tuple[int, Tile]]:
        return list(enumerate(self.tiles, start=self.first_number))

    def tile(self, number: int) -> Tile:
        """The tile with job number ``number``; IndexError for one this plan does not hold."""
        i = number - self.first_number
        if not 0 <= i < len(self.tiles):
            raise IndexError(f"tile {number} is not in this plan (tiles {self.first_number}.."
                             f"{self.first_number + len(self.tiles) - 1})")
        return self.tiles[i]

    def to_json(self) -> dict[str, Any]:
        tiles = []
        for number, t in self.numbered():
            d = {
                "number": number, "id": t.id, "row": t.row, "col": t.col, "pass": t.pass_, "size": _r(t.size),
                "waypoint": _rl(t.waypoint), "normal": _rl(t.normal, 9), "pose": _rl(t.pose, 9),
                "focus_offset": _r(t.focus_offset), "focus_error": _r(t.focus_error), "area": _r(t.area, 9),
            }
            if t.raster_area:
                d["raster_area"] = _r(t.raster_area, 9)
            if t.power is not None:
                d["power"] = _r(t.power, 6)
            if t.clip is not None:
                d["clip"] = [_rl(p) for p in t.clip]
            tiles.append(d)
        out: dict[str, Any] = {
            "schema": SCHEMA,
            "kind": self.kind,
            "units": "m",
            "frame": "base",
            "laser": {"focal_length": self.focal_length, "depth_of_field": self.depth_of_field,
                      "tile_size": self.tile_size},
            "overlap": self.overlap,
            "surface": self.surface,
            "tiles": tiles,
            "rejected": [asdict(r) for r in self.rejected],
            "metrics": self.metrics,
            "outline": [[_rl(p) for p in ring] for ring in self.outline],
            "holes": [[_rl(p) for p in ring] for ring in self.holes],
            "meta": self.meta,
            "keepouts": [{"index": k.index, "name": k.name, "source": k.source, "margin": k.margin,
                          "ring": [_rl(p) for p in k.ring], "grown": [[_rl(p) for p in r] for r in k.grown]}
                         for k in self.keepouts],
        }
        if self.follows is not None:
            out["follows"] = self.follows
        return out

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_json(), indent=1))
        return path


def _r(x: float, nd: int = 7) -> float:
    return round(float(x), nd)


def _rl(xs, nd: int = 7) -> list[float]:
    return [round(float(x), nd) for x in xs]


# --- loading -----------------------------------------------------------------------------------


def _need(d: dict, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise PlanError(f"{where}: missing key {key!r}")
    return d[key]


def _num(x: Any, where: str, positive: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
        raise PlanError(f"{where}: must be a finite number, got {x!r}")
    if positive and x <= 0:
        raise PlanError(f"{where}: must be > 0, got {x!r}")
    return float(x)


def _power(x: Any, where: str) -> float | None:
    if x is None:
        return None
    v = _num(x, where, positive=True)
    if v > 1.0:
        raise PlanError(f"{where}: a fraction of the source's power, at most 1, got {x!r}")
    return v


def _vec(x: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(x, list) or len(x) != n:
        raise PlanError(f"{where}: must be a list of {n} numbers, got {x!r}"[:200])
    return tuple(_num(v, f"{where}[{i}]") for i, v in enumerate(x))


def plan_from_json(data: Any, source: str = "plan.json") -> Plan:
    if not isinstance(data, dict):
        raise PlanError(f"{source}: must hold a JSON object")
    schema = data.get("schema")
    if schema not in READABLE:
        raise PlanError(f"{source}: schema is {schema!r}, this cellctl reads {' and '.join(map(repr, READABLE))}")
    if data.get("units") != "m" or data.get("frame") != "base":
        raise PlanError(f"{source}: units must be 'm' and frame 'base'")
    kind = data.get("kind", "plan")
    if kind not in KINDS:
        raise PlanError(f"{source}: kind is {kind!r}; a plan is one of {', '.join(KINDS)}")
    follows = data.get("follows")
    if kind == "rework" and not isinstance(follows, dict):
        raise PlanError(f"{source}: a rework plan needs 'follows', the plan it follows")
    laser = _need(data, "laser", source)
    f = _num(_need(laser, "focal_length", f"{source}: laser"), f"{source}: laser.focal_length", True)
    dof = _num(_need(laser, "depth_of_field", f"{source}: laser"), f"{source}: laser.depth_of_field", True)
    size = _num(_need(laser, "tile_size", f"{source}: laser"), f"{source}: laser.tile_size", True)
    overlap = _num(_need(data, "overlap", source), f"{source}: overlap")
    raw_tiles = _need(data, "tiles", source)
    if not isinstance(raw_tiles, list):
        raise PlanError(f"{source}: tiles must be a list")
    tiles = []
    seen: set[tuple[str, int]] = set()
    meta_in = data.get("meta", {})
    first = meta_in.get("first_number", 1) if isinstance(meta_in, dict) else 1
    if not isinstance(first, int) or isinstance(first, bool) or first < 1:
        raise PlanError(f"{source}: meta.first_number must be a whole number from 1, got {first!r}")
    for i, t in enumerate(raw_tiles):
        w = f"{source}: tiles[{i}]"
        tid = _need(t, "id", w)
        if not isinstance(tid, str) or not tid:
            raise PlanError(f"{w}.id: must be a non-empty string")
        number = t.get("number", first + i)
        if number != first + i or isinstance(number, bool):
            raise PlanError(f"{w}.number: tiles are numbered {first}, {first + 1}, ... in execution order; "
                            f"expected {first + i}, got {number!r}")
        pass_ = int(_num(_need(t, "pass", w), f"{w}.pass"))
        if (tid, pass_) in seen:
            raise PlanError(f"{w}: tile {tid!r} appears twice in pass {pass_}")
        seen.add((tid, pass_))
        pose = _vec(_need(t, "pose", w), 6, f"{w}.pose")
        clip = t.get("clip")
        if clip is not None:
            if not isinstance(clip, list) or len(clip) < 3:
                raise PlanError(f"{w}.clip: must be a polygon of at least 3 [x, y] points")
            clip = tuple(_vec(p, 2, f"{w}.clip[{j}]") for j, p in enumerate(clip))
        normal = _vec(_need(t, "normal", w), 3, f"{w}.normal")
        if abs(np.linalg.norm(normal) - 1.0) > 1e-3:
            raise PlanError(f"{w}.normal: must be a unit vector")
        tiles.append(Tile(
            id=tid, row=int(_num(_need(t, "row", w), f"{w}.row")), col=int(_num(_need(t, "col", w), f"{w}.col")),
            pass_=pass_, size=_num(t.get("size", size), f"{w}.size", True),
            waypoint=_vec(_need(t, "waypoint", w), 3, f"{w}.waypoint"), normal=normal, pose=pose,  # type: ignore[arg-type]
            clip=clip, focus_offset=_num(t.get("focus_offset", 0.0), f"{w}.focus_offset"),  # type: ignore[arg-type]
            focus_error=_num(t.get("focus_error", 0.0), f"{w}.focus_error"), area=_num(t.get("area", 0.0), f"{w}.area"),
            raster_area=_num(t.get("raster_area", 0.0), f"{w}.raster_area"),
            power=_power(t.get("power"), f"{w}.power"),
        ))
    rejected = tuple(
        Rejected(str(_need(r, "id", f"{source}: rejected")), str(r.get("reason", "")),
                 tuple(r.get("waypoint", (0.0, 0.0, 0.0))))  # type: ignore[arg-type]
        for r in data.get("rejected", [])
    )
    return Plan(
        focal_length=f, depth_of_field=dof, tile_size=size, overlap=overlap,
        surface=dict(data.get("surface", {})), tiles=tuple(tiles), rejected=rejected,
        metrics=dict(data.get("metrics", {})),
        outline=tuple(tuple(tuple(p) for p in ring) for ring in data.get("outline", [])),
        holes=tuple(tuple(tuple(p) for p in ring) for ring in data.get("holes", [])),
        meta=dict(data.get("meta", {})),
        keepouts=_keepouts(data.get("keepouts", []), source),
        kind=kind, follows=dict(follows) if isinstance(follows, dict) else None,
    )


def _ring(x: Any, where: str) -> tuple[tuple[float, float, float], ...]:
    if not isinstance(x, list) or len(x) < 3:
        raise PlanError(f"{where}: must be a ring of at least 3 [x, y, z] points")
    return tuple(_vec(p, 3, f"{where}[{j}]") for j, p in enumerate(x))  # type: ignore[misc]


def _keepouts(raw: Any, source: str) -> tuple[PlanKeepOut, ...]:
    if not isinstance(raw, list):
        raise PlanError(f"{source}: keepouts must be a list")
    out = []
    for i, k in enumerate(raw):
        w = f"{source}: keepouts[{i}]"
        grown = _need(k, "grown", w)
        if not isinstance(grown, list) or not grown:
            raise PlanError(f"{w}.grown: must be a list of rings")
        src = k.get("source", {})
        out.append(PlanKeepOut(
            index=int(_num(_need(k, "index", w), f"{w}.index")), source=dict(src) if isinstance(src, dict) else {},
            ring=_ring(_need(k, "ring", w), f"{w}.ring"),
            grown=tuple(_ring(r, f"{w}.grown[{j}]") for j, r in enumerate(grown)),
            margin=_num(k.get("margin", 0.0), f"{w}.margin"), name=str(k.get("name", "")),
        ))
    return tuple(out)


def load_plan(path: str | Path) -> Plan:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise PlanError(f"{path}: no such plan file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PlanError(f"{path}: not valid JSON ({exc})") from None
    return plan_from_json(data, str(path))
