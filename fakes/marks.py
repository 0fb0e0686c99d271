"""What the beam leaves on the part in the simulated cell, and how the fake camera sees it.

Every shot of the fake laser is traced from the TRUE laser frame (``T_flange_laser @
sim.truth.laser_error``) and the TRUE focal length (``laser.focal_length +
sim.truth.focal_length_error``): the beam axis meets the part at some distance ``L``; the programmed
pattern (a tile's square or clip polygon, in metres at the focal plane) lands scaled by ``L / f``
around that point, widened on every side by half the spot, whose diameter grows with defocus as a
Gaussian beam's does, ``spot_width * sqrt(1 + ((L - f) / rayleigh_length)^2)``. The camera darkens
each pixel by ``mark_contrast`` times the share of its footprint the marks cover (exact polygon
areas, so a line narrower than a pixel still darkens it by the right amount).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from cellctl.core import geometry
from fakes.scenes import cast_rays


@dataclass(frozen=True, eq=False)
class Ablation:
    """One shot's footprint on the part (part frame x-y) and what made it."""

    footprint: Polygon
    centre_part: np.ndarray  # where the true beam axis met the part, part frame
    distance: float  # true tool origin to the part along the true beam, metres
    defocus: float  # distance - true focal length
    spot: float  # beam diameter on the part, metres


def true_frames(truth, T_flange_laser, focal_length: float) -> tuple[np.ndarray, float]:
    """(true T_flange_laser, true focal length) of the simulated cell, from the nominal ones and
    ``sim.truth``."""
    T = np.asarray(T_flange_laser, dtype=float) @ geometry.pose_to_matrix(truth.laser_error)
    return T, float(focal_length) + truth.focal_length_error


class MarkRecorder:
    """An emission observer of the simulated world: records each shot's footprint on the part.
    ``T_flange_laser`` and ``focal_length`` are the nominal ones (the config's); the world's
    ``sim.truth`` says how far the true ones are off."""

    def __init__(self, world, T_flange_laser, focal_length: float) -> None:
        self.world = world
        self.T_flange_laser, self.focal_length = true_frames(world.sim.truth, T_flange_laser, focal_length)
        self.ablations: list[Ablation] = []
        self._lock = threading.Lock()

    @classmethod
    def of(cls, world, T_flange_laser, focal_length: float) -> "MarkRecorder":
        """The recorder of ``world``, attached to its emissions on first use."""
        rec = getattr(world, "_mark_recorder", None)
        if rec is None:
            rec = cls(world, T_flange_laser, focal_length)
            world._mark_recorder = rec
            world.emission_observers.append(rec)
        return rec

    def __call__(self, shot) -> None:
        pose = shot.pose
        robot = self.world.devices.get("robot")
        if pose is None or robot is None:
            return
        T_base_flange = geometry.pose_to_matrix(pose) @ geometry.invert(np.asarray(robot.T_flange_tool))
        self.record(T_base_flange, shot.pattern)

    def record(self, T_base_flange: np.ndarray, pattern) -> Ablation | None:
        truth = self.world.sim.truth
        scene = self.world.scene
        T_laser = T_base_flange @ self.T_flange_laser
        o, z = T_laser[:3, 3], T_laser[:3, 2]
        t, on_part = cast_rays(scene, o, z[None])
        if not np.isfinite(t[0]) or not on_part[0]:
            return None
        L = float(t[0])
        f = self.focal_length
        defocus = L - f
        spot = truth.spot_width * float(np.sqrt(1.0 + (defocus / truth.rayleigh_length) ** 2))
        if pattern.clip is not None:
            xy = np.asarray(pattern.clip, dtype=float)
        else:
            h = pattern.size / 2
            xy = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        scale = L / f
        p_base = o + L * z + scale * (xy[:, :1] * T_laser[:3, 0] + xy[:, 1:] * T_laser[:3, 1])
        p_part = scene.to_part(p_base)
        # land along the beam onto the part's height field (exact on a flat coupon)
        n_part = geometry.invert(scene.T_base_part)[:3, :3] @ z
        h_part = scene.surface.height(p_part[:, 0], p_part[:, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.where(abs(n_part[2]) > 1e-6, (h_part - p_part[:, 2]) / n_part[2], 0.0)
        p_part = p_part + k[:, None] * n_part
        poly = Polygon(p_part[:, :2])
        if not poly.is_valid:
            poly = poly.buffer(0)
        footprint = poly.buffer(spot / 2, quad_segs=4, join_style="mitre")
        centre = scene.to_part((o + L * z)[None])[0]
        ab = Ablation(footprint, centre, L, defocus, spot)
        with self._lock:
            self.ablations.append(ab)
        return ab

    # --- rendering --------------------------------------------------------------------------------
    def paint(self, contrast: float):
        """A ``paint`` hook for fakes.scenes.render that darkens the marked part of each pixel."""
        with self._lock:
            marks = list(self.ablations)
        if not marks:
            return None
        union = shapely.union_all([m.footprint for m in marks])
        bounds = np.array(union.bounds)
        shapely.prepare(union)

        def paint(p: np.ndarray, on_part: np.ndarray, rgb: np.ndarray, pixel: np.ndarray) -> np.ndarray:
            near = on_part & (p[:, 0] >= bounds[0] - pixel) & (p[:, 0] <= bounds[2] + pixel) & \
                (p[:, 1] >= bounds[1] - pixel) & (p[:, 1] <= bounds[3] + pixel)
            idx = np.nonzero(near)[0]
            if idx.size == 0:
                return rgb
            x, y, s = p[idx, 0], p[idx, 1], np.maximum(pixel[idx], 1e-6)
            cells = shapely.box(x - s / 2, y - s / 2, x + s / 2, y + s / 2)
            touch = shapely.intersects(union, cells)
            cover = np.zeros(idx.size)
            if touch.any():
                cover[touch] = shapely.area(shapely.intersection(cells[touch], union)) / (s[touch] ** 2)
            out = rgb.copy()
            out[idx] *= (1.0 - contrast * np.clip(cover, 0.0, 1.0))[:, None]
            return out

        return paint
