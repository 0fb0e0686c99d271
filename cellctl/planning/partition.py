"""Exact exposure: the part partitioned into one cell per tile; each tile rasters its cell grown by
half the configured overlap across every side and clipped to the part, so the area rastered twice
is the configured overlap band and nothing more.

Cells live in (a, t) coordinates over the part: ``a`` along the row axis in the surface's (u, v)
(metres), ``t`` the arc length up the part along the surface at fixed ``a``. A row is a band of t,
its cells spans of a measured in arc length along the row's centre line: inner rows and
cells exactly one pitch (``tile_size - overlap``), so inner tiles are plain squares overlapping
their neighbours by exactly the configured overlap; the end rows and cells share the remainder. Everything here is pure
computation over arrays; a tile's geometry (beam, focal plane, square, clip polygon) comes from
the region it rasters, not from a point: the beam is the region's mean normal, computed exactly
from heights along the region's boundary (the vector area of a height field is a boundary
integral), and the focal plane sits midway across the region's depth spread along that beam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from cellctl.perception.surface import Surface


def _rotate(R: np.ndarray, a, b, c, o=None) -> np.ndarray:
    """R @ (a, b, c) for many points, with no BLAS call (on a loaded machine BLAS threads cost
    more than they save on these thin arrays)."""
    out = np.empty((len(a), 3))
    for k in range(3):
        out[:, k] = R[k, 0] * a + R[k, 1] * b + R[k, 2] * c + (0.0 if o is None else o[k])
    return out


def _bilinear(Z: np.ndarray, x0: float, y0: float, h: float, x, y) -> np.ndarray:
    fx = (np.asarray(x, dtype=float) - x0) / h
    fy = (np.asarray(y, dtype=float) - y0) / h
    i = np.clip(np.floor(fx).astype(np.int64), 0, Z.shape[0] - 2)
    j = np.clip(np.floor(fy).astype(np.int64), 0, Z.shape[1] - 2)
    u = np.clip(fx - i, 0.0, 1.0)
    v = np.clip(fy - j, 0.0, 1.0)
    return (Z[i, j] * (1 - u) * (1 - v) + Z[i + 1, j] * u * (1 - v)
            + Z[i, j + 1] * (1 - u) * v + Z[i + 1, j + 1] * u * v)


def to_ab(geom, s_dir: np.ndarray, t_dir: np.ndarray):
    return shapely.affinity.affine_transform(geom, [s_dir[0], s_dir[1], t_dir[0], t_dir[1], 0.0, 0.0])


def polygons_of(geom) -> list[Polygon]:
    if geom is None or geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and not g.is_empty]


@dataclass(frozen=True, eq=False)
class ArcGrid:
    """Arc length up the part, tabulated on a regular (a, b) grid, and its inverse."""

    surface: Surface
    s_dir: np.ndarray
    t_dir: np.ndarray
    a0: float
    b0: float
    h: float
    T: np.ndarray  # (nA, nB) arc length along b at fixed a, from b0
    Binv: np.ndarray  # (nA, nT) b where the arc length reaches k * h

    @property
    def A(self) -> np.ndarray:
        return self.a0 + self.h * np.arange(self.T.shape[0])

    def t_of(self, a, b) -> np.ndarray:
        return _bilinear(self.T, self.a0, self.b0, self.h, a, b)

    def b_of(self, a, t) -> np.ndarray:
        return _bilinear(self.Binv, self.a0, 0.0, self.h, a, t)

    def uv(self, a, t) -> np.ndarray:
        a = np.asarray(a, dtype=float)
        b = self.b_of(a, t)
        return np.stack([a * self.s_dir[0] + b * self.t_dir[0], a * self.s_dir[1] + b * self.t_dir[1]], axis=-1)

    def point(self, a, t) -> np.ndarray:
        uv = self.uv(a, t)
        return self.surface.point(uv[..., 0], uv[..., 1])


def build_grid(surface: Surface, domain, size: float, s_dir: np.ndarray, t_dir: np.ndarray,
               max_points: int = 200_000) -> ArcGrid:
    """The arc-length table over the domain's extent plus a tile's width all round. Its size is
    bounded by ``max_points`` (coarser steps for larger parts) unless that would make the step
    coarser than a fifth of a tile; the caller bounds the part's size by the tile count."""
    minx, miny, maxx, maxy = to_ab(domain, s_dir, t_dir).bounds
    area = (maxx - minx + 2 * size) * (maxy - miny + 2 * size)
    h = float(np.clip(np.sqrt(area / max_points), 0.001, max(0.001, size / 5)))
    A = np.arange(minx - size, maxx + size + h, h)
    B = np.arange(miny - size, maxy + size + h, h)
    AA, BB = np.meshgrid(A, B, indexing="ij")
    UU, VV = AA * s_dir[0] + BB * t_dir[0], AA * s_dir[1] + BB * t_dir[1]
    if surface.is_height_field:
        steps = np.sqrt(h * h + np.diff(surface.field.height(UU, VV), axis=1) ** 2)
    else:  # a sheet that may wrap round: arc length up each column on the surface itself
        steps = np.linalg.norm(np.diff(surface.point(UU, VV), axis=1), axis=2)
    T = np.concatenate([np.zeros((len(A), 1)), np.cumsum(steps, axis=1)], axis=1)
    tq = np.arange(0.0, float(T[:, -1].max()) + 2 * h, h)
    Binv = np.empty((len(A), len(tq)))
    for i in range(len(A)):  # one row per column of the table: a few hundred short interpolations
        Binv[i] = np.interp(tq, T[i], B)
    return ArcGrid(surface, np.asarray(s_dir, float), np.asarray(t_dir, float), float(A[0]), float(B[0]), h, T, Binv)


