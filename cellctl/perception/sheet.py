"""A surface model that need not be a height field: a parametric bicubic B-spline sheet.

Leading edges, fairings and wrapped cylinders turn their normals through 140 to 180 degrees: no
one frame sees them as a height field, and a height field over the cloud's principal plane cannot
follow a tight radius on a steep flank (#18). Here the part is a map p(u, v) -> base frame over a
parameter plane whose (u, v) are close to arc length along the surface:

1. **Unroll** the fused cloud (Isomap): a nearest-neighbour graph over points about 5 mm apart,
   edges only between points whose normals agree (the two sides of a thin edge never join),
   geodesic distances from ~60 landmarks by Dijkstra, landmark MDS to the plane. A developable
   part (leading edge, cylinder) unrolls without distortion; a doubly curved one within a few per
   cent. (u, v) are turned so u x v follows the measured normals.
2. **Fit** x, y and z as one penalised bicubic B-spline of (u, v) (the height field's P-spline,
   three right-hand sides), then **project** every point onto the fit (Gauss-Newton foot points)
   and fit again: the parameters settle on the surface's own, residuals are along the normal.
3. **Refine** knot intervals where the normal residual has structure, as the height field does.

Rays and closest points go through a 2 mm tessellation of the map (Open3D's BVH: first hits, self
occlusion) and are then solved on the spline itself by Newton, so a tessellation never limits
accuracy. The interface is the height field's: ``point``, ``normal``, ``tangents``,
``area_element``, ``intersect``, ``project``, ``domain`` in (u, v), ``T_base_local``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol

import numpy as np
import structlog
from scipy import sparse
from scipy.interpolate import NdBSpline
from scipy.spatial import cKDTree

from cellctl.core import geometry
from cellctl.core.errors import PlanError
from cellctl.perception.surface import FitDiagnostics, _clamped, _difference, _refine, misfit, residual_map

_log = structlog.get_logger(__name__)


class ParamMap(Protocol):
    bounds: tuple[float, float, float, float]  # u0, u1, v0, v1: where the map is backed by data

    def point(self, u: np.ndarray, v: np.ndarray) -> np.ndarray: ...

    def derivatives(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True, eq=False)
class SplineMap:
    """p(u, v) = sum c_ij B_i(u) B_j(v), a bicubic B-spline with (x, y, z) coefficients in the base
    frame; beyond its knot grid it goes on along the tangent plane of its edge."""

    tu: np.ndarray
    tv: np.ndarray
    coef: np.ndarray  # (nu, nv, 3)
    bounds: tuple[float, float, float, float]

    def _prep(self, u, v):
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        shape = np.broadcast(u, v).shape
        uu, vv = np.broadcast_to(u, shape).ravel(), np.broadcast_to(v, shape).ravel()
        u0, u1, v0, v1 = self.bounds
        return shape, uu, vv, np.clip(uu, u0, u1), np.clip(vv, v0, v1)

    @cached_property
    def _spline(self) -> NdBSpline:
        return NdBSpline((self.tu, self.tv), self.coef, 3)

    def _at(self, uc: np.ndarray, vc: np.ndarray):
        xi = np.stack([uc, vc], axis=1)
        sp = self._spline
        return sp(xi), sp(xi, nu=(1, 0)), sp(xi, nu=(0, 1))

    def evaluate(self, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(point, dp/du, dp/dv) in one pass."""
        shape, uu, vv, uc, vc = self._prep(u, v)
        p, pu, pv = self._at(uc, vc)
        du, dv = uu - uc, vv - vc
        p = p + pu * du[:, None] + pv * dv[:, None]  # zero inside the grid
        return p.reshape(shape + (3,)), pu.reshape(shape + (3,)), pv.reshape(shape + (3,))

    def point(self, u, v):
        return self.evaluate(u, v)[0]

    def derivatives(self, u, v):
        _, pu, pv = self.evaluate(u, v)
        return pu, pv


