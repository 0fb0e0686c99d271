"""Tile planning on a surface model: grid, clip polygons, focus check and splits, gap fill,
operation points, ordering, reach checks, metrics. Pure functions over numpy and shapely.

Two ways to lay the tiles (``plan.exposure``):

- ``exact`` (the default, with clip polygons): the part is partitioned into one cell per tile
  and each tile rasters its cell grown by overlap / 2 on every side, clipped to the part and the
  keep-out zones (``partition.py``): the area rastered twice is the configured overlap band. A
  tile's beam is the mean normal of the area it rasters, its focal plane midway across that
  area's depth along the beam.
- ``legacy``: the tiling below, kept as the baseline the benchmark compares against and for
  fixed-pattern heads (``plan.clip = false`` always plans this way: a plain square cannot be cut
  to its cell).

The legacy grid is laid in the part's own axes (the outline's minimum-area rectangle), so a part clamped
at an angle takes the tiles an aligned one takes. Rows are spaced by arc length along the surface
and tiles within a row by arc length along the row, so steep slopes keep the pitch the tiles were
sized for. Each row's run of tiles is spread to end flush with the part's edges. A tile is the
square of side ``size`` in the plane normal to the beam; a telecentric scan head rasters the part
area whose projection along the beam falls in the square (and in its clip polygon).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
import structlog
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial import cKDTree
from shapely.geometry import MultiPolygon, Polygon, box

from cellctl.core import geometry
from cellctl.core.errors import PlanError
from cellctl.perception.surface import Surface
from cellctl.planning import partition
from cellctl.planning.plan import Plan, PlanKeepOut, Rejected, Tile

_log = structlog.get_logger(__name__)

ReachCheck = Callable[[Sequence[float]], "str | None"]


@dataclass(frozen=True)
class PlanParams:
    tile_size: float
    overlap: float
    focal_length: float
    depth_of_field: float
    clip: bool = True
    order: str = "serpentine"
    passes: int = 1
    max_split_depth: int = 3
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    workspace_min: tuple[float, float, float] | None = None
    workspace_max: tuple[float, float, float] | None = None
    robot_base: tuple[float, float, float] = (0.0, 0.0, 0.0)
    focus_samples: int = 7
    min_tile_area: float = 0.002  # of the square: a tile covering less part than this is dropped
    gap_fill: bool = True
    edge_margin: float = 0.0005  # ablate this far past the outline, so its uncertainty leaves no paint
    exposure: str = "exact"  # exact | legacy (see the module docstring)
    max_field: float | None = None  # the scan head's largest square; None: no limit beyond tile_size's
    max_tiles: int = 20_000  # refuse a plan that would need more tiles than this, before working on it
    raster_rate: float | None = None  # m^2 the head rasters per second, for the laser-on estimate

    @property
    def pitch(self) -> float:
        return self.tile_size - self.overlap

    @property
    def field_limit(self) -> float:
        return float(self.max_field) if self.max_field is not None else 1.2 * self.tile_size

    @classmethod
    def from_config(cls, config) -> "PlanParams":
        return cls(
            tile_size=config.laser.tile_size, overlap=config.plan.overlap,
            focal_length=config.laser.focal_length, depth_of_field=config.laser.depth_of_field,
            clip=config.plan.clip, order=config.plan.order, passes=config.plan.passes,
            max_split_depth=config.plan.max_split_depth, up=tuple(config.frames.up),
            edge_margin=config.plan.edge_margin,
            workspace_min=tuple(config.limits.workspace_min), workspace_max=tuple(config.limits.workspace_max),
            exposure=config.plan.exposure, max_field=config.laser.max_field, max_tiles=config.plan.max_tiles,
            raster_rate=config.laser.raster_rate or config.laser.tile_size ** 2 / config.laser.tile_time,
        )


@dataclass
class _Tile:
    """A tile while it is being planned (mutable; becomes a frozen Tile at the end)."""

    row: int
    col: str  # grid column name: c04, c04.2 for a split child, f0003 for a gap-fill tile
    uv: np.ndarray
    size: float
    ab: np.ndarray  # grid coordinates (along the row, up the part), for ordering
    parent_ab: np.ndarray
    x_hint: np.ndarray
    depth: int = 0
    sub: int = 0  # position among a split parent's children: 0..3 = bottom-left .. top-right
    p: np.ndarray = field(default_factory=lambda: np.zeros(3))
    n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    x: np.ndarray = field(default_factory=lambda: np.zeros(3))
    y: np.ndarray = field(default_factory=lambda: np.zeros(3))
    clip: np.ndarray | None = None  # ring in tile coordinates
    part: object = None  # shapely geometry: the part inside the square, tile coordinates
    on_part: float = 0.0
    focus_offset: float = 0.0
    focus_error: float = 0.0
    focus_ok: bool = True
    max_dev: float = 0.0
    col_index: int = 0
    raster_area: float = 0.0  # rastered per pass, in the tile's plane
    region: object = None  # exact exposure: the (u, v) region the tile is meant to raster

    @property
    def id(self) -> str:
        return f"r{self.row:02d}{self.col}"


# --- grid ------------------------------------------------------------------------------------------


def grid_axes(surface: Surface, up: np.ndarray, robot_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(along-row, up-the-part) unit vectors in the surface's (u, v): the outline's rectangle axes,
    the second one the axis closest to the cell's up, the first pointing right as the laser sees."""
    rect = shapely.minimum_rotated_rectangle(surface.domain)
    c = np.asarray(rect.exterior.coords)
    e0, e1 = c[1] - c[0], c[2] - c[1]
    a1 = e0 / max(np.linalg.norm(e0), 1e-12)
    a2 = e1 / max(np.linalg.norm(e1), 1e-12)
    R = surface.T_base_local[:3, :3]
    g = (R.T @ np.asarray(up, dtype=float))[:2]
    if np.linalg.norm(g) < 0.17:  # the part faces (nearly) straight up or down: far from the robot is up
        centre = surface.T_base_local[:3, 3]
        g = (R.T @ (centre - np.asarray(robot_base, dtype=float)))[:2]
        if np.linalg.norm(g) < 1e-9:
            g = np.array([0.0, 1.0])
    cands = [a1, -a1, a2, -a2]
    t_dir = max(cands, key=lambda v: float(np.dot(v, g)))
    s_dir = np.array([t_dir[1], -t_dir[0]])  # right = forward x up, forward = -normal
    return s_dir, t_dir


def _to_ab(geom, s_dir: np.ndarray, t_dir: np.ndarray):
    return shapely.affinity.affine_transform(geom, [s_dir[0], s_dir[1], t_dir[0], t_dir[1], 0.0, 0.0])


