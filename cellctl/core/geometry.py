"""Rigid transforms and UR poses: small pure functions over numpy arrays."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cellctl.core.types import Pose


def rotvec_to_matrix(rotvec: Sequence[float]) -> np.ndarray:
    r = np.asarray(rotvec, dtype=float)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix, stable near 0 and pi."""
    R = np.asarray(R, dtype=float)
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle < 1e-9:
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if np.pi - angle < 1e-6:
        # axis from the symmetric part: R = 2 k k^T - I at pi
        M = (R + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(M)))
        k = M[:, i] / np.sqrt(max(M[i, i], 1e-12))
        return k / np.linalg.norm(k) * angle
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return axis * angle


def pose_to_matrix(pose: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(pose[3:6])
    T[:3, 3] = pose[:3]
    return T


def matrix_to_pose(T: np.ndarray) -> Pose:
    r = matrix_to_rotvec(T[:3, :3])
    p = T[:3, 3]
    return (float(p[0]), float(p[1]), float(p[2]), float(r[0]), float(r[1]), float(r[2]))


def invert(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return np.einsum("ij,kj->ik", p, T[:3, :3]) + T[:3, 3]


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        return False
    R = T[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=tol) and np.linalg.det(R) > 0)


def frame_from_z_x(origin: np.ndarray, z: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """A right-handed frame with z along ``z`` and x as close to ``x_hint`` as z allows."""
    z = np.asarray(z, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_hint, dtype=float) - np.dot(x_hint, z) * z
    n = np.linalg.norm(x)
    if n < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
        n = np.linalg.norm(x)
    x = x / n
    T = np.eye(4)
    T[:3, 0] = x
    T[:3, 1] = np.cross(z, x)
    T[:3, 2] = z
    T[:3, 3] = origin
    return T


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float]) -> np.ndarray:
    """Camera optical frame (x right, y down, z forward) at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z /= np.linalg.norm(z)
    down = -np.asarray(up, dtype=float)
    return frame_from_z_x(eye, z, np.cross(down, z))


def pose_distance(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """(translation in metres, rotation in radians) between two UR poses."""
    Ta, Tb = pose_to_matrix(a), pose_to_matrix(b)
    dp = float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]))
    R = Ta[:3, :3].T @ Tb[:3, :3]
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    return dp, angle
