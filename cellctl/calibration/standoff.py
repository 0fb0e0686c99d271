"""Standoff checks with the end effector's three distance sensors, before a tile fires.

With the robot settled at a tile's operation point, each sensor's distance is compared with the
distance the plan expects along the same beam (ray-cast on the job's surface model, so a curved
part is no false alarm). The differences, turned into displacements along the part's normal, are
fitted with a plane over the three spots: its offset at the beam axis is the standoff error, its
slope the tilt. Within ``limits.touch_up`` the tile's pose is corrected (the focal point moved onto
the surface where the beam axis meets it, the beam turned back onto the normal) and the robot
re-settles; beyond, the tile must not fire, with the reason in one line.

A sensor that reads nothing is named; one the model says looks past the part's edge is left out
(the plane is then fitted to what remains: two sensors give the standoff and the tilt along their
line, one the standoff alone). A stuck sensor, one that keeps its value while the geometry says it
should have changed, is found from the last few settled readings (:func:`stuck_sensors`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellctl.core import geometry
from cellctl.core.types import Pose

Distances = tuple["float | None", ...]


@dataclass(frozen=True, eq=False)
class SensorGeometry:
    """Where the sensors are on the flange and where they look (flange frame)."""

    names: tuple[str, ...]
    positions: np.ndarray  # (n, 3) metres
    directions: np.ndarray  # (n, 3) unit
    min_range: float = 0.05
    max_range: float = 0.40

    @classmethod
    def from_config(cls, section) -> "SensorGeometry":
        return cls(tuple(s.name for s in section.sensors),
                   np.array([s.position for s in section.sensors], dtype=float).reshape(-1, 3),
                   np.array([s.direction for s in section.sensors], dtype=float).reshape(-1, 3),
                   float(section.min_range), float(section.max_range))

    def rays(self, T_base_flange: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(origins, unit directions) in the base frame."""
        R, t = T_base_flange[:3, :3], T_base_flange[:3, 3]
        return self.positions @ R.T + t, self.directions @ R.T

    def in_range(self, d: float | None) -> bool:
        return d is not None and np.isfinite(d) and self.min_range <= d <= self.max_range


def expected_on_surface(surface, geom: SensorGeometry, T_base_flange: np.ndarray) -> Distances:
    """Distances the job's surface model expects along each sensor beam; None where the beam meets
    the model outside the part's outline (or not within the sensors' range)."""
    import shapely

    o, d = geom.rays(T_base_flange)
    uvt = surface.intersect(o, d)
    p = o + uvt[:, 2:] * d
    # converged: the point lies on the model
    local = surface.to_local(p)
    on = np.abs(local[:, 2] - surface.field.height(local[:, 0], local[:, 1])) < 1e-6
    inside = np.ones(len(o), dtype=bool) if surface.domain is None else shapely.contains_xy(
        surface.domain, uvt[:, 0], uvt[:, 1])
    return tuple(float(t) if ok and geom.min_range <= t <= geom.max_range else None
                 for t, ok in zip(uvt[:, 2], on & inside))