def _column_inverse(T: np.ndarray, B: np.ndarray, value: float) -> np.ndarray:
    """For each column a_i, the b where the monotone arc length T[i, :] reaches ``value``."""
    j = np.clip(np.sum(T < value, axis=1) - 1, 0, T.shape[1] - 2)
    i = np.arange(T.shape[0])
    t0, t1 = T[i, j], T[i, j + 1]
    f = np.clip((value - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)
    return B[j] + f * (B[j + 1] - B[j])


def _parts(geom) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    # collections (what an intersection of thin pieces gives) may hold multipolygons, lines, points
    return [p for g in getattr(geom, "geoms", []) for p in _parts(g)]


def _spread(lo: float, hi: float, size: float, pitch: float) -> np.ndarray:
    """Centres of the fewest tiles of ``size`` at most ``pitch`` apart covering [lo, hi], the run
    ending flush with both ends (so no tile hangs over an edge it need not)."""
    L = hi - lo
    if L <= size:
        return np.array([(lo + hi) / 2])
    n = int(np.ceil((L - size) / pitch - 1e-9)) + 1
    return lo + size / 2 + np.arange(n) * ((L - size) / (n - 1))


def grid_tiles(surface: Surface, params: PlanParams, s_dir: np.ndarray, t_dir: np.ndarray) -> tuple[list[_Tile], dict]:
    S, P = params.tile_size, params.pitch
    dom_ab = _to_ab(surface.domain, s_dir, t_dir)
    minx, miny, maxx, maxy = dom_ab.bounds
    area = (maxx - minx + 2 * S) * (maxy - miny + 2 * S)
    h = float(np.clip(np.sqrt(area / 2e5), 0.001, 0.01))
    A = np.arange(minx - S, maxx + S + h, h)
    B = np.arange(miny - S, maxy + S + h, h)
    AA, BB = np.meshgrid(A, B, indexing="ij")
    U = AA * s_dir[0] + BB * t_dir[0]
    V = AA * s_dir[1] + BB * t_dir[1]
    if surface.is_height_field:
        steps = np.sqrt(h * h + np.diff(surface.field.height(U, V), axis=1) ** 2)
    else:  # a sheet that may wrap: arc length up each column on the surface itself
        steps = np.linalg.norm(np.diff(surface.point(U, V), axis=1), axis=2)
    T = np.concatenate([np.zeros((len(A), 1)), np.cumsum(steps, axis=1)], axis=1)
    t_of = RegularGridInterpolator((A, B), T, bounds_error=False, fill_value=None)
    bnd = [np.asarray(r.coords) for poly in _parts(dom_ab) for r in [poly.exterior]]
    bnd_pts = np.vstack([np.asarray(shapely.segmentize(Polygon(b), h).exterior.coords) for b in bnd])
    tb = t_of(bnd_pts)
    t_rows = _spread(float(tb.min()), float(tb.max()), S, P)

    tiles: list[_Tile] = []
    for r, tr in enumerate(t_rows):
        b_c = _column_inverse(T, B, tr)
        b_lo = _column_inverse(T, B, tr - S / 2)
        b_hi = _column_inverse(T, B, tr + S / 2)
        band = Polygon(np.vstack([np.stack([A, b_lo], 1), np.stack([A[::-1], b_hi[::-1]], 1)]))
        if not band.is_valid:
            band = shapely.make_valid(band)
        pieces = _parts(shapely.intersection(dom_ab, band))
        intervals = sorted((g.bounds[0], g.bounds[2]) for g in pieces if g.area > 1e-9)
        merged: list[list[float]] = []
        for lo, hi in intervals:
            if merged and lo - merged[-1][1] < S / 2:
                merged[-1][1] = max(merged[-1][1], hi)
            else:
                merged.append([lo, hi])
        uc = A * s_dir[0] + b_c * t_dir[0]
        vc = A * s_dir[1] + b_c * t_dir[1]
        Pc = surface.point(uc, vc)
        s_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Pc, axis=0), axis=1))])
        tangent = np.gradient(Pc, axis=0)
        col = 0
        for lo, hi in merged:
            centres = _spread(float(np.interp(lo, A, s_arc)), float(np.interp(hi, A, s_arc)), S, P)
            a_k = np.interp(centres, s_arc, A)
            b_k = np.interp(a_k, A, b_c)
            for a, b in zip(a_k, b_k):
                uv = a * s_dir + b * t_dir
                xh = np.array([np.interp(a, A, tangent[:, k]) for k in range(3)])
                tiles.append(_Tile(row=r, col=f"c{col:02d}", uv=uv, size=S, ab=np.array([a, b]),
                                   parent_ab=np.array([a, b]), x_hint=xh, col_index=col))
                col += 1
    return tiles, {"rows": len(t_rows), "grid_step": h}


# --- one tile's geometry ----------------------------------------------------------------------------