@dataclass(frozen=True, eq=False)
class Cells:
    """Tile cells as arrays: grid cells by their (a, t) bounds, free cells (gap fill) by their share
    polygon in (u, v) (a_lo etc. NaN for them)."""

    row: np.ndarray
    col: np.ndarray
    a_lo: np.ndarray
    a_hi: np.ndarray
    t_lo: np.ndarray
    t_hi: np.ndarray
    depth: np.ndarray
    sub: np.ndarray
    parent: np.ndarray  # index of the depth-0 cell this one came from
    share: np.ndarray  # object array: free cells' share polygons, None for grid cells
    pa: np.ndarray  # the depth-0 cell's region centre in (a, b), for the order; NaN until known
    pb: np.ndarray

    def __len__(self) -> int:
        return len(self.row)

    def take(self, idx) -> "Cells":
        idx = np.asarray(idx, dtype=np.int64)
        return Cells(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))

    @staticmethod
    def concat(parts: list["Cells"]) -> "Cells":
        return Cells(*(np.concatenate([getattr(p, f) for p in parts]) for f in Cells.__dataclass_fields__))

    @staticmethod
    def free(shares: list, row: int = -1, start: int = 0) -> "Cells":
        n = len(shares)
        nan = np.full(n, np.nan)
        share = np.empty(n, dtype=object)
        share[:] = shares
        return Cells(np.full(n, row), np.arange(start, start + n), nan, nan.copy(), nan.copy(), nan.copy(),
                     np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.full(n, -1), share,
                     nan.copy(), nan.copy())


def cut(length: float, size: float, overlap: float) -> np.ndarray:
    """Cell edges (from 0 to ``length``) for the fewest tiles of ``size`` that cover ``length`` with
    ``overlap``: inner cells exactly one pitch (their tiles plain squares at the configured
    overlap), the two end cells sharing the rest equally."""
    pitch = size - overlap
    n = max(1, int(np.ceil((length - overlap) / pitch - 1e-9)))
    if n == 1:
        return np.array([0.0, length])
    end = (length - (n - 2) * pitch) / 2
    return np.concatenate([[0.0], end + pitch * np.arange(n - 1), [length]])


