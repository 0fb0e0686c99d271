"""Tile planning on a surface model: grid, clip polygons, focus check and splits, gap fill,
operation points, ordering, reach checks, metrics. Pure functions over numpy and shapely.

The grid is laid in the part's own axes (the outline's minimum-area rectangle), so a part clamped
at an angle takes the tiles an aligned one takes. Rows are spaced by arc length along the surface
and tiles within a row by arc length along the row, so steep slopes keep the pitch the tiles were
sized for. Each row's run of tiles is spread to end flush with the part's edges. A tile is the
square of side ``size`` in the plane normal to the beam; a telecentric scan head rasters the part
area whose projection along the beam falls in the square (and in its clip polygon).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import shapely
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial import cKDTree
from shapely.geometry import MultiPolygon, Polygon, box

from cellctl import geometry, log
from cellctl.perception.surface import Surface
from cellctl.planning.plan import Plan, Rejected, Tile
from drivers.base import PlanError

_log = log.get(__name__)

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

    @property
    def pitch(self) -> float:
        return self.tile_size - self.overlap

    @classmethod
    def from_config(cls, config) -> "PlanParams":
        return cls(
            tile_size=config.laser.tile_size, overlap=config.plan.overlap,
            focal_length=config.laser.focal_length, depth_of_field=config.laser.depth_of_field,
            clip=config.plan.clip, order=config.plan.order, passes=config.plan.passes,
            max_split_depth=config.plan.max_split_depth, up=tuple(config.frames.up),
            edge_margin=config.plan.edge_margin,
            workspace_min=tuple(config.limits.workspace_min), workspace_max=tuple(config.limits.workspace_max),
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
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and not g.is_empty]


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


def coverage(samples: Samples, tiles: list[_Tile], dof: float) -> np.ndarray:
    """How many tiles ablate each sample in focus: inside the tile's square and part region,
    and within half the depth of field of its focal plane."""
    count = np.zeros(len(samples.p), dtype=np.int32)
    if not tiles:
        return count
    P = np.array([t.p for t in tiles])
    X = np.array([t.x for t in tiles])
    Y = np.array([t.y for t in tiles])
    N = np.array([t.n for t in tiles])
    half = np.array([t.size / 2 for t in tiles])
    focus = np.array([t.focus_offset for t in tiles])
    # each sample against its nearest tile centres: arrays all the way, no per-tile lists
    k = min(len(tiles), 8)
    dist, ti = cKDTree(P).query(samples.p, k=k, distance_upper_bound=float(half.max() * 1.5))
    dist, ti = dist.reshape(len(samples.p), -1), ti.reshape(len(samples.p), -1)
    hit = np.isfinite(dist)
    idx = np.repeat(np.arange(len(samples.p)), hit.sum(axis=1))
    ti = ti[hit]
    order = np.argsort(ti, kind="stable")
    idx, ti = idx[order], ti[order]
    d = samples.p[idx] - P[ti]
    x = np.einsum("ij,ij->i", d, X[ti])
    y = np.einsum("ij,ij->i", d, Y[ti])
    h = np.einsum("ij,ij->i", d, N[ti])
    inside = (np.abs(x) <= half[ti]) & (np.abs(y) <= half[ti]) & (np.abs(h - focus[ti]) <= dof / 2 + 1e-6)
    starts = np.searchsorted(ti, np.arange(len(tiles) + 1))
    for k, t in enumerate(tiles):
        if t.clip is None or starts[k] == starts[k + 1]:
            continue
        sel = np.flatnonzero(inside[starts[k]:starts[k + 1]]) + starts[k]
        if sel.size:
            inside[sel] = shapely.contains_xy(t.part, x[sel], y[sel]) | shapely.intersects_xy(
                t.part.boundary, x[sel], y[sel])
    np.add.at(count, idx[inside], 1)
    return count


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
            return (round(sign * t.parent_ab[0], 6),) + tuple(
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


def _pose(t: _Tile, focal_length: float) -> tuple[float, ...]:
    op = t.p + (t.focus_offset + focal_length) * t.n
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = t.x, t.y, -t.n, op
    return geometry.matrix_to_pose(T)


def plan_surface(surface: Surface, params: PlanParams, reach: ReachCheck | None = None,
                 sample_budget: int = 150_000) -> Plan:
    """Plan the tiles for one surface model. Raises PlanError when nothing is plannable."""
    if surface.domain is None or surface.domain.is_empty:
        raise PlanError("the surface model has no outline to plan on")
    t0 = time.perf_counter()
    measured = surface
    if params.edge_margin > 0:  # plan on the outline grown by the margin, measure on the outline
        from dataclasses import replace as _replace

        surface = _replace(surface, domain=surface.domain.buffer(params.edge_margin, join_style="mitre"))
    s_dir, t_dir = grid_axes(surface, np.asarray(params.up), np.asarray(params.robot_base))
    grid, info = grid_tiles(surface, params, s_dir, t_dir)
    t1 = time.perf_counter()
    tiles, unfocusable = refine_focus(surface, grid, params)
    t2 = time.perf_counter()

    spacing = max(0.002, params.tile_size / 25, np.sqrt(surface.domain.area / sample_budget))
    samples = sample_part(measured, spacing)
    if params.gap_fill and tiles:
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
    final: list[_Tile] = []
    poses = {}
    for t in ordered:
        pose = _pose(t, params.focal_length)
        reason = _reach_problem(pose, params, reach)
        if reason:
            rejected.append(Rejected(t.id, f"unreachable: {reason}", tuple(float(v) for v in t.p)))
            continue
        poses[id(t)] = pose
        final.append(t)
    if not final:
        why = rejected[0].reason if rejected else "the outline holds no area a tile can cover"
        raise PlanError(f"no plannable tile ({len(rejected)} rejected; first: {why})")

    cov = coverage(samples, final, params.depth_of_field)
    metrics = _metrics(samples, final, cov, params, surface)
    metrics.update({
        "rows": info["rows"], "split_tiles": sum(1 for t in final if t.depth > 0),
        "gap_fill_tiles": sum(1 for t in final if t.col.startswith("f")),
        "rejected_tiles": len(rejected),
        "timing_s": {"grid": round(t1 - t0, 4), "focus": round(t2 - t1, 4), "gaps": round(t3 - t2, 4),
                     "total": round(time.perf_counter() - t0, 4)},
    })
    out_tiles = []
    for pass_ in range(1, params.passes + 1):
        for t in final:
            out_tiles.append(Tile(
                id=t.id, row=t.row, col=t.col_index, pass_=pass_, size=t.size,
                waypoint=tuple(float(v) for v in t.p), normal=tuple(float(v) for v in t.n), pose=poses[id(t)],
                clip=None if t.clip is None else tuple((float(a), float(b)) for a, b in t.clip),
                focus_offset=float(t.focus_offset), focus_error=float(t.focus_error), area=float(t.on_part),
            ))
    outer, holes = _outline_rings(measured)
    _log.info("plan ready", tiles=len(final), passes=params.passes, rejected=len(rejected),
              coverage=metrics["coverage"], seconds=metrics["timing_s"]["total"])
    return Plan(
        focal_length=params.focal_length, depth_of_field=params.depth_of_field, tile_size=params.tile_size,
        overlap=params.overlap,
        surface={"model": surface.model, "rms_residual": surface.fit.rms, "max_residual": surface.fit.max},
        tiles=tuple(out_tiles), rejected=tuple(rejected), metrics=metrics,
        outline=tuple(tuple(tuple(float(c) for c in p) for p in ring) for ring in outer),
        holes=tuple(tuple(tuple(float(c) for c in p) for p in ring) for ring in holes),
        meta={"order": params.order, "clip": params.clip, "s_dir": s_dir.tolist(), "t_dir": t_dir.tolist()},
    )


def _from_plan_tile(t: Tile) -> _Tile:
    T = t.T_base_tool()
    square = box(-t.size / 2, -t.size / 2, t.size / 2, t.size / 2)
    part = square if t.clip is None else shapely.make_valid(Polygon(t.clip)).intersection(square)
    w = np.asarray(t.waypoint)
    return _Tile(row=t.row, col="", uv=np.zeros(2), size=t.size, ab=np.zeros(2), parent_ab=np.zeros(2),
                 x_hint=T[:3, 0], p=w, n=np.asarray(t.normal), x=T[:3, 0], y=T[:3, 1],
                 clip=None if t.clip is None else np.asarray(t.clip), part=part,
                 on_part=t.area or float(part.area), focus_offset=t.focus_offset, focus_error=t.focus_error)


def apply_reach(plan: Plan, surface: Surface, params: PlanParams, reach: ReachCheck,
                sample_budget: int = 150_000) -> Plan:
    """Ask the robot about every pose (a check only the daemon, which holds the robot, can make),
    move unreachable tiles to ``rejected`` and recompute the metrics without them."""
    from dataclasses import replace

    bad = {t.id: why for t in plan.tiles if t.pass_ == 1 for why in [reach(t.pose)] if why}
    if not bad:
        return plan
    kept = tuple(t for t in plan.tiles if t.id not in bad)
    if not kept:
        raise PlanError(f"no plannable tile ({len(bad)} unreachable; first: {next(iter(bad.values()))})")
    rejected = plan.rejected + tuple(Rejected(t.id, f"unreachable: {bad[t.id]}", t.waypoint)
                                     for t in plan.tiles if t.pass_ == 1 and t.id in bad)
    work = [_from_plan_tile(t) for t in kept if t.pass_ == 1]
    spacing = max(0.002, params.tile_size / 25, np.sqrt(surface.domain.area / sample_budget))
    samples = sample_part(surface, spacing)
    metrics = {**plan.metrics, **_metrics(samples, work, coverage(samples, work, params.depth_of_field), params, surface),
               "rejected_tiles": len(rejected)}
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


def _metrics(samples: Samples, tiles: list[_Tile], cov: np.ndarray, params: PlanParams, surface: Surface) -> dict:
    part_area = float(samples.weight.sum())
    covered = float(samples.weight[cov > 0].sum())
    twice = float(samples.weight[cov > 1].sum())
    ablated_clipped = sum(t.on_part for t in tiles)  # a clipped tile ablates just the part
    ablated_plain = sum(t.size * t.size for t in tiles)
    ablated = ablated_clipped if params.clip else ablated_plain
    off = ablated - ablated_clipped
    ideal = part_area / (params.pitch**2)
    return {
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
        "worst_focus_error_m": round(max((t.focus_error for t in tiles), default=0.0), 7),
        "depth_of_field_half_m": round(params.depth_of_field / 2, 7),
        "pitch_m": round(params.pitch, 7),
    }

