"""Score a plan against a synthetic scene's true geometry, independently of the planner's own
surface model: what the laser would really ablate, where, and in or out of focus.

Each tile rasters the points of its square (inside its clip polygon, if any) in the focal plane;
a telecentric head sends each point's beam along the tool z axis. Where that beam meets the true
part (or misses it, through a hole or past an edge) decides on-part, off-part and focus.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from matplotlib.path import Path as MplPath
from scipy.spatial import cKDTree

from cellctl.core import geometry
from cellctl.planning.plan import Plan
from fakes.scenes import Scene, SheetScene


@dataclass(frozen=True)
class Score:
    coverage: float  # share of the true part area ablated in focus by at least one tile
    coverage_any: float  # ... ablated at all, in focus or not
    ablated_area: float  # m^2, first pass: what the rasters sweep, in the tiles' planes
    off_part_area: float  # ablated beyond an edge or through a hole
    off_part_fraction: float
    out_of_focus_area: float  # on-part area ablated further than DOF/2 from the focal plane
    beam_error_max_deg: float  # beam axis against the true normal at each waypoint
    beam_error_p95_deg: float
    tiles: int
    part_area: float
    # beam axis against the mean true normal of the part area each tile really rasters
    beam_vs_area_max_deg: float = 0.0
    beam_vs_area_p95_deg: float = 0.0
    # true part area rastered by two or more tiles, split into the configured overlap band and excess
    double_area: float = 0.0
    double_band_area: float = 0.0
    double_excess_area: float = 0.0
    keepout_violation_area: float = 0.0  # rastered inside a keep-out zone (as drawn, true geometry)
    coverage_outside_keepouts: float = 0.0  # coverage of the part less the zones grown by their margin
    ablate_area: float = 0.0  # the part area to ablate: part less the grown zones
    incidence_max_deg: float = 0.0  # worst angle between a beam and the true normal where it ablates
    # beam against the plain mean true normal of what each tile ablates (each raster ray one vote)
    beam_vs_ablated_max_deg: float = 0.0
    ablated_twice_fraction: float = 0.0  # share of the part ablated in focus by two tiles or more
    exposures_mean: float = 0.0  # in-focus exposures per ablated point of the part, on average
    rasters_per_part_area: float = 0.0  # rastered area / part area: 1.0 is every point once
    worst_focus_error_m: float = 0.0  # the farthest the true part lies from a tile's focal plane where it rasters
    worst_beam_tile: str = ""  # the tile whose beam is farthest from the mean true normal of what it rasters

    def row(self) -> dict:
        return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in self.__dict__.items()}

    @property
    def rastered_per_part(self) -> float:
        return self.ablated_area / self.ablate_area if self.ablate_area else 0.0


def _hit(scene: Scene, origin_base: np.ndarray, dir_base: np.ndarray, iterations: int = 12,
         back: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rays (starting near the surface) against the true surface: (where they hit in the outline's
    coordinates: the part frame's x-y, a sheet's (s, t); t along the ray; on the part; the true
    normal there in the base frame). A sheet is hit first from ``back`` before the origin (where
    the beam comes from); a height field at its crossing nearest the origin."""
    if isinstance(scene, SheetScene):
        Ti = geometry.invert(scene.T_base_part)
        o = geometry.transform_points(Ti, origin_base - back * dir_base)
        d = dir_base @ Ti[:3, :3].T
        t, st = scene.caster.cast(o, d)
        on = np.isfinite(t)
        n = np.zeros((len(o), 3))
        n[on] = scene.surface.normal(st[on, 0], st[on, 1]) @ scene.T_base_part[:3, :3].T
        return np.where(on[:, None], st, np.inf), t - back, on, n
    hit, t = _hit_height_field(scene, origin_base, dir_base, iterations)
    on = shapely.contains_xy(scene.outline, hit[:, 0], hit[:, 1]) & np.isfinite(t)
    n = scene.surface.normal(hit[:, 0], hit[:, 1]) @ scene.T_base_part[:3, :3].T
    return hit[:, :2], t, on, n