def lay_cells(grid: ArcGrid, domain, size: float, overlap: float) -> tuple[Cells, dict]:
    """Rows up the part by arc length, each row's runs of part cut into cells by arc length along
    the row's centre line (see ``cut``): the fewest of each that tiles of ``size`` with ``overlap``
    cover. The outer cells reach a tile's width past the part, the clip removes it."""
    s_dir, t_dir = grid.s_dir, grid.t_dir
    dom_ab = to_ab(domain, s_dir, t_dir)
    A = grid.A
    bnd = np.vstack([np.asarray(shapely.segmentize(Polygon(p.exterior), grid.h).exterior.coords)
                     for p in polygons_of(dom_ab)])
    tb = grid.t_of(bnd[:, 0], bnd[:, 1])
    t_min, t_max = float(tb.min()), float(tb.max())
    edges = t_min + cut(t_max - t_min, size, overlap)
    n_rows = len(edges) - 1
    lo_edges = edges[:-1].copy()
    hi_edges = edges[1:].copy()
    lo_edges[0] = max(0.0, t_min - size)
    hi_edges[-1] = t_max + size
    shapely.prepare(dom_ab)
    rows, cols, a_lo, a_hi, t_lo, t_hi = [], [], [], [], [], []
    for r in range(n_rows):
        band_lo = grid.b_of(A, edges[r] - overlap / 2)
        band_hi = grid.b_of(A, edges[r + 1] + overlap / 2)
        band = Polygon(np.vstack([np.stack([A, band_lo], 1), np.stack([A[::-1], band_hi[::-1]], 1)]))
        if not band.is_valid:
            band = shapely.make_valid(band)
        pieces = polygons_of(shapely.intersection(dom_ab, band))
        intervals = sorted((g.bounds[0], g.bounds[2]) for g in pieces if g.area > 1e-9)
        runs: list[list[float]] = []
        for lo, hi in intervals:
            if runs and lo - runs[-1][1] < size / 2:
                runs[-1][1] = max(runs[-1][1], hi)
            else:
                runs.append([lo, hi])
        if not runs:
            continue
        t_c = (edges[r] + edges[r + 1]) / 2
        Pc = grid.point(A, np.full_like(A, t_c))
        s_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Pc, axis=0), axis=1))])
        col = 0
        for k, (lo, hi) in enumerate(runs):
            s_lo, s_hi = float(np.interp(lo, A, s_arc)), float(np.interp(hi, A, s_arc))
            a_edges = np.interp(s_lo + cut(s_hi - s_lo, size, overlap), s_arc, A)
            n = len(a_edges) - 1
            a_edges[0] = A[0] if k == 0 else (runs[k - 1][1] + lo) / 2
            a_edges[-1] = A[-1] if k == len(runs) - 1 else (hi + runs[k + 1][0]) / 2
            for j in range(n):
                rows.append(r)
                cols.append(col)
                a_lo.append(a_edges[j])
                a_hi.append(a_edges[j + 1])
                t_lo.append(lo_edges[r])
                t_hi.append(hi_edges[r])
                col += 1
    n = len(rows)
    cells = Cells(np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64), np.array(a_lo), np.array(a_hi),
                  np.array(t_lo), np.array(t_hi), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64),
                  np.arange(n), np.full(n, None, dtype=object), np.full(n, np.nan), np.full(n, np.nan))
    return cells, {"rows": n_rows, "grid_step": grid.h, "row_edges": edges}


def _stretch(grid: ArcGrid, a: np.ndarray, t: np.ndarray, eps: float = 0.001) -> np.ndarray:
    """Surface length per unit of a at fixed t."""
    d = grid.point(a + eps, t) - grid.point(a - eps, t)
    return np.maximum(np.linalg.norm(d, axis=-1) / (2 * eps), 1e-6)


