"""The rework plan: tiles over what an inspection found left, planned by the planner's public entry
on the part's surface model with its outline replaced by the residue region grown by the margin,
so clip polygons, the focus check and splits, gap fill, ordering and reach checks are the ones
every plan gets."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon

from cellctl.core.errors import PlanError
from cellctl.core.types import Capture
from cellctl.inspection.classify import (
    Calibration,
    Classification,
    InspectParams,
    Observation,
    References,
    TexelGrid,
    classify,
    observe,
)
from cellctl.inspection.residue import ResidueMap, polygonal, residue_map, trace_polygons
from cellctl.planning.plan import Plan, Tile
from cellctl.planning.planner import PlanParams, ReachCheck, keyhole, plan_surface


def plan_digest(plan: Plan) -> str:
    """sha256 of the plan as written: names the plan a rework follows, whatever its file is called."""
    return hashlib.sha256(json.dumps(plan.to_json(), sort_keys=True).encode()).hexdigest()


def part_domain(plan: Plan | None, surface):
    """The part's outline in the surface's (u, v): the plan's own outline and holes (base frame) where
    it has them, so the inspection judges the part the plan was made for; else the surface's."""
    if plan is None or not plan.outline:
        return surface.domain
    shells = [surface.to_local(np.asarray(r, dtype=float))[:, :2] for r in plan.outline if len(r) >= 3]
    holes = [Polygon(surface.to_local(np.asarray(r, dtype=float))[:, :2]) for r in plan.holes if len(r) >= 3]
    polys = [Polygon(s) for s in shells]
    geom = shapely.union_all([p if p.is_valid else shapely.make_valid(p) for p in polys])
    if holes:
        geom = geom.difference(shapely.union_all([h if h.is_valid else shapely.make_valid(h) for h in holes]))
    return geom if not geom.is_empty else surface.domain


def inspection_grid(surface, params: InspectParams, plan_params: PlanParams) -> TexelGrid:
    """Texels over the part's outline and the edge margin past it that every plan rasters: where the
    outline perception found falls short of the part, the camera still judges what is there."""
    grown = surface.domain.buffer(plan_params.edge_margin, join_style="mitre") if plan_params.edge_margin > 0 else surface.domain
    return TexelGrid.build(replace(surface, domain=grown), params.texel)


@dataclass(frozen=True, eq=False)
class PassResult:
    """One inspection after a pass: the residue map, the rework plan (None when nothing is left or
    the layer's passes are used up), and whether this layer is finished."""

    residue: ResidueMap
    plan: Plan | None
    final: bool
    layer: str
    pass_: int  # the pass just inspected (1 = the layer's first); the plan is for pass_ + 1
    timings: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        out = {**self.residue.summary(), "pass": self.pass_, "final": self.final, "timing_s": self.timings}
        if self.plan is not None:
            m = self.plan.metrics
            out["rework"] = {"tiles": len(self.plan.tiles), "rastered_area_m2": m.get("ablated_area_m2"),
                             "coverage_of_region": m.get("coverage"), "rejected": len(self.plan.rejected),
                             "bare_substrate_rastered_m2": round(bare_rastered(self.residue.classification,
                                                                               self.plan), 8)}
        return out


