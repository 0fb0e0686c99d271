"""Rigid fits the calibration shares: the least-squares transform between point sets, the mean pose."""

from __future__ import annotations

from typing import Sequence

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