def grid_polygons(grid: ArcGrid, cells: Cells, grow: float, k: int = 5) -> np.ndarray:
    """Each grid cell as a polygon in (u, v), grown by ``grow`` of arc length on every side."""
    n = len(cells)
    if n == 0:
        return np.empty(0, dtype=object)
    tm = (cells.t_lo + cells.t_hi) / 2
    d_lo = grow / _stretch(grid, cells.a_lo, tm) if grow > 0 else np.zeros(n)
    d_hi = grow / _stretch(grid, cells.a_hi, tm) if grow > 0 else np.zeros(n)
    a0, a1 = cells.a_lo - d_lo, cells.a_hi + d_hi
    t0, t1 = cells.t_lo - grow, cells.t_hi + grow
    g = np.linspace(0.0, 1.0, k)
    a_bot = a0[:, None] + (a1 - a0)[:, None] * g[None, :]
    a = np.concatenate([a_bot, a_bot[:, ::-1]], axis=1)
    t = np.concatenate([np.repeat(t0[:, None], k, 1), np.repeat(t1[:, None], k, 1)], axis=1)
    uv = grid.uv(a, t)
    return shapely.polygons(uv)


def split_cells(grid: ArcGrid, cells: Cells) -> Cells:
    """Four children per cell: grid cells at the arc-length midpoints of their (a, t) span, free
    cells at the middle of their share's bounding box; bottom-left first, as the laser sees it."""
    out = []
    is_grid = ~np.isnan(cells.a_lo)
    if is_grid.any():
        g = cells.take(np.flatnonzero(is_grid))
        tm = (g.t_lo + g.t_hi) / 2
        f = np.linspace(0.0, 1.0, 9)
        a_s = g.a_lo[:, None] + (g.a_hi - g.a_lo)[:, None] * f[None, :]
        P = grid.point(a_s, np.repeat(tm[:, None], 9, 1))
        s = np.concatenate([np.zeros((len(g), 1)), np.cumsum(np.linalg.norm(np.diff(P, axis=1), axis=2), axis=1)], 1)
        am = np.array([np.interp(si[-1] / 2, si, ai) for si, ai in zip(s, a_s)])
        quads = [(g.a_lo, am, g.t_lo, tm), (am, g.a_hi, g.t_lo, tm), (g.a_lo, am, tm, g.t_hi), (am, g.a_hi, tm, g.t_hi)]
        for k, (al, ah, tl, th) in enumerate(quads):
            out.append(Cells(g.row, g.col, al, ah, tl, th, g.depth + 1, g.sub * 4 + k, g.parent, g.share, g.pa, g.pb))
    if (~is_grid).any():
        fr = cells.take(np.flatnonzero(~is_grid))
        for k in range(4):
            shares = []
            for share in fr.share:
                x0, y0, x1, y1 = share.bounds
                xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
                # bottom / left in the grid's (a, b) sense
                a_mid = np.array([xm, ym]) @ grid.s_dir
                b_mid = np.array([xm, ym]) @ grid.t_dir
                half = 10.0 * max(x1 - x0, y1 - y0, 1e-3)
                lo_a, hi_a = (a_mid - half, a_mid) if k % 2 == 0 else (a_mid, a_mid + half)
                lo_b, hi_b = (b_mid - half, b_mid) if k < 2 else (b_mid, b_mid + half)
                quad_ab = shapely.box(lo_a, lo_b, hi_a, hi_b)
                S, T_ = grid.s_dir, grid.t_dir
                quad = shapely.affinity.affine_transform(quad_ab, [S[0], T_[0], S[1], T_[1], 0.0, 0.0])
                shares.append(shapely.intersection(share, quad))
            sh = np.empty(len(shares), dtype=object)
            sh[:] = shares
            out.append(Cells(fr.row, fr.col, fr.a_lo, fr.a_hi, fr.t_lo, fr.t_hi, fr.depth + 1, fr.sub * 4 + k,
                             fr.parent, sh, fr.pa, fr.pb))
    return Cells.concat(out) if out else cells.take([])


