"""Re-registration of a re-clamped part: the job's stored plan against a new scan's surface model,
and the remaining tiles moved with the part.

What a job keeps of its part is its plan: the outline in the base frame (traced at sub-pixel
precision from the scan) and every tile's waypoint and normal on the surface. A new scan gives a new
surface model with its own outline. The part is the same, clamped again some millimetres and degrees
away, so the rigid motion that takes the stored part onto the new one is found from the two things
that pin it down: the outline (where the part is across its surface: the edges, the holes) and the
surface under the stored waypoints (where it is along its normal, and how it is tilted). A smooth
surface alone cannot say how far a part slid along itself; an outline alone cannot say how it
tilted.

Coarse to fine: the outlines' centroids, a search over turns about the part's normal (a re-clamp
turns a part in its own plane), point-to-point fits of the outlines, then Gauss-Newton over
outline-to-outline distances across the edge and waypoint-to-surface distances along the normal.
A fit that leaves outline or surface points unmatched, or a residual too large, is refused by name.

``T_new_old`` (base frame) takes a point where the part was to where it is now; tiles not done are
moved by it, done tiles keep their record.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import shapely

from cellctl.calibration.errors import RegistrationRefused
from cellctl.calibration.rigid import kabsch
from cellctl.core import geometry


@dataclass(frozen=True, eq=False)
class Reregistration:
    T_new_old: np.ndarray  # base frame: old part positions -> new ones
    fitness: float  # share of the stored outline and surface points matched after the fit
    outline_rmse: float  # metres, stored outline points to the new outline, across the edge
    surface_rmse: float  # metres, stored waypoints to the new surface, along the normal
    translation: float  # metres the part's centroid moved
    rotation: float  # degrees the part turned

    def journal(self) -> dict:
        return {"T_new_old": [[round(float(x), 9) for x in r] for r in self.T_new_old],
                "fitness": round(self.fitness, 4), "outline_rmse_m": round(self.outline_rmse, 6),
                "surface_rmse_m": round(self.surface_rmse, 6), "moved_m": round(self.translation, 5),
                "turned_deg": round(self.rotation, 4)}


def _resample(ring: np.ndarray, step: float) -> np.ndarray:
    ring = np.asarray(ring, dtype=float)
    if len(ring) < 2:
        return ring
    closed = np.vstack([ring, ring[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(s[-1] / step), len(ring))
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.stack([np.interp(t, s, closed[:, k]) for k in range(3)], axis=1)


def _outline_points(rings, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points along the rings and each one's tangent (unit), base frame."""
    pts, tans = [], []
    for ring in rings:
        p = _resample(np.asarray(ring, dtype=float), step)
        if len(p) < 3:
            continue
        t = np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        pts.append(p)
        tans.append(t)
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.vstack(pts), np.vstack(tans)


def surface_outline(surface) -> list[np.ndarray]:
    """The surface model's outline rings (exterior and holes) in the base frame."""
    geoms = getattr(surface.domain, "geoms", [surface.domain])
    rings = []
    for g in geoms:
        for ring in [g.exterior, *g.interiors]:
            c = np.asarray(ring.coords)[:-1]
            rings.append(surface.point(c[:, 0], c[:, 1]))
    return rings


