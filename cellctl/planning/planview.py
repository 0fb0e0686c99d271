"""The plan flattened for a screen or a printed record: tiles, outline, holes, rejected tiles and
keep-out zones as 2-D polygons in millimetres, as the laser sees the part (the same view as the plan
picture, cellctl/planning/picture.py), in SVG's orientation: x to the right, y downward.

Pure: plan.json (a dict, schema cellctl.plan/1) in, plain JSON-able data out, so the web HMI sends
it to the browser as is and the quality record draws it without matplotlib.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cellctl.core import geometry

RING_KEYS = ("polygon", "ring", "points", "outline", "vertices")


def _frame(tiles: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, origin) of the view: looking against the mean beam, right along the mean tile x."""
    T = [geometry.pose_to_matrix(t["pose"]) for t in tiles]
    if not T:
        return np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.zeros(3)
    n = -np.mean([m[:3, 2] for m in T], axis=0)
    n /= max(np.linalg.norm(n), 1e-12)
    right = np.mean([m[:3, 0] for m in T], axis=0)
    right -= np.dot(right, n) * n
    if np.linalg.norm(right) < 1e-9:
        right = np.cross([0.0, 0.0, 1.0], n) if abs(n[2]) < 0.9 else np.cross([0.0, 1.0, 0.0], n)
    right /= np.linalg.norm(right)
    up = np.cross(n, right)
    origin = np.mean([t["waypoint"] for t in tiles], axis=0)
    return right, up, origin


def _points(raw: Any, z: float) -> np.ndarray | None:
    """A ring of 3-D points (2-D ones are taken at height ``z``), or None when it is not one."""
    if isinstance(raw, dict):
        raw = next((raw[k] for k in RING_KEYS if k in raw), None)
    if not isinstance(raw, (list, tuple)) or len(raw) < 3:
        return None
    pts = []
    for p in raw:
        if not isinstance(p, (list, tuple)) or len(p) not in (2, 3) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in p):
            return None
        pts.append([float(p[0]), float(p[1]), float(p[2]) if len(p) == 3 else z])
    return np.asarray(pts)


def plan_view(plan: dict[str, Any]) -> dict[str, Any]:
    """Everything a screen draws of a plan, in mm (x right, y down). Each tile keeps its number in
    the journal (``seq``: the plan's ``number`` where tiles carry one, else the tile's index in
    execution order), its index (``index``) and its id; keep-out zones come from a ``keepouts`` list
    when the plan has one (each a ring of points, or an object with the ring under one of
    RING_KEYS and an optional ``id``/``name`` and ``reason``)."""
    tiles = [t for t in plan.get("tiles", []) if isinstance(t, dict) and "pose" in t and "waypoint" in t]
    first = [t for t in tiles if t.get("pass", 1) == min((x.get("pass", 1) for x in tiles), default=1)]
    right, up, origin = _frame(first)
    f = float(plan.get("laser", {}).get("focal_length", 0.0))
    default_size = float(plan.get("laser", {}).get("tile_size", 0.0))

    def proj(p: np.ndarray) -> list[list[float]]:
        d = np.atleast_2d(p) - origin
        return [[round(float(x), 2), round(float(y), 2)] for x, y in zip(d @ right * 1000.0, -(d @ up) * 1000.0)]

    out_tiles = []
    for seq, t in enumerate(plan.get("tiles", [])):
        if not (isinstance(t, dict) and "pose" in t and "waypoint" in t):
            continue
        T = geometry.pose_to_matrix(t["pose"])
        c = T[:3, 3] + f * T[:3, 2]
        h = float(t.get("size", default_size)) / 2.0
        square = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])

        def ring3(ring: np.ndarray) -> np.ndarray:
            return c + np.outer(ring[:, 0], T[:3, 0]) + np.outer(ring[:, 1], T[:3, 1])

        clip = t.get("clip")
        entry = {
            # the tile's number in the journal: the plan's own `number` where it carries one, else
            # its place in the plan's execution order
            "seq": t["number"] if isinstance(t.get("number"), int) else seq, "index": seq, "id": t.get("id"),
            "pass": t.get("pass", 1), "row": t.get("row"), "col": t.get("col"),
            "poly": proj(ring3(square)), "centre": proj(c)[0],
            "clip": proj(ring3(np.asarray(clip, dtype=float))) if clip else None,
            "area_m2": t.get("area"), "focus_error_m": t.get("focus_error"), "focus_offset_m": t.get("focus_offset"),
        }
        for k in ("number", "recipe", "recipe_id", "layer"):  # fields a later plan may carry
            if k in t:
                entry[k] = t[k]
        out_tiles.append(entry)
    z = float(origin[2])
    rings = lambda key: [proj(r) for r in (_points(x, z) for x in plan.get(key, []) or []) if r is not None]
    rejected = [{"id": r.get("id"), "reason": r.get("reason", ""), "at": proj(np.asarray(r["waypoint"], dtype=float))[0]}
                for r in plan.get("rejected", []) or [] if isinstance(r, dict) and _is_point(r.get("waypoint"))]
    keepouts = []
    for i, k in enumerate(plan.get("keepouts", []) or []):
        ring = _points(k, z)
        if ring is None:
            continue
        meta = k if isinstance(k, dict) else {}
        keepouts.append({"id": str(meta.get("id", meta.get("name", f"keep-out {i + 1}"))),
                         "reason": str(meta.get("reason", "")), "poly": proj(ring)})
    view = {"units": "mm", "tiles": out_tiles, "outline": rings("outline"), "holes": rings("holes"),
            "rejected": rejected, "keepouts": keepouts,
            "passes": max((t["pass"] for t in out_tiles), default=0)}
    view["bounds"] = _bounds(view)
    return view


def _is_point(p: Any) -> bool:
    return isinstance(p, (list, tuple)) and len(p) == 3 and all(isinstance(v, (int, float)) for v in p)


def _bounds(view: dict[str, Any]) -> list[float]:
    pts: list[Sequence[float]] = []
    for t in view["tiles"]:
        pts += t["poly"]
    for key in ("outline", "holes"):
        for ring in view[key]:
            pts += ring
    for k in view["keepouts"]:
        pts += k["poly"]
    pts += [r["at"] for r in view["rejected"]]
    if not pts:
        return [-50.0, -50.0, 50.0, 50.0]
    a = np.asarray(pts, dtype=float)
    lo, hi = a.min(axis=0), a.max(axis=0)
    pad = max(5.0, 0.04 * float(max(hi - lo)))
    return [round(float(lo[0] - pad), 2), round(float(lo[1] - pad), 2),
            round(float(hi[0] + pad), 2), round(float(hi[1] + pad), 2)]