def polygonal(geoms: np.ndarray) -> np.ndarray:
    """Intersections keep only their areas: a cell touching the outline along an edge or at a
    corner also yields lines and points."""
    geoms = np.asarray(geoms, dtype=object)
    mixed = np.flatnonzero(shapely.get_type_id(geoms) == 7)  # GeometryCollection
    for i in mixed:
        polys = polygons_of(geoms[i])
        geoms[i] = (polys[0] if len(polys) == 1 else shapely.MultiPolygon(polys)) if polys else Polygon()
    return geoms


def tighten(grid: ArcGrid, cells: Cells, grown: np.ndarray) -> Cells:
    """Grid cells' (a, t) bounds shrunk to the extent of their regions (an end cell reaches a
    tile's width past the part; split it there and its children would miss the part)."""
    is_grid = ~np.isnan(cells.a_lo)
    if not is_grid.any():
        return cells
    uv, gi = shapely.get_coordinates(grown, return_index=True)
    a = uv @ grid.s_dir
    t = grid.t_of(a, uv @ grid.t_dir)
    n = len(cells)
    lo_a, hi_a, lo_t, hi_t = np.full(n, np.inf), np.full(n, -np.inf), np.full(n, np.inf), np.full(n, -np.inf)
    np.minimum.at(lo_a, gi, a)
    np.maximum.at(hi_a, gi, a)
    np.minimum.at(lo_t, gi, t)
    np.maximum.at(hi_t, gi, t)
    out = cells.take(np.arange(n))
    g = is_grid & np.isfinite(lo_a)
    out.a_lo[g] = np.maximum(cells.a_lo[g], lo_a[g])
    out.a_hi[g] = np.minimum(cells.a_hi[g], hi_a[g])
    out.t_lo[g] = np.maximum(cells.t_lo[g], lo_t[g])
    out.t_hi[g] = np.minimum(cells.t_hi[g], hi_t[g])
    return out


def regions(grid: ArcGrid, cells: Cells, domain, overlap: float) -> tuple[np.ndarray, np.ndarray]:
    """(grown region, share) of each cell in (u, v): the cell grown by overlap / 2 and clipped to
    ``domain``, and the cell alone clipped to it (empty share: the tile has nothing of its own)."""
    n = len(cells)
    grown = np.empty(n, dtype=object)
    share = np.empty(n, dtype=object)
    is_grid = ~np.isnan(cells.a_lo)
    gi = np.flatnonzero(is_grid)
    if gi.size:
        g = cells.take(gi)
        big = grid_polygons(grid, g, overlap / 2)
        inside = shapely.contains(domain, big)
        grown[gi[inside]] = big[inside]
        share[gi[inside]] = None  # wholly inside: the share is the cell, never empty
        edge = np.flatnonzero(~inside)
        if edge.size:
            own = grid_polygons(grid, g.take(edge), 0.0)
            grown[gi[edge]] = polygonal(shapely.intersection(big[edge], domain))
            share[gi[edge]] = polygonal(shapely.intersection(own, domain))
    fi = np.flatnonzero(~is_grid)
    if fi.size:
        sh = cells.share[fi]
        share[fi] = polygonal(shapely.intersection(sh, domain))
        grown[fi] = polygonal(shapely.intersection(shapely.buffer(share[fi], overlap / 2, join_style="mitre"), domain))
    return grown, share


