"""Keep-out zones: areas of the part the beam must never enter (rivet heads, sensors, sealant, drain
holes, data plates).

A zone is a polygon either in a capture's pixel coordinates (what an operator draws on the colour
image), cast through that capture's pinhole model and ``T_base_camera`` onto the surface model, or
in the base frame (from CAD or a fixture definition), projected onto the surface model. The
planner grows every zone by ``plan.keepout_margin`` and leaves the grown zone out of every tile.

The JSON form (``cellctl plan --keepout FILE``, and the same list as a job's ``keepouts``)::

    [{"capture": 0, "pixels": [[u, v], ...], "name": "rivet row"},
     {"frame": "base", "points": [[x, y, z], ...]}]

Parsing refuses anything else with one line naming the zone's index and the field.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon

from cellctl.core.errors import PlanError

MAX_ZONES = 500
MAX_POINTS = 2000  # per zone


@dataclass(frozen=True)
class KeepOut:
    """One zone as given: pixels of capture ``capture``, or ``points`` in the base frame (metres)."""

    index: int
    capture: int | None = None
    pixels: tuple[tuple[float, float], ...] = ()
    points: tuple[tuple[float, float, float], ...] = ()
    name: str = ""

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = ({"capture": self.capture, "pixels": [list(p) for p in self.pixels]}
                             if self.capture is not None else
                             {"frame": "base", "points": [list(p) for p in self.points]})
        if self.name:
            d["name"] = self.name
        return d


def _where(source: str, i: int, field: str | None = None) -> str:
    return f"{source}[{i}]" + (f".{field}" if field else "")


def _numbers(pts: Any, n: int, where: str) -> list[tuple[float, ...]]:
    if not isinstance(pts, list):
        raise PlanError(f"{where}: must be a list of [{', '.join('xyz'[:n] if n == 3 else 'uv')}] points")
    if len(pts) < 3:
        raise PlanError(f"{where}: a zone needs at least 3 points, got {len(pts)}")
    if len(pts) > MAX_POINTS:
        raise PlanError(f"{where}: at most {MAX_POINTS} points, got {len(pts)}")
    out = []
    for j, p in enumerate(pts):
        if (not isinstance(p, list) or len(p) != n
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in p)):
            raise PlanError(f"{where}[{j}]: must be a list of {n} finite numbers, got {p!r}"[:200])
        out.append(tuple(float(v) for v in p))
    return out


def _simple(ring2d: np.ndarray, where: str) -> None:
    poly = Polygon(ring2d)
    if not poly.is_valid:
        raise PlanError(f"{where}: the polygon crosses itself ({shapely.is_valid_reason(poly)})")
    if poly.area <= 0:
        raise PlanError(f"{where}: the polygon has no area")


def parse_keepouts(data: Any, source: str = "keepouts") -> tuple[KeepOut, ...]:
    """Validate the JSON form; errors name the zone's index and the field."""
    if data is None:
        return ()
    if not isinstance(data, list):
        raise PlanError(f"{source}: must be a list of zones, each {{\"capture\": N, \"pixels\": [[u, v], ...]}} "
                        "or {\"frame\": \"base\", \"points\": [[x, y, z], ...]}")
    if len(data) > MAX_ZONES:
        raise PlanError(f"{source}: at most {MAX_ZONES} zones, got {len(data)}")
    zones = []
    for i, z in enumerate(data):
        if not isinstance(z, dict):
            raise PlanError(f"{_where(source, i)}: must be an object with capture and pixels, or frame and points")
        name = z.get("name", "")
        if not isinstance(name, str) or len(name) > 200:
            raise PlanError(f"{_where(source, i, 'name')}: must be a string of at most 200 characters")
        if "capture" in z or "pixels" in z:
            unknown = sorted(set(z) - {"capture", "pixels", "name"})
            if unknown:
                raise PlanError(f"{_where(source, i, unknown[0])}: unknown key (a pixel zone has capture, pixels, name)")
            cap = z.get("capture")
            if isinstance(cap, bool) or not isinstance(cap, int) or cap < 0:
                raise PlanError(f"{_where(source, i, 'capture')}: must be a capture index (0, 1, ...), got {cap!r}")
            if "pixels" not in z:
                raise PlanError(f"{_where(source, i, 'pixels')}: required key is missing")
            px = _numbers(z["pixels"], 2, _where(source, i, "pixels"))
            _simple(np.asarray(px), _where(source, i, "pixels"))
            zones.append(KeepOut(index=i, capture=cap, pixels=tuple(px), name=name))  # type: ignore[arg-type]
        elif "frame" in z or "points" in z:
            unknown = sorted(set(z) - {"frame", "points", "name"})
            if unknown:
                raise PlanError(f"{_where(source, i, unknown[0])}: unknown key (a base-frame zone has frame, points, name)")
            if z.get("frame") != "base":
                raise PlanError(f"{_where(source, i, 'frame')}: must be \"base\" (the robot base frame), got {z.get('frame')!r}")
            if "points" not in z:
                raise PlanError(f"{_where(source, i, 'points')}: required key is missing")
            pts = np.asarray(_numbers(z["points"], 3, _where(source, i, "points")))
            if np.abs(pts).max() > 10.0:
                raise PlanError(f"{_where(source, i, 'points')}: coordinates are metres in the base frame; "
                                f"{np.abs(pts).max():g} is beyond any cell (millimetres?)")
            # the polygon must span an area: its points' best-fit plane must hold a simple polygon
            c = pts.mean(axis=0)
            _, sv, Vt = np.linalg.svd(pts - c)
            if sv[1] < 1e-6:
                raise PlanError(f"{_where(source, i, 'points')}: the points lie on a line")
            _simple((pts - c) @ Vt[:2].T, _where(source, i, "points"))
            zones.append(KeepOut(index=i, points=tuple(map(tuple, pts.tolist())), name=name))  # type: ignore[arg-type]
        else:
            raise PlanError(f"{_where(source, i)}: give capture and pixels, or frame and points")
    return tuple(zones)


