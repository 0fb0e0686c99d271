"""The measured cloud a surface model was fitted to, kept with the model: figures computed against
the data rather than against the model itself (a model that cannot follow the part cannot then
vouch for itself), the seen-area analysis and the fit gate all start from it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class MeasuredCloud:
    """Every view's cleaned points in the base frame (after registration), not merged."""

    points: np.ndarray  # (N, 3)
    normals: np.ndarray  # (N, 3) unit, toward the camera that saw the point (plane of the blocks around it)
    view: np.ndarray  # (N,) index of the capture that saw it
    footprint: np.ndarray  # (N,) metres: the longest side on the surface of the pixel block it stands for
    area: np.ndarray  # (N,) m^2 of surface it stands for, in its own view
    eyes: np.ndarray  # (V, 3) camera positions, base frame
    noise: np.ndarray | None = None  # (V,) metres: each view's point noise (robust standard deviation)

    def __len__(self) -> int:
        return len(self.points)

    def incidence(self) -> np.ndarray:
        """Degrees between each point's normal and the ray back to the camera that saw it."""
        to_eye = self.eyes[self.view] - self.points
        to_eye /= np.maximum(np.linalg.norm(to_eye, axis=1, keepdims=True), 1e-12)
        return np.degrees(np.arccos(np.clip(np.sum(self.normals * to_eye, axis=1), -1.0, 1.0)))

    def subset(self, keep: np.ndarray) -> "MeasuredCloud":
        return MeasuredCloud(self.points[keep], self.normals[keep], self.view[keep], self.footprint[keep],
                             self.area[keep], self.eyes, self.noise)

    def point_noise(self) -> np.ndarray:
        """(N,) each point's noise, from its view's."""
        return np.zeros(len(self.points)) if self.noise is None else np.asarray(self.noise)[self.view]

    @classmethod
    def from_views(cls, points: list[np.ndarray], normals: list[np.ndarray], footprints: list[np.ndarray],
                   areas: list[np.ndarray], eyes: list[np.ndarray],
                   noise: list[float] | None = None) -> "MeasuredCloud":
        view = np.concatenate([np.full(len(p), k, dtype=np.int32) for k, p in enumerate(points)])
        return cls(np.vstack(points), np.vstack(normals), view, np.concatenate(footprints), np.concatenate(areas),
                   np.asarray(eyes, dtype=float).reshape(-1, 3), None if noise is None else np.asarray(noise, float))