def _tile_frames(tiles: Sequence[Tile]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T = np.array([t.T_base_tool() for t in tiles])
    return np.array([t.waypoint for t in tiles]), T[:, :3, 0], T[:, :3, 1]


def _clip_geom(t: Tile):
    """A tile's rastered area in tile coordinates as polygons (a keyhole ring's zero-width bridges,
    which make_valid returns as lines, left out)."""
    half = t.size / 2
    square = shapely.box(-half, -half, half, half)
    if t.clip is None:
        return square
    poly = Polygon(t.clip)
    return polygonal((poly if poly.is_valid else shapely.make_valid(poly)).intersection(square))


def rastered_texels(grid: TexelGrid, plan: Plan) -> np.ndarray:
    """How many of ``plan``'s tiles raster each texel (a telecentric head: along each tile's beam)."""
    count = np.zeros(len(grid.uv), dtype=np.int32)
    if not plan.tiles:
        return count
    W, X, Y = _tile_frames(plan.tiles)
    for k, t in enumerate(plan.tiles):
        d = grid.p_base - W[k]
        x, y = d @ X[k], d @ Y[k]
        cand = np.flatnonzero(np.maximum(np.abs(x), np.abs(y)) <= t.size / 2)
        if cand.size and t.clip is not None:
            cand = cand[shapely.contains_xy(_clip_geom(t), x[cand], y[cand])]
        count[cand] += 1
    return count


def bare_rastered(c: Classification, plan: Plan) -> float:
    """m^2 of what inspection ``c`` judged bare substrate that ``plan`` would raster (once per texel):
    report.json's "substrate rastered after it was bare", as the cell can know it."""
    from cellctl.inspection.classify import SUBSTRATE

    hit = rastered_texels(c.grid, plan) > 0
    return float(c.grid.area[hit & (c.category == SUBSTRATE)].sum())


def trim_overlaps(plan: Plan, surface, grid: TexelGrid, region, overlap: float) -> Plan:
    """Tiles over scattered residue overlap far more than the configured overlap (a run of part a
    little longer than a tile gets two tiles ending flush with it): give each texel of the region to
    the tile that holds it most centrally (a piece one tile holds whole goes to it whole: no seam
    through it), keep each tile's share grown by half of ``overlap`` (so neighbours share that),
    and drop tiles left with nothing. Coverage is kept: a texel
    keeps the tile it was given."""
    tiles = list(plan.tiles)
    if len(tiles) < 2:
        return plan
    inside = shapely.contains_xy(region, grid.uv[:, 0], grid.uv[:, 1])
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return plan
    W, X, Y = _tile_frames(tiles)
    clips = [_clip_geom(t) for t in tiles]
    best = np.full(idx.size, np.inf)
    owner = np.full(idx.size, -1)
    p = grid.p_base[idx]
    holds = np.zeros((len(tiles), idx.size), dtype=bool)  # tile k rasters texel i
    cheb_all = np.full((len(tiles), idx.size), np.inf)
    for k, t in enumerate(tiles):
        d = p - W[k]
        x, y = d @ X[k], d @ Y[k]
        cheb = np.maximum(np.abs(x), np.abs(y))
        cand = np.flatnonzero(cheb <= t.size / 2)
        if cand.size and t.clip is not None:
            cand = cand[shapely.contains_xy(clips[k], x[cand], y[cand])]
        holds[k, cand] = True
        cheb_all[k, cand] = cheb[cand]
        better = cand[cheb[cand] < best[cand]]
        best[better] = cheb[better]
        owner[better] = k
    # a piece of the region that one tile holds whole goes to that tile whole: no seam through it
    pieces = [q for q in getattr(region, "geoms", [region]) if isinstance(q, Polygon) and not q.is_empty]
    if len(pieces) > 1:
        for q in pieces:
            members = np.flatnonzero(shapely.contains_xy(q, grid.uv[idx, 0], grid.uv[idx, 1]))
            if members.size == 0:
                continue
            whole = np.flatnonzero(holds[:, members].all(axis=1))
            if whole.size:
                k = int(whole[np.argmin(cheb_all[whole][:, members].max(axis=1))])
                owner[members] = k
    grow = int(np.ceil(overlap / 2 / grid.step))
    from types import SimpleNamespace

    from scipy import ndimage

    disk = np.hypot(*np.mgrid[-grow:grow + 1, -grow:grow + 1]) <= grow + 1e-9
    nv, nu = grid.shape
    rows, cols = np.divmod(grid.flat[idx], nu)
    kept: list[Tile] = []
    for k, t in enumerate(tiles):
        mine = owner == k
        if not mine.any():
            continue  # every texel it held is held more centrally by another tile
        # the tile's share on a crop of the grid around it, grown by half the overlap
        r, c = rows[mine], cols[mine]
        r0, c0 = max(int(r.min()) - grow - 2, 0), max(int(c.min()) - grow - 2, 0)
        r1, c1 = min(int(r.max()) + grow + 3, nv), min(int(c.max()) + grow + 3, nu)
        crop = np.zeros((r1 - r0, c1 - c0), dtype=bool)
        crop[r - r0, c - c0] = True
        if grow:
            crop = ndimage.binary_dilation(crop, structure=disk)
        sub = SimpleNamespace(u0=grid.u0 + c0 * grid.step, v0=grid.v0 + r0 * grid.step, step=grid.step)
        # whole texels and a little more, the staircase smoothed (neighbours share the overlap, so no gap opens)
        share = shapely.simplify(trace_polygons(crop, sub), 0.5 * grid.step, preserve_topology=True).buffer(
            grid.step * 0.75, join_style="mitre", mitre_limit=2.0)
        rings = []
        for poly in getattr(share, "geoms", [share]):
            if poly.is_empty:
                continue

            def to_tile(ring):
                uv = np.asarray(ring.coords)
                q = surface.point(uv[:, 0], uv[:, 1]) - W[k]
                return np.stack([q @ X[k], q @ Y[k]], 1)

            rings.append(Polygon(to_tile(poly.exterior), [to_tile(h) for h in poly.interiors]))
        if not rings:
            continue
        geom = shapely.union_all([r if r.is_valid else shapely.make_valid(r) for r in rings]).intersection(clips[k])
        geom = geom.simplify(grid.step * 0.25, preserve_topology=True)
        if geom.is_empty or geom.area <= 0:
            continue
        full = abs(geom.area - t.size * t.size) < 1e-9 and t.clip is None
        clip = None if full else tuple((float(a), float(b)) for a, b in keyhole(geom))
        kept.append(replace(t, clip=clip, area=float(geom.area)))
    if not kept:
        return plan
    metrics = dict(plan.metrics)
    before = metrics.get("ablated_area_m2")
    metrics["ablated_area_m2"] = round(sum(t.area for t in kept), 6)
    metrics["tiles"] = len(kept)
    metrics["trimmed"] = {"tiles_dropped": len(tiles) - len(kept), "ablated_area_before_m2": before}
    return replace(plan, tiles=tuple(kept), metrics=metrics)


DEFAULT_MAX_VERTICES = 32  # the Modbus scan head's default (driver.laser.max_vertices)


def max_clip_vertices(config) -> int:
    """The clip-polygon corners the configured scan head holds (driver.laser.max_vertices)."""
    value = (config.driver.get("laser") or {}).get("max_vertices", DEFAULT_MAX_VERTICES)
    return int(value) if isinstance(value, int) and value >= 3 else DEFAULT_MAX_VERTICES


def _ring_vertices(geom) -> int:
    return len(keyhole(geom)) if not geom.is_empty else 0


def reduce_outward(ring: np.ndarray, budget: int) -> np.ndarray:
    """A counter-clockwise ring with at most ``budget`` corners that contains the given one, grown as
    little as it can be: greedily, the cheapest of dropping a concave corner (the triangle it cut
    off is added) and replacing an edge between two convex corners by the meeting point of its
    neighbouring edges (the triangle beyond it is added)."""
    pts = [np.asarray(q, dtype=float) for q in ring]
    while len(pts) > max(budget, 3):
        P = np.array(pts)
        A, C, D = np.roll(P, 1, axis=0), np.roll(P, -1, axis=0), np.roll(P, -2, axis=0)
        ab, bc, cd = P - A, C - P, D - C
        turn = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]  # > 0: convex corner at P (ccw)
        cost = np.where(turn <= 1e-15, np.abs(turn) / 2, np.inf)  # drop P: the triangle A P C
        # edge P-C between convex corners: extend A->P and D->C until they meet at X
        den = ab[:, 0] * cd[:, 1] - ab[:, 1] * cd[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((C - P)[:, 0] * cd[:, 1] - (C - P)[:, 1] * cd[:, 0]) / den
        t = np.where(np.isfinite(t), t, -1.0)  # parallel edges never meet
        X = P + t[:, None] * ab
        turn_c = np.roll(turn, -1)
        tri = np.abs((X - P)[:, 0] * (C - P)[:, 1] - (X - P)[:, 1] * (C - P)[:, 0]) / 2
        ok = (turn > 1e-15) & (turn_c > 1e-15) & (t > 0) & np.isfinite(t) & (den > 1e-15)
        collapse = np.where(ok, tri, np.inf)
        for _ in range(len(pts)):
            i = int(np.argmin(np.minimum(cost, collapse)))
            best = min(cost[i], collapse[i])
            if not np.isfinite(best):
                return np.array(pts)  # no corner can go without losing part of the shape
            if cost[i] <= collapse[i]:
                trial = pts[:i] + pts[i + 1:]
            else:
                j = (i + 1) % len(pts)
                trial = [X[i] if k == i else q for k, q in enumerate(pts) if k != j]
            if Polygon(trial).is_valid:
                pts = trial
                break
            cost[i] = collapse[i] = np.inf
        else:
            return np.array(pts)
    return np.array(pts)


def fit_clip(geom, square, limit: int, step: float):
    """``geom`` (tile coordinates) as a polygon of at most ``limit`` corners, one ring joining its
    pieces and holes, that still contains it: holes that do not fit are filled and each piece's
    outline is reduced outward (reduce_outward); paint is never left for a corner count."""
    if _ring_vertices(geom) <= limit:
        return geom
    pieces = [p for p in getattr(geom, "geoms", [geom]) if isinstance(p, Polygon) and not p.is_empty]
    pieces = [shapely.geometry.polygon.orient(Polygon(p.exterior), 1.0) for p in pieces]  # holes filled
    for shrink in range(8):
        # corners for each piece, in proportion to its own, less two per bridge joining it to the others
        total = sum(len(p.exterior.coords) - 1 for p in pieces)
        room = limit - 2 * (len(pieces) - 1) - shrink * 2
        if room < 3 * len(pieces):
            break
        out = []
        for p in pieces:
            ring = np.asarray(p.exterior.coords)[:-1]
            share = max(3, int(room * len(ring) / total))
            out.append(Polygon(reduce_outward(ring, share)))
        fitted = shapely.union_all([q if q.is_valid else shapely.make_valid(q) for q in out]).intersection(square)
        if not fitted.is_empty and fitted.buffer(1e-9).covers(geom) and _ring_vertices(fitted) <= limit:
            return fitted
    hull = geom.convex_hull
    if len(hull.exterior.coords) - 1 > limit:
        hull = Polygon(reduce_outward(np.asarray(hull.exterior.coords)[:-1], limit))
    hull = hull.intersection(square)
    return hull if not hull.is_empty and _ring_vertices(hull) <= limit else square


def fit_vertices(plan: Plan, limit: int, step: float) -> Plan:
    """Every clip polygon within the scan head's corner count (``limit``), as fit_clip makes it."""
    tiles = []
    changed = False
    for t in plan.tiles:
        if t.clip is None or len(t.clip) <= limit:
            tiles.append(t)
            continue
        square = shapely.box(-t.size / 2, -t.size / 2, t.size / 2, t.size / 2)
        geom = fit_clip(_clip_geom(t), square, limit, step)
        if geom.equals(square):
            tiles.append(replace(t, clip=None, area=t.size * t.size))
        else:
            tiles.append(replace(t, clip=tuple((float(a), float(b)) for a, b in keyhole(geom)), area=float(geom.area)))
        changed = True
    if not changed:
        return plan
    metrics = {**plan.metrics, "ablated_area_m2": round(sum(t.area for t in tiles), 6), "max_clip_vertices": limit}
    return replace(plan, tiles=tuple(tiles), metrics=metrics)


def rework_plan(surface, residue: ResidueMap, params: PlanParams, *, follows: dict[str, Any], layer: str,
                layer_index: int, pass_: int, recipe: str | None = None, reach: ReachCheck | None = None,
                trim: bool = True, max_vertices: int = DEFAULT_MAX_VERTICES, seam_overlap: float | None = None,
                keepouts: Sequence = ()) -> Plan | None:
    """Tiles over ``residue.rework`` for pass ``pass_`` of ``layer``; None when there is nothing to plan.
    ``keepouts``: the fired plan's keep-out zones (``PlanKeepOut``): paint left in one is left there."""
    if residue.rework.is_empty or residue.rework_area <= 0:
        return None
    from cellctl.planning.keepout import zones_of_plan

    zones = zones_of_plan(keepouts, surface) if keepouts else []
    rework = residue.rework
    if zones:
        rework = rework.difference(shapely.union_all([z.grown for z in zones]))
        if rework.is_empty or rework.area <= 0:
            return None
    region = replace(surface, domain=rework)
    try:
        # the margin band is the rework's edge margin; at the part's own edge the region already runs
        # params.edge_margin past the outline (inspect_pass grows the part by it)
        plan = plan_surface(region, replace(params, passes=1, edge_margin=0.0), reach, keepouts=zones)
    except PlanError:
        return None
    if trim:
        seam = params.overlap if seam_overlap is None else min(seam_overlap, params.overlap)
        plan = trim_overlaps(plan, surface, residue.classification.grid, rework, seam)
    plan = fit_vertices(plan, max_vertices, residue.classification.grid.step)
    prefix = f"L{layer_index}P{pass_}."
    tiles = tuple(replace(t, id=prefix + t.id) for t in plan.tiles)
    rejected = tuple(replace(r, id=prefix + r.id) for r in plan.rejected)
    meta = {**plan.meta, "layer": layer, "layer_index": layer_index, "pass": pass_, "recipe": recipe,
            "residue_area_m2": round(residue.residue_area, 8), "rework_region_m2": round(residue.rework_area, 8)}
    outline, holes = part_rings(surface)  # the part, not the region: what the next inspection judges
    return replace(plan, tiles=tiles, rejected=rejected, meta=meta, kind="rework", follows=follows,
                   outline=outline, holes=holes)


def part_rings(surface, step: float = 0.003) -> tuple[tuple, tuple]:
    """The outline and holes of ``surface.domain`` as rings in the base frame (as plan.json holds them)."""
    outer, holes = [], []
    geom = surface.domain
    for poly in getattr(geom, "geoms", [geom]):
        if not isinstance(poly, Polygon) or poly.is_empty:
            continue
        seg = shapely.segmentize(poly, step)
        for ring, into in [(seg.exterior, outer)] + [(r, holes) for r in seg.interiors]:
            c = np.asarray(ring.coords)
            p = surface.point(c[:, 0], c[:, 1])
            into.append(tuple(tuple(float(v) for v in q) for q in p))
    return tuple(outer), tuple(holes)


def inspect_pass(surface, captures: Sequence[Capture], refs: References, layer: int, params: InspectParams,
                 plan_params: PlanParams, *, pass_: int, follows: dict[str, Any], before: Sequence[Capture] = (),
                 domain=None, reach: ReachCheck | None = None, recipe: str | None = None,
                 grid: TexelGrid | None = None, before_obs: "Observation | Calibration | None" = None,
                 max_vertices: int = DEFAULT_MAX_VERTICES, keepouts: Sequence = ()) -> PassResult:
    """Judge the part after pass ``pass_`` (0: before the layer's first pass, which is then planned
    over what is left of it) of layer ``layer`` and plan the next pass, if one is due.

    ``surface`` is the part's surface model (its domain the part's outline unless ``domain`` says
    otherwise); ``captures`` the after-pass scan from the same views as the first; ``before`` the
    first scan (or ``before_obs``, its observation on ``grid``, computed once per job)."""
    t0, c0 = time.perf_counter(), time.process_time()
    dom = surface.domain if domain is None else domain
    part = replace(surface, domain=dom)
    grid = grid if grid is not None else inspection_grid(part, params, plan_params)
    obs = observe(grid, captures, params)
    if before_obs is None and before:
        before_obs = observe(grid, before, params)
    t1 = time.perf_counter()
    c: Classification = classify(grid, obs, refs, layer, params, before_obs)
    within = dom.buffer(plan_params.edge_margin, join_style="mitre") if plan_params.edge_margin > 0 else dom
    res = residue_map(c, within, params.min_area, params.margin, part=dom, substrate_margin=params.substrate_margin)
    t2 = time.perf_counter()
    name = refs.names[layer]
    plan = None
    final = res.residue_area <= 0 or pass_ > params.max_rework_passes
    if not final:
        plan = rework_plan(part, res, plan_params, follows=follows, layer=name, layer_index=layer, pass_=pass_ + 1,
                           recipe=recipe, reach=reach, max_vertices=max_vertices, seam_overlap=params.seam_overlap,
                           keepouts=keepouts)
        final = plan is None
    t3 = time.perf_counter()
    # cpu: the processor time this took, whatever else the machine was doing meanwhile
    timings = {"observe": round(t1 - t0, 4), "classify": round(t2 - t1, 4), "plan": round(t3 - t2, 4),
               "total": round(t3 - t0, 4), "cpu": round(time.process_time() - c0, 4)}
    return PassResult(res, plan, final, name, pass_, timings)
