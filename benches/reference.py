"""Straightforward implementations of the reference design, as baselines for the benchmarks.

Perception: per-point k-d tree region growing from the prompt pixel's point (a Python loop over a
queue, one radius query per point), pinhole deprojection, statistical outlier removal, and a cubic
polynomial z = f(x, y) fitted with scikit-learn in the camera frame.
Planning: a square grid of waypoints grown from the prompt point along camera x and y at the tile
pitch, kept where the cloud has points; normals from the cross product of the surface gradients;
operation points a focal length out along the normal; rows ordered bottom-left upward; plain
squares, no clipping, no focus check; the robot base frame comes last.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.spatial import cKDTree

from cellctl.core import geometry
from cellctl.core.types import Capture
from cellctl.planning.plan import Plan, Tile


def reference_segment(capture: Capture, prompt: tuple[int, int] | None = None, radius: float = 0.003) -> np.ndarray:
    """Camera-frame points of the region grown from the prompt, one k-d tree query per point."""
    i = capture.intrinsics
    z = capture.depth.astype(np.float64) * capture.depth_scale
    v, u = np.nonzero(capture.depth > 0)
    zz = z[v, u]
    pts = np.stack([(u - i.ppx) / i.fx * zz, (v - i.ppy) / i.fy * zz, zz], axis=1)
    pu, pv = prompt if prompt is not None else (i.width // 2, i.height // 2)
    seed = int(np.argmin((u - pu) ** 2 + (v - pv) ** 2))
    tree = cKDTree(pts)
    taken = np.zeros(len(pts), dtype=bool)
    taken[seed] = True
    queue = deque([seed])
    while queue:
        k = queue.popleft()
        for j in tree.query_ball_point(pts[k], radius):
            if not taken[j]:
                taken[j] = True
                queue.append(j)
    return pts[taken]


def reference_surface(points: np.ndarray):
    """Cubic polynomial z = f(x, y) (scikit-learn), after statistical outlier removal."""
    import open3d as o3d
    from sklearn.linear_model import LinearRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import PolynomialFeatures

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    pts = points[np.asarray(kept)]
    model = make_pipeline(PolynomialFeatures(3), LinearRegression()).fit(pts[:, :2], pts[:, 2])
    return model, pts


def reference_perceive(capture: Capture, prompt=None):
    pts = reference_segment(capture, prompt)
    model, kept = reference_surface(pts)
    return model, kept


def _z_and_gradient(model, xy: np.ndarray, eps: float = 1e-4):
    z = model.predict(xy)
    zx = (model.predict(xy + [eps, 0]) - model.predict(xy - [eps, 0])) / (2 * eps)
    zy = (model.predict(xy + [0, eps]) - model.predict(xy - [0, eps])) / (2 * eps)
    return z, zx, zy


def reference_plan(capture: Capture, tile_size: float, overlap: float, focal_length: float, depth_of_field: float,
                   prompt=None) -> Plan:
    model, pts = reference_perceive(capture, prompt)
    pitch = tile_size - overlap
    tree = cKDTree(pts[:, :2])
    i = capture.intrinsics
    pu, pv = prompt if prompt is not None else (i.width // 2, i.height // 2)
    z0 = float(np.median(pts[:, 2]))
    start = np.array([(pu - i.ppx) / i.fx * z0, (pv - i.ppy) / i.fy * z0])
    # grow the grid from the prompt point while the cells land on the cloud
    cells = {(0, 0)}
    queue = deque([(0, 0)])
    while queue:
        a, b = queue.popleft()
        for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            c = (a + da, b + db)
            if c in cells:
                continue
            xy = start + pitch * np.array(c, dtype=float)
            if tree.query(xy)[0] <= pitch / 2:
                cells.add(c)
                queue.append(c)
    keys = sorted(cells, key=lambda c: (-c[1], c[0]))  # camera y points down: bottom row first, then left
    xy = np.array([start + pitch * np.array(c, dtype=float) for c in keys])
    z, zx, zy = _z_and_gradient(model, xy)
    tiles = []
    T_bc = capture.T_base_camera
    for _k, ((a, b), p, gx, gy, zz) in enumerate(zip(keys, xy, zx, zy, z)):
        tx = np.array([1.0, 0.0, gx])
        ty = np.array([0.0, 1.0, gy])
        n = np.cross(tx, ty)
        n /= np.linalg.norm(n)
        if n[2] > 0:  # toward the camera
            n = -n
        wp = np.array([p[0], p[1], zz])
        T = geometry.frame_from_z_x(wp + focal_length * n, -n, [1.0, 0.0, 0.0])
        T_base = T_bc @ T
        wp_b = geometry.transform_points(T_bc, wp[None])[0]
        tiles.append(Tile(id=f"g{a:+d}{b:+d}", row=-b, col=a, pass_=1, size=tile_size,
                          waypoint=tuple(wp_b), normal=tuple(T_bc[:3, :3] @ n), pose=geometry.matrix_to_pose(T_base)))
    return Plan(focal_length=focal_length, depth_of_field=depth_of_field, tile_size=tile_size, overlap=overlap,
                surface={"model": "reference-poly3"}, tiles=tuple(tiles))
