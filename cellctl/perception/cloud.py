"""Point clouds: pinhole deprojection, base frame, outlier removal, multi-view ICP fusion."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import structlog
from scipy import ndimage

from cellctl.core import geometry
from cellctl.core.errors import CaptureError
from cellctl.core.types import Capture

_log = structlog.get_logger(__name__)


def deproject(capture: Capture, mask: np.ndarray, erode: int = 1) -> np.ndarray:
    """Points of the masked pixels in the camera frame (pinhole model). The mask's outermost
    ``erode`` pixels are left out of the cloud: real sensors mix part and background there."""
    if erode > 0:
        mask = ndimage.binary_erosion(mask, iterations=erode, border_value=0) & mask
    mask = mask & (capture.depth > 0)
    v, u = np.nonzero(mask)
    i = capture.intrinsics
    z = capture.depth[v, u].astype(np.float64) * capture.depth_scale
    x = (u - i.ppx) / i.fx * z
    y = (v - i.ppy) / i.fy * z
    return np.stack([x, y, z], axis=1)


def _box3(a: np.ndarray) -> np.ndarray:
    """Sum over each cell's 3x3 neighbourhood (zero beyond the grid)."""
    p = np.pad(a, 1)
    return (p[:-2, :-2] + p[:-2, 1:-1] + p[:-2, 2:] + p[1:-1, :-2] + p[1:-1, 1:-1] + p[1:-1, 2:]
            + p[2:, :-2] + p[2:, 1:-1] + p[2:, 2:])


def _box(a: np.ndarray, r: int) -> np.ndarray:
    """Sum over each cell's (2r+1)^2 neighbourhood (zero beyond the grid), from cumulative sums."""
    p = np.pad(a, ((r + 1, r), (r + 1, r)))
    c = p.cumsum(axis=0).cumsum(axis=1)
    k = 2 * r + 1
    return c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]


@dataclass(frozen=True, eq=False)
class BlockCloud:
    """One view's cleaned cloud in the camera frame, with what figures against the data need."""

    points: np.ndarray  # (N, 3) camera frame
    normals: np.ndarray  # (N, 3) camera frame, toward the camera: the plane of the 9 x 9 blocks around
    footprint: np.ndarray  # (N,) metres: the block's longest side on the surface
    area: np.ndarray  # (N,) m^2 of surface the block stands for
    report: "OutlierReport"
    noise: float = 0.0  # metres: robust standard deviation of a block off the plane of its neighbours


def block_cloud(capture: Capture, mask: np.ndarray, spacing: float, std_ratio: float = 2.0,
                erode: int = 1) -> tuple[np.ndarray, OutlierReport]:
    """The view's cloud in the camera frame (``block_cloud_full`` has the normals and footprints)."""
    bc = block_cloud_full(capture, mask, spacing, std_ratio, erode)
    return bc.points, bc.report