def _hit_height_field(scene: Scene, origin_base: np.ndarray, dir_base: np.ndarray,
                      iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Rays against the true height field by Newton: (hit in the part frame, t)."""
    Ti = geometry.invert(scene.T_base_part)
    o = geometry.transform_points(Ti, origin_base)
    d = dir_base @ Ti[:3, :3].T
    t = np.zeros(len(o))
    for _ in range(iterations):
        p = o + t[:, None] * d
        gx, gy = scene.surface.gradient(p[:, 0], p[:, 1])
        g = p[:, 2] - scene.surface.height(p[:, 0], p[:, 1])
        dg = d[:, 2] - gx * d[:, 0] - gy * d[:, 1]
        t = t - g / np.where(np.abs(dg) < 1e-9, 1e-9, dg)
    return o + t[:, None] * d, t


def _inside_clip(clip, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    if clip is None:
        return np.ones(len(x), dtype=bool)
    return MplPath(np.asarray(clip)).contains_points(np.stack([x, y], 1), radius=1e-9)


def _raster_region(t, half: float):
    square = shapely.box(-half, -half, half, half)
    if t.clip is None:
        return square
    poly = shapely.make_valid(shapely.Polygon(np.asarray(t.clip)))
    return shapely.intersection(poly, square)


def score(plan: Plan, scene: Scene, spacing: float = 0.0015, raster: float = 0.0015,
          keepouts: Sequence[shapely.Polygon] = (), keepout_margin: float = 0.0, band_tolerance: float = 0.0003) -> Score:
    """``keepouts``: zones as polygons in the true part frame's x-y (a sheet's (s, t)), as drawn,
    without margin.
    Double exposure: a point rastered by several tiles lies in the configured overlap band when,
    of the tiles rastering it, all but the one it lies deepest in have an edge within overlap / 2
    of it (edges along the part's outline or a keep-out zone do not count: they are no shared
    edge); the rest is excess."""
    tiles = [t for t in plan.tiles if t.pass_ == 1]
    f, dof = plan.focal_length, plan.depth_of_field
    xy, p_true, w = scene.points_on_part(spacing)
    part_area = float(w.sum())
    zones = shapely.union_all(list(keepouts)) if len(keepouts) else None
    grown_zones = zones.buffer(keepout_margin) if zones is not None and keepout_margin > 0 else zones
    outside = np.ones(len(w), dtype=bool) if grown_zones is None else ~shapely.contains_xy(grown_zones, xy[:, 0], xy[:, 1])
    inner_outline = scene.outline.buffer(-0.001)
    near_zone = None if zones is None else zones.buffer(keepout_margin + 0.001)
    cov = np.zeros(len(p_true), dtype=bool)
    cov_any = np.zeros(len(p_true), dtype=bool)
    exposures = np.zeros(len(p_true), dtype=np.int32)
    tile_beam = []
    back = f if isinstance(scene, SheetScene) else 0.0  # a sheet's beam comes from the head
    frames = [t.T_base_tool() for t in tiles]
    if tiles:
        centres = np.array([T[:3, 3] + f * T[:3, 2] for T in frames])
        tree = cKDTree(p_true)
        lists = tree.query_ball_point(centres, max(t.size for t in tiles) * 0.8 + dof, return_sorted=False)
    else:
        lists = []
    ablated = off = oof = violation = 0.0
    pair_s, pair_d = [], []
    area_angles = []
    area_ids = []
    incidence = 0.0
    worst_focus = 0.0
    for i, (t, T, c, idx) in enumerate(zip(tiles, frames, centres if tiles else [], lists)):
        X, Y, Z = T[:3, 0], T[:3, 1], T[:3, 2]
        half = t.size / 2
        # the raster's edges that are shared with other tiles: not along the outline or a zone
        region = _raster_region(t, half)
        edge = np.vstack([np.asarray(shapely.segmentize(r, 0.0003).coords) for r in
                          shapely.get_rings(shapely.get_parts(region))]) if not region.is_empty else np.zeros((0, 2))
        if len(edge):
            eo = c + np.outer(edge[:, 0], X) + np.outer(edge[:, 1], Y)
            eh, _, eon, _ = _hit(scene, eo, np.broadcast_to(Z, eo.shape).copy(), back=back)
            shared = eon & shapely.contains_xy(inner_outline, eh[:, 0], eh[:, 1])
            if near_zone is not None:
                shared &= ~shapely.contains_xy(near_zone, eh[:, 0], eh[:, 1])
            edge_tree = cKDTree(edge[shared]) if shared.any() else None
        else:
            edge_tree = None
        if idx:
            idx = np.asarray(idx)
            d = p_true[idx] - c
            x, y, z = d @ X, d @ Y, d @ Z
            inside = (np.abs(x) <= half) & (np.abs(y) <= half) & _inside_clip(t.clip, x, y)
            cov_any[idx[inside]] = True
            cov[idx[inside & (np.abs(z) <= dof / 2 + 1e-6)]] = True
            np.add.at(exposures, idx[inside & (np.abs(z) <= dof / 2 + 1e-6)], 1)
            if inside.any():
                dist = (edge_tree.query(np.stack([x[inside], y[inside]], 1))[0] if edge_tree is not None
                        else np.full(int(inside.sum()), np.inf))
                pair_s.append(idx[inside])
                pair_d.append(dist)
        # what the raster really hits: one ray at a random place in each raster x raster cell of the
        # square (stratified: an edge that lines up with a grid, a square's own, is sampled as
        # fairly as any other, and a thin strip along an edge is not all-or-nothing)
        rng = np.random.default_rng(i)
        k = np.arange(-half, half, raster)
        gx, gy = np.meshgrid(k, k)
        gx = gx.ravel() + rng.uniform(0.0, raster, gx.size)
        gy = gy.ravel() + rng.uniform(0.0, raster, gy.size)
        keep = (gx <= half) & (gy <= half)
        gx, gy = gx[keep], gy[keep]
        sel = _inside_clip(t.clip, gx, gy)
        gx, gy = gx[sel], gy[sel]
        origin = c + np.outer(gx, X) + np.outer(gy, Y)
        hit, tt, on, n_hit = _hit(scene, origin, np.broadcast_to(Z, origin.shape).copy(), back=back)
        on = on & (np.abs(tt) < 0.05)
        cell = raster * raster
        ablated += len(gx) * cell
        off += float((~on).sum()) * cell
        oof += float((on & (np.abs(tt) > dof / 2 + 1e-6)).sum()) * cell
        if zones is not None:
            violation += float(shapely.contains_xy(zones, hit[:, 0], hit[:, 1]).sum()) * cell
        if on.any():
            worst_focus = max(worst_focus, float(np.abs(tt[on]).max()))
            # mean true normal of the rastered part area: each raster cell stands for cell / cos of
            # the surface it meets
            n = n_hit[on]
            m = n.mean(axis=0)  # the plain mean: each raster ray one vote
            tile_beam.append(float(np.degrees(np.arccos(np.clip(float(-Z @ m) / np.linalg.norm(m), -1.0, 1.0)))))
            incidence = max(incidence, float(np.degrees(np.arccos(np.clip(-(n @ Z), -1.0, 1.0).min()))))
            cosv = np.clip(-(n @ Z), 0.05, 1.0)
            mean = (n / cosv[:, None]).sum(axis=0)
            mean /= np.linalg.norm(mean)
            area_angles.append(float(np.degrees(np.arccos(np.clip(-(mean @ Z), -1.0, 1.0)))))
            area_ids.append(t.id)
    if tiles:
        wp = np.array([t.waypoint for t in tiles])
        n_true = scene.normal_at_base(wp)
        beam = np.array([T[:3, 2] for T in frames])
        ang = np.degrees(np.arccos(np.clip(np.sum(beam * -n_true, axis=1), -1.0, 1.0)))
    else:
        ang = np.zeros(1)
    # double exposure, band and excess
    double = band = 0.0
    if pair_s:
        ps, pd = np.concatenate(pair_s), np.concatenate(pair_d)
        count = np.bincount(ps, minlength=len(w))
        sel = count[ps] >= 2
        ps, pd = ps[sel], pd[sel]
    if pair_s and ps.size:
        order = np.lexsort((pd, ps))
        ps, pd = ps[order], pd[order]
        last = np.r_[ps[1:] != ps[:-1], True]  # the deepest tile of each point
        second = np.flatnonzero(last) - 1  # the next deepest: every other tile is shallower still
        pts = ps[last]
        ok = pd[second] <= plan.overlap / 2 + band_tolerance
        double = float(w[pts].sum())
        band = float(w[pts[ok]].sum())
    aa = np.array(area_angles) if area_angles else np.zeros(1)
    ablate = float(w[outside].sum())
    return Score(
        coverage=float(w[cov].sum() / part_area), coverage_any=float(w[cov_any].sum() / part_area),
        ablated_area=ablated, off_part_area=off, off_part_fraction=off / ablated if ablated else 0.0,
        out_of_focus_area=oof, beam_error_max_deg=float(ang.max()), beam_error_p95_deg=float(np.percentile(ang, 95)),
        tiles=len(tiles), part_area=part_area,
        beam_vs_area_max_deg=float(aa.max()), beam_vs_area_p95_deg=float(np.percentile(aa, 95)),
        double_area=double, double_band_area=band, double_excess_area=double - band,
        keepout_violation_area=violation,
        coverage_outside_keepouts=float(w[cov & outside].sum() / ablate) if ablate else 0.0,
        ablate_area=ablate, incidence_max_deg=incidence,
        beam_vs_ablated_max_deg=float(max(tile_beam, default=0.0)),
        ablated_twice_fraction=float(w[exposures > 1].sum() / part_area),
        exposures_mean=float((w * exposures).sum() / max(w[exposures > 0].sum(), 1e-12)),
        rasters_per_part_area=ablated / part_area if part_area else 0.0,
        worst_focus_error_m=worst_focus,
        worst_beam_tile=area_ids[int(np.argmax(aa))] if area_ids else "",
    )
