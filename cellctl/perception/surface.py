"""Surface models: a height field w = f(u, v) over the part's own principal frame.

Two models share one interface (height, gradient, point, normal at any (u, v), fit diagnostics):
``poly3``, the reference design's cubic polynomial (scikit-learn), and ``spline``, a penalised
bicubic B-spline (P-spline) whose local support follows any number of curves without the
polynomial's over/undershoot, and whose smoothness penalty bridges holes and gaps in the cloud.
Fitting in the principal frame rather than the base frame keeps tilted parts a height field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy import sparse
from scipy.interpolate import NdBSpline
from scipy.sparse.linalg import spsolve

from cellctl.core import geometry
from cellctl.core.errors import PlanError


class HeightField(Protocol):
    name: str

    def height(self, u: np.ndarray, v: np.ndarray) -> np.ndarray: ...

    def gradient(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True, eq=False)
class ResidualMap:
    """The residual's systematic part cell by cell (10 mm cells of the model's (u, v)): where a
    model fails to follow the part (a steep flank, a tight radius), not only how much on average."""

    centre: np.ndarray  # (K, 3) base frame, the cell's mean measured point
    systematic: np.ndarray  # (K,) metres along the normal: |cell mean| less what noise leaves in it
    area: np.ndarray  # (K,) m^2 of surface each cell stands for
    points: np.ndarray  # (K,) measured points in the cell

    def worst(self, limit: float) -> tuple[float, float, np.ndarray | None]:
        """(largest systematic residual, area over ``limit``, where the worst cell is)."""
        if len(self.systematic) == 0:
            return 0.0, 0.0, None
        k = int(np.argmax(self.systematic))
        return float(self.systematic[k]), float(self.area[self.systematic > limit].sum()), self.centre[k]


@dataclass(frozen=True)
class FitDiagnostics:
    rms: float  # metres, residual along the model's w (height fields) or normal (sheets), noise included
    max: float
    p99: float
    points: int
    misfit: float = 0.0  # RMS of the residual's systematic part: the model, not the sensor
    p999: float = 0.0
    local: ResidualMap | None = field(default=None, compare=False)  # the same, cell by cell, along the normal


def residual_map(uv: np.ndarray, resid_n: np.ndarray, p_base: np.ndarray, area_per_uv: np.ndarray | None = None,
                 cell: float = 0.01, min_points: int = 8) -> ResidualMap:
    """Per cell of ``cell`` metres in (u, v): the systematic residual along the normal. Points
    further than five robust standard deviations from zero (speckle the outlier removal left) do
    not count, so one stray point cannot fail a cell; each cell mean is shrunk by what sensor
    noise alone leaves in the worst of that many cells, so a noisy sensor fails no cell."""
    a = np.abs(resid_n)
    sigma = 1.4826 * float(np.median(a)) if len(a) else 0.0
    keep = a <= max(5.0 * sigma, 1e-4)
    uv, r, p = uv[keep], resid_n[keep], p_base[keep]
    if len(r) == 0:
        z = np.zeros(0)
        return ResidualMap(np.zeros((0, 3)), z, z, z.astype(int))
    ij = np.floor((uv - uv.min(axis=0)) / cell).astype(np.int64)
    key = ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1]
    _, inv, n = np.unique(key, return_inverse=True, return_counts=True)
    mean = np.bincount(inv, weights=r) / n
    var = float(np.mean(r**2))
    centre = np.stack([np.bincount(inv, weights=p[:, k]) / n for k in range(3)], axis=1)
    stretch = np.ones(len(n)) if area_per_uv is None else np.bincount(inv, weights=area_per_uv[keep]) / n
    ok = n >= min_points
    # what noise alone can leave in the worst of K cell means: about sqrt(2 ln K) standard errors
    z = np.sqrt(2.0 * np.log(max(int(ok.sum()), 10))) + 1.0
    systematic = np.maximum(0.0, np.abs(mean) - z * np.sqrt(var / n))
    return ResidualMap(centre[ok], systematic[ok], (cell * cell * stretch)[ok], n[ok])


def misfit(uv: np.ndarray, resid: np.ndarray, cell: float = 0.01) -> float:
    """RMS of the residual averaged over small cells, less what noise alone leaves in a cell mean:
    a model that cannot follow the part leaves structure; a good one leaves only noise."""
    ij = np.floor((uv - uv.min(axis=0)) / cell).astype(np.int64)
    key = ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1]
    _, inv, n = np.unique(key, return_inverse=True, return_counts=True)
    mean = np.bincount(inv, weights=resid) / n
    var = float(np.mean(resid**2))
    ok = n >= 5
    if not ok.any():
        return 0.0
    return float(np.sqrt(max(0.0, float(np.mean(mean[ok] ** 2 - var / n[ok])))))


@dataclass(frozen=True, eq=False)
class Surface:
    """A fitted part surface: the local frame in the base frame, the height field over it, the
    part's real outline in local (u, v) with holes, and how well the field fits the cloud."""

    T_base_local: np.ndarray
    field: HeightField
    fit: FitDiagnostics
    domain: object = None  # shapely Polygon or MultiPolygon in (u, v), metres
    meta: dict = field(default_factory=dict)
    cloud: object = None  # cellctl.perception.measured.MeasuredCloud: the points the model was fitted to

    is_height_field = True

    @property
    def model(self) -> str:
        return self.field.name

    def tangents(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """dp/du and dp/dv in the base frame (their lengths are the metric of (u, v))."""
        gu, gv = self.field.gradient(np.asarray(u, dtype=float), np.asarray(v, dtype=float))
        R = self.T_base_local[:3, :3]
        one, zero = np.ones_like(gu), np.zeros_like(gu)
        return np.stack([one, zero, gu], axis=-1) @ R.T, np.stack([zero, one, gv], axis=-1) @ R.T

    def area_element(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Surface area per unit (u, v) area."""
        gu, gv = self.field.gradient(np.asarray(u, dtype=float), np.asarray(v, dtype=float))
        return np.sqrt(1 + gu**2 + gv**2)

    def project(self, p_base: np.ndarray, iterations: int = 4) -> np.ndarray:
        """(u, v, d) of each point's foot on the surface and its signed distance along the normal
        (positive out of the part): the distance a focus or fit test needs, steep or not."""
        loc = self.to_local(np.atleast_2d(p_base))
        u, v = loc[:, 0].copy(), loc[:, 1].copy()
        for _ in range(iterations):  # Gauss-Newton on the distance to (u, v, f(u, v))
            gu, gv = self.field.gradient(u, v)
            r = loc[:, 2] - self.field.height(u, v)
            du, dv = loc[:, 0] - u, loc[:, 1] - v
            a11, a12, a22 = 1 + gu * gu, gu * gv, 1 + gv * gv
            b1, b2 = du + gu * r, dv + gv * r
            det = a11 * a22 - a12 * a12
            u = u + (a22 * b1 - a12 * b2) / det
            v = v + (a11 * b2 - a12 * b1) / det
        n = self.local_normal(u, v)
        q = self.local_points(u, v)
        return np.stack([u, v, np.sum((loc - q) * n, axis=1)], axis=1)

    def local_points(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.stack([u, v, self.field.height(u, v)], axis=-1)

    def point(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Surface points in the base frame."""
        return self.local_points(u, v) @ self.T_base_local[:3, :3].T + self.T_base_local[:3, 3]

    def local_normal(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        gu, gv = self.field.gradient(u, v)
        n = np.stack([-gu, -gv, np.ones_like(gu)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def normal(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit normals in the base frame, pointing out of the part toward the camera."""
        return self.local_normal(u, v) @ self.T_base_local[:3, :3].T

    def to_local(self, p_base: np.ndarray) -> np.ndarray:
        return geometry.transform_points(geometry.invert(self.T_base_local), p_base)

    def intersect(self, origin_base: np.ndarray, direction_base: np.ndarray, iterations: int = 12,
                  from_origin: bool = False) -> np.ndarray:
        """(u, v, t) where rays meet the surface: Newton on the height field, starting where the
        ray crosses w = 0, or at the origin itself when it already lies near the surface."""
        R = self.T_base_local[:3, :3]
        d = np.atleast_2d(direction_base) @ R
        o = (np.atleast_2d(origin_base) - self.T_base_local[:3, 3]) @ R
        o, d = np.broadcast_arrays(o, d)
        if from_origin:
            t = np.zeros(len(d))
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -o[:, 2] / d[:, 2]
            t = np.nan_to_num(t)
        for _ in range(iterations):
            p = o + t[:, None] * d
            gu, gv = self.field.gradient(p[:, 0], p[:, 1])
            g = p[:, 2] - self.field.height(p[:, 0], p[:, 1])
            dg = d[:, 2] - gu * d[:, 0] - gv * d[:, 1]
            step = g / np.where(np.abs(dg) < 1e-9, 1e-9, dg)
            t = t - np.clip(step, -0.05, 0.05)
            if np.max(np.abs(step)) < 1e-9:
                break
        p = o + t[:, None] * d
        return np.stack([p[:, 0], p[:, 1], t], axis=1)


# --- local frame --------------------------------------------------------------------------------


def principal_frame(points: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Frame at the centroid with z the least-variance axis (turned toward ``toward``, the camera)
    and x the most-variance axis."""
    c = points.mean(axis=0)
    sample = points if len(points) <= 50000 else points[:: len(points) // 50000 + 1]
    _, _, Vt = np.linalg.svd(sample - c, full_matrices=False)
    x, z = Vt[0], Vt[2]
    if np.dot(z, toward - c) < 0:
        z = -z
    return geometry.frame_from_z_x(c, z, x)


# --- the reference model: cubic polynomial -----------------------------------------------------


@dataclass(frozen=True)
class PolyField:
    """w = sum c_ij u^i v^j for i + j <= 3, as scikit-learn's PolynomialFeatures orders them."""

    coef: np.ndarray  # (10,) for 1, u, v, u^2, uv, v^2, u^3, u^2 v, u v^2, v^3
    name: str = "poly3"

    def height(self, u, v):
        c = self.coef
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        return (c[0] + c[1] * u + c[2] * v + c[3] * u * u + c[4] * u * v + c[5] * v * v
                + c[6] * u**3 + c[7] * u * u * v + c[8] * u * v * v + c[9] * v**3)

    def gradient(self, u, v):
        c = self.coef
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        gu = c[1] + 2 * c[3] * u + c[4] * v + 3 * c[6] * u * u + 2 * c[7] * u * v + c[8] * v * v
        gv = c[2] + c[4] * u + 2 * c[5] * v + c[7] * u * u + 2 * c[8] * u * v + 3 * c[9] * v * v
        return gu, gv


def fit_poly3(uvw: np.ndarray) -> PolyField:
    from sklearn.linear_model import LinearRegression
    from sklearn.preprocessing import PolynomialFeatures

    feats = PolynomialFeatures(degree=3, include_bias=True).fit_transform(uvw[:, :2])
    reg = LinearRegression(fit_intercept=False).fit(feats, uvw[:, 2])
    return PolyField(np.asarray(reg.coef_, dtype=float))


# --- penalised bicubic B-spline -----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SplineField:
    spline: NdBSpline
    bounds: tuple[float, float, float, float]  # u0, u1, v0, v1 of the knot grid
    name: str = "spline"

    def _clip(self, u, v):
        u0, u1, v0, v1 = self.bounds
        return np.clip(u, u0, u1), np.clip(v, v0, v1)

    def height(self, u, v):
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        shape = np.broadcast(u, v).shape
        uu, vv = np.broadcast_to(u, shape).ravel(), np.broadcast_to(v, shape).ravel()
        uc, vc = self._clip(uu, vv)
        xi = np.stack([uc, vc], axis=1)
        h = self.spline(xi)
        out = (uc != uu) | (vc != vv)
        if out.any():  # beyond the knot grid continue along the tangent plane of its edge
            xo = xi[out]
            h[out] += self.spline(xo, nu=(1, 0)) * (uu[out] - uc[out]) + self.spline(xo, nu=(0, 1)) * (vv[out] - vc[out])
        return h.reshape(shape)

    def gradient(self, u, v):
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        shape = np.broadcast(u, v).shape
        uc, vc = self._clip(np.broadcast_to(u, shape).ravel(), np.broadcast_to(v, shape).ravel())
        xi = np.stack([uc, vc], axis=1)
        return self.spline(xi, nu=(1, 0)).reshape(shape), self.spline(xi, nu=(0, 1)).reshape(shape)


def _difference(n: int, order: int) -> sparse.csr_matrix:
    coeffs = {2: [1.0, -2.0, 1.0], 3: [-1.0, 3.0, -3.0, 1.0]}[order]
    return sparse.diags(coeffs, list(range(order + 1)), shape=(max(n - order, 1), n), format="csr")


def _clamped(inner: np.ndarray, k: int = 3) -> np.ndarray:
    return np.concatenate([np.full(k, inner[0]), inner, np.full(k, inner[-1])])


def _solve_pspline(u, v, w, inner_u, inner_v, smoothing: float, order: int) -> SplineField:
    tu, tv = _clamped(inner_u), _clamped(inner_v)
    nu, nv = len(tu) - 4, len(tv) - 4
    B = NdBSpline.design_matrix(np.stack([u, v], axis=1), (tu, tv), 3).tocsr()
    # scipy sizes the matrix by the last column it fills; the basis has nu * nv columns
    B = sparse.csr_array((B.data, B.indices, B.indptr), shape=(len(u), nu * nv))
    Du, Dv = _difference(nu, order), _difference(nv, order)
    P = sparse.kron(Du.T @ Du, sparse.identity(nv)) + sparse.kron(sparse.identity(nu), Dv.T @ Dv)
    lam = smoothing * len(u) / (nu * nv)
    A = (B.T @ B + lam * P + 1e-10 * sparse.identity(nu * nv)).tocsc()
    c = spsolve(A, B.T @ w)
    return SplineField(NdBSpline((tu, tv), c.reshape(nu, nv), 3),
                       (float(inner_u[0]), float(inner_u[-1]), float(inner_v[0]), float(inner_v[-1])))


def _refine(inner: np.ndarray, x: np.ndarray, other_inner: np.ndarray, y: np.ndarray, r: np.ndarray,
            min_spacing: float, sub: int = 4) -> np.ndarray:
    """Split the knot intervals (along x) where the residual has structure: the signed mean
    residual in small cells standing far above its standard error means the spline is too stiff
    there (a tight bend); noise alone averages out. Heights can look fine while the normals are
    off by degrees, so the test is on the cell means, not on the residual size."""
    k = np.clip(np.searchsorted(inner, x, side="right") - 1, 0, len(inner) - 2)
    frac = (x - inner[k]) / np.maximum(np.diff(inner)[k], 1e-12)
    cell_x = k * sub + np.clip((frac * sub).astype(int), 0, sub - 1)
    ky = np.clip(np.searchsorted(other_inner, y, side="right") - 1, 0, len(other_inner) - 2)
    cell = cell_x * (len(other_inner) - 1) + ky
    ncell = (len(inner) - 1) * sub * (len(other_inner) - 1)
    n = np.bincount(cell, minlength=ncell)
    mean = np.bincount(cell, weights=r, minlength=ncell) / np.maximum(n, 1)
    var = float(np.mean(r**2))
    z2 = np.where(n >= 20, n * mean**2 / max(var, 1e-18), 0.0)
    used = (n >= 20).astype(float)
    per_interval = (len(other_inner) - 1) * sub
    chi = z2.reshape(len(inner) - 1, per_interval).sum(axis=1)
    dof = used.reshape(len(inner) - 1, per_interval).sum(axis=1)
    split = (dof >= 4) & (chi > 3.0 * np.maximum(dof, 1)) & (np.diff(inner) >= 2 * min_spacing)
    if not split.any():
        return inner
    mids = (inner[:-1] + inner[1:])[split] / 2
    return np.sort(np.concatenate([inner, mids]))


def fit_spline(uvw: np.ndarray, knot_spacing: float, smoothing: float, margin: float | None = None,
               order: int = 2, refine_rounds: int = 3) -> SplineField:
    """Least squares on a bicubic B-spline basis plus a difference penalty on the coefficients
    (the penalty only decides where the data is silent: holes, beyond the edges). Knot intervals
    whose residual is more than noise are split, so tight bends get fine knots and flat areas keep
    coarse ones (fewer knots, less noise in the normals)."""
    margin = knot_spacing if margin is None else margin
    u, v, w = uvw[:, 0], uvw[:, 1], uvw[:, 2]
    u0, u1 = float(u.min() - margin), float(u.max() + margin)
    v0, v1 = float(v.min() - margin), float(v.max() + margin)
    inner_u = np.linspace(u0, u1, max(1, int(np.ceil((u1 - u0) / knot_spacing))) + 1)
    inner_v = np.linspace(v0, v1, max(1, int(np.ceil((v1 - v0) / knot_spacing))) + 1)
    fld = _solve_pspline(u, v, w, inner_u, inner_v, smoothing, order)
    for _ in range(refine_rounds):
        r = w - fld.height(u, v)
        new_u = _refine(inner_u, u, inner_v, v, r, knot_spacing / 4)
        new_v = _refine(inner_v, v, inner_u, u, r, knot_spacing / 4)
        if len(new_u) == len(inner_u) and len(new_v) == len(inner_v):
            break
        inner_u, inner_v = new_u, new_v
        fld = _solve_pspline(u, v, w, inner_u, inner_v, smoothing, order)
    return fld


def fit_surface(points_base: np.ndarray, toward: np.ndarray, model: str = "spline", knot_spacing: float = 0.02,
                smoothing: float = 1e-3, T_base_local: np.ndarray | None = None) -> Surface:
    if len(points_base) < 30:
        raise PlanError(f"surface fit needs at least 30 points, the cloud has {len(points_base)}")
    T = principal_frame(points_base, toward) if T_base_local is None else T_base_local
    uvw = geometry.transform_points(geometry.invert(T), points_base)
    if model == "poly3":
        fld: HeightField = fit_poly3(uvw)
    elif model == "spline":
        fld = fit_spline(uvw, knot_spacing, smoothing)
    else:
        raise PlanError(f"unknown surface model {model!r}; known: spline, poly3")
    resid = uvw[:, 2] - fld.height(uvw[:, 0], uvw[:, 1])
    a = np.abs(resid)
    gu, gv = fld.gradient(uvw[:, 0], uvw[:, 1])
    stretch = np.sqrt(1 + gu**2 + gv**2)
    fit = FitDiagnostics(rms=float(np.sqrt(np.mean(resid**2))), max=float(a.max()),
                         p99=float(np.percentile(a, 99)), points=len(resid),
                         misfit=misfit(uvw[:, :2], resid), p999=float(np.percentile(a, 99.9)),
                         local=residual_map(uvw[:, :2], resid / stretch, points_base, stretch))
    return Surface(T_base_local=T, field=fld, fit=fit)
