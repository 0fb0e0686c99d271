"""From judged texels to the region a rework pass must raster: connected residue, small specks
ignored, small clean islands inside residue filled, traced as polygons on the surface model's
(u, v) and grown by ``inspect.margin`` within the part."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy import ndimage
from shapely.geometry import MultiPolygon, Polygon

from cellctl.inspection.classify import REMAINS, SUBSTRATE, Classification
from cellctl.perception.outline import mask_contours

_EIGHT = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True, eq=False)
class ResidueMap:
    """Where paint remains on the part after a pass, and the region its rework covers."""

    classification: Classification
    remains: np.ndarray  # (N,) bool per texel, after the min-area filter
    ignored: np.ndarray  # (N,) bool: residue specks smaller than min_area, left alone
    regions: object  # shapely geometry in (u, v): the residue as polygons
    rework: object  # shapely geometry in (u, v): regions grown by the margin, within the part
    part_area: float  # m^2 of the part judged (seen or not)
    residue_area: float  # m^2 of texels in ``remains``
    rework_area: float  # m^2 of the rework region
    pieces: int  # separate residue regions

    def summary(self) -> dict:
        c = self.classification
        by_layer = {}
        for k, name in enumerate(c.refs.names):
            by_layer[name] = round(float(c.grid.area[c.top == k].sum()), 8)
        return {
            "layer": c.refs.names[c.layer],
            "part_area_m2": round(self.part_area, 8),
            "residue_area_m2": round(self.residue_area, 8),
            "residue_fraction": round(self.residue_area / self.part_area, 6) if self.part_area else 0.0,
            "rework_area_m2": round(self.rework_area, 8),
            "residue_regions": self.pieces,
            "ignored_specks_m2": round(float(c.grid.area[self.ignored].sum()), 8),
            "unknown_colour_m2": round(float(c.grid.area[c.unknown].sum()), 8),
            "not_seen_m2": round(float(c.grid.area[c.top < 0].sum()), 8),
            "top_layer_m2": by_layer,
            "shading_from": c.shading_from,
            "references_srgb": {n: [int(v) for v in rgb] for n, rgb in zip(c.refs.names, c.refs.srgb)},
        }


def residue_map(c: Classification, part_domain, min_area: float, margin: float, part=None,
                substrate_margin: float | None = None) -> ResidueMap:
    """``part_domain``: the outline in the surface's (u, v) the rework stays inside; ``part``: the
    part's own outline, whose area the fractions are of (default ``part_domain``);
    ``substrate_margin``: how far the band may reach onto what was judged bare substrate (default
    ``margin``): rastering bare metal is what the margin costs, and it costs most on the last layer."""
    g = c.grid
    cell = g.step * g.step
    raw = g.raster(c.category == REMAINS, fill=False)
    on_part = g.raster(np.ones(len(g.flat), dtype=bool), fill=False)
    labels, n = ndimage.label(raw, structure=_EIGHT)
    sizes = np.bincount(labels.ravel(), minlength=n + 1) * cell
    keep = raw & (sizes[labels] >= min_area)
    # clean islands inside residue smaller than min_area: rastered with it, one polygon, no slivers
    holes, m = ndimage.label(~keep & on_part, structure=np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool))
    if m:
        hsizes = np.bincount(holes.ravel(), minlength=m + 1) * cell
        touches = np.zeros(m + 1, dtype=bool)
        grown = ndimage.binary_dilation(~on_part, structure=_EIGHT, border_value=1)
        touches[np.unique(holes[grown & (holes > 0)])] = True  # islands at the part's edge are no holes
        fill = (holes > 0) & (hsizes[holes] < min_area) & ~touches[holes]
        keep = keep | fill
    remains = keep.ravel()[g.flat]
    ignored = (c.category == REMAINS) & ~remains
    regions = trace_polygons(keep, g)
    if regions.is_empty:
        rework = Polygon()
    else:
        # traced along texel edges, a region is a staircase of corners no scan head holds: smoothed by
        # half a texel (the trace's own uncertainty) before the margin, with few corners on its arcs
        smooth = shapely.simplify(regions, 0.5 * g.step, preserve_topology=True)
        rework = shapely.intersection(smooth.buffer(margin, join_style="round", quad_segs=2), part_domain)
        if substrate_margin is not None and substrate_margin < margin:
            bare = trace_polygons(g.raster(c.category == SUBSTRATE, fill=False), g)
            if not bare.is_empty:
                near = smooth.buffer(substrate_margin, join_style="round", quad_segs=2)
                rework = shapely.difference(rework, shapely.difference(bare, near))
        # what the cuts leave detached from any residue (slivers of band between bare patches) is no rework
        rework = polygonal(rework)
        kept = [q for q in getattr(rework, "geoms", [rework]) if q.intersects(smooth)]
        rework = shapely.union_all(kept) if kept else Polygon()
        rework = polygonal(rework)
    pieces = len(getattr(regions, "geoms", [regions])) if not regions.is_empty else 0
    on = shapely.contains_xy(part if part is not None else part_domain, g.uv[:, 0], g.uv[:, 1])
    return ResidueMap(c, remains, ignored, regions, rework, float(g.area[on].sum()), float(g.area[remains].sum()),
                      float(rework.area) if not rework.is_empty else 0.0, pieces)


def trace_polygons(mask: np.ndarray, g) -> Polygon | MultiPolygon:
    """The raster's True cells traced as polygons in (u, v) (edges halfway between texel centres);
    ``g`` gives the raster's origin and step (``u0``, ``v0``, ``step``), a TexelGrid or a crop of one."""
    if not mask.any():
        return Polygon()
    polys = []
    for outer, holes in mask_contours(mask):
        def uv(ring: np.ndarray) -> np.ndarray:
            return np.stack([g.u0 + (ring[:, 0] + 0.5) * g.step, g.v0 + (ring[:, 1] + 0.5) * g.step], 1)

        shell = uv(outer)
        if len(shell) < 4:
            continue
        poly = Polygon(shell, [uv(h) for h in holes if len(h) >= 4])
        polys.append(poly if poly.is_valid else shapely.make_valid(poly))
    return polygonal(shapely.union_all(polys)) if polys else Polygon()


def polygonal(geom) -> Polygon | MultiPolygon:
    """The polygons of a shapely result (lines and points that set operations leave dropped)."""
    if isinstance(geom, (Polygon, MultiPolygon)):
        return geom
    parts = [p for p in getattr(geom, "geoms", []) if isinstance(p, Polygon) and not p.is_empty]
    for p in getattr(geom, "geoms", []):
        if isinstance(p, MultiPolygon):
            parts.extend(p.geoms)
    if not parts:
        return Polygon()
    return parts[0] if len(parts) == 1 else MultiPolygon(parts)
