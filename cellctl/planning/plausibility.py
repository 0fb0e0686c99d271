"""Geometry that cannot be right is refused before a tile is planned or fired.

A commissioning engineer's checks, each refusal one line naming the capture or the config key:

- the camera was somewhere the robot can hold it: outside the keep-clear column over the robot
  base (an identity ``T_base_camera``, a pose never set, puts it at the base's origin);
- the scene, and then the part, lie in front of the camera within its rated depth range (a wrong
  ``depth_scale`` puts them kilometres or millimetres away: the refusal names it);
- every beam points from the tool toward the part, within ``plan.max_view_angle`` of the line of
  sight of a camera that saw that spot (a flipped normal or a wrong pose points it elsewhere);
- every operation point stays outside ``limits.keep_clear_radius`` of the robot base's axis.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

from cellctl.core.errors import PlanError


def _name(k: int, capture) -> str:
    src = getattr(capture, "source", "") or ""
    return f"capture {k}" + (f" ({src})" if src else "")


def _pose_hint(T: np.ndarray) -> str:
    if np.allclose(T, np.eye(4), atol=1e-9):
        return "T_base_camera is the identity: the camera's pose was never set"
    return "check T_base_camera (the camera's pose in the robot base frame)"


def check_captures(captures: Sequence, camera, limits) -> None:
    """Before perception: where each camera was and how far its scene is. ``camera`` and
    ``limits`` are the config's [camera] and [limits] sections."""
    for k, cap in enumerate(captures):
        T = np.asarray(cap.T_base_camera, dtype=float)
        c = T[:3, 3]
        r = float(np.hypot(c[0], c[1]))
        if r < limits.keep_clear_radius:
            raise PlanError(f"{_name(k, cap)}: the camera was at {np.round(c, 3).tolist()} m in the base frame, "
                            f"{r * 1000:.0f} mm from the robot base's axis, inside limits.keep_clear_radius "
                            f"({limits.keep_clear_radius:g} m): {_pose_hint(T)}")
        depth = np.asarray(cap.depth)[::4, ::4]
        valid = depth[depth > 0]
        if valid.size == 0:
            continue  # no depth at all: perception says so
        med = float(np.median(valid)) * float(cap.depth_scale)
        if not camera.min_depth <= med <= camera.max_depth:
            raise PlanError(f"{_name(k, cap)}: the scene reads {med:.3g} m from the camera, outside its rated range "
                            f"{camera.min_depth:g}-{camera.max_depth:g} m (camera.min_depth, camera.max_depth): "
                            f"check the capture's depth_scale ({cap.depth_scale:g} m per depth unit)")


def _part_points(surface, n: int = 400) -> np.ndarray:
    """A few hundred points of the surface model over the part: a grid inside and its outline."""
    dom = surface.domain
    minx, miny, maxx, maxy = dom.bounds
    step = max(float(np.sqrt(dom.area / n)), 1e-4)
    gu, gv = np.meshgrid(np.arange(minx, maxx, step) + step / 2, np.arange(miny, maxy, step) + step / 2)
    u, v = gu.ravel(), gv.ravel()
    keep = shapely.contains_xy(dom, u, v)
    edge = shapely.get_coordinates(shapely.segmentize(shapely.boundary(dom), step))
    uv = np.vstack([np.stack([u[keep], v[keep]], axis=1), edge])
    return surface.point(uv[:, 0], uv[:, 1])


def check_part(surface, captures: Sequence, camera) -> None:
    """After perception: the surface model lies in front of every camera that saw it, within the
    camera's rated range (``captures`` as perception used them, after registration)."""
    p = _part_points(surface)
    if len(p) == 0:
        return
    for k, cap in enumerate(captures):
        T = np.asarray(cap.T_base_camera, dtype=float)
        z = (p - T[:3, 3]) @ T[:3, 2]
        if (z <= 0).any():
            raise PlanError(f"{_name(k, cap)}: part of the surface model lies behind the camera: {_pose_hint(T)}")
        lo, hi = float(z.min()), float(z.max())
        if lo < camera.min_depth or hi > camera.max_depth:
            raise PlanError(f"{_name(k, cap)}: the part lies {lo:.3g}-{hi:.3g} m from the camera, outside its rated "
                            f"range {camera.min_depth:g}-{camera.max_depth:g} m (camera.min_depth, camera.max_depth): "
                            f"check the capture's depth_scale ({cap.depth_scale:g} m per depth unit)")


def check_plan(plan, limits, max_view_angle: float, captures: Sequence = ()) -> None:
    """Every tile's beam and operation point (first pass). ``captures``: where the cameras were
    that saw the part; without them (a plan loaded from a file) the view check is skipped."""
    tiles = [t for t in plan.tiles if t.pass_ == 1]
    if not tiles:
        return
    T = np.array([t.T_base_tool() for t in tiles])
    op, z = T[:, :3, 3], T[:, :3, 2]
    wp = np.array([t.waypoint for t in tiles])
    ahead = np.einsum("ij,ij->i", wp - op, z)
    if (ahead <= 0).any():
        i = int(np.argmin(ahead))
        raise PlanError(f"tile {tiles[i].id}: its beam points away from the part (the waypoint lies "
                        f"{-ahead[i] * 1000:.0f} mm behind the tool): the surface normal or the poses are wrong")
    r = np.hypot(op[:, 0], op[:, 1])
    if (r < limits.keep_clear_radius).any():
        i = int(np.argmin(r))
        raise PlanError(f"tile {tiles[i].id}: its operation point {np.round(op[i], 3).tolist()} m is {r[i] * 1000:.0f} mm "
                        f"from the robot base's axis, inside limits.keep_clear_radius ({limits.keep_clear_radius:g} m): "
                        "the part or T_base_camera cannot be where the plan says")
    if captures:
        cams = np.array([np.asarray(c.T_base_camera, dtype=float)[:3, 3] for c in captures])
        los = wp[:, None, :] - cams[None, :, :]
        los /= np.maximum(np.linalg.norm(los, axis=2, keepdims=True), 1e-12)
        ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ikj->ik", z, los), -1.0, 1.0)))
        best = ang.min(axis=1)
        if (best > max_view_angle).any():
            i = int(np.argmax(best))
            k = int(np.argmin(ang[i]))
            raise PlanError(f"tile {tiles[i].id}: its beam is {best[i]:.0f} deg from capture {k}'s line of sight to it, "
                            f"more than plan.max_view_angle ({max_view_angle:g} deg): the surface model or "
                            "T_base_camera is wrong")
