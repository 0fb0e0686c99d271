"""A plan's figures against the measured points, not against the model it was planned on (#18.4).

The planner's own coverage, focus and off-part figures come from the surface model; a model that
cannot follow the part (a height field over a leading edge) then vouches for itself. Here every
tile's raster is laid over the fused measured cloud instead: each raster cell takes the nearest
measured point under it (unless one lies well before it along the beam: the laser reaches that
first), and measures its distance from the tile's focal plane. A cell with no measured point under it rasters
where nothing was measured (off the part, through a hole). A measured point is covered when some
tile's raster takes it within half the depth of field.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from cellctl.perception.measured import MeasuredCloud
from cellctl.planning.plan import Plan, Tile


@dataclass(frozen=True)
class TileMeasure:
    id: str
    cells: int  # raster cells inside the tile's square and clip
    measured: int  # ... with a measured point under them
    focus_error_p99: float  # metres from the focal plane, 99th percentile of the measured cells
    focus_error_max: float
    out_of_focus: float  # share of the measured cells beyond half the depth of field (more than noise allows)
    focus_excess_p99: float = 0.0  # 99th percentile of the distance less what the points' noise allows

    @property
    def unmeasured(self) -> float:
        return 1.0 - self.measured / self.cells if self.cells else 0.0


@dataclass(frozen=True)
class MeasuredFigures:
    coverage: float  # share of the measured part (by area) that some tile ablates in focus (noise allowed for)
    out_of_focus_fraction: float  # share of the rastered, measured area beyond half the depth of field
    # (by more than 2.5 standard deviations of the points' own noise: a surface at the edge of the
    # depth of field is not out of focus for the noise on its measurement)
    worst_focus_error_m: float  # the largest tile's 99th percentile distance from its focal plane
    worst_focus_error_max_m: float  # the same, the single worst measured cell (noise included)
    off_part_fraction: float  # share of the rastered area over which nothing was measured
    tiles_out_of_focus: tuple[str, ...]  # tiles whose measured points leave the depth of field
    tiles: tuple[TileMeasure, ...]

    def metrics(self) -> dict:
        """The figures for plan.json's ``metrics["measured"]`` (numbers only)."""
        return {
            "coverage": round(self.coverage, 5), "out_of_focus_fraction": round(self.out_of_focus_fraction, 5),
            "worst_focus_error_m": round(self.worst_focus_error_m, 7),
            "worst_focus_error_max_m": round(self.worst_focus_error_max_m, 7),
            "off_part_fraction": round(self.off_part_fraction, 5),
            "tiles_out_of_focus": len(self.tiles_out_of_focus),
        }


def _clip_region(t: Tile):
    if t.clip is None:
        return None
    poly = Polygon(t.clip)
    return poly if poly.is_valid else shapely.make_valid(poly)


