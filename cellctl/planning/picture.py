"""Plan pictures an operator reads at a glance: the part as the laser sees it with its outline,
holes, keep-out zones and tiles coloured by execution order, each labelled with the number the
journal, status and `decide` use; and a 3D view of operation points and beam axes.

Drawn with Pillow rather than matplotlib: the picture is on the path from scan to approval, and a
plot library's import and layout took seconds of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from cellctl.planning.plan import Plan, Tile

# viridis, sampled: the order colour map (dark first tile, yellow last) without matplotlib
_VIRIDIS = np.array([
    (68, 1, 84), (72, 36, 117), (65, 68, 135), (53, 95, 141), (42, 120, 142), (33, 145, 140),
    (34, 168, 132), (68, 191, 112), (122, 209, 81), (189, 223, 38), (253, 231, 37)], dtype=float)

MIN_LABEL_PX = 11  # a label any smaller is not read from a cell PC's screen


def order_colour(f: float) -> tuple[int, int, int]:
    """Colour of a tile ``f`` of the way (0..1) through the execution order."""
    x = float(np.clip(f, 0.0, 1.0)) * (len(_VIRIDIS) - 1)
    i = min(int(x), len(_VIRIDIS) - 2)
    c = _VIRIDIS[i] + (x - i) * (_VIRIDIS[i + 1] - _VIRIDIS[i])
    return int(c[0]), int(c[1]), int(c[2])


@lru_cache(maxsize=16)
def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def view_frame(plan: Plan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, toward the laser) of the plan as the laser sees the part."""
    T = [t.T_base_tool() for t in plan.tiles if t.pass_ == 1]
    n = -np.mean([m[:3, 2] for m in T], axis=0)
    n /= np.linalg.norm(n)
    right = np.mean([m[:3, 0] for m in T], axis=0)
    right -= np.dot(right, n) * n
    right /= np.linalg.norm(right)
    up = np.cross(n, right)
    return right, up, n


def _corners(t: Tile, plan: Plan, ring=None) -> np.ndarray:
    T = t.T_base_tool()
    c = T[:3, 3] + plan.focal_length * T[:3, 2]
    if ring is None:
        h = t.size / 2
        ring = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    ring = np.asarray(ring, dtype=float)
    return c + np.outer(ring[:, 0], T[:3, 0]) + np.outer(ring[:, 1], T[:3, 1])


def tile_labels(plan: Plan) -> dict[str, str]:
    """Each tile's label: the numbers it runs as, one per pass ("3", or "3/38" with two passes) —
    the numbers the journal, status, events and `decide` use."""
    numbers: dict[str, list[int]] = {}
    for n, t in plan.numbered():
        numbers.setdefault(t.id, []).append(n)
    return {tid: "/".join(str(n) for n in ns) for tid, ns in numbers.items()}


def label_point(t: Tile) -> tuple[float, float]:
    """Where in tile coordinates a label sits on what the tile ablates: the clip polygon's pole of
    inaccessibility (never on a hole or off the part), else the centre."""
    if t.clip is None:
        return 0.0, 0.0
    import shapely
    from shapely.geometry import Polygon
    from shapely.ops import polylabel

    poly = Polygon(t.clip)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
        if poly.geom_type != "Polygon":
            parts = [g for g in getattr(poly, "geoms", []) if g.geom_type == "Polygon"]
            if not parts:
                return 0.0, 0.0
            poly = max(parts, key=lambda g: g.area)
    p = polylabel(poly, tolerance=t.size / 200)
    return float(p.x), float(p.y)


@dataclass(frozen=True)
class _Canvas:
    """Millimetres in the picture plane to pixels: x right, y up, equal scale."""

    x0: float
    y1: float
    scale: float  # px per mm
    left: int
    top: int

    def px(self, xy: np.ndarray) -> list[tuple[float, float]]:
        xy = np.atleast_2d(xy)
        return [(self.left + (x - self.x0) * self.scale, self.top + (self.y1 - y) * self.scale) for x, y in xy]


def _nice_step(span: float, target: int = 8) -> float:
    raw = span / max(target, 1)
    mag = 10 ** np.floor(np.log10(max(raw, 1e-9)))
    return float(min((1, 2, 2.5, 5, 10), key=lambda k: abs(k * mag - raw)) * mag)


