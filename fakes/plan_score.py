"""Score a plan against a synthetic scene's true geometry, independently of the planner's own
surface model: what the laser would really ablate, where, and in or out of focus.

Each tile rasters the points of its square (inside its clip polygon, if any) in the focal plane;
a telecentric head sends each point's beam along the tool z axis. Where that beam meets the true
part (or misses it, through a hole or past an edge) decides on-part, off-part and focus.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from matplotlib.path import Path as MplPath
from scipy.spatial import cKDTree

from cellctl import geometry
from cellctl.planning.plan import Plan
from fakes.scenes import Scene, SheetScene


@dataclass(frozen=True)
class Score:
    coverage: float  # share of the true part area ablated in focus by at least one tile
    coverage_any: float  # ... ablated at all, in focus or not
    ablated_area: float  # m^2, first pass
    off_part_area: float  # ablated beyond an edge or through a hole
    off_part_fraction: float
    out_of_focus_area: float  # on-part area ablated further than DOF/2 from the focal plane
    beam_error_max_deg: float  # beam axis against the true normal at each waypoint
    beam_error_p95_deg: float
    tiles: int
    part_area: float
    beam_vs_ablated_max_deg: float = 0.0  # beam against the mean true normal of what each tile ablates
    ablated_twice_fraction: float = 0.0  # share of the part ablated in focus by two tiles or more
    exposures_mean: float = 0.0  # in-focus exposures per ablated point of the part, on average
    rasters_per_part_area: float = 0.0  # rastered area / part area: 1.0 is every point once

    def row(self) -> dict:
        return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def _hit(scene: Scene, origin_base: np.ndarray, dir_base: np.ndarray, iterations: int = 12,
         back: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rays (starting near the surface) against the true surface: (hit in part frame, t, on the
    part, true normal there in the base frame). A sheet is hit first from ``back`` before the
    origin (where the beam comes from); a height field at its crossing nearest the origin."""
    if isinstance(scene, SheetScene):
        Ti = geometry.invert(scene.T_base_part)
        o = geometry.transform_points(Ti, origin_base - back * dir_base)
        d = dir_base @ Ti[:3, :3].T
        t, st = scene.caster.cast(o, d)
        on = np.isfinite(t)
        hit = o + np.nan_to_num(t)[:, None] * d
        n = np.zeros_like(hit)
        n[on] = scene.surface.normal(st[on, 0], st[on, 1]) @ scene.T_base_part[:3, :3].T
        return hit, t - back, on, n
    hit, t = _hit_height_field(scene, origin_base, dir_base, iterations)
    on = shapely.contains_xy(scene.outline, hit[:, 0], hit[:, 1]) & np.isfinite(t)
    n = scene.surface.normal(hit[:, 0], hit[:, 1]) @ scene.T_base_part[:3, :3].T
    return hit, t, on, n


def _hit_height_field(scene: Scene, origin_base: np.ndarray, dir_base: np.ndarray,
                      iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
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


def score(plan: Plan, scene: Scene, spacing: float = 0.0015, raster: float = 0.0015) -> Score:
    tiles = [t for t in plan.tiles if t.pass_ == 1]
    f, dof = plan.focal_length, plan.depth_of_field
    xy, p_true, w = scene.points_on_part(spacing)
    part_area = float(w.sum())
    cov = np.zeros(len(p_true), dtype=bool)
    cov_any = np.zeros(len(p_true), dtype=bool)
    exposures = np.zeros(len(p_true), dtype=np.int32)
    tile_beam = []
    frames = [t.T_base_tool() for t in tiles]
    if tiles:
        centres = np.array([T[:3, 3] + f * T[:3, 2] for T in frames])
        tree = cKDTree(p_true)
        lists = tree.query_ball_point(centres, max(t.size for t in tiles) * 0.8 + dof, return_sorted=False)
    else:
        lists = []
    ablated = off = oof = 0.0
    for t, T, c, idx in zip(tiles, frames, centres if tiles else [], lists):
        X, Y, Z = T[:3, 0], T[:3, 1], T[:3, 2]
        half = t.size / 2
        if idx:
            idx = np.asarray(idx)
            d = p_true[idx] - c
            x, y, z = d @ X, d @ Y, d @ Z
            inside = (np.abs(x) <= half) & (np.abs(y) <= half) & _inside_clip(t.clip, x, y)
            cov_any[idx[inside]] = True
            cov[idx[inside & (np.abs(z) <= dof / 2 + 1e-6)]] = True
            np.add.at(exposures, idx[inside & (np.abs(z) <= dof / 2 + 1e-6)], 1)
        # what the raster really hits
        k = np.arange(-half + raster / 2, half, raster)
        gx, gy = np.meshgrid(k, k)
        gx, gy = gx.ravel(), gy.ravel()
        sel = _inside_clip(t.clip, gx, gy)
        gx, gy = gx[sel], gy[sel]
        origin = c + np.outer(gx, X) + np.outer(gy, Y)
        hit, tt, on, n_hit = _hit(scene, origin, np.broadcast_to(Z, origin.shape).copy(), back=f)
        on = on & (np.abs(tt) < 0.05)
        if on.any():  # the beam against the mean true normal of what the tile ablates
            m = n_hit[on].mean(axis=0)
            tile_beam.append(np.degrees(np.arccos(np.clip(float(-Z @ m) / np.linalg.norm(m), -1.0, 1.0))))
        cell = raster * raster
        ablated += len(gx) * cell
        off += float((~on).sum()) * cell
        oof += float((on & (np.abs(tt) > dof / 2 + 1e-6)).sum()) * cell
    if tiles:
        wp = np.array([t.waypoint for t in tiles])
        n_true = scene.normal_at_base(wp)
        beam = np.array([T[:3, 2] for T in frames])
        ang = np.degrees(np.arccos(np.clip(np.sum(beam * -n_true, axis=1), -1.0, 1.0)))
    else:
        ang = np.zeros(1)
    return Score(
        coverage=float(w[cov].sum() / part_area), coverage_any=float(w[cov_any].sum() / part_area),
        ablated_area=ablated, off_part_area=off, off_part_fraction=off / ablated if ablated else 0.0,
        out_of_focus_area=oof, beam_error_max_deg=float(ang.max()), beam_error_p95_deg=float(np.percentile(ang, 95)),
        tiles=len(tiles), part_area=part_area,
        beam_vs_ablated_max_deg=float(max(tile_beam, default=0.0)),
        ablated_twice_fraction=float(w[exposures > 1].sum() / part_area),
        exposures_mean=float((w * exposures).sum() / max(w[exposures > 0].sum(), 1e-12)),
        rasters_per_part_area=ablated / part_area if part_area else 0.0,
    )