def measured_figures(tiles: Sequence[Tile], cloud: MeasuredCloud, focal_length: float, depth_of_field: float,
                     raster: float = 0.002, noise_factor: float = 2.5, occluder_gap: float = 0.003) -> MeasuredFigures:
    """Figures of ``tiles`` (one pass) against ``cloud``: see the module's docstring."""
    tiles = [t for t in tiles if t.pass_ == 1] or list(tiles)
    half_dof = depth_of_field / 2
    pts, foot, area = cloud.points, cloud.footprint, cloud.area
    noise_allow = noise_factor * cloud.point_noise()  # a point is out of focus by more than its noise
    tree = cKDTree(pts)
    covered = np.zeros(len(pts), dtype=bool)
    per_tile: list[TileMeasure] = []
    total_cells = measured_cells = oof_cells = 0
    for t in tiles:
        T = t.T_base_tool()
        X, Y, Z = T[:3, 0], T[:3, 1], T[:3, 2]
        c = T[:3, 3] + focal_length * Z
        half = t.size / 2
        near = np.asarray(tree.query_ball_point(c, np.sqrt(2) * half + 0.05), dtype=np.int64)
        k = np.arange(-half + raster / 2, half, raster)
        gx, gy = (a.ravel() for a in np.meshgrid(k, k))
        region = _clip_region(t)
        if region is not None:
            inside = shapely.contains_xy(region, gx, gy) | shapely.intersects_xy(region.boundary, gx, gy)
            gx, gy = gx[inside], gy[inside]
        if near.size == 0 or gx.size == 0:
            per_tile.append(TileMeasure(t.id, int(gx.size), 0, 0.0, 0.0, 0.0))
            total_cells += gx.size
            continue
        d = pts[near] - c
        x, y, z = d @ X, d @ Y, d @ Z
        reach = 0.75 * foot[near] + raster / 2
        close = (np.abs(x) <= half + reach) & (np.abs(y) <= half + reach)
        near, x, y, z, reach = near[close], x[close], y[close], z[close], reach[close]
        # each raster cell: the nearest measured point whose footprint it falls in, unless another
        # lies well before it along the beam (then that one is what the laser reaches first)
        first = np.full(gx.size, np.inf)
        allow = np.zeros(gx.size)
        i = np.zeros(0, dtype=np.int64)
        if near.size:
            pairs = cKDTree(np.stack([gx, gy], axis=1)).sparse_distance_matrix(
                cKDTree(np.stack([x, y], axis=1)), float(reach.max()), output_type="ndarray")
            keep = pairs["v"] <= reach[pairs["j"]]
            i, j, v = pairs["i"][keep], pairs["j"][keep], pairs["v"][keep]
        if i.size:  # some raster cell has a measured point under it
            order = np.lexsort((v, i))
            i, j = i[order], j[order]
            lead = np.r_[True, i[1:] != i[:-1]]
            first[i[lead]] = z[j[lead]]
            allow[i[lead]] = noise_allow[near[j[lead]]]
            ahead = np.full(gx.size, np.inf)
            np.minimum.at(ahead, i, z[j])
            occluded = ahead < first - occluder_gap
            first[occluded] = ahead[occluded]
        got = np.isfinite(first)
        err = np.abs(first[got])
        n_oof = int((err > half_dof + allow[got] + 1e-6).sum())
        excess = err - allow[got]  # beyond what the points' own noise explains
        per_tile.append(TileMeasure(t.id, int(gx.size), int(got.sum()),
                                    float(np.percentile(err, 99)) if err.size else 0.0,
                                    float(err.max()) if err.size else 0.0, n_oof / err.size if err.size else 0.0,
                                    float(np.percentile(excess, 99)) if err.size else 0.0))
        total_cells += gx.size
        measured_cells += int(got.sum())
        oof_cells += n_oof
        # the measured points this tile takes in focus (in its square and clip, the first surface there)
        sq = (np.abs(x) <= half) & (np.abs(y) <= half) & (np.abs(z) <= half_dof + noise_allow[near] + 1e-6)
        if region is not None and sq.any():
            sel = np.flatnonzero(sq)
            sq[sel] = (shapely.contains_xy(region, x[sel], y[sel])
                       | shapely.intersects_xy(region.boundary, x[sel], y[sel]))
        covered[near[sq]] = True
    worst = max(per_tile, key=lambda m: m.focus_error_p99, default=None)
    return MeasuredFigures(
        coverage=float(area[covered].sum() / area.sum()) if area.sum() > 0 else 0.0,
        out_of_focus_fraction=oof_cells / measured_cells if measured_cells else 0.0,
        worst_focus_error_m=worst.focus_error_p99 if worst else 0.0,
        worst_focus_error_max_m=max((m.focus_error_max for m in per_tile), default=0.0),
        off_part_fraction=1.0 - measured_cells / total_cells if total_cells else 0.0,
        tiles_out_of_focus=tuple(m.id for m in per_tile if m.focus_excess_p99 > half_dof),
        tiles=tuple(per_tile),
    )


def with_measured_figures(plan: Plan, cloud: MeasuredCloud | None) -> Plan:
    """The plan with ``metrics["measured"]`` (the figures) and ``metrics["measured_tiles_out_of_focus"]``
    (their ids) filled in; unchanged when there is no measured cloud (a plan from an exact model)."""
    if cloud is None or len(cloud) == 0:
        return plan
    from dataclasses import replace

    fig = measured_figures(plan.tiles, cloud, plan.focal_length, plan.depth_of_field)
    return replace(plan, metrics={**plan.metrics, "measured": fig.metrics(),
                                  "measured_tiles_out_of_focus": list(fig.tiles_out_of_focus)})