def _hatch(draw, poly_px: Sequence[tuple[float, float]], colour, spacing: float = 8.0) -> None:
    """Diagonal hatching inside a polygon (keep-out zones read as "never here" at a glance)."""
    import shapely
    from shapely.geometry import LineString, Polygon

    poly = shapely.make_valid(Polygon(poly_px))
    x0, y0, x1, y1 = poly.bounds
    h = y1 - y0
    for k in np.arange(x0 - h, x1, spacing):
        cut = poly.intersection(LineString([(k, y1), (k + h, y0)]))
        for seg in getattr(cut, "geoms", [cut]):
            if seg.geom_type == "LineString" and not seg.is_empty:
                draw.line(list(seg.coords), fill=colour, width=2)


def _text(draw, xy, text: str, size: int, fill=(0, 0, 0), anchor: str = "mm", halo: bool = True) -> None:
    kw = {"stroke_width": 2, "stroke_fill": (255, 255, 255)} if halo else {}
    draw.text(xy, text, font=_font(size), fill=fill, anchor=anchor, **kw)


def draw_plan(plan: Plan, path: str | Path, title: str = "") -> Path:
    """plan.png: the part as the laser sees it (up is up), tiles numbered in execution order."""
    from PIL import Image, ImageDraw

    W, H = 1280, 960
    left, right_m, top, bottom = 78, 150, 48, 86
    right, up, _ = view_frame(plan)
    origin = np.mean([t.waypoint for t in plan.tiles], axis=0) if plan.tiles else np.zeros(3)

    def proj(p) -> np.ndarray:
        d = np.atleast_2d(np.asarray(p, dtype=float)) - origin
        return np.stack([d @ right, d @ up], axis=-1) * 1000.0

    tiles = [t for t in plan.tiles if t.pass_ == 1]
    keepouts = [proj(ring) for zone in plan.keepouts for ring in (zone.grown or (zone.ring,)) if len(ring) >= 3]
    squares = [proj(_corners(t, plan)) for t in tiles]
    rings = [proj(r) for r in plan.outline]
    everything = np.vstack(squares + rings + keepouts + [np.zeros((1, 2))])
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    pad = 0.04 * max(hi - lo) + 1.0
    lo, hi = lo - pad, hi + pad
    scale = min((W - left - right_m) / (hi[0] - lo[0]), (H - top - bottom) / (hi[1] - lo[1]))
    width_px, height_px = (hi - lo) * scale
    cv = _Canvas(lo[0], hi[1], scale, left + int((W - left - right_m - width_px) / 2),
                 top + int((H - top - bottom - height_px) / 2))

    img = Image.new("RGB", (W, H), "white")
    draw = ImageDraw.Draw(img, "RGBA")
    # grid and axes, in mm from the part centre
    step = _nice_step(max(hi - lo))
    x_box = (cv.left, cv.left + width_px)
    y_box = (cv.top, cv.top + height_px)
    for k in np.arange(np.ceil(lo[0] / step) * step, hi[0], step):
        (x, _), = cv.px([k, 0])
        draw.line([(x, y_box[0]), (x, y_box[1])], fill=(225, 225, 225))
        _text(draw, (x, y_box[1] + 12), f"{k:g}", 12, (60, 60, 60), halo=False)
    for k in np.arange(np.ceil(lo[1] / step) * step, hi[1], step):
        (_, y), = cv.px([0, k])
        draw.line([(x_box[0], y), (x_box[1], y)], fill=(225, 225, 225))
        _text(draw, (x_box[0] - 6, y), f"{k:g}", 12, (60, 60, 60), anchor="rm", halo=False)
    draw.rectangle([x_box[0], y_box[0], x_box[1], y_box[1]], outline=(90, 90, 90))
    _text(draw, ((x_box[0] + x_box[1]) / 2, y_box[1] + 32), "right of the part centre (mm)", 13, halo=False)
    _text(draw, (x_box[0] - 44, y_box[0] - 14), "up (mm)", 13, anchor="lm", halo=False)

    for ring in rings:
        draw.polygon(cv.px(ring), fill=(217, 217, 217), outline=(0, 0, 0), width=2)
    for ring in plan.holes:
        draw.polygon(cv.px(proj(ring)), fill=(255, 255, 255), outline=(0, 0, 0), width=1)

    n = len(tiles)
    colours = [order_colour(i / max(n - 1, 1)) for i in range(n)]
    for t, sq, c in zip(tiles, squares, colours):
        if t.clip:
            draw.polygon(cv.px(proj(_corners(t, plan, t.clip))), fill=(*c, 130))
        else:
            draw.polygon(cv.px(sq), fill=(*c, 70))
    for sq, c in zip(squares, colours):
        draw.polygon(cv.px(sq), outline=(*c, 230), width=1)
    for ring in keepouts:
        pts = cv.px(ring)
        _hatch(draw, pts, (200, 30, 30, 200))
        draw.polygon(pts, outline=(200, 30, 30), width=2)

    centres = [proj(_corners(t, plan, [label_point(t)]))[0] for t in tiles]
    if len(centres) > 1:
        draw.line(cv.px(np.array(centres)), fill=(60, 60, 60, 150), width=1)
    labels = tile_labels(plan)
    if n:  # first and last as rings around their labels, so the number stays readable
        for k, colour in ((0, (0, 150, 0)), (n - 1, (0, 0, 0))):
            (x, y), = cv.px(centres[k])
            r = max(MIN_LABEL_PX, 0.18 * tiles[k].size * 1000 * scale)
            draw.ellipse([x - r, y - r, x + r, y + r], outline=colour, width=3)
    if n <= 400:
        for t, c in zip(tiles, centres):
            side_px = t.size * 1000 * scale
            size = int(np.clip(0.26 * side_px, MIN_LABEL_PX, 18))
            _text(draw, cv.px(c)[0], labels[t.id], size)
    for r in plan.rejected:
        (x, y), = cv.px(proj(np.asarray(r.waypoint))[0])
        draw.line([(x - 8, y - 8), (x + 8, y + 8)], fill=(220, 0, 0), width=4)
        draw.line([(x - 8, y + 8), (x + 8, y - 8)], fill=(220, 0, 0), width=4)

    # order colour bar
    bx0, bx1, by0, by1 = W - right_m + 40, W - right_m + 62, y_box[0], y_box[1]
    for y in range(int(by0), int(by1)):
        draw.line([(bx0, y), (bx1, y)], fill=order_colour((by1 - y) / max(by1 - by0, 1)))
    draw.rectangle([bx0, by0, bx1, by1], outline=(90, 90, 90))
    for k in sorted({1, n, *range(0, n + 1, max(1, int(_nice_step(n, 6))))} - {0}) if n else ():
        y = by1 - (k - 1) / max(n - 1, 1) * (by1 - by0)
        _text(draw, (bx1 + 6, y), str(k), 12, anchor="lm", halo=False)
    _text(draw, ((bx0 + bx1) / 2, by0 - 14), "order", 12, halo=False)

    # legend, title and summary
    lx, ly = x_box[0] + 8, y_box[0] + 8
    legend: list[tuple[str, tuple[int, int, int]]] = [("first tile", (0, 150, 0)), ("last tile", (0, 0, 0))]
    if plan.rejected:
        legend.append((f"rejected ({len(plan.rejected)})", (220, 0, 0)))
    if keepouts:
        legend.append((f"keep-out ({len(plan.keepouts)}, with margin)", (200, 30, 30)))
    for i, (text, colour) in enumerate(legend):
        y = ly + 10 + 18 * i
        draw.ellipse([lx, y - 6, lx + 12, y + 6], outline=colour, width=3)
        _text(draw, (lx + 18, y), text, 12, anchor="lm")
    m = plan.metrics
    _text(draw, (W / 2, 22), title or "Ablation plan (as the laser sees the part, up is up)", 17, halo=False)
    passes = plan.passes()
    summary = (f"{n} tiles x {passes} pass(es), labels are the tile numbers the journal and `decide` use"
               + (" (one per pass)" if passes > 1 else ""))
    figures = (f"tile {plan.tile_size * 1000:.0f} mm, overlap {plan.overlap * 1000:.0f} mm | coverage "
               f"{m.get('coverage', 0) * 100:.2f} % | off part {m.get('off_part_fraction', 0) * 100:.2f} % | worst focus "
               f"{m.get('worst_focus_error_m', 0) * 1000:.2f} of {plan.depth_of_field * 500:.2f} mm | "
               f"split {m.get('split_tiles', 0)}")
    _text(draw, (W / 2, H - 30), summary, 13, halo=False)
    _text(draw, (W / 2, H - 12), figures, 13, halo=False)
    path = Path(path)
    img.save(path, optimize=False, compress_level=1)
    return path