def block_cloud_full(capture: Capture, mask: np.ndarray, spacing: float, std_ratio: float = 2.0,
                     erode: int = 1) -> BlockCloud:
    """The view's cloud in the camera frame: pixels averaged over square blocks about ``spacing``
    metres wide on the part (the voxel mean, done on the image grid the points came from), then
    statistical outlier removal along the surface normal with each block's grid neighbours as
    its neighbourhood: each point's distance from the plane of the eight around it, against the
    mean and spread of that distance over the view. Unlike the usual test on neighbour distances,
    it does not thin out areas that are merely sparse (a flange seen at 50 degrees), while
    speckle a few millimetres off the paint still goes."""
    if erode > 0:
        mask = ndimage.binary_erosion(mask, iterations=erode, border_value=0) & mask
    mask = mask & (capture.depth > 0)
    if not mask.any():
        z3 = np.zeros((0, 3))
        return BlockCloud(z3, z3.copy(), np.zeros(0), np.zeros(0), OutlierReport(0, 0), 0.0)
    i = capture.intrinsics
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    z_all = capture.depth[mask].astype(np.float64) * capture.depth_scale
    b = max(1, int(round(spacing / max(float(np.median(z_all)) / i.fx, 1e-9)))) if spacing > 0 else 1
    # work on the mask's bounding box, aligned to the block grid
    v0, u0 = rows[0] // b * b, cols[0] // b * b
    v1, u1 = (rows[-1] // b + 1) * b, (cols[-1] // b + 1) * b
    sub = np.zeros((v1 - v0, u1 - u0), dtype=bool)
    crop = mask[v0:v1, u0:u1]
    sub[:crop.shape[0], :crop.shape[1]] = crop
    zsub = np.zeros(sub.shape)
    dz = capture.depth[v0:v1, u0:u1].astype(np.float64) * capture.depth_scale
    zsub[:dz.shape[0], :dz.shape[1]] = dz
    H, W = sub.shape
    m = sub.reshape(H // b, b, W // b, b)
    zz = np.where(m, zsub.reshape(H // b, b, W // b, b), 0.0)
    u = (u0 + np.arange(W, dtype=np.float64)).reshape(1, 1, W // b, b)
    v = (v0 + np.arange(H, dtype=np.float64)).reshape(H // b, b, 1, 1)
    n = m.sum(axis=(1, 3)).astype(np.float64)
    M = n > 0
    nn = np.maximum(n, 1)
    Z = zz.sum(axis=(1, 3)) / nn
    X = (zz * (u - i.ppx) / i.fx).sum(axis=(1, 3)) / nn
    Y = (zz * (v - i.ppy) / i.fy).sum(axis=(1, 3)) / nn

    # the plane z = a x + b y + c of each cell's neighbours (itself left out), from window sums
    w = M.astype(np.float64)
    sums = {k: _box3(a * w) - a * w for k, a in
            {"1": np.ones_like(X), "x": X, "y": Y, "z": Z, "xx": X * X, "yy": Y * Y, "xy": X * Y,
             "xz": X * Z, "yz": Y * Z}.items()}
    cnt = np.maximum(sums["1"], 1)
    mx, my, mz = sums["x"] / cnt, sums["y"] / cnt, sums["z"] / cnt
    cxx = sums["xx"] / cnt - mx * mx
    cyy = sums["yy"] / cnt - my * my
    cxy = sums["xy"] / cnt - mx * my
    cxz = sums["xz"] / cnt - mx * mz
    cyz = sums["yz"] / cnt - my * mz
    det = cxx * cyy - cxy * cxy
    ok = M & (sums["1"] >= 4) & (det > 1e-18)
    det = np.where(ok, det, 1.0)
    ga = (cyy * cxz - cxy * cyz) / det
    gb = (cxx * cyz - cxy * cxz) / det
    dev = np.abs(Z - mz - ga * (X - mx) - gb * (Y - my)) / np.sqrt(1 + ga * ga + gb * gb)
    pts = np.stack([X[M], Y[M], Z[M]], axis=1)
    d = dev[M]
    judged = ok[M]
    keep = np.ones(len(pts), dtype=bool)
    noise = 0.0
    if judged.sum() > 10:
        dj = d[judged]
        noise = 1.4826 * float(np.median(dj))
        limit = dj.mean() + std_ratio * dj.std()
        inner = dj[dj <= limit]  # a second look with the outliers out of the statistics
        # within half a millimetre of its neighbours' plane a point is paint, whatever the spread
        limit = max(inner.mean() + 2.0 * std_ratio * inner.std(), 0.0005)
        keep = ~judged | (d <= limit)
    report = OutlierReport(len(pts), int((~keep).sum()))
    _log.debug("outliers removed", before=report.before, removed=report.removed, block=b)
    normals, footprint, area = _block_normals(X, Y, Z, M, b, i)
    return BlockCloud(pts[keep], normals[keep], footprint[keep], area[keep], report, noise)


def _block_normals(X, Y, Z, M, b: int, i, r: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normals (toward the camera) from the plane z = a x + b y + c of the (2r+1)^2 blocks around
    each block (about 18 mm at 2 mm blocks, wide enough that sensor noise does not steer ICP), and
    the surface each block stands for: its side b z / f on the image, stretched by the incidence."""
    w = M.astype(np.float64)
    S = {k: _box(a * w, r) for k, a in {"1": np.ones_like(X), "x": X, "y": Y, "z": Z, "xx": X * X, "yy": Y * Y,
                                         "xy": X * Y, "xz": X * Z, "yz": Y * Z}.items()}
    cnt = np.maximum(S["1"], 1)
    mx, my, mz = S["x"] / cnt, S["y"] / cnt, S["z"] / cnt
    cxx, cyy, cxy = S["xx"] / cnt - mx * mx, S["yy"] / cnt - my * my, S["xy"] / cnt - mx * my
    cxz, cyz = S["xz"] / cnt - mx * mz, S["yz"] / cnt - my * mz
    det = cxx * cyy - cxy * cxy
    ok = (S["1"] >= 5) & (det > 1e-18)
    det = np.where(ok, det, 1.0)
    ga = np.where(ok, (cyy * cxz - cxy * cyz) / det, 0.0)
    gb = np.where(ok, (cxx * cyz - cxy * cxz) / det, 0.0)
    n = np.stack([ga, gb, -np.ones_like(ga)], axis=-1)[M]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = np.stack([X[M], Y[M], Z[M]], axis=1)
    ray = p / np.linalg.norm(p, axis=1, keepdims=True)
    cos = np.clip(-np.sum(n * ray, axis=1), 0.1, 1.0)
    side = b * p[:, 2] / np.sqrt(i.fx * i.fy)
    return n, side / cos, side * side / cos


def to_base(capture: Capture, p_camera: np.ndarray) -> np.ndarray:
    return geometry.transform_points(capture.T_base_camera, p_camera)


def _o3d():
    import open3d as o3d

    return o3d


def _pcd(points: np.ndarray):
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return pcd


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean of the points in each voxel (numpy, so there is no copy through Open3D)."""
    if voxel <= 0 or len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    uniq, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = np.zeros((len(uniq), 3))
    np.add.at(out, inv, points)
    return out / counts[:, None]


@dataclass(frozen=True)
class OutlierReport:
    before: int
    removed: int


def icp_point_to_plane(src: np.ndarray, dst: np.ndarray, dst_normals: np.ndarray, max_distance: float,
                       spacing: float, iterations: int = 40, prior: float = 1e-3, coarse_points: int | None = None,
                       coarse_iterations: int = 12, fine_iterations: int = 3, tree=None) -> np.ndarray:
    """Point-to-plane ICP from the robot-pose alignment (identity), returning the 4x4 correction
    for ``src``. Two guards against the drift plain ICP shows on smooth parts: a source point
    whose nearest target point lies off to the side (past the edge of what the other views saw)
    gives no correspondence; and the correction as a whole is held to the robot's pose by a small
    prior, so a direction the geometry cannot pin down (sliding along a cylinder's axis, across a
    flat panel) stays where the robot put it.

    With ``coarse_points``, ``coarse_iterations`` run on an even subsample of about that many
    points (six unknowns need no more to get close), then ``fine_iterations`` on all of them: the
    whole view's answer (the same to a few micrometres on the bench scenes) in a third of the time."""
    from scipy.spatial import cKDTree

    tree = cKDTree(dst) if tree is None else tree
    c = src.mean(axis=0)
    L = max(float(np.linalg.norm(src - c, axis=1).max()), 1e-3)
    state = (np.eye(4), np.zeros(6), max_distance)
    if coarse_points is not None and len(src) > 2 * coarse_points:
        step = len(src) // coarse_points
        state = _icp_steps(src[::step], tree, dst, dst_normals, spacing, prior, c, L, state, coarse_iterations)
        state = _icp_steps(src, tree, dst, dst_normals, spacing, prior, c, L, state, fine_iterations)
    else:
        state = _icp_steps(src, tree, dst, dst_normals, spacing, prior, c, L, state, iterations)
    return state[0]


def _icp_steps(src, tree, dst, dst_normals, spacing, prior, c, L, state, iterations):
    """Damped Gauss-Newton steps from ``state`` = (T, accumulated correction, reach)."""
    S = np.diag([L] * 3 + [1.0] * 3)  # rotation as arc length at the cloud's size
    Si = np.linalg.inv(S)
    T, total, reach = state
    for _ in range(iterations):
        p = geometry.transform_points(T, src)
        d, j = tree.query(p, distance_upper_bound=reach)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        pk, q, n = p[ok] - c, dst[j[ok]] - c, dst_normals[j[ok]]
        diff = q - pk
        normal_part = np.einsum("ij,ij->i", diff, n)
        side = np.linalg.norm(diff - normal_part[:, None] * n, axis=1)
        use = side <= 2.0 * spacing
        if use.sum() < 6:
            break
        pk, n, r = pk[use], n[use], normal_part[use]
        A = np.empty((len(r), 6))  # d(residual)/d(rotation about c, translation): [pk x n, n]
        A[:, 0] = pk[:, 1] * n[:, 2] - pk[:, 2] * n[:, 1]
        A[:, 1] = pk[:, 2] * n[:, 0] - pk[:, 0] * n[:, 2]
        A[:, 2] = pk[:, 0] * n[:, 1] - pk[:, 1] * n[:, 0]
        A[:, 3:] = n
        Hs = Si @ (A.T @ A) @ Si
        mu = prior * float(np.linalg.eigvalsh(Hs).max())
        g = Si @ (A.T @ r) - mu * (S @ total)
        xi = Si @ np.linalg.solve(Hs + mu * np.eye(6), g)
        total = total + xi
        dT = np.eye(4)
        dT[:3, :3] = geometry.rotvec_to_matrix(xi[:3])
        dT[:3, 3] = xi[3:] + c - dT[:3, :3] @ c
        T = dT @ T
        rms = float(np.sqrt(np.mean(r**2)))
        reach = max(min(reach, 4.0 * rms + 2.0 * spacing), 2.0 * spacing)
        if np.linalg.norm(xi[3:]) < 1e-7 and np.linalg.norm(xi[:3]) < 1e-8:
            break
    return T, total, reach


@dataclass(frozen=True)
class Registration:
    view: int
    fitness: float
    rmse: float
    T_correction: np.ndarray  # applied to the view's base-frame cloud (and camera pose)


def voxel_downsample_with(points: np.ndarray, voxel: float, *attrs: np.ndarray,
                          unit: tuple[int, ...] = ()) -> tuple[np.ndarray, ...]:
    """``voxel_downsample`` that averages per-point attributes (normals, areas) along with the
    points; the attributes numbered in ``unit`` (0 = the first) are unit vectors, renormalised."""
    if voxel <= 0 or len(points) == 0:
        return (points, *attrs)
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    uniq, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = []
    for k, a in enumerate((points, *attrs)):
        a2 = a.reshape(len(a), -1)
        m = np.stack([np.bincount(inv, weights=a2[:, j], minlength=len(uniq)) for j in range(a2.shape[1])], axis=1)
        m = m / counts[:, None]
        if k - 1 in unit:
            m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
        out.append(m.reshape((len(uniq),) + a.shape[1:]))
    return tuple(out)


def _normals_for(points: np.ndarray, voxel: float) -> np.ndarray:
    o3d = _o3d()
    pcd = _pcd(points)
    # normals over a wide patch: the sensor noise must not steer point-to-plane ICP
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(0.01, 5 * voxel), max_nn=60))
    return np.asarray(pcd.normals)


def _evaluate(tree, src: np.ndarray, T: np.ndarray, max_distance: float) -> tuple[float, float]:
    """Open3D's evaluate_registration, on the tree ICP already built: (fitness, inlier RMSE)."""
    d, _ = tree.query(geometry.transform_points(T, src), distance_upper_bound=max_distance)
    ok = d < max_distance
    if not ok.any():
        return 0.0, 0.0
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2)))


def register_views(clouds: list[np.ndarray], max_distance: float, min_fitness: float,
                   sources: list[str] | None = None, voxel: float = 0.002,
                   normals: list[np.ndarray] | None = None, icp_points: int = 3000) -> list[Registration]:
    """Refine each view against the views before it, from their robot-pose alignment, by
    point-to-plane ICP. A view that does not register is an error naming it, never merged.

    ``normals`` (per view, from the image grid) spare the nearest-neighbour normal estimate; ICP
    gets close on ``icp_points`` of the view's points and finishes on all of them."""
    from scipy.spatial import cKDTree

    sources = sources or [f"view {i}" for i in range(len(clouds))]
    results = [Registration(0, 1.0, 0.0, np.eye(4))]
    if normals is not None:
        reference, ref_n = voxel_downsample_with(clouds[0], voxel, normals[0], unit=(0,))
    else:
        reference = voxel_downsample(clouds[0], voxel)
        ref_n = None
    for i in range(1, len(clouds)):
        src_pts = voxel_downsample(clouds[i], voxel)
        dst_n = ref_n if ref_n is not None else _normals_for(reference, voxel)
        tree = cKDTree(reference)
        T = icp_point_to_plane(src_pts, reference, dst_n, max_distance, voxel, coarse_points=icp_points, tree=tree)
        fitness, rmse = _evaluate(tree, src_pts, T, max_distance)
        # fitness is the share of the view that overlaps the others; judge it on the overlap
        if fitness < min_fitness:
            raise CaptureError(
                f"{sources[i]}: view does not register with the views before it "
                f"(ICP fitness {fitness:.2f} < {min_fitness:.2f}, RMSE {rmse * 1000:.2f} mm)"
            )
        results.append(Registration(i, fitness, rmse, T))
        _log.info("view registered", view=sources[i], fitness=round(fitness, 3), rmse_mm=round(rmse * 1000, 3))
        moved = geometry.transform_points(T, clouds[i])
        if normals is not None:
            add, add_n = voxel_downsample_with(moved, voxel, normals[i] @ T[:3, :3].T, unit=(0,))
            reference, ref_n = np.vstack([reference, add]), np.vstack([ref_n, add_n])
        else:
            reference = np.vstack([reference, voxel_downsample(moved, voxel)])
    return results
