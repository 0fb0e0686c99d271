"""Rigid fits the calibration shares: the least-squares transform between point sets, the mean pose."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid T with T @ src ~ dst in the least-squares sense, both (N, 3)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def mean_pose(Ts: Sequence[np.ndarray]) -> np.ndarray:
    """Chordal mean of rigid transforms: mean translation, rotation nearest the mean matrix."""
    R = np.mean([T[:3, :3] for T in Ts], axis=0)
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    out = np.eye(4)
    out[:3, :3] = U @ D @ Vt
    out[:3, 3] = np.mean([T[:3, 3] for T in Ts], axis=0)
    return out


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust plane through (N, 3) points: (centroid, unit normal, inlier mask); two passes of
    least squares with points past 3 sigma left out (paint specks, mixed pixels at the edges)."""
    keep = np.ones(len(points), dtype=bool)
    c, n = points.mean(axis=0), np.array([0.0, 0.0, 1.0])
    for _ in range(3):
        c = points[keep].mean(axis=0)
        _, _, Vt = np.linalg.svd(points[keep] - c, full_matrices=False)
        n = Vt[2]
        d = (points - c) @ n
        sigma = max(float(np.std(d[keep])), 1e-6)
        keep = np.abs(d) <= 3.0 * sigma
    return c, n, keep