def draw_plan_3d(plan: Plan, path: str | Path, cloud: np.ndarray | None = None) -> Path:
    """plan_3d.png: operation points, beam axes and the measured cloud, seen from beside the beams
    and a little from the laser's side, so the beams show their length; tiles numbered."""
    from PIL import Image, ImageDraw

    W, H = 1100, 880
    tiles = [t for t in plan.tiles if t.pass_ == 1]
    T = np.array([t.T_base_tool() for t in tiles]).reshape(-1, 4, 4)
    ops = T[:, :3, 3]
    beams = T[:, :3, 2] * plan.focal_length
    n = -beams.mean(axis=0) if len(beams) else np.array([0.0, 0.0, 1.0])
    n /= max(np.linalg.norm(n), 1e-12)
    # a camera looking across the beams: azimuth 60 degrees round from the beam, 25 degrees up
    world_up = np.array([0.0, 0.0, 1.0])
    side = np.cross(world_up, n)
    if np.linalg.norm(side) < 1e-6:
        side = np.array([1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    az, el = np.radians(60.0), np.radians(25.0)
    horiz = np.cos(az) * n + np.sin(az) * side
    horiz -= np.dot(horiz, world_up) * world_up
    horiz /= max(np.linalg.norm(horiz), 1e-12)
    view = np.cos(el) * horiz + np.sin(el) * world_up  # toward the viewer
    x_ax = np.cross(world_up, view)
    x_ax /= max(np.linalg.norm(x_ax), 1e-12)
    y_ax = np.cross(view, x_ax)

    pts = [ops, ops + beams]
    sel = None
    if cloud is not None and len(cloud):
        sel = np.asarray(cloud)[:: max(1, len(cloud) // 6000)]
        pts.append(sel)
    allp = np.vstack(pts)
    mid = allp.mean(axis=0)

    def p2(p: np.ndarray) -> np.ndarray:
        d = np.atleast_2d(p) - mid
        return np.stack([d @ x_ax, d @ y_ax, d @ view], axis=-1)

    flat = p2(allp)
    span = max(np.ptp(flat[:, 0]), np.ptp(flat[:, 1]), 1e-6)
    scale = 0.82 * min(W, H - 80) / span
    cx, cy = W / 2, (H + 40) / 2

    def px(q: np.ndarray) -> list[tuple[float, float]]:
        return [(cx + a * scale, cy - b * scale) for a, b, _ in q]

    canvas = np.full((H, W, 3), 255, dtype=np.uint8)
    if sel is not None:  # the cloud as grey pixels, set all at once
        q = p2(sel)
        cols = np.round(cx + q[:, 0] * scale).astype(int)
        rows = np.round(cy - q[:, 1] * scale).astype(int)
        ok = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
        canvas[rows[ok], cols[ok]] = 85
    img = Image.fromarray(canvas)
    draw = ImageDraw.Draw(img, "RGBA")
    count = max(len(tiles) - 1, 1)
    labels = tile_labels(plan)
    a2, b2 = p2(ops), p2(ops + beams)
    for i in np.argsort(a2[:, 2]):  # far ones first
        c = order_colour(i / count)
        (xa, ya), (xb, yb) = px(a2[i:i + 1])[0], px(b2[i:i + 1])[0]
        draw.line([(xa, ya), (xb, yb)], fill=(*c, 220), width=1)
        draw.ellipse([xa - 3, ya - 3, xa + 3, ya + 3], fill=c)
        if len(tiles) <= 200:
            _text(draw, (xa + 5, ya - 5), labels[tiles[i].id], MIN_LABEL_PX, anchor="lb")
    # the base frame's axes, for orientation
    ox, oy = 70, H - 70
    for axis, name, colour in ((np.eye(3)[0], "x", (200, 0, 0)), (np.eye(3)[1], "y", (0, 150, 0)),
                               (np.eye(3)[2], "z", (0, 0, 200))):
        e = np.array([axis @ x_ax, axis @ y_ax]) * 45
        draw.line([(ox, oy), (ox + e[0], oy - e[1])], fill=colour, width=3)
        _text(draw, (ox + 1.2 * e[0], oy - 1.2 * e[1]), name, 13, fill=colour, halo=False)
    _text(draw, (W / 2, 22), "Operation points and beam axes (base frame), labelled with tile numbers", 16, halo=False)
    path = Path(path)
    img.save(path, optimize=False, compress_level=1)
    return path