def _group_min(values: np.ndarray, groups: np.ndarray, n: int) -> np.ndarray:
    """Minimum of ``values`` per group 0..n-1 (inf for an empty group)."""
    out = np.full(n, np.inf)
    order = np.argsort(groups, kind="stable")
    g = groups[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    out[g[starts]] = np.minimum.reduceat(values[order], starts)
    return out


@dataclass(frozen=True, eq=False)
class RegionFit:
    """Each region's tile: beam normal, frame, square, focal plane and raster polygon."""

    n: np.ndarray  # (N, 3) mean normal of the region, out of the part (the beam is -n)
    x: np.ndarray
    y: np.ndarray
    waypoint: np.ndarray  # (N, 3) under the square's centre along the beam
    focus_offset: np.ndarray  # the square's centre above the waypoint along n
    spread: np.ndarray  # depth of the region along the beam (max - min)
    size: np.ndarray
    raster: np.ndarray  # object array: the rastered polygon in tile coordinates
    raster_area: np.ndarray
    centroid_uv: np.ndarray


def fit_regions(surface: Surface, region_uv: np.ndarray, s_dir: np.ndarray, nominal: np.ndarray,
                max_field: float, on_part, segment: float, grid_n: int = 5) -> RegionFit:
    """Fit a tile to each region (a polygon or multipolygon in (u, v), non-empty). ``nominal`` is
    each tile's least square size; a square grows to hold its region, up to ``max_field``, and a
    region larger than that is cut by the square. ``on_part``: the (prepared) domain, to decide
    whether a waypoint can sit on the model."""
    N = len(region_uv)
    R, o = surface.T_base_local[:3, :3], surface.T_base_local[:3, 3]
    segd = shapely.segmentize(region_uv, segment)
    parts, part_tile = shapely.get_parts(segd, return_index=True)
    parts = shapely.orient_polygons(parts)  # exteriors counter-clockwise, holes clockwise
    rings, ring_part = shapely.get_rings(parts, return_index=True)
    ring_tile = part_tile[ring_part]
    xy, vert_ring = shapely.get_coordinates(rings, return_index=True)
    vert_tile = ring_tile[vert_ring]
    i0 = np.flatnonzero(vert_ring[:-1] == vert_ring[1:])
    i1 = i0 + 1
    seg_tile = vert_tile[i0]
    mid = (xy[i0] + xy[i1]) / 2

    # interior samples: a grid over each region's bounding box, kept where inside
    b = shapely.bounds(region_uv)
    f = (np.arange(grid_n) + 0.5) / grid_n
    gu = (b[:, 0, None, None] + (b[:, 2] - b[:, 0])[:, None, None] * f[None, None, :]) + 0 * f[None, :, None]
    gv = (b[:, 1, None, None] + (b[:, 3] - b[:, 1])[:, None, None] * f[None, :, None]) + 0 * f[None, None, :]
    gtile = np.repeat(np.arange(N), grid_n * grid_n)
    gu, gv = gu.ravel(), gv.ravel()
    shapely.prepare(region_uv)
    keep = shapely.contains_xy(region_uv[gtile], gu, gv)
    gu, gv, gtile = gu[keep], gv[keep], gtile[keep]

    # area and centroid (shoelace), then the vector area from the boundary (Green's theorem)
    u0, v0, u1, v1 = xy[i0, 0], xy[i0, 1], xy[i1, 0], xy[i1, 1]
    cross = u0 * v1 - u1 * v0
    A2 = np.bincount(seg_tile, cross, N)
    A2s = np.where(np.abs(A2) > 1e-18, A2, 1e-18)
    cu = np.bincount(seg_tile, (u0 + u1) * cross, N) / (3 * A2s)
    cv = np.bincount(seg_tile, (v0 + v1) * cross, N) / (3 * A2s)

    uu = np.concatenate([xy[:, 0], mid[:, 0], gu, cu])
    vv = np.concatenate([xy[:, 1], mid[:, 1], gv, cv])
    nv, nm, ng = len(xy), len(mid), len(gu)
    ptile = np.concatenate([vert_tile, seg_tile, gtile, np.arange(N)])
    if not surface.is_height_field:
        n, x, y, c, h, px, py = _sheet_frames(surface, uu, vv, nv, nm, ng, i0, i1, seg_tile, vert_tile, ptile,
                                              cu, cv, s_dir, N)
        return _finish(surface, n, x, y, c, h, px, py, ptile, vert_tile, parts, part_tile, nominal, max_field,
                       on_part, np.stack([cu, cv], axis=1))
    ww = surface.field.height(uu, vv)
    w_v, w_m, w_c = ww[:nv], ww[nv:nv + nm], ww[nv + nm + ng:]
    wbar = (w_v[i0] + 4 * w_m + w_v[i1]) / 6  # Simpson along each straight (u, v) segment
    Iu = np.bincount(seg_tile, wbar * (v1 - v0), N)  # closed integral of w dv = area integral of dw/du
    Iv = np.bincount(seg_tile, wbar * (u1 - u0), N)  # closed integral of w du = -area integral of dw/dv
    n_loc = np.stack([-Iu, Iv, A2 / 2], axis=1)
    n_loc /= np.maximum(np.linalg.norm(n_loc, axis=1, keepdims=True), 1e-30)
    n = _rotate(R, n_loc[:, 0], n_loc[:, 1], n_loc[:, 2])
    c = _rotate(R, cu, cv, w_c, o)
    lam = -(s_dir[0] * n_loc[:, 0] + s_dir[1] * n_loc[:, 1]) / np.where(np.abs(n_loc[:, 2]) < 1e-9, 1e-9, n_loc[:, 2])
    x = _rotate(R, np.full(N, s_dir[0]), np.full(N, s_dir[1]), lam)
    x -= np.sum(x * n, axis=1, keepdims=True) * n
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(-n, x)

    # heights along each tile's beam, and the boundary in tile coordinates, all in the local frame:
    # (q - c_local) . (R^T v) = (R q + o - c) . v
    c_loc = np.stack([cu, cv, w_c], axis=1)
    dq = [q - c_loc[ptile, k] for k, q in enumerate((uu, vv, ww))]

    def along(v: np.ndarray, rows: np.ndarray, upto: int | None = None) -> np.ndarray:
        vl = v @ R  # local components, one row per tile
        sl = slice(0, upto)
        return dq[0][sl] * vl[rows, 0] + dq[1][sl] * vl[rows, 1] + dq[2][sl] * vl[rows, 2]

    h = along(n, ptile)
    # the region in tile coordinates: its boundary projected along the beam
    px = along(x, vert_tile, nv)
    py = along(y, vert_tile, nv)
    return _finish(surface, n, x, y, c, h, px, py, ptile, vert_tile, parts, part_tile, nominal, max_field, on_part,
                   np.stack([cu, cv], axis=1))


def _sheet_frames(surface: Surface, uu, vv, nv: int, nm: int, ng: int, i0, i1, seg_tile, vert_tile, ptile, cu, cv,
                  s_dir: np.ndarray, N: int):
    """``fit_regions`` on a surface that need not be a height field (a sheet that wraps round):
    the same frames from the surface's points in the base frame. The mean normal is the region's
    vector area, from its boundary alone (Stokes: the integral of n dA over a patch is half the
    closed integral of p x dp round its edge, whatever the surface does inside), each boundary
    segment taken as the parabola through its ends and its midpoint on the surface."""
    P = surface.point(uu, vv)
    c = P[nv + nm + ng:]  # the surface under each region's (u, v) centroid
    p0, pm, p1 = P[i0] - c[seg_tile], P[nv:nv + nm] - c[seg_tile], P[i1] - c[seg_tile]
    b = 4 * pm - 3 * p0 - p1
    q = 2 * p0 + 2 * p1 - 4 * pm  # p(s) = p0 + b s + q s^2 on s in [0, 1]
    seg = np.cross(p0, b) + np.cross(p0, q) + np.cross(b, q) / 3  # integral of p x p' ds
    area = np.stack([np.bincount(seg_tile, seg[:, k], N) for k in range(3)], axis=1) / 2
    n = area / np.maximum(np.linalg.norm(area, axis=1, keepdims=True), 1e-30)
    # x along the rows' direction in the tangent plane at the centroid, then square to the beam
    su, sv = surface.tangents(cu, cv)
    x = su * s_dir[0] + sv * s_dir[1]
    x -= np.sum(x * n, axis=1, keepdims=True) * n
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-30)
    y = np.cross(-n, x)
    dq = P - c[ptile]
    h = np.einsum("ij,ij->i", dq, n[ptile])
    dv = dq[:nv]
    px = np.einsum("ij,ij->i", dv, x[vert_tile])
    py = np.einsum("ij,ij->i", dv, y[vert_tile])
    return n, x, y, c, h, px, py