def load_keepouts(path: str | Path) -> tuple[KeepOut, ...]:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise PlanError(f"{path}: no such keep-out file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PlanError(f"{path}: not valid JSON ({exc})") from None
    return parse_keepouts(data, str(path))


def check_captures(zones: Sequence[KeepOut], captures: Sequence, source: str = "keepouts") -> None:
    """Pixel zones name a capture that exists and lie on its image."""
    for z in zones:
        if z.capture is None:
            continue
        if z.capture >= len(captures):
            raise PlanError(f"{_where(source, z.index, 'capture')}: capture {z.capture} does not exist "
                            f"(the job has {len(captures)} capture{'s' if len(captures) != 1 else ''})")
        intr = captures[z.capture].intrinsics
        px = np.asarray(z.pixels)
        out = (px[:, 0] < -0.5) | (px[:, 1] < -0.5) | (px[:, 0] > intr.width - 0.5) | (px[:, 1] > intr.height - 0.5)
        if out.any():
            j = int(np.argmax(out))
            raise PlanError(f"{_where(source, z.index, 'pixels')}[{j}]: [{z.pixels[j][0]:g}, {z.pixels[j][1]:g}] is outside capture "
                            f"{z.capture}'s {intr.width}x{intr.height} image")


@dataclass(frozen=True, eq=False)
class SurfaceZone:
    """A zone on the surface model: as drawn, and grown by the margin, in the model's (u, v)."""

    keepout: KeepOut
    uv: Polygon
    grown: Polygon
    margin: float


def _pixel_rays(capture, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    i = capture.intrinsics
    d_cam = np.stack([(px[:, 0] - i.ppx) / i.fx, (px[:, 1] - i.ppy) / i.fy, np.ones(len(px))], axis=1)
    T = capture.T_base_camera
    return T[:3, 3], d_cam @ T[:3, :3].T


def _densify(ring: np.ndarray, step: float) -> np.ndarray:
    """Points along a closed ring no further apart than ``step`` (a straight edge in the image or
    in space is a curve on a curved part)."""
    closed = np.vstack([ring, ring[:1]])
    out = []
    for p, q in zip(closed[:-1], closed[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(q - p) / step)))
        out.append(p + (q - p) * (np.arange(k) / k)[:, None])
    return np.vstack(out)


def project_to_surface(surface, p_base: np.ndarray, iterations: int = 10) -> np.ndarray:
    """(u, v) of the surface point nearest to each base-frame point (Gauss-Newton on the model)."""
    if not getattr(surface, "is_height_field", True):  # a sheet finds its own foot points
        return np.asarray(surface.project(np.asarray(p_base, dtype=float)))[:, :2].copy()
    local = surface.to_local(np.asarray(p_base, dtype=float))
    u, v = local[:, 0].copy(), local[:, 1].copy()
    for _ in range(iterations):
        w = surface.field.height(u, v)
        gu, gv = surface.field.gradient(u, v)
        r = np.stack([u - local[:, 0], v - local[:, 1], w - local[:, 2]], axis=1)
        Ju = np.stack([np.ones_like(u), np.zeros_like(u), gu], axis=1)
        Jv = np.stack([np.zeros_like(u), np.ones_like(u), gv], axis=1)
        a, b, d = np.sum(Ju * Ju, 1), np.sum(Ju * Jv, 1), np.sum(Jv * Jv, 1)
        ru, rv = np.sum(Ju * r, 1), np.sum(Jv * r, 1)
        det = a * d - b * b
        du = (d * ru - b * rv) / det
        dv = (a * rv - b * ru) / det
        u -= np.clip(du, -0.05, 0.05)
        v -= np.clip(dv, -0.05, 0.05)
        if max(np.abs(du).max(), np.abs(dv).max()) < 1e-9:
            break
    return np.stack([u, v], axis=1)


def cast_zones(zones: Sequence[KeepOut], surface, captures: Sequence, margin: float,
               step: float = 0.002, source: str = "keepouts") -> tuple[SurfaceZone, ...]:
    """Each zone on the surface model, as drawn and grown by ``margin``. Pixel zones use the
    capture as perception used it (after registration), so pass the perceived views' captures."""
    out = []
    for z in zones:
        if z.capture is not None:
            cap = captures[z.capture]
            # densify in pixels: about ``step`` on the part at the capture's range
            px = np.asarray(z.pixels, dtype=float)
            o, d = _pixel_rays(cap, px)
            uvt = surface.intersect(o, d)
            rng = float(np.median(np.abs(uvt[:, 2]) * np.linalg.norm(d, axis=1)))
            px_step = max(0.5, step / max(rng, 1e-3) * cap.intrinsics.fx)
            dense = _densify(px, px_step)
            o, d = _pixel_rays(cap, dense)
            uvt = surface.intersect(o, d)
            if not np.all(np.isfinite(uvt)) or np.any(uvt[:, 2] <= 0):
                raise PlanError(f"{_where(source, z.index, 'pixels')}: the zone does not lie on the part seen by "
                                f"capture {z.capture}")
            uv = uvt[:, :2]
        else:
            uv = project_to_surface(surface, _densify(np.asarray(z.points), step))
        poly = Polygon(uv)
        if not poly.is_valid:
            poly = shapely.make_valid(poly).buffer(0)
        if poly.is_empty or poly.area <= 0:
            raise PlanError(f"{_where(source, z.index)}: the zone has no area on the surface model")
        # margin in (u, v) is at least the margin along the surface (the surface is never shorter)
        out.append(SurfaceZone(z, poly, poly.buffer(margin, join_style="round") if margin > 0 else poly, margin))
    return tuple(out)


def zones_of_plan(plan_keepouts: Sequence, surface) -> list[SurfaceZone]:
    """A plan's keep-out zones (``PlanKeepOut``, as the plan recorded them in the base frame) back on
    ``surface``: what a later plan of the same part (a rework) must keep out of too."""
    out = []
    for k in plan_keepouts:
        source = dict(k.source)
        drawn = parse_keepouts([source], "plan.keepouts")[0]
        grown = [Polygon(project_to_surface(surface, np.asarray(r, dtype=float))) for r in k.grown if len(r) >= 3]
        ring = Polygon(project_to_surface(surface, np.asarray(k.ring, dtype=float))) if len(k.ring) >= 3 else None
        geom = shapely.union_all([g if g.is_valid else shapely.make_valid(g) for g in grown]) if grown else ring
        if geom is None or geom.is_empty:
            continue
        out.append(SurfaceZone(KeepOut(k.index, drawn.capture, drawn.pixels, drawn.points, k.name),
                               ring if ring is not None else geom, geom, k.margin))
    return out


def union(zones: Sequence[SurfaceZone]):
    return shapely.union_all([z.grown for z in zones]) if zones else None


def rings_base(surface, geom, step: float = 0.002) -> tuple[tuple[tuple[float, float, float], ...], ...]:
    """A (u, v) polygon's exterior rings on the surface in the base frame, for pictures and HMIs."""
    out = []
    for poly in (getattr(geom, "geoms", None) or [geom]):
        if poly.is_empty:
            continue
        e = np.asarray(shapely.segmentize(poly, step).exterior.coords)
        p = surface.point(e[:, 0], e[:, 1])
        out.append(tuple(tuple(round(float(c), 7) for c in q) for q in p))
    return tuple(out)
