"""The part's real boundary: the mask edge traced at sub-pixel precision, cast back through the
camera onto the surface model, as a polygon with holes in the surface's local (u, v)."""

from __future__ import annotations

import contourpy
import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from cellctl.core.types import Capture


def mask_contours(mask: np.ndarray) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """(outer ring, hole rings) in pixel coordinates (u, v), traced where the mask crosses 0.5, so
    each edge lies halfway between the last part pixel and the first pixel off it."""
    padded = np.pad(mask.astype(np.float64), 1)
    gen = contourpy.contour_generator(z=padded, fill_type=contourpy.FillType.OuterOffset)
    points, offsets = gen.filled(0.5, 2.0)
    out = []
    for pts, offs in zip(points, offsets):
        rings = [pts[offs[i]:offs[i + 1]] - 1.0 for i in range(len(offs) - 1)]
        if rings:
            out.append((rings[0], rings[1:]))
    return out


def _to_uv(capture: Capture, surface, ring_px: np.ndarray) -> np.ndarray:
    i = capture.intrinsics
    d_cam = np.stack([(ring_px[:, 0] - i.ppx) / i.fx, (ring_px[:, 1] - i.ppy) / i.fy, np.ones(len(ring_px))], axis=1)
    T = capture.T_base_camera
    d_base = d_cam @ T[:3, :3].T
    uvt = surface.intersect(T[:3, 3], d_base)
    miss = ~np.isfinite(uvt[:, 0])
    if miss.any():  # rays past a silhouette (a wrapped part's limb): where they passed the part,
        m, hit = np.flatnonzero(miss), np.flatnonzero(~miss)  # from the nearest hit along the ring
        guess = None
        if hit.size:
            n = len(uvt)
            k = np.searchsorted(hit, m)
            before, after = hit[(k - 1) % hit.size], hit[k % hit.size]
            guess = uvt[np.where((m - before) % n <= (after - m) % n, before, after)]
        uvt[miss, :2] = surface.ray_closest(T[:3, 3], d_base[miss], guess)
    return uvt[:, :2]


def outline_from_mask(capture: Capture, mask: np.ndarray, surface, min_hole_area: float = 4e-6,
                      simplify: float = 0.0002) -> Polygon | MultiPolygon:
    polys = []
    for outer, holes in mask_contours(mask):
        shell = _to_uv(capture, surface, outer)
        rings = [_to_uv(capture, surface, h) for h in holes]
        poly = Polygon(shell, [r for r in rings if len(r) >= 4 and Polygon(r).area >= min_hole_area])
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
        polys.append(poly)
    if not polys:
        return Polygon()
    geom = shapely.union_all(polys)
    if simplify > 0:
        geom = geom.simplify(simplify, preserve_topology=True)
    return largest_parts(geom, min_area=1e-4)


def largest_parts(geom, min_area: float) -> Polygon | MultiPolygon:
    """Keep the polygons worth planning on; a stray pixel island is no part."""
    if isinstance(geom, Polygon):
        return geom
    parts = [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and g.area >= min_area]
    if not parts:
        return Polygon()
    return parts[0] if len(parts) == 1 else MultiPolygon(parts)