def _frames(surface: Surface, tiles: list[_Tile]) -> None:
    uv = np.array([t.uv for t in tiles])
    p = surface.point(uv[:, 0], uv[:, 1])
    n = surface.normal(uv[:, 0], uv[:, 1])
    if surface.domain is not None:
        # beyond the outer edge; over a hole the model interpolates from all round and stands
        outer = shapely.union_all([Polygon(g.exterior) for g in _parts(surface.domain)])
        off = np.flatnonzero(~shapely.contains_xy(outer, uv[:, 0], uv[:, 1]))
        for i in off:
            got = _extrapolated_frame(surface, uv[i], tiles[i].size)
            if got is not None:
                p[i], n[i] = got
    xh = np.array([t.x_hint for t in tiles])
    x = xh - np.sum(xh * n, axis=1, keepdims=True) * n
    bad = np.linalg.norm(x, axis=1) < 1e-9
    if bad.any():
        x[bad] = np.cross(n[bad], [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(-n, x)
    for i, t in enumerate(tiles):
        t.p, t.n, t.x, t.y = p[i], n[i], x[i], y[i]


def _extrapolated_frame(surface: Surface, uv: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Point and normal at a tile centre that lies off the part. The model has no data there
    and its own continuation wanders; a quadratic fitted to the model over the part under the
    tile carries the part's curvature out to the centre instead."""
    k = np.linspace(-1.0, 1.0, 17) * size
    du, dv = (a.ravel() for a in np.meshgrid(k, k))
    on = shapely.contains_xy(surface.domain, uv[0] + du, uv[1] + dv)
    if on.sum() < 12:
        return None
    du, dv = du[on], dv[on]
    q = surface.point(uv[0] + du, uv[1] + dv)  # base frame: a height field or a wrapped sheet alike
    A = np.stack([np.ones_like(du), du, dv, du * du, du * dv, dv * dv], axis=1)
    for cols in (6, 3):  # a sliver of part may not span a quadratic: a plane then
        c, _, rank, _ = np.linalg.lstsq(A[:, :cols] / np.r_[1.0, size, size, size**2, size**2, size**2][:cols], q, rcond=1e-6)
        if rank == cols:
            break
    else:
        return None
    n = np.cross(c[1] / size, c[2] / size)  # p_u x p_v points out of the part
    return c[0], n / np.linalg.norm(n)


def _cast(surface: Surface, tiles: list[_Tile], gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cast tile-plane points (tile coords gx, gy: (N, M)) along each tile's normal onto the
    surface: the (u, v) they land on and their height above the tile's tangent plane."""
    p = np.array([t.p for t in tiles])[:, None, :]
    x = np.array([t.x for t in tiles])[:, None, :]
    y = np.array([t.y for t in tiles])[:, None, :]
    n = np.array([t.n for t in tiles])[:, None, :]
    origin = p + x * gx[..., None] + y * gy[..., None]
    dirn = np.broadcast_to(n, origin.shape)
    uvt = surface.intersect(origin.reshape(-1, 3), dirn.reshape(-1, 3), iterations=8, from_origin=True)
    return uvt[:, :2].reshape(gx.shape + (2,)), uvt[:, 2].reshape(gx.shape)


def _footprints(surface: Surface, tiles: list[_Tile], per_side: int = 6) -> list[Polygon]:
    """Each tile's square cast onto the surface, as a polygon in (u, v)."""
    k = np.linspace(-0.5, 0.5, per_side + 1)[:-1]
    ring = np.concatenate([np.stack([k, np.full_like(k, -0.5)], 1), np.stack([np.full_like(k, 0.5), k], 1),
                           np.stack([-k, np.full_like(k, 0.5)], 1), np.stack([np.full_like(k, -0.5), -k], 1)])
    sizes = np.array([t.size for t in tiles])[:, None]
    uv, _ = _cast(surface, tiles, ring[None, :, 0] * sizes, ring[None, :, 1] * sizes)
    return list(shapely.polygons(uv))


def _to_tile(surface: Surface, t: _Tile, uv: np.ndarray) -> np.ndarray:
    q = surface.point(uv[:, 0], uv[:, 1])
    d = q - t.p
    return np.stack([d @ t.x, d @ t.y], axis=1)


def _geom_to_tile(surface: Surface, t: _Tile, geom, step: float):
    polys = []
    for poly in _parts(shapely.segmentize(geom, step)):
        shell = _to_tile(surface, t, np.asarray(poly.exterior.coords))
        holes = [_to_tile(surface, t, np.asarray(r.coords)) for r in poly.interiors]
        pg = Polygon(shell, holes)
        polys.append(pg if pg.is_valid else shapely.make_valid(pg))
    return shapely.union_all(polys) if polys else Polygon()


def keyhole(geom) -> np.ndarray:
    """One ring for a polygon with holes, or several polygons: holes and pieces are joined by
    zero-width bridges, so a scan head that takes one polygon still leaves the holes out."""
    parts = [shapely.geometry.polygon.orient(p, 1.0) for p in _parts(geom)]
    parts.sort(key=lambda p: -p.area)
    if not parts:  # nothing with an area: no raster
        return np.zeros((0, 2))
    ring = np.asarray(parts[0].exterior.coords)[:-1]
    extra = [np.asarray(h.coords)[:-1] for h in parts[0].interiors]
    for p in parts[1:]:
        extra.append(np.asarray(p.exterior.coords)[:-1])
        extra += [np.asarray(h.coords)[:-1] for h in p.interiors]
    for other in extra:
        d = np.linalg.norm(ring[:, None, :] - other[None, :, :], axis=2)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        loop = np.vstack([other[j:], other[: j + 1]])
        ring = np.vstack([ring[: i + 1], loop, ring[i:]])
    return ring


def clip_tiles(surface: Surface, tiles: list[_Tile], params: PlanParams) -> list[_Tile]:
    """Work out the part inside each tile's square; drop tiles that cover (nearly) nothing."""
    domain = surface.domain
    shapely.prepare(domain)
    feet = _footprints(surface, tiles)
    inside = shapely.contains(domain, feet)
    kept = []
    for t, foot, full in zip(tiles, feet, inside):
        square = box(-t.size / 2, -t.size / 2, t.size / 2, t.size / 2)
        if full:
            t.part, t.on_part, t.clip = square, t.size * t.size, None
            kept.append(t)
            continue
        piece = shapely.intersection(domain, foot.buffer(0.25 * t.size))
        if piece.is_empty:
            continue
        part = shapely.intersection(_geom_to_tile(surface, t, piece, min(0.0015, t.size / 20)), square)
        part = part.simplify(5e-5, preserve_topology=True)
        part = MultiPolygon(_parts(part)) if len(_parts(part)) > 1 else (_parts(part) or [Polygon()])[0]
        if part.is_empty or part.area < params.min_tile_area * t.size * t.size:
            continue
        t.part, t.on_part = part, float(part.area)
        t.clip = keyhole(part) if params.clip and part.area < 0.999 * t.size * t.size else None
        kept.append(t)
    return kept


def focus_check(surface: Surface, tiles: list[_Tile], params: PlanParams) -> None:
    """Place each tile's focal plane midway between the nearest and farthest part surface under
    it and record whether the whole part area stays within the depth of field."""
    m = params.focus_samples
    k = np.linspace(-0.5, 0.5, m)
    gx, gy = np.meshgrid(k, k)
    gx, gy = gx.ravel(), gy.ravel()
    sizes = np.array([t.size for t in tiles])[:, None]
    uv, h = _cast(surface, tiles, gx[None, :] * sizes, gy[None, :] * sizes)
    on = shapely.contains_xy(surface.domain, uv[..., 0].ravel(), uv[..., 1].ravel()).reshape(h.shape)
    margin = 0.02 * params.depth_of_field
    for i, t in enumerate(tiles):
        hs = h[i][on[i]]
        if t.clip is not None or not on[i].all():
            # the part's own corners and slivers between the samples
            ring = np.asarray(t.part.exterior.coords) if isinstance(t.part, Polygon) else np.vstack(
                [np.asarray(g.exterior.coords) for g in _parts(t.part)])
            _, hv = _cast(surface, [t], ring[None, :, 0], ring[None, :, 1])
            hs = np.concatenate([hs, hv[0]])
        if hs.size == 0:
            hs = h[i]
        lo, hi = float(hs.min()), float(hs.max())
        t.focus_offset = (lo + hi) / 2
        t.focus_error = (hi - lo) / 2
        t.max_dev = hi - lo
        t.focus_ok = (hi - lo) <= params.depth_of_field - margin


def split(surface: Surface, t: _Tile) -> list[_Tile]:
    """Four half-size tiles over the parent's square, bottom-left first as the laser sees it."""
    q = t.size / 4
    offs = [(-q, q), (q, q), (-q, -q), (q, -q)]  # tile y points down: +y is the bottom row
    gx = np.array([[o[0] for o in offs]])
    gy = np.array([[o[1] for o in offs]])
    uv, _ = _cast(surface, [t], gx, gy)
    kids = []
    for k, (ox, oy) in enumerate(offs):
        kids.append(_Tile(row=t.row, col=f"{t.col}.{k}", uv=uv[0, k], size=t.size / 2,
                          ab=t.ab + np.array([ox, -oy]), parent_ab=t.parent_ab, x_hint=t.x,
                          depth=t.depth + 1, sub=t.sub * 4 + k, col_index=t.col_index))
    return kids


def refine_focus(surface: Surface, tiles: list[_Tile], params: PlanParams) -> tuple[list[_Tile], list[_Tile]]:
    """Split tiles that do not fit the depth of field until they do; (good, not plannable)."""
    good: list[_Tile] = []
    bad: list[_Tile] = []
    todo = tiles
    while todo:
        _frames(surface, todo)
        todo = clip_tiles(surface, todo, params)
        if not todo:
            break
        focus_check(surface, todo, params)
        nxt: list[_Tile] = []
        for t in todo:
            if t.focus_ok:
                good.append(t)
            elif params.clip and t.depth < params.max_split_depth:
                nxt.extend(split(surface, t))
            else:
                bad.append(t)
        todo = nxt
    return good, bad


# --- coverage ------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Samples:
    uv: np.ndarray
    p: np.ndarray
    weight: np.ndarray  # surface area each sample stands for


def sample_part(surface: Surface, spacing: float) -> Samples:
    minx, miny, maxx, maxy = surface.domain.bounds
    gu, gv = np.meshgrid(np.arange(minx, maxx, spacing) + spacing / 2, np.arange(miny, maxy, spacing) + spacing / 2)
    u, v = gu.ravel(), gv.ravel()
    keep = shapely.contains_xy(surface.domain, u, v)
    u, v = u[keep], v[keep]
    w = spacing * spacing * surface.area_element(u, v)
    return Samples(np.stack([u, v], 1), surface.point(u, v), w)


def coverage_counts(samples: Samples, tiles: list[_Tile], dof: float) -> tuple[np.ndarray, np.ndarray]:
    """How many tiles ablate each sample (in focus, and at all): inside the tile's square and clip
    polygon, and within half the depth of field of its focal plane (at all: anywhere near it)."""
    n = len(samples.p)
    if not tiles:
        return np.zeros(n, dtype=np.int32), np.zeros(n, dtype=np.int32)
    P = np.array([t.p for t in tiles])
    X = np.array([t.x for t in tiles])
    Y = np.array([t.y for t in tiles])
    N = np.array([t.n for t in tiles])
    half = np.array([t.size / 2 for t in tiles])
    focus = np.array([t.focus_offset for t in tiles])
    # each sample against its nearest tile centres: arrays all the way, no per-tile lists
    k = min(len(tiles), 8)
    dist, ti = cKDTree(P).query(samples.p, k=k, distance_upper_bound=float(half.max() * 1.5 + dof))
    dist, ti = dist.reshape(n, -1), ti.reshape(n, -1)
    hit = np.isfinite(dist)
    idx = np.repeat(np.arange(n), hit.sum(axis=1))
    ti = ti[hit]
    d = samples.p[idx] - P[ti]
    x = np.einsum("ij,ij->i", d, X[ti])
    y = np.einsum("ij,ij->i", d, Y[ti])
    h = np.abs(np.einsum("ij,ij->i", d, N[ti]) - focus[ti])
    hs = half[ti]
    inside = (np.abs(x) <= hs) & (np.abs(y) <= hs) & (h <= np.maximum(dof, hs / 2))
    clipped = np.array([t.clip is not None for t in tiles])
    sel = np.flatnonzero(inside & clipped[ti])
    if sel.size:
        parts = np.empty(len(tiles), dtype=object)
        parts[:] = [t.part for t in tiles]
        shapely.prepare(parts[clipped])
        inside[sel] = shapely.intersects_xy(parts[ti[sel]], x[sel], y[sel])
    focused = inside & (h <= dof / 2 + 1e-6)
    return (np.bincount(idx[focused], minlength=n).astype(np.int32),
            np.bincount(idx[inside], minlength=n).astype(np.int32))


def coverage(samples: Samples, tiles: list[_Tile], dof: float) -> np.ndarray:
    """How many tiles ablate each sample in focus."""
    return coverage_counts(samples, tiles, dof)[0]


def _significant_gaps(samples: Samples, gap: np.ndarray, min_area: float) -> np.ndarray:
    """Indices of uncovered samples in gaps worth a tile: slivers along an edge, thinner than the
    outline's own uncertainty, are not."""
    from scipy import ndimage

    idx = np.flatnonzero(gap)
    if idx.size == 0:
        return idx
    uv = samples.uv[idx]
    step = float(np.sqrt(np.median(samples.weight)))  # the sampling pitch (near enough)
    ij = np.round((uv - uv.min(axis=0)) / step).astype(int)
    raster = np.zeros(ij.max(axis=0) + 1, dtype=bool)
    raster[ij[:, 0], ij[:, 1]] = True
    labels, n = ndimage.label(raster, structure=np.ones((3, 3)))
    lab = labels[ij[:, 0], ij[:, 1]]
    area = np.bincount(lab, weights=samples.weight[idx], minlength=n + 1)
    return idx[area[lab] >= min_area]


def fill_gaps(surface: Surface, samples: Samples, tiles: list[_Tile], params: PlanParams,
              s_dir: np.ndarray, t_dir: np.ndarray, max_rounds: int = 4) -> tuple[list[_Tile], list[_Tile]]:
    """Place extra tiles on part area no tile covers in focus (doubly curved parts, odd shapes)."""
    added: list[_Tile] = []
    bad: list[_Tile] = []
    total = float(samples.weight.sum())
    for rnd in range(max_rounds):
        cov = coverage(samples, tiles + added, params.depth_of_field)
        free = _significant_gaps(samples, cov == 0, 0.02 * params.tile_size**2)
        if samples.weight[free].sum() <= 1e-4 * total:
            break
        tree = cKDTree(samples.uv[free])
        taken = np.zeros(len(free), dtype=bool)
        new: list[_Tile] = []
        for k in np.argsort(samples.uv[free] @ t_dir * 1e3 + samples.uv[free] @ s_dir):
            if taken[k]:
                continue
            near = tree.query_ball_point(samples.uv[free][k], params.tile_size * 0.4)
            taken[near] = True
            uv = samples.uv[free][near].mean(axis=0)
            ab = np.array([uv @ s_dir, uv @ t_dir])
            tangent = surface.point(*(uv + 1e-3 * s_dir)) - surface.point(*(uv - 1e-3 * s_dir))
            new.append(_Tile(row=-1, col=f"f{rnd}{len(new):03d}", uv=uv, size=params.tile_size, ab=ab,
                             parent_ab=ab, x_hint=np.ravel(tangent)))
        good, nogo = refine_focus(surface, new, params)
        added += good
        bad += nogo
        if not good:
            break
    return added, bad


# --- exact exposure ------------------------------------------------------------------------------


def _nominal(params: PlanParams, depth: np.ndarray) -> np.ndarray:
    """The least square of a cell at split depth d: its share (pitch / 2^d) plus the overlap."""
    return params.pitch / 2.0 ** np.asarray(depth, dtype=float) + params.overlap


def _exact_tiles(cells: partition.Cells, idx: np.ndarray, fit: partition.RegionFit, grown: np.ndarray, naming,
                 s_dir: np.ndarray, t_dir: np.ndarray, focus_ok: bool) -> list[_Tile]:
    """Tiles for cells ``idx`` of a fit, prepared in arrays (tens of thousands of tiles)."""
    if len(idx) == 0:
        return []
    raster = fit.raster[idx]
    size = fit.size[idx]
    area = fit.raster_area[idx]
    simple = (shapely.get_type_id(raster) == 3) & (shapely.get_num_interior_rings(raster) == 0)
    full = simple & (area >= (1 - 1e-3) * size * size)
    squares = shapely.box(-size / 2, -size / 2, size / 2, size / 2)
    rings: list = [None] * len(idx)
    cut = np.flatnonzero(simple & ~full)
    if cut.size:
        ext = shapely.get_exterior_ring(shapely.orient_polygons(raster[cut]))
        xy, gi = shapely.get_coordinates(ext, return_index=True)
        bounds = np.searchsorted(gi, np.arange(cut.size + 1))
        for j, k in enumerate(cut):
            rings[k] = xy[bounds[j]:bounds[j + 1] - 1]
    for k in np.flatnonzero(~simple):
        rings[k] = keyhole(raster[k])
    uv = fit.centroid_uv[idx]
    ab = np.stack([uv @ s_dir, uv @ t_dir], axis=1)
    pab = np.stack([cells.pa[idx], cells.pb[idx]], axis=1)
    pab = np.where(np.isnan(pab), ab, pab)
    out = []
    for j, i in enumerate(idx):
        depth, sub = int(cells.depth[i]), int(cells.sub[i])
        name = naming(cells, i)
        if depth:
            name += "".join(f".{(sub >> (2 * (depth - 1 - d))) & 3}" for d in range(depth))
        t = _Tile(row=int(cells.row[i]), col=name, uv=uv[j], size=float(size[j]), ab=ab[j], parent_ab=pab[j],
                  x_hint=fit.x[i], depth=depth, sub=sub, p=fit.waypoint[i], n=fit.n[i], x=fit.x[i], y=fit.y[i],
                  col_index=int(cells.col[i]), focus_offset=float(fit.focus_offset[i]),
                  focus_error=float(fit.spread[i]) / 2, max_dev=float(fit.spread[i]), focus_ok=focus_ok,
                  region=grown[i])
        if full[j]:
            t.part, t.clip, t.on_part = squares[j], None, float(area[j])
            t.raster_area = float(size[j]) ** 2
        else:
            if rings[j] is None or len(rings[j]) < 3 or area[j] <= 0:
                continue  # a sliver with no area left to raster
            t.part, t.clip, t.on_part = raster[j], rings[j], float(area[j])
            t.raster_area = float(area[j])
        out.append(t)
    return out


def _refine_cells(surface: Surface, grid: partition.ArcGrid, cells: partition.Cells, params: PlanParams,
                  naming, budget: int) -> tuple[list[_Tile], list[_Tile]]:
    """Fit a tile to every cell; split the cells whose area does not fit the depth of field into
    four, down to ``max_split_depth``; (good, not plannable). Cells with no part of their own (the
    neighbours' overlap covers them) make no tile."""
    D = surface.domain
    S, ov, dof = params.tile_size, params.overlap, params.depth_of_field
    margin = 0.02 * dof
    good: list[_Tile] = []
    bad: list[_Tile] = []
    todo = cells
    while len(todo):
        grown, share = partition.regions(grid, todo, D, ov)
        nominal = _nominal(params, todo.depth)
        share_area = shapely.area(share)
        keep = (shapely.area(grown) > 0) & (np.isnan(share_area) | (share_area >= params.min_tile_area * nominal**2))
        todo, grown, nominal = todo.take(np.flatnonzero(keep)), grown[keep], nominal[keep]
        if not len(todo):
            break
        fit = partition.fit_regions(surface, grown, grid.s_dir, nominal, params.field_limit, D, segment=S / 4)
        unset = np.isnan(todo.pa)
        todo.pa[unset] = fit.centroid_uv[unset] @ grid.s_dir
        todo.pb[unset] = fit.centroid_uv[unset] @ grid.t_dir
        ok = fit.spread <= dof - margin
        good += _exact_tiles(todo, np.flatnonzero(ok), fit, grown, naming, grid.s_dir, grid.t_dir, True)
        can = ~ok & (todo.depth < params.max_split_depth)
        bad += _exact_tiles(todo, np.flatnonzero(~ok & ~can), fit, grown, naming, grid.s_dir, grid.t_dir, False)
        sel = np.flatnonzero(can)
        todo = partition.split_cells(grid, partition.tighten(grid, todo.take(sel), grown[sel]))
        if len(good) + len(todo) > budget:
            raise PlanError(f"the plan would need more than plan.max_tiles ({params.max_tiles}) tiles after "
                            f"splitting tiles for focus: check laser.depth_of_field and laser.tile_size")
    return good, bad


def _grid_name(cells: partition.Cells, i: int) -> str:
    return f"c{int(cells.col[i]):02d}"


def plan_exact(surface: Surface, params: PlanParams, s_dir: np.ndarray, t_dir: np.ndarray
               ) -> tuple[partition.ArcGrid, list[_Tile], list[_Tile], dict]:
    """The exact-exposure tiles on ``surface`` (whose domain is the area to raster: the outline
    grown by the edge margin, less the keep-out zones)."""
    S, ov = params.tile_size, params.overlap
    grid = partition.build_grid(surface, surface.domain, S, s_dir, t_dir)
    cells, info = partition.lay_cells(grid, surface.domain, S, ov)
    _check_count(len(cells), params, "")
    good, bad = _refine_cells(surface, grid, cells, params, _grid_name, params.max_tiles)
    return grid, good, bad, info


def fill_gaps_exact(surface: Surface, grid: partition.ArcGrid, samples: Samples, tiles: list[_Tile],
                    params: PlanParams, max_rounds: int = 4) -> tuple[list[_Tile], list[_Tile], tuple | None]:
    """Extra tiles on part area no tile covers in focus: each rasters the gap grown by overlap / 2.
    Also the coverage counts of the final tiles, when the last look found no gap (else None)."""
    added: list[_Tile] = []
    bad: list[_Tile] = []
    counts = None
    total = float(samples.weight.sum())
    step = float(np.sqrt(np.median(samples.weight))) if len(samples.weight) else 0.002
    s_dir, t_dir = grid.s_dir, grid.t_dir
    for rnd in range(max_rounds):
        counts = coverage_counts(samples, tiles + added, params.depth_of_field)
        free = _significant_gaps(samples, counts[0] == 0, 0.02 * params.tile_size**2)
        if samples.weight[free].sum() <= 1e-4 * total:
            break
        counts = None
        uv_free = samples.uv[free]
        tree = cKDTree(uv_free)
        taken = np.zeros(len(free), dtype=bool)
        shares = []
        for k in np.argsort(uv_free @ t_dir * 1e3 + uv_free @ s_dir):
            if taken[k]:
                continue
            near = [j for j in tree.query_ball_point(uv_free[k], params.tile_size * 0.35) if not taken[j]]
            taken[near] = True
            shares.append(shapely.buffer(shapely.multipoints(uv_free[near]), 0.75 * step, cap_style="square"))
        cells = partition.Cells.free(shares)

        def naming(c: partition.Cells, i: int, rnd=rnd) -> str:
            return f"f{rnd}{int(c.col[i]):03d}"

        good, nogo = _refine_cells(surface, grid, cells, params, naming, params.max_tiles - len(tiles) - len(added))
        added += good
        bad += nogo
        if not good:
            break
    return added, bad, counts


def _check_count(n: int, params: PlanParams, what: str) -> None:
    if n > params.max_tiles:
        raise PlanError(f"the part needs {n} tiles of {params.tile_size * 1000:g} mm{what}, more than plan.max_tiles "
                        f"({params.max_tiles}): check laser.tile_size (metres) and the capture's depth_scale, "
                        "or raise plan.max_tiles")


def check_size(domain, params: PlanParams) -> None:
    """Refuse, before any work that grows with the part, a part that needs more tiles than
    ``max_tiles`` (its area in the model's plane, a lower bound of its surface, over a pitch
    squared): a unit slip (millimetres for metres) must not cost minutes and gigabytes."""
    estimate = domain.area / params.pitch**2
    if estimate > params.max_tiles:
        _check_count(int(estimate), params, f" ({domain.area:.3g} m\u00b2 of part)")


def exposure_split(samples: Samples, tiles: list[_Tile], count_any: np.ndarray) -> dict[str, float | None]:
    """Double-exposed area, split: inside the configured overlap band (every raster of the point
    explained by a tile whose own region holds it) and excess. None where a tile has no region
    (legacy plans: the benchmark scores them against the true part instead)."""
    double = count_any >= 2
    area = float(samples.weight[double].sum())
    if any(t.region is None for t in tiles):
        return {"double": area, "band": None, "excess": None}
    idx = np.flatnonzero(double)
    if idx.size == 0:
        return {"double": 0.0, "band": 0.0, "excess": 0.0}
    regions = np.empty(len(tiles), dtype=object)
    regions[:] = [t.region for t in tiles]
    tree = shapely.STRtree(regions)
    # a sample on a region's edge (to the model's numerical tolerance) is held by it
    q = tree.query(shapely.points(samples.uv[idx]), predicate="dwithin", distance=2e-4)
    held = np.bincount(q[0], minlength=idx.size)
    band = count_any[idx] <= held
    b = float(samples.weight[idx[band]].sum())
    return {"double": area, "band": b, "excess": area - b}


# --- assembly ------------------------------------------------------------------------------------


def _order(tiles: list[_Tile], rows_t: np.ndarray, order: str) -> list[_Tile]:
    """Rows bottom-up; within a row left to right as the laser sees the part, alternating
    direction when serpentine; a split tile's children bottom row first."""
    for t in tiles:
        if t.row < 0:  # a gap-fill tile joins the row whose centre line is nearest
            t.row = int(np.argmin(np.abs(rows_t - t.parent_ab[1])))
            t.col_index = -1
    by_row: dict[int, list[_Tile]] = {}
    for t in tiles:
        by_row.setdefault(t.row, []).append(t)
    out: list[_Tile] = []
    for k, r in enumerate(sorted(by_row)):
        sign = -1.0 if (order == "serpentine" and k % 2 == 1) else 1.0
        row = by_row[r]

        def key(t: _Tile) -> tuple:
            sub_rows = [(t.sub >> (2 * (t.depth - 1 - d))) & 3 for d in range(t.depth)]
            return (round(sign * float(t.parent_ab[0]), 6),) + tuple(
                (s >= 2, sign * ((s & 1) - 0.5)) for s in sub_rows
            )

        row_sorted = sorted(row, key=key)
        for i, t in enumerate(row_sorted):
            if t.col_index < 0:  # numbered after the grid tile it follows
                t.col_index = row_sorted[i - 1].col_index if i else 0
        out.extend(row_sorted)
    return out


def _outline_rings(surface: Surface) -> tuple[list, list]:
    outer, holes = [], []
    for poly in _parts(shapely.segmentize(surface.domain, 0.003)):
        e = np.asarray(poly.exterior.coords)
        outer.append(surface.point(e[:, 0], e[:, 1]))
        for r in poly.interiors:
            c = np.asarray(r.coords)
            holes.append(surface.point(c[:, 0], c[:, 1]))
    return outer, holes


def _poses(tiles: list[_Tile], focal_length: float) -> list[tuple[float, ...]]:
    """Each tile's laser tool pose: origin at ``waypoint + (focus_offset + focal_length) * n``,
    z = -n, x and y the tile's edges (the rotation vectors in arrays; rotations within a hair of 0
    or 180 degrees one by one, as geometry.matrix_to_rotvec treats them)."""
    if not tiles:
        return []
    p = np.array([t.p for t in tiles])
    n = np.array([t.n for t in tiles])
    foc = np.array([t.focus_offset for t in tiles])
    R = np.stack([np.array([t.x for t in tiles]), np.array([t.y for t in tiles]), -n], axis=2)  # columns x, y, z
    op = p + (foc + focal_length)[:, None] * n
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    odd = (angle < 1e-9) | (np.pi - angle < 1e-6)
    rv = axis * (angle / (2.0 * np.where(odd, 1.0, np.sin(angle))))[:, None]
    for i in np.flatnonzero(odd):
        rv[i] = geometry.matrix_to_rotvec(R[i])
    return [tuple(row) for row in np.concatenate([op, rv], axis=1).tolist()]


def plan_surface(surface: Surface, params: PlanParams, reach: ReachCheck | None = None,
                 sample_budget: int = 100_000, keepouts: Sequence = ()) -> Plan:
    """Plan the tiles for one surface model. ``keepouts``: zones on this model
    (``keepout.SurfaceZone``, already grown by their margin) that no tile may raster. Raises
    PlanError when nothing is plannable or the part needs more than ``max_tiles`` tiles."""
    if surface.domain is None or surface.domain.is_empty:
        raise PlanError("the surface model has no outline to plan on")
    t0 = time.perf_counter()
    measured = surface
    zones = shapely.union_all([z.grown for z in keepouts]) if keepouts else None
    check_size(surface.domain, params)
    grown = surface.domain.buffer(params.edge_margin, join_style="mitre") if params.edge_margin > 0 else surface.domain
    s_dir, t_dir = grid_axes(replace(surface, domain=grown), np.asarray(params.up), np.asarray(params.robot_base))
    target = measured.domain if zones is None else measured.domain.difference(zones)
    plan_domain = grown if zones is None else grown.difference(zones)
    if plan_domain.is_empty:
        raise PlanError("no tile can be planned: the keep-out zones cover the whole part")
    # plan on the outline grown by the margin (less the keep-outs), measure on the outline itself
    surface = replace(surface, domain=plan_domain)
    exact = params.exposure == "exact" and params.clip
    spacing = max(0.002, params.tile_size / 25, np.sqrt(measured.domain.area / sample_budget))
    samples = sample_part(replace(measured, domain=target), spacing)
    t1 = time.perf_counter()
    if exact:
        grid, tiles, unfocusable, info = plan_exact(surface, params, s_dir, t_dir)
    else:
        legacy, info = grid_tiles(surface, params, s_dir, t_dir)
        _check_count(len(legacy), params, "")
        tiles, unfocusable = refine_focus(surface, legacy, params)
    t2 = time.perf_counter()
    counts = None
    if params.gap_fill and tiles:
        if exact:
            extra, bad, counts = fill_gaps_exact(surface, grid, samples, tiles, params)
        else:
            extra, bad = fill_gaps(surface, samples, tiles, params, s_dir, t_dir)
        tiles += extra
        unfocusable += bad
    t3 = time.perf_counter()

    rows_b: dict[int, list[float]] = {}
    for t in tiles:
        if t.row >= 0:
            rows_b.setdefault(t.row, []).append(float(t.parent_ab[1]))
    row_centres = np.array([np.median(rows_b[r]) for r in sorted(rows_b)]) if rows_b else np.zeros(1)
    ordered = _order(tiles, row_centres, params.order)

    rejected = [Rejected(t.id, f"not plannable: the surface varies {t.max_dev * 1000:.2f} mm under the tile "
                         f"({t.size * 1000:.0f} mm), more than the depth of field {params.depth_of_field * 1000:.2f} mm",
                         tuple(float(v) for v in t.p)) for t in unfocusable]
    if zones is not None and not params.clip:
        # a head with one fixed pattern cannot leave a zone out of its square: no tile over one
        feet = _footprints(surface, ordered) if ordered else []
        over = shapely.intersects(np.asarray(feet, dtype=object), zones) if ordered else []
        for t in [t for t, o in zip(ordered, over) if o]:
            rejected.append(Rejected(t.id, "keep-out: its square covers a keep-out zone and plan.clip = false "
                                     "(the head cannot leave the zone out)", tuple(float(v) for v in t.p)))
        ordered = [t for t, o in zip(ordered, over) if not o]
    final: list[_Tile] = []
    poses = {}
    for t, pose in zip(ordered, _poses(ordered, params.focal_length)):
        reason = _reach_problem(pose, params, reach)
        if reason:
            rejected.append(Rejected(t.id, f"unreachable: {reason}", tuple(float(v) for v in t.p)))
            continue
        poses[id(t)] = pose
        final.append(t)
    if not final:
        why = rejected[0].reason if rejected else "the outline holds no area a tile can cover"
        raise PlanError(f"no plannable tile ({len(rejected)} rejected; first: {why})")
    for t in final:
        if not t.raster_area:
            t.raster_area = float(t.on_part) if (params.clip and t.clip is not None) else t.size * t.size

    if len(final) != len(tiles):
        counts = None  # tiles rejected since the coverage was counted
    metrics = _metrics(samples, final, params, surface, counts)
    metrics.update({
        "exposure": "exact" if exact else "legacy",
        "keepout_zones": len(keepouts),
        "keepout_area_m2": round(float(measured.domain.intersection(zones).area), 6) if zones is not None else 0.0,
        "rows": info["rows"], "split_tiles": sum(1 for t in final if t.depth > 0),
        "gap_fill_tiles": sum(1 for t in final if t.col.startswith("f")),
        "rejected_tiles": len(rejected),
        "timing_s": {"grid": round(t2 - t1, 4), "gaps": round(t3 - t2, 4),
                     "total": round(time.perf_counter() - t0, 4)},
    })
    out_tiles = []
    waypoints = np.array([t.p for t in final]).tolist()
    normals = np.array([t.n for t in final]).tolist()
    clips = [None if t.clip is None else tuple(map(tuple, np.asarray(t.clip, dtype=float).tolist())) for t in final]
    for pass_ in range(1, params.passes + 1):
        for t, wp, nn, clip in zip(final, waypoints, normals, clips):
            out_tiles.append(Tile(
                id=t.id, row=t.row, col=t.col_index, pass_=pass_, size=float(t.size),
                waypoint=tuple(wp), normal=tuple(nn), pose=poses[id(t)], clip=clip,
                focus_offset=float(t.focus_offset), focus_error=float(t.focus_error), area=float(t.on_part),
                raster_area=float(t.raster_area),
            ))
    outer, holes = _outline_rings(measured)
    _log.info("plan ready", tiles=len(final), passes=params.passes, rejected=len(rejected), exposure=metrics["exposure"],
              coverage=metrics["coverage"], seconds=metrics["timing_s"]["total"])
    from cellctl.planning.keepout import rings_base

    return Plan(
        focal_length=params.focal_length, depth_of_field=params.depth_of_field, tile_size=params.tile_size,
        overlap=params.overlap,
        surface={"model": surface.model, "rms_residual": surface.fit.rms, "max_residual": surface.fit.max},
        tiles=tuple(out_tiles), rejected=tuple(rejected), metrics=metrics,
        outline=tuple(tuple(tuple(float(c) for c in p) for p in ring) for ring in outer),
        holes=tuple(tuple(tuple(float(c) for c in p) for p in ring) for ring in holes),
        meta={"order": params.order, "clip": params.clip, "exposure": metrics["exposure"],
              "s_dir": s_dir.tolist(), "t_dir": t_dir.tolist(), "raster_rate_m2_s": params.raster_rate},
        keepouts=tuple(PlanKeepOut(index=z.keepout.index, source=z.keepout.to_json(), name=z.keepout.name,
                                   ring=rings_base(measured, z.uv)[0], grown=rings_base(measured, z.grown),
                                   margin=z.margin) for z in keepouts),
    )


def _from_plan_tile(t: Tile) -> _Tile:
    T = t.T_base_tool()
    square = box(-t.size / 2, -t.size / 2, t.size / 2, t.size / 2)
    part = square if t.clip is None else shapely.make_valid(Polygon(t.clip)).intersection(square)
    w = np.asarray(t.waypoint)
    return _Tile(row=t.row, col="", uv=np.zeros(2), size=t.size, ab=np.zeros(2), parent_ab=np.zeros(2),
                 x_hint=T[:3, 0], p=w, n=np.asarray(t.normal), x=T[:3, 0], y=T[:3, 1],
                 clip=None if t.clip is None else np.asarray(t.clip), part=part,
                 on_part=t.area or float(part.area), focus_offset=t.focus_offset, focus_error=t.focus_error,
                 raster_area=t.raster_area or float(part.area))


def apply_reach(plan: Plan, surface: Surface, params: PlanParams, reach: ReachCheck,
                sample_budget: int = 100_000) -> Plan:
    """Ask the robot about every pose (a check only the daemon, which holds the robot, can make),
    move unreachable tiles to ``rejected`` and recompute the metrics without them. The tiles'
    own regions are not in the plan: the excess double exposure is then the smaller of the
    plan's and the new total (dropping tiles never adds excess), an upper bound."""
    bad = {t.id: f"unreachable: {why}" for t in plan.tiles if t.pass_ == 1 for why in [reach(t.pose)] if why}
    if not bad:
        return plan
    if len(bad) == len({t.id for t in plan.tiles}):
        raise PlanError(f"no plannable tile ({len(bad)} unreachable; first: {next(iter(bad.values()))})")
    return drop_tiles(plan, surface, params, bad, sample_budget)


def drop_tiles(plan: Plan, surface: Surface | None, params: PlanParams, reasons: dict[str, str],
               sample_budget: int = 100_000) -> Plan:
    """The plan without the tiles ``reasons`` names (by id, every pass), which move to ``rejected``
    with their reason; the metrics are recomputed on ``surface`` (kept as they were without one)."""
    kept = tuple(t for t in plan.tiles if t.id not in reasons)
    rejected = plan.rejected + tuple(Rejected(t.id, reasons[t.id], t.waypoint)
                                     for t in plan.tiles if t.pass_ == 1 and t.id in reasons)
    if surface is None or not kept:
        return replace(plan, tiles=kept, rejected=rejected,
                       metrics={**plan.metrics, "tiles": len({t.id for t in kept}), "rejected_tiles": len(rejected)})
    work = [_from_plan_tile(t) for t in kept if t.pass_ == 1]
    spacing = max(0.002, params.tile_size / 25, np.sqrt(surface.domain.area / sample_budget))
    from cellctl.planning.keepout import project_to_surface

    domain = surface.domain
    for k in plan.keepouts:  # the zones as the plan recorded them, back on this model
        for ring in k.grown:
            domain = domain.difference(Polygon(project_to_surface(surface, np.asarray(ring))))
    samples = sample_part(replace(surface, domain=domain), spacing)
    new = _metrics(samples, work, params, surface)
    old = plan.metrics
    if old.get("double_exposed_excess_m2") is not None:
        excess = min(float(old["double_exposed_excess_m2"]), new["double_exposed_m2"])
        _split_into(new, new["double_exposed_m2"], new["double_exposed_m2"] - excess, excess)
    metrics = {**old, **new, "rejected_tiles": len(rejected)}
    return replace(plan, tiles=kept, rejected=rejected, metrics=metrics)


def _reach_problem(pose: Sequence[float], params: PlanParams, reach: ReachCheck | None) -> str | None:
    p = np.asarray(pose[:3])
    if params.workspace_min is not None and params.workspace_max is not None:
        lo, hi = np.asarray(params.workspace_min), np.asarray(params.workspace_max)
        if np.any(p < lo) or np.any(p > hi):
            return f"operation point {np.round(p, 3).tolist()} is outside the workspace box"
    if reach is not None:
        return reach(pose)
    return None


def _split_into(m: dict, double: float, band: float | None, excess: float | None) -> None:
    part = m["part_area_m2"] or 1.0
    m["double_exposed_m2"] = round(double, 6)
    m["double_exposed_fraction"] = round(double / part, 5)
    m["double_exposed_band_m2"] = None if band is None else round(band, 6)
    m["double_exposed_band_fraction"] = None if band is None else round(band / part, 5)
    m["double_exposed_excess_m2"] = None if excess is None else round(excess, 6)
    m["double_exposed_excess_fraction"] = None if excess is None else round(excess / part, 5)


def _metrics(samples: Samples, tiles: list[_Tile], params: PlanParams, surface: Surface,
             counts: tuple | None = None) -> dict:
    """Against the planner's own model, first pass. Areas on the part are surface areas; rastered
    areas are in the tiles' planes (what the head sweeps, which the laser-on time follows)."""
    cov, count_any = counts if counts is not None else coverage_counts(samples, tiles, params.depth_of_field)
    part_area = float(samples.weight.sum())
    covered = float(samples.weight[cov > 0].sum())
    twice = float(samples.weight[cov > 1].sum())
    ablated_clipped = sum(t.on_part for t in tiles)  # a clipped tile ablates just the part
    ablated_plain = sum(t.size * t.size for t in tiles)
    ablated = ablated_clipped if params.clip else ablated_plain
    off = ablated - ablated_clipped
    rastered = float(sum(t.raster_area or (t.on_part if (params.clip and t.clip is not None) else t.size**2)
                         for t in tiles))
    ideal = part_area / (params.pitch**2)
    laser_on = rastered * params.passes / params.raster_rate if params.raster_rate else None
    m = {
        "part_area_m2": round(part_area, 6),
        "coverage": round(covered / part_area, 5) if part_area else 0.0,
        "tiles": len(tiles),
        "tiles_per_ideal": round(len(tiles) / ideal, 3) if ideal else None,
        "ideal_tiles": round(ideal, 1),
        "ablated_area_m2": round(ablated, 6),
        "ablated_off_part_m2": round(off, 6),
        "off_part_fraction": round(off / ablated, 5) if ablated else 0.0,
        "off_part_fraction_plain_squares": round((ablated_plain - ablated_clipped) / ablated_plain, 5) if ablated_plain else 0.0,
        "ablated_twice_m2": round(twice, 6),
        "ablated_twice_fraction": round(twice / part_area, 5) if part_area else 0.0,
        "rastered_area_m2": round(rastered, 6),
        "rastered_per_part_area": round(rastered / part_area, 4) if part_area else None,
        "raster_rate_m2_s": params.raster_rate,
        "laser_on_s": None if laser_on is None else round(laser_on, 2),
        "laser_on_s_per_m2": None if laser_on is None or not part_area else round(laser_on / part_area, 1),
        "worst_focus_error_m": round(max((t.focus_error for t in tiles), default=0.0), 7),
        "depth_of_field_half_m": round(params.depth_of_field / 2, 7),
        "pitch_m": round(params.pitch, 7),
        "overlap_m": params.overlap,
    }
    split = exposure_split(samples, tiles, count_any)
    _split_into(m, split["double"], split["band"], split["excess"])
    return m