def _finish(surface: Surface, n, x, y, c, h, px, py, ptile, vert_tile, parts, part_tile, nominal, max_field, on_part,
            centroid_uv) -> RegionFit:
    """The tiles from their frames: square, focal plane, waypoint and raster polygon."""
    N = len(n)
    lo, hi = _group_min(h, ptile, N), -_group_min(-h, ptile, N)
    bx0, by0 = _group_min(px, vert_tile, N), _group_min(py, vert_tile, N)
    bx1, by1 = -_group_min(-px, vert_tile, N), -_group_min(-py, vert_tile, N)
    cx, cy = (bx0 + bx1) / 2, (by0 + by1) / 2
    need = np.maximum(bx1 - bx0, by1 - by0)
    nominal = np.asarray(nominal, dtype=float)
    # the nominal square unless the region really needs more (a few microns over is rounding)
    size = np.minimum(np.where(need <= nominal * (1 + 1e-4), nominal, need + 2e-6), max_field)
    foc = (lo + hi) / 2

    plane = c + cx[:, None] * x + cy[:, None] * y
    uvt = surface.intersect(plane, n, iterations=8, from_origin=True)
    on = shapely.contains_xy(on_part, uvt[:, 0], uvt[:, 1]) & (np.abs(uvt[:, 2]) < 0.5 * size + 0.01)
    t_hit = np.where(on, uvt[:, 2], 0.0)
    waypoint = plane + t_hit[:, None] * n
    focus_offset = foc - t_hit

    # the raster polygon: each part's coordinates (in the order the rings were read) replaced by
    # their tile coordinates, the parts regrouped per tile; a region a few microns over its square
    # (rounding) is held to it
    half = (size / 2)[vert_tile]
    shapely.set_coordinates(parts, np.stack([np.clip(px - cx[vert_tile], -half, half),
                                             np.clip(py - cy[vert_tile], -half, half)], axis=1))
    counts = np.bincount(part_tile, minlength=N)
    raster = np.empty(N, dtype=object)
    single = counts[part_tile] == 1
    raster[part_tile[single]] = parts[single]
    multi = np.flatnonzero(counts > 1)
    if multi.size:
        sel = np.isin(part_tile, multi)
        grouped = shapely.multipolygons(parts[sel], indices=np.searchsorted(multi, part_tile[sel]))
        raster[multi] = grouped
    # a region that fills its square is rastered as the plain square; simplify only the others
    part = np.flatnonzero(shapely.area(raster) < (1 - 1e-3) * size * size)
    raster[part] = shapely.simplify(raster[part], 2e-5)
    bad = part[~shapely.is_valid(raster[part])]
    if bad.size:
        raster[bad] = shapely.make_valid(raster[bad])
    too_big = need > size * (1 + 2e-4)  # capped by the head's field: cut by the square
    if too_big.any():
        half = size[too_big] / 2
        raster[too_big] = shapely.intersection(raster[too_big], shapely.box(-half, -half, half, half))
    return RegionFit(n=n, x=x, y=y, waypoint=waypoint, focus_offset=focus_offset, spread=hi - lo, size=size,
                     raster=raster, raster_area=shapely.area(raster), centroid_uv=centroid_uv)