def evaluate(pmap, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point, dp/du, dp/dv) of any parametric map, in one pass where it can."""
    if hasattr(pmap, "evaluate"):
        return pmap.evaluate(u, v)
    su, sv = pmap.derivatives(u, v)
    return pmap.point(u, v), su, sv


# --- the surface --------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SheetSurface:
    """A fitted part surface p(u, v) that may wrap round: same interface as the height field's
    ``Surface`` (``field`` aside). (u, v) are metres, near arc length."""

    T_base_local: np.ndarray  # a frame at the middle of the domain: x along u, z the normal there
    map: ParamMap
    fit: FitDiagnostics
    domain: object = None  # shapely Polygon or MultiPolygon in (u, v), metres
    meta: dict = field(default_factory=dict)
    cloud: object = None  # cellctl.perception.measured.MeasuredCloud
    name: str = "sheet"
    mesh_step: float = 0.003  # tessellation for ray and closest-point searches (answers come from Newton)
    margin: float = 0.03  # the tessellation reaches this far beyond the map's data bounds

    is_height_field = False

    @property
    def model(self) -> str:
        return self.name

    @classmethod
    def from_map(cls, pmap: ParamMap, fit: FitDiagnostics, domain=None, name: str = "sheet", cloud=None,
                 meta: dict | None = None) -> "SheetSurface":
        if domain is not None and not domain.is_empty:
            c = domain.representative_point() if not domain.contains(domain.centroid) else domain.centroid
            uc, vc = float(c.x), float(c.y)
        else:
            u0, u1, v0, v1 = pmap.bounds
            uc, vc = (u0 + u1) / 2, (v0 + v1) / 2
        p = pmap.point(np.array([uc]), np.array([vc]))[0]
        su, sv = (a[0] for a in pmap.derivatives(np.array([uc]), np.array([vc])))
        T = geometry.frame_from_z_x(p, np.cross(su, sv), su)
        return cls(T_base_local=T, map=pmap, fit=fit, domain=domain, name=name, cloud=cloud, meta=meta or {})

    # -- geometry
    def point(self, u, v) -> np.ndarray:
        return self.map.point(u, v)

    def tangents(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        return self.map.derivatives(u, v)

    def normal(self, u, v) -> np.ndarray:
        su, sv = self.map.derivatives(u, v)
        n = np.cross(su, sv)
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-15)

    def area_element(self, u, v) -> np.ndarray:
        su, sv = self.map.derivatives(u, v)
        return np.linalg.norm(np.cross(su, sv), axis=-1)

    def to_local(self, p_base: np.ndarray) -> np.ndarray:
        return geometry.transform_points(geometry.invert(self.T_base_local), p_base)

    # -- tessellation
    @cached_property
    def _mesh(self):
        import open3d as o3d

        u0, u1, v0, v1 = self.map.bounds
        m = self.margin
        u0, u1, v0, v1 = u0 - m, u1 + m, v0 - m, v1 + m
        gu, gv = np.meshgrid(np.linspace(u0, u1, 9), np.linspace(v0, v1, 9), indexing="ij")
        su, sv = self.map.derivatives(gu, gv)
        # the metric where the part is (the corners of the parameter box may stretch far); the
        # tessellation only seeds Newton, so a coarser patch there costs an iteration, not accuracy
        lu, lv = (float(np.percentile(np.linalg.norm(a, axis=-1), 75)) for a in (su, sv))
        nu = int(np.clip(np.ceil((u1 - u0) * lu / self.mesh_step), 2, 400)) + 1
        nv = int(np.clip(np.ceil((v1 - v0) * lv / self.mesh_step), 2, 400)) + 1
        U, V = np.meshgrid(np.linspace(u0, u1, nu), np.linspace(v0, v1, nv), indexing="ij")
        uv = np.stack([U.ravel(), V.ravel()], axis=1)
        verts = self.map.point(U, V).reshape(-1, 3)
        i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1), indexing="ij")
        a = (i * nv + j).ravel()
        tris = np.concatenate([np.stack([a, a + nv, a + nv + 1], 1), np.stack([a, a + nv + 1, a + 1], 1)])
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
        return scene, tris, uv, (u0, u1, v0, v1)

    def _uv_of(self, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
        _, tris, uv, _ = self._mesh
        tri = tris[prim]
        w = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)
        return np.einsum("ij,ijk->ik", w, uv[tri])

    def _clip_uv(self, uv: np.ndarray) -> np.ndarray:
        u0, u1, v0, v1 = self._mesh[3]
        return np.stack([np.clip(uv[:, 0], u0, u1), np.clip(uv[:, 1], v0, v1)], axis=1)

    def _closest_uv(self, p: np.ndarray, iterations: int = 5) -> np.ndarray:
        import open3d as o3d

        scene = self._mesh[0]
        r = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(p, dtype=np.float32)))
        uv = self._uv_of(r["primitive_ids"].numpy().astype(np.int64), r["primitive_uvs"].numpy().astype(float))
        return foot_points(self.map, p, uv, iterations, self._clip_uv)

    def project(self, p_base: np.ndarray) -> np.ndarray:
        """(u, v, d): each point's foot on the surface and its signed distance along the normal
        (positive out of the part)."""
        p = np.atleast_2d(np.asarray(p_base, dtype=float))
        uv = self._closest_uv(p)
        q = self.map.point(uv[:, 0], uv[:, 1])
        n = self.normal(uv[:, 0], uv[:, 1])
        return np.column_stack([uv, np.sum((p - q) * n, axis=1)])

    def intersect(self, origin_base: np.ndarray, direction_base: np.ndarray, iterations: int = 12,
                  from_origin: bool = False) -> np.ndarray:
        """(u, v, t) where rays meet the surface, t in units of the direction's length. From the
        origin's own foot point when ``from_origin`` (the crossing nearest to a point near the
        surface, either way along the ray), else the first hit ahead; nan where a ray misses."""
        import open3d as o3d

        d = np.atleast_2d(np.asarray(direction_base, dtype=float))
        o = np.atleast_2d(np.asarray(origin_base, dtype=float))
        o, d = (np.ascontiguousarray(a) for a in np.broadcast_arrays(o, d))
        out = np.full((len(d), 3), np.nan)
        if from_origin:
            uv = self._closest_uv(o, iterations=3)
            q = self.map.point(uv[:, 0], uv[:, 1])
            t = np.sum((q - o) * d, axis=1) / np.maximum(np.sum(d * d, axis=1), 1e-18)
            rows = np.arange(len(d))
        else:
            scene = self._mesh[0]
            r = scene.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))
            th = r["t_hit"].numpy().astype(float)
            rows = np.flatnonzero(np.isfinite(th))
            if rows.size == 0:
                return out
            uv = self._uv_of(r["primitive_ids"].numpy()[rows].astype(np.int64),
                             r["primitive_uvs"].numpy()[rows].astype(float))
            t = th[rows]
        oo, dd = o[rows], d[rows]
        active = np.arange(len(rows))
        for _ in range(iterations):  # Newton on p(u, v) = o + t d, each ray until it has converged
            a = active
            p, su, sv = evaluate(self.map, uv[a, 0], uv[a, 1])
            J = np.stack([su, sv, -dd[a]], axis=2)
            F = p - oo[a] - t[a, None] * dd[a]
            good = np.abs(np.linalg.det(J)) > 1e-15
            step = np.zeros((len(a), 3))
            step[good] = np.linalg.solve(J[good], F[good][..., None])[..., 0]
            step[:, :2] = np.clip(step[:, :2], -0.02, 0.02)
            uv[a] -= step[:, :2]
            t[a] -= step[:, 2]
            active = a[np.max(np.abs(step), axis=1) >= 1e-10]
            if active.size == 0:
                break
        out[rows] = np.column_stack([uv, t])
        if not from_origin:  # a ray that found no crossing near its tessellation hit has missed
            F = self.map.point(uv[:, 0], uv[:, 1]) - oo - t[:, None] * dd
            out[rows[np.linalg.norm(F, axis=1) > 1e-5]] = np.nan
        return out

    def ray_closest(self, origin_base: np.ndarray, direction_base: np.ndarray, guess: np.ndarray | None = None,
                    step: float = 0.005) -> np.ndarray:
        """(u, v) of the surface point nearest each ray: where a ray grazes past the surface (the
        outline at a silhouette), where it passed the part. From ``guess`` (u, v, t per ray, t in
        units of the direction's length) when given, else from samples along the stretch of the
        ray inside the tessellation's box; then damped Gauss-Newton on (u, v, t)."""
        o = np.atleast_2d(np.asarray(origin_base, dtype=float))
        d = np.atleast_2d(np.asarray(direction_base, dtype=float))
        o, d = (np.ascontiguousarray(a) for a in np.broadcast_arrays(o, d))
        scale = np.linalg.norm(d, axis=1)
        d = d / scale[:, None]
        if guess is not None:
            return self._ray_closest_from(o, d, np.asarray(guess[:, :2], dtype=float), guess[:, 2] * scale, 20)
        lo, hi = self._box
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (lo - o) / d, (hi - o) / d
        t_in = np.nanmax(np.where(np.isfinite(ta), np.minimum(ta, tb), -np.inf), axis=1)
        t_out = np.nanmin(np.where(np.isfinite(ta), np.maximum(ta, tb), np.inf), axis=1)
        t_in, t_out = np.maximum(t_in, 0.0), np.maximum(t_out, t_in + step)
        k = int(np.clip(np.ceil(np.max(t_out - t_in) / step), 2, 400))
        ts = t_in[:, None] + (t_out - t_in)[:, None] * np.linspace(0.0, 1.0, k)[None, :]
        pts = (o[:, None, :] + ts[..., None] * d[:, None, :]).reshape(-1, 3)
        uv_all = self._closest_uv(pts, iterations=1)
        dist = np.linalg.norm(self.map.point(uv_all[:, 0], uv_all[:, 1]) - pts, axis=1).reshape(ts.shape)
        j = np.argmin(dist, axis=1)
        rows = np.arange(len(o))
        return self._ray_closest_from(o, d, uv_all.reshape(ts.shape + (2,))[rows, j], ts[rows, j], 8)

    def _ray_closest_from(self, o, d, uv, t, iterations: int) -> np.ndarray:
        for _ in range(iterations):  # min |p(u, v) - (o + t d)| over (u, v, t), damped
            p, su, sv = evaluate(self.map, uv[:, 0], uv[:, 1])
            J = np.stack([su, sv, -d], axis=2)
            F = p - o - t[:, None] * d
            JtJ = np.einsum("nki,nkj->nij", J, J)
            g = np.einsum("nki,nk->ni", J, F)
            damp = 1e-6 * np.trace(JtJ, axis1=1, axis2=2)[:, None, None] * np.eye(3)
            x = np.linalg.solve(JtJ + damp, g[..., None])[..., 0]
            uv = self._clip_uv(uv - np.clip(x[:, :2], -0.01, 0.01))
            t = t - np.clip(x[:, 2], -0.01, 0.01)
        return uv

    @cached_property
    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        u0, u1, v0, v1 = self._mesh[3]
        U, V = np.meshgrid(np.linspace(u0, u1, 25), np.linspace(v0, v1, 25), indexing="ij")
        p = self.map.point(U, V).reshape(-1, 3)
        return p.min(axis=0) - 0.01, p.max(axis=0) + 0.01


def foot_points(pmap: ParamMap, p: np.ndarray, uv: np.ndarray, iterations: int = 4, clip=None) -> np.ndarray:
    """Gauss-Newton on |p(u, v) - p|: the parameters of each point's foot on the map."""
    uv = uv.copy()
    active = np.arange(len(p))
    for _ in range(iterations):
        a = active
        q, su, sv = evaluate(pmap, uv[a, 0], uv[a, 1])
        e = p[a] - q
        a11, a12, a22 = np.sum(su * su, 1), np.sum(su * sv, 1), np.sum(sv * sv, 1)
        b1, b2 = np.sum(su * e, 1), np.sum(sv * e, 1)
        det = np.maximum(a11 * a22 - a12 * a12, 1e-18)
        du = np.clip((a22 * b1 - a12 * b2) / det, -0.02, 0.02)
        dv = np.clip((a11 * b2 - a12 * b1) / det, -0.02, 0.02)
        uv[a, 0] += du
        uv[a, 1] += dv
        if clip is not None:
            uv[a] = clip(uv[a])
        active = a[np.maximum(np.abs(du), np.abs(dv)) >= 1e-9]
        if active.size == 0:
            break
    return uv


# --- unrolling -------------------------------------------------------------------------------------


def _voxel_index(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    return inv, counts


def unroll(points: np.ndarray, normals: np.ndarray, spacing: float = 0.005, neighbours: int = 10,
           landmarks: int = 64, max_turn: float = 45.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Isomap of the cloud onto the plane: (voxel points, their normals, their (u, v)), the
    voxels ``spacing`` apart; (u, v) in metres along the surface, right-handed about the normals.
    Points not connected to the largest piece of the surface are left out."""
    from scipy.sparse.csgraph import connected_components, dijkstra

    inv, counts = _voxel_index(points, spacing)
    P = np.stack([np.bincount(inv, weights=points[:, k]) for k in range(3)], axis=1) / counts[:, None]
    N = np.stack([np.bincount(inv, weights=normals[:, k]) for k in range(3)], axis=1)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    M = len(P)
    k = min(neighbours, M - 1)
    dist, idx = cKDTree(P).query(P, k + 1)
    dist, idx = dist[:, 1:], idx[:, 1:]
    rows = np.repeat(np.arange(M), k)
    cols, w = idx.ravel(), dist.ravel()
    agree = np.sum(N[rows] * N[cols], axis=1) > np.cos(np.radians(max_turn))
    near = w < 3.0 * spacing
    keep = agree & near & (w > 0)
    G = sparse.csr_matrix((w[keep], (rows[keep], cols[keep])), shape=(M, M))
    G = G.maximum(G.T)
    ncomp, labels = connected_components(G, directed=False)
    main = labels == np.argmax(np.bincount(labels))
    sel = np.flatnonzero(main)
    G = G[sel][:, sel]
    P, N = P[sel], N[sel]
    M = len(P)
    # landmarks by farthest-point sampling (Euclidean is fine for spreading them out)
    L = min(landmarks, M)
    lm = [int(np.argmin(np.linalg.norm(P - P.mean(axis=0), axis=1)))]
    dmin = np.linalg.norm(P - P[lm[0]], axis=1)
    for _ in range(L - 1):
        nxt = int(np.argmax(dmin))
        lm.append(nxt)
        dmin = np.minimum(dmin, np.linalg.norm(P - P[nxt], axis=1))
    D = dijkstra(G, directed=False, indices=lm)  # (L, M) geodesic distances
    finite = np.isfinite(D).all(axis=0)
    D = np.where(np.isfinite(D), D, 0.0)
    # landmark MDS (de Silva and Tenenbaum)
    D2 = D[:, lm] ** 2
    H = np.eye(L) - 1.0 / L
    B = -0.5 * H @ D2 @ H
    evals, evecs = np.linalg.eigh(B)
    top = np.argsort(evals)[::-1][:2]
    lam, V = np.maximum(evals[top], 1e-18), evecs[:, top]
    pinv = V / np.sqrt(lam)  # (L, 2)
    uv = -0.5 * ((D**2 - D2.mean(axis=1, keepdims=True)).T @ pinv)
    uv = uv - uv.mean(axis=0)
    P, N, uv = P[finite], N[finite], uv[finite]
    # right-handed: p_u x p_v along the measured normals (local least squares on the neighbours)
    _, nb = cKDTree(uv).query(uv, min(8, len(uv)))
    dP = P[nb] - P[:, None, :]
    dU = uv[nb] - uv[:, None, :]
    sample = np.linspace(0, len(uv) - 1, min(200, len(uv))).astype(int)
    A, Bm = dU[sample], dP[sample]  # least squares dP = dU J per sample, J's rows p_u, p_v
    J = np.linalg.solve(np.einsum("nki,nkj->nij", A, A) + 1e-12 * np.eye(2), np.einsum("nki,nkj->nij", A, Bm))
    if np.sum(np.sign(np.einsum("ni,ni->n", np.cross(J[:, 0], J[:, 1]), N[sample]))) < 0:
        uv[:, 1] = -uv[:, 1]
    return P, N, uv


# --- fitting ---------------------------------------------------------------------------------------


def _solve_sheet(uv: np.ndarray, P: np.ndarray, inner_u, inner_v, smoothing: float, order: int) -> SplineMap:
    from scipy.sparse.linalg import splu

    tu, tv = _clamped(inner_u), _clamped(inner_v)
    nu, nv = len(tu) - 4, len(tv) - 4
    B = NdBSpline.design_matrix(uv, (tu, tv), 3).tocsr()
    B = sparse.csr_array((B.data, B.indices, B.indptr), shape=(len(uv), nu * nv))
    Du, Dv = _difference(nu, order), _difference(nv, order)
    pen = sparse.kron(Du.T @ Du, sparse.identity(nv)) + sparse.kron(sparse.identity(nu), Dv.T @ Dv)
    lam = smoothing * len(uv) / (nu * nv)
    A = (B.T @ B + lam * pen + 1e-10 * sparse.identity(nu * nv)).tocsc()
    C = splu(A).solve(np.asarray(B.T @ P))
    return SplineMap(tu, tv, C.reshape(nu, nv, 3),
                     (float(inner_u[0]), float(inner_u[-1]), float(inner_v[0]), float(inner_v[-1])))


def _knots(lo: float, hi: float, spacing: float) -> np.ndarray:
    return np.linspace(lo, hi, max(1, int(np.ceil((hi - lo) / spacing))) + 1)


def fit_sheet(points: np.ndarray, normals: np.ndarray, knot_spacing: float = 0.018, smoothing: float = 1e-4,
              order: int = 2, refine_rounds: int = 3, correct_rounds: int = 2, spacing: float = 0.005) -> SheetSurface:
    """The sheet model of a fused cloud (base frame) whose normals point out of the part (toward
    the cameras). Raises PlanError when the cloud does not unroll into one piece."""
    if len(points) < 100:
        raise PlanError(f"sheet fit needs at least 100 points, the cloud has {len(points)}")
    # a few points per knot interval's smallest split are all a cubic patch needs: fit on voxel
    # means about an eighth of the knot spacing apart (the noise averages the same)
    inv, counts = _voxel_index(points, knot_spacing / 8)
    points = np.stack([np.bincount(inv, weights=points[:, k]) for k in range(3)], axis=1) / counts[:, None]
    nsum = np.stack([np.bincount(inv, weights=normals[:, k]) for k in range(3)], axis=1)
    normals = nsum / np.maximum(np.linalg.norm(nsum, axis=1, keepdims=True), 1e-12)
    P_vox, _, uv_vox = unroll(points, normals, spacing=spacing)
    if len(P_vox) < 20:
        raise PlanError(f"sheet fit: the cloud does not unroll ({len(P_vox)} connected samples)")
    margin = knot_spacing
    u0, v0 = uv_vox.min(axis=0) - margin
    u1, v1 = uv_vox.max(axis=0) + margin
    inner_u, inner_v = _knots(u0, u1, knot_spacing), _knots(v0, v1, knot_spacing)
    pmap = _solve_sheet(uv_vox, P_vox, inner_u, inner_v, smoothing, order)

    def clip(uv):
        return np.stack([np.clip(uv[:, 0], u0, u1), np.clip(uv[:, 1], v0, v1)], axis=1)

    # every point onto the voxel fit, from the parameters of its voxel's neighbours
    _, nb = cKDTree(P_vox).query(points, 4)
    uv = clip(foot_points(pmap, points, uv_vox[nb].mean(axis=1), 4, clip))
    far = np.linalg.norm(points - pmap.point(uv[:, 0], uv[:, 1]), axis=1) > 4 * spacing
    use = ~far  # not in the unrolled piece (a stray cluster): left out of the fit
    P, uv = points[use], uv[use]
    for _ in range(correct_rounds):
        pmap = _solve_sheet(uv, P, inner_u, inner_v, smoothing, order)
        uv = foot_points(pmap, P, uv, 2, clip)
    for _ in range(refine_rounds):
        n = _normal(pmap, uv)
        r = np.sum((P - pmap.point(uv[:, 0], uv[:, 1])) * n, axis=1)
        new_u = _refine(inner_u, uv[:, 0], inner_v, uv[:, 1], r, knot_spacing / 4)
        new_v = _refine(inner_v, uv[:, 1], inner_u, uv[:, 0], r, knot_spacing / 4)
        if len(new_u) == len(inner_u) and len(new_v) == len(inner_v):
            break
        inner_u, inner_v = new_u, new_v
        pmap = _solve_sheet(uv, P, inner_u, inner_v, smoothing, order)
        uv = foot_points(pmap, P, uv, 2, clip)
    n = _normal(pmap, uv)
    resid = np.sum((P - pmap.point(uv[:, 0], uv[:, 1])) * n, axis=1)
    a = np.abs(resid)
    su, sv = pmap.derivatives(uv[:, 0], uv[:, 1])
    stretch = np.linalg.norm(np.cross(su, sv), axis=1)
    fit = FitDiagnostics(rms=float(np.sqrt(np.mean(resid**2))), max=float(a.max()), p99=float(np.percentile(a, 99)),
                         points=len(resid), misfit=misfit(uv, resid), p999=float(np.percentile(a, 99.9)),
                         local=residual_map(uv, resid, P, stretch))
    _log.debug("sheet fitted", points=len(P), left_out=int(far.sum()), knots_u=len(inner_u), knots_v=len(inner_v),
               rms_mm=round(fit.rms * 1000, 3))
    return SheetSurface.from_map(pmap, fit, meta={"left_out": int(far.sum())})


def _normal(pmap: ParamMap, uv: np.ndarray) -> np.ndarray:
    su, sv = pmap.derivatives(uv[:, 0], uv[:, 1])
    n = np.cross(su, sv)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)