def expected_on_plane(geom: SensorGeometry, T_base_flange: np.ndarray, point: Sequence[float],
                      normal: Sequence[float]) -> Distances:
    """Distances to the plane through ``point`` with ``normal`` (a tile's tangent plane, when no
    surface model is at hand: exact on flat parts only)."""
    o, d = geom.rays(T_base_flange)
    n = np.asarray(normal, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((np.asarray(point, dtype=float) - o) @ n) / (d @ n)
    return tuple(float(x) if np.isfinite(x) and geom.min_range <= x <= geom.max_range else None for x in t)


@dataclass(frozen=True)
class StandoffCheck:
    """One tile's standoff check, for the emission gate and the journal."""

    tile: str
    planned: float  # metres, tool origin to the surface along the beam, as planned
    standoff: float | None  # as measured (planned + error)
    error: float | None  # metres, + = the surface is further away than planned
    tilt: float | None  # degrees between the measured and the planned surface normal
    readings: Distances
    expected: Distances
    used: tuple[str, ...]  # sensors the plane was fitted to
    corrected_pose: Pose | None = None  # within touch-up: where the robot must re-settle
    refused: str | None = None  # why the tile must not fire
    notes: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.refused is None

    def journal(self) -> dict[str, Any]:
        """The tile's journal fields: measured standoff and tilt, and what was done about them."""
        return {
            "standoff_m": None if self.standoff is None else round(self.standoff, 6),
            "standoff_error_m": None if self.error is None else round(self.error, 6),
            "tilt_deg": None if self.tilt is None else round(self.tilt, 4),
            "sensors": {"read_m": [None if r is None else round(r, 6) for r in self.readings],
                        "expected_m": [None if e is None else round(e, 6) for e in self.expected],
                        "used": list(self.used)},
            "corrected": self.corrected_pose is not None,
            "corrected_pose": None if self.corrected_pose is None else [round(x, 7) for x in self.corrected_pose],
            "refused": self.refused,
        }


def check_tile(
    tile: str,
    planned_pose: Sequence[float],
    planned_standoff: float,
    actual_pose: Sequence[float],
    T_flange_tool: np.ndarray,
    readings: Distances,
    expected: Distances,
    geom: SensorGeometry,
    touch_up_standoff: float,
    touch_up_angle: float,
    stuck: Sequence[str] = (),
    names: Sequence[str] | None = None,
) -> StandoffCheck:
    """Compare the sensors with the plan at the settled ``actual_pose`` (TCP = laser tool); the
    correction, if any, is applied to ``planned_pose``. ``expected`` comes from
    :func:`expected_on_surface` at the actual pose's flange."""
    names = tuple(names or geom.names)
    base = dict(tile=tile, planned=float(planned_standoff), readings=tuple(readings), expected=tuple(expected))

    def refuse(why: str, **kw) -> StandoffCheck:
        return StandoffCheck(**{**dict(standoff=None, error=None, tilt=None, used=()), **base, **kw}, refused=why)

    if len(readings) != len(names) or len(expected) != len(names):
        return refuse(f"tile {tile}: {len(readings)} distance readings for {len(names)} sensors")
    for name in stuck:
        return refuse(f"tile {tile}: distance sensor {name} is stuck (its reading has not changed while the arm moved)")
    for name, r in zip(names, readings):
        if not geom.in_range(r):
            return refuse(f"tile {tile}: distance sensor {name} reads nothing "
                          f"(no surface within {geom.min_range * 1000:.0f}..{geom.max_range * 1000:.0f} mm)")
    T_tool = geometry.pose_to_matrix(actual_pose)
    T_base_flange = T_tool @ geometry.invert(T_flange_tool)
    o, d = geom.rays(T_base_flange)
    beam = T_tool[:3, 2]  # into the part; the planned normal is -beam
    rows, h, used = [], [], []
    notes = []
    for k, name in enumerate(names):
        e = expected[k]
        if e is None:
            notes.append(f"{name} looks past the part's edge")
            continue
        spot = o[k] + e * d[k]
        local = geometry.transform_points(geometry.invert(T_tool), spot[None])[0]
        rows.append([1.0, local[0], local[1]])
        # the reading's excess along the sensor beam, as a displacement along the beam axis
        h.append((readings[k] - e) * float(d[k] @ beam))
        used.append(name)
    if not used:
        return refuse(f"tile {tile}: no distance sensor sees the part here (the plan puts every spot past its edge)")
    A, hv = np.asarray(rows), np.asarray(h)
    if len(used) == 3 and np.linalg.cond(A) < 1e6:
        a, gx, gy = np.linalg.solve(A, hv)
    elif len(used) >= 2:
        # the plane's slope along the line of the spots only
        line = A[1, 1:] - A[0, 1:]
        L = float(np.linalg.norm(line))
        u = line / L
        s = A[:, 1:] @ u
        slope = (hv[1] - hv[0]) / (s[1] - s[0])
        a = float(hv[0] - slope * s[0])
        gx, gy = slope * u
        notes.append("tilt across the spots' line not measured")
    else:
        a, gx, gy = float(hv[0]), 0.0, 0.0
        notes.append("tilt not measured")
    tilt = float(np.degrees(np.arctan(np.hypot(gx, gy))))
    error = float(a)
    measured = dict(standoff=planned_standoff + error, error=error, tilt=tilt, used=tuple(used), notes=tuple(notes))
    if abs(error) > touch_up_standoff:
        side = "further away than" if error > 0 else "closer than"
        return refuse(f"tile {tile}: the surface is {abs(error) * 1000:.2f} mm {side} planned along the beam "
                      f"(touch-up limit limits.touch_up.standoff = {touch_up_standoff * 1000:.2f} mm)", **measured)
    if tilt > touch_up_angle:
        return refuse(f"tile {tile}: the surface is tilted {tilt:.2f} deg from the plan "
                      f"(touch-up limit limits.touch_up.angle = {touch_up_angle:.2f} deg)", **measured)
    corrected = correct(planned_pose, planned_standoff, error, gx, gy)
    return StandoffCheck(**base, **measured, corrected_pose=corrected)


def correct(planned_pose: Sequence[float], planned_standoff: float, error: float, gx: float, gy: float) -> Pose:
    """The planned tool pose moved so the focal point lies on the measured surface where the beam
    axis meets it and the beam is normal to it again (slopes ``gx``, ``gy`` in the tool frame)."""
    T = geometry.pose_to_matrix(planned_pose)
    # measured surface in tool coordinates: z = planned_standoff + error + gx x + gy y
    z_new = np.array([-gx, -gy, 1.0])
    z_new /= np.linalg.norm(z_new)
    axis = np.cross([0.0, 0.0, 1.0], z_new)
    s = float(np.linalg.norm(axis))
    R = np.eye(3) if s < 1e-12 else geometry.rotvec_to_matrix(axis / s * np.arcsin(min(s, 1.0)))
    focal = np.array([0.0, 0.0, planned_standoff + error])
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = focal - planned_standoff * z_new
    return geometry.matrix_to_pose(T @ D)


def stuck_sensors(history: Sequence[tuple], names: Sequence[str], count: int = 4, min_change: float = 0.0005,
                  min_motion: float = 0.001) -> list[str]:
    """Sensors whose last ``count`` settled readings are all exactly the same although the arm moved
    (``min_motion`` metres or more between each of them: a robot never returns to within a sensor's
    resolution, so a live sensor's value always changes) or although the distance the model expected
    along their beam changed by ``min_change``. ``history`` holds (readings, expected[, flange
    position]) per settled tile."""
    if len(history) < count:
        return []
    recent = history[-count:]
    moved = all(len(h) > 2 for h in recent) and all(
        float(np.linalg.norm(np.asarray(a[2]) - np.asarray(b[2]))) >= min_motion for a, b in zip(recent, recent[1:]))
    out = []
    for k, name in enumerate(names):
        reads = [h[0][k] for h in recent]
        exp = [h[1][k] for h in recent]
        if any(x is None for x in reads):
            continue
        if max(reads) - min(reads) > 1e-12:
            continue
        if moved or (all(x is not None for x in exp) and max(exp) - min(exp) >= min_change):
            out.append(name)
    return out


@dataclass
class StandoffWatch:
    """The supervisor's per-job helper: keeps the settled readings for :func:`stuck_sensors`."""

    geom: SensorGeometry
    count: int = 4
    history: list[tuple] = field(default_factory=list)

    def check(self, tile: str, planned_pose, planned_standoff: float, actual_pose, T_flange_tool,
              readings: Distances, expected_fn: Callable[[np.ndarray], Distances], touch_up_standoff: float,
              touch_up_angle: float) -> StandoffCheck:
        T_base_flange = geometry.pose_to_matrix(actual_pose) @ geometry.invert(T_flange_tool)
        expected = expected_fn(T_base_flange)
        self.history.append((tuple(readings), tuple(expected), T_base_flange[:3, 3].copy()))
        del self.history[:-self.count * 2]
        stuck = stuck_sensors(self.history, self.geom.names, self.count)
        return check_tile(tile, planned_pose, planned_standoff, actual_pose, T_flange_tool, readings, expected,
                          self.geom, touch_up_standoff, touch_up_angle, stuck)


# --- expectations from the plan alone ---------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LocalSurface:
    """A tile's neighbourhood of the part as the plan has it, for when the surface model is gone (a
    daemon restarted mid-job): ``z = a x^2 + b x y + c y^2`` in the tile's frame (origin at its
    waypoint, z out of the part), fitted to the neighbouring tiles' waypoints; and the part's outline
    in that frame, to tell a spot past the edge."""

    T_base_local: np.ndarray
    coef: tuple[float, float, float]
    outline: Any = None  # shapely geometry in the local x-y, or None

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        a, b, c = self.coef
        return a * x * x + b * x * y + c * y * y


def local_surface(plan, tile, radius: float = 0.09) -> LocalSurface:
    """The tile's :class:`LocalSurface` from ``plan`` (its tiles' waypoints and its outline)."""
    import shapely

    n = np.asarray(tile.normal, dtype=float)
    T = geometry.frame_from_z_x(np.asarray(tile.waypoint, dtype=float), n, geometry.pose_to_matrix(tile.pose)[:3, 0])
    Ti = geometry.invert(T)
    radius = max(radius, 2.5 * tile.size)  # big tiles: their neighbours are further away
    seen: dict[tuple, tuple] = {}
    for t in plan.tiles:  # every pass repeats the tiles: each waypoint once
        seen.setdefault(tuple(np.round(t.waypoint, 7)), (t.waypoint, t.normal))
    w = np.array([v[0] for v in seen.values()], dtype=float)
    normals = np.array([v[1] for v in seen.values()], dtype=float)
    local = geometry.transform_points(Ti, w)
    n_local = normals @ Ti[:3, :3].T
    r2 = local[:, 0] ** 2 + local[:, 1] ** 2
    near = (r2 > 1e-8) & (r2 <= radius * radius) & (n_local[:, 2] > 0.2)
    coef = (0.0, 0.0, 0.0)
    if near.any():
        # the neighbours' heights and their normals' slopes (the beams: mean normals of what each
        # rasters), so that even three neighbours at a corner pin the curvature down
        x, y, z = local[near, 0], local[near, 1], local[near, 2]
        gx, gy = -n_local[near, 0] / n_local[near, 2], -n_local[near, 1] / n_local[near, 2]
        r = np.sqrt(r2[near])
        A = np.vstack([np.stack([x * x, x * y, y * y], axis=1),
                       r[:, None] * np.stack([2 * x, y, np.zeros_like(x)], axis=1),
                       r[:, None] * np.stack([np.zeros_like(x), x, 2 * y], axis=1)])
        rhs = np.concatenate([z, r * gx, r * gy])
        sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
        coef = tuple(float(v) for v in sol)  # type: ignore[assignment]
    outline = None
    if plan.outline:
        rings = [geometry.transform_points(Ti, np.asarray(r, dtype=float))[:, :2] for r in plan.outline]
        outline = shapely.union_all([shapely.Polygon(r) for r in rings if len(r) >= 3])
        for h in plan.holes:
            hl = geometry.transform_points(Ti, np.asarray(h, dtype=float))[:, :2]
            if len(hl) >= 3:
                outline = outline.difference(shapely.Polygon(hl))
    return LocalSurface(T, coef, outline)  # type: ignore[arg-type]


def expected_on_local(local: LocalSurface, geom: SensorGeometry, T_base_flange: np.ndarray,
                      iterations: int = 10) -> Distances:
    """Distances the tile's :class:`LocalSurface` expects along each sensor beam (None past the edge)."""
    import shapely

    o, d = geom.rays(T_base_flange)
    Ti = geometry.invert(local.T_base_local)
    ol = o @ Ti[:3, :3].T + Ti[:3, 3]
    dl = d @ Ti[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -ol[:, 2] / dl[:, 2]
    t = np.nan_to_num(t)
    a, b, c = local.coef
    for _ in range(iterations):
        p = ol + t[:, None] * dl
        g = p[:, 2] - local.height(p[:, 0], p[:, 1])
        gx, gy = 2 * a * p[:, 0] + b * p[:, 1], b * p[:, 0] + 2 * c * p[:, 1]
        dg = dl[:, 2] - gx * dl[:, 0] - gy * dl[:, 1]
        t = t - g / np.where(np.abs(dg) < 1e-9, 1e-9, dg)
    p = ol + t[:, None] * dl
    inside = np.ones(len(o), dtype=bool) if local.outline is None else shapely.contains_xy(local.outline, p[:, 0], p[:, 1])
    return tuple(float(x) if ok and geom.min_range <= x <= geom.max_range else None for x, ok in zip(t, inside))