def _stored_surface_points(plan) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints (with normals) of tiles whose waypoint lies on the part (not extrapolated)."""
    w = np.array([t.waypoint for t in plan.tiles], dtype=float).reshape(-1, 3)
    n = np.array([t.normal for t in plan.tiles], dtype=float).reshape(-1, 3)
    if len(w) == 0:
        return w, n
    keys = {}
    for p, q in zip(w, n):
        keys.setdefault(tuple(np.round(p, 6)), (p, q))  # one per tile, whatever the passes
    w = np.array([v[0] for v in keys.values()])
    n = np.array([v[1] for v in keys.values()])
    if plan.outline:
        # inside the outline, judged in the plane of the part
        c = w.mean(axis=0)
        z = n.mean(axis=0)
        z /= np.linalg.norm(z)
        F = geometry.frame_from_z_x(c, z, [1.0, 0.0, 0.0])
        Fi = geometry.invert(F)
        rings = [geometry.transform_points(Fi, np.asarray(r, dtype=float))[:, :2] for r in plan.outline]
        holes = [geometry.transform_points(Fi, np.asarray(r, dtype=float))[:, :2] for r in plan.holes]
        shapes = [shapely.Polygon(r) for r in rings if len(r) >= 3]
        area = shapely.union_all(shapes)
        for h in holes:
            if len(h) >= 3:
                area = area.difference(shapely.Polygon(h))
        local = geometry.transform_points(Fi, w)[:, :2]
        inside = shapely.contains_xy(area.buffer(-0.002), local[:, 0], local[:, 1])
        w, n = w[inside], n[inside]
    return w, n


def register_plan(plan, surface, *, max_turn: float = 10.0, max_move: float = 0.03, outline_step: float = 0.001,
                  match: float = 0.002, min_fitness: float = 0.9, max_rmse: float = 0.0008,
                  iterations: int = 30) -> Reregistration:
    """The motion of the job's part from its ``plan`` to the new scan's ``surface`` model.

    ``max_turn`` degrees and ``max_move`` metres: how far the part may have moved for the coarse
    stage to find it; ``match``: a stored point further than this from the new part after the fit
    is unmatched; ``min_fitness``: the share of matched points needed; ``max_rmse``: the residual
    allowed (outline and surface alike)."""
    from scipy.spatial import cKDTree

    if not plan.outline:
        raise RegistrationRefused("re-registration refused: the job's plan holds no outline of the part to register to")
    if surface.domain is None or surface.domain.is_empty:
        raise RegistrationRefused("re-registration refused: the new scan's surface model has no outline")
    q_old, _ = _outline_points([*plan.outline, *plan.holes], outline_step)
    q_new, t_new = _outline_points(surface_outline(surface), outline_step)
    p_old, n_old = _stored_surface_points(plan)
    if len(q_old) < 20 or len(q_new) < 20:
        raise RegistrationRefused(f"re-registration refused: outlines of {len(q_old)} (stored) and {len(q_new)} "
                                  "(new scan) points; needs 20 of each")
    if len(p_old) < 3:
        raise RegistrationRefused(f"re-registration refused: {len(p_old)} stored tile waypoints on the part, needs 3")
    tree = cKDTree(q_new)
    normal = n_old.mean(axis=0)
    normal /= np.linalg.norm(normal)
    c_old = q_old.mean(axis=0)

    def outline_rms(T: np.ndarray, reach: float) -> tuple[float, float]:
        d, _ = tree.query(geometry.transform_points(T, q_old), distance_upper_bound=reach)
        ok = np.isfinite(d)
        return (float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else np.inf), float(ok.mean())

    def p2p(T: np.ndarray, reach: float, steps: int = 15) -> np.ndarray:
        for _ in range(steps):
            p = geometry.transform_points(T, q_old)
            d, j = tree.query(p, distance_upper_bound=reach)
            ok = np.isfinite(d)
            if ok.sum() < 10:
                return T
            T = kabsch(p[ok], q_new[j[ok]]) @ T
        return T

    # coarse: centroids, then the best turn about the normal
    shift = q_new.mean(axis=0) - c_old
    if np.linalg.norm(shift) > max_move * 2:
        raise RegistrationRefused(f"re-registration refused: the new outline's centre is {np.linalg.norm(shift) * 1000:.0f} mm "
                                  f"from the stored one (at most {max_move * 1000:.0f} mm expected): another part?")
    best, best_rms = None, np.inf
    for turn in np.arange(-max_turn, max_turn + 1e-9, 1.0):
        T = np.eye(4)
        T[:3, :3] = geometry.rotvec_to_matrix(normal * np.radians(turn))
        T[:3, 3] = c_old + shift - T[:3, :3] @ c_old
        T = p2p(T, max_move / 3, steps=6)
        rms, frac = outline_rms(T, max_move / 3)
        score = rms / max(frac, 1e-3)
        if score < best_rms:
            best, best_rms = T, score
    T = p2p(best, 4 * match)

    # fine: across the edges and along the normals together
    for _ in range(iterations):
        q = geometry.transform_points(T, q_old)
        d, j = tree.query(q, distance_upper_bound=4 * match)
        ok = np.isfinite(d)
        R = T[:3, :3]
        p = geometry.transform_points(T, p_old)
        n = n_old @ R.T
        uvt = surface.intersect(p + 0.02 * n, -n)
        s_ok = np.isfinite(uvt[:, 2]) & (np.abs(uvt[:, 2] - 0.02) < 4 * match)
        if ok.sum() < 10 or s_ok.sum() < 3:
            break
        # outline: the distance to the new outline across its tangent, in the part's plane
        tk = t_new[j[ok]]
        m = np.cross(tk, normal)
        m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
        e = q_new[j[ok]] - q[ok]
        r_o = np.einsum("ij,ij->i", e, m)
        A_o = np.hstack([np.cross(q[ok] - c_old, m), m])
        # surface: the distance along the normal from each moved waypoint to the new surface
        r_s = 0.02 - uvt[s_ok, 2]
        ns = n[s_ok]
        A_s = np.hstack([np.cross(p[s_ok] - c_old, ns), ns])
        # each set weighed as a whole: the outline has many more points than there are waypoints
        w_o, w_s = 1.0 / np.sqrt(len(r_o)), 1.0 / np.sqrt(len(r_s))
        A = np.vstack([w_o * A_o, w_s * A_s])
        b = np.concatenate([w_o * r_o, w_s * r_s])
        xi = np.linalg.lstsq(A, b, rcond=None)[0]
        dT = np.eye(4)
        dT[:3, :3] = geometry.rotvec_to_matrix(xi[:3])
        dT[:3, 3] = xi[3:] + c_old - dT[:3, :3] @ c_old
        T = dT @ T
        if np.linalg.norm(xi[3:]) < 1e-8 and np.linalg.norm(xi[:3]) < 1e-8:
            break

    # judge: every stored point, matched within ``match`` or not
    q = geometry.transform_points(T, q_old)
    d, j = tree.query(q, distance_upper_bound=match)
    ok = np.isfinite(d)
    m = np.cross(t_new[np.where(ok, j, 0)], normal)
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
    across = np.einsum("ij,ij->i", q_new[np.where(ok, j, 0)] - q, m)[ok]
    p = geometry.transform_points(T, p_old)
    n = n_old @ T[:3, :3].T
    uvt = surface.intersect(p + 0.02 * n, -n)
    gap = np.abs(0.02 - uvt[:, 2])
    s_ok = np.isfinite(gap) & (gap <= match)
    fitness = float((ok.sum() + s_ok.sum()) / (len(ok) + len(s_ok)))
    o_rmse = float(np.sqrt(np.mean(across**2))) if ok.any() else np.inf
    s_rmse = float(np.sqrt(np.mean(gap[s_ok] ** 2))) if s_ok.any() else np.inf
    moved = float(np.linalg.norm(geometry.transform_points(T, c_old[None])[0] - c_old))
    turned = float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))
    if fitness < min_fitness or max(o_rmse, s_rmse) > max_rmse:
        raise RegistrationRefused(
            f"re-registration refused: {fitness * 100:.0f} % of the stored part matches the new scan within "
            f"{match * 1000:.1f} mm (needs {min_fitness * 100:.0f} %), residual {o_rmse * 1000:.2f} mm across the "
            f"outline and {s_rmse * 1000:.2f} mm along the surface (limit {max_rmse * 1000:.2f} mm): is it the same part, "
            f"fully in view, moved less than {max_move * 1000:.0f} mm and {max_turn:g} deg?")
    return Reregistration(T, fitness, o_rmse, s_rmse, moved, turned)


def move_tiles(plan, reg: Reregistration, done: set[tuple[str, int]]):
    """The plan with every tile not in ``done`` ((tile id, pass)) moved with the part; the outline
    too, and the registration in ``meta`` (the journal keeps the plan it started from)."""
    T = reg.T_new_old

    def move_point(p):
        return tuple(float(x) for x in geometry.transform_points(T, np.asarray(p, dtype=float)[None])[0])

    tiles = []
    for t in plan.tiles:
        if (t.id, t.pass_) in done:
            tiles.append(t)
            continue
        pose = geometry.matrix_to_pose(T @ t.T_base_tool())
        normal = tuple(float(x) for x in T[:3, :3] @ np.asarray(t.normal, dtype=float))
        tiles.append(replace(t, pose=pose, waypoint=move_point(t.waypoint), normal=normal))
    outline = tuple(tuple(move_point(p) for p in ring) for ring in plan.outline)
    holes = tuple(tuple(move_point(p) for p in ring) for ring in plan.holes)
    meta = {**plan.meta, "reregistration": reg.journal()}
    return replace(plan, tiles=tuple(tiles), outline=outline, holes=holes, meta=meta)

