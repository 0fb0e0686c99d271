"""Segment the part from a prompt pixel: a pixel mask with sharp edges and its holes left out.

The default method grows a region on the depth image itself: neighbouring pixels belong together
unless depth jumps (by more than the noise allows) or the surface normal turns sharply; the
dominant plane seen at the image border (the table or fixture plate) is cut away when the prompt
is not on it. Connected components are labelled in one pass (scipy), never a loop per point.
``kdtree`` is the reference design's radius growth over the point cloud; ``sam`` asks Segment
Anything for the mask and keeps only the depth components it covers, so holes stay out.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import structlog
from scipy import ndimage

from cellctl.core.errors import CaptureError
from cellctl.core.types import Capture

_log = structlog.get_logger(__name__)


@dataclass(frozen=True)
class SegmentParams:
    method: str = "depth"
    depth_jump: float = 0.004  # metres: the least step between neighbours that is an edge
    normal_angle: float = 25.0  # degrees
    background_plane: bool = True
    kdtree_radius: float = 0.003
    min_hole_area: float = 4e-6  # m^2: smaller holes in the mask are noise, not rivet holes
    sam_checkpoint: str | None = None
    sam_model: str = "vit_h"

    @classmethod
    def from_config(cls, p) -> "SegmentParams":
        return cls(
            method=p.segmentation, depth_jump=p.depth_jump, normal_angle=p.normal_angle,
            background_plane=p.background_plane, kdtree_radius=p.kdtree_radius,
            sam_checkpoint=p.sam_checkpoint, sam_model=p.sam_model,
        )


@dataclass(frozen=True, eq=False)
class Segmentation:
    mask: np.ndarray  # (H, W) bool
    prompt: tuple[int, int]  # (u, v) actually used
    method: str
    area: int  # pixels
    bbox: tuple[int, int, int, int]  # u0, v0, u1, v1 inclusive
    predicted_iou: float | None = None
    stability_score: float | None = None
    noise: float = 0.0  # estimated depth noise, metres


def camera_points(capture: Capture) -> np.ndarray:
    """(H, W, 3) points in the camera frame; rows and columns of no data hold z = 0."""
    i = capture.intrinsics
    z = capture.depth_m()
    u = np.arange(i.width, dtype=np.float32)
    v = np.arange(i.height, dtype=np.float32)
    x = (u[None, :] - np.float32(i.ppx)) / np.float32(i.fx) * z
    y = (v[:, None] - np.float32(i.ppy)) / np.float32(i.fy) * z
    return np.stack([x, y, z], axis=-1)


def estimate_noise(z: np.ndarray, valid: np.ndarray) -> float:
    """Depth noise from the second difference along rows, robust to edges (MAD)."""
    z, valid = z[::3], valid[::3]  # every third row is plenty for a median
    d2 = z[:, 2:] - 2 * z[:, 1:-1] + z[:, :-2]
    ok = valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]
    vals = np.abs(d2[ok])
    if vals.size < 100:
        return 0.0
    return float(1.4826 * np.median(vals) / np.sqrt(6.0))


def _prompt_pixel(capture: Capture, prompt: tuple[int, int] | None, valid: np.ndarray) -> tuple[int, int]:
    h, w = valid.shape
    u, v = prompt if prompt is not None else (w // 2, h // 2)
    if not (0 <= u < w and 0 <= v < h):
        raise CaptureError(f"{capture.source}: prompt pixel ({u}, {v}) is outside the {w}x{h} image")
    if valid[v, u]:
        return u, v
    r = max(2, int(0.03 * min(w, h)))
    v0, v1, u0, u1 = max(0, v - r), min(h, v + r + 1), max(0, u - r), min(w, u + r + 1)
    vv, uu = np.nonzero(valid[v0:v1, u0:u1])
    if vv.size == 0:
        raise CaptureError(f"{capture.source}: no valid depth under the prompt pixel ({u}, {v}) or within {r} px of it")
    k = int(np.argmin((vv + v0 - v) ** 2 + (uu + u0 - u) ** 2))
    return int(uu[k] + u0), int(vv[k] + v0)


def _normals(z: np.ndarray, valid: np.ndarray, capture: Capture, sigma: float = 1.5) -> np.ndarray:
    """Unit normals (camera frame) from the smoothed depth image's gradients: for a pinhole
    camera the normal is (-fx z_u, -fy z_v, (u - cx) z_u + (v - cy) z_v + z), up to scale."""
    i = capture.intrinsics
    wgt = ndimage.gaussian_filter(valid.astype(np.float32), sigma, truncate=3.0)
    zs = ndimage.gaussian_filter(np.where(valid, z, 0).astype(np.float32), sigma, truncate=3.0) / np.maximum(wgt, 1e-6)
    zu = np.zeros_like(zs)
    zv = np.zeros_like(zs)
    zu[:, 1:-1] = (zs[:, 2:] - zs[:, :-2]) / 2
    zv[1:-1] = (zs[2:] - zs[:-2]) / 2
    u = np.arange(z.shape[1], dtype=np.float32)[None, :] - np.float32(i.ppx)
    v = np.arange(z.shape[0], dtype=np.float32)[:, None] - np.float32(i.ppy)
    n = np.stack([-np.float32(i.fx) * zu, -np.float32(i.fy) * zv, u * zu + v * zv + zs], axis=-1)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _creases(z: np.ndarray, valid: np.ndarray, capture: Capture, normal_angle: float) -> np.ndarray:
    """Pixels where the surface normal turns by more than ``normal_angle`` within two pixels.
    Worked out at half resolution (a crease is a feature of the surface, not of one pixel) and
    brought back to full size."""
    h, w = z.shape
    h2, w2 = h // 2 * 2, w // 2 * 2
    zb = np.where(valid, z, 0)[:h2, :w2].reshape(h2 // 2, 2, w2 // 2, 2)
    vb = valid[:h2, :w2].reshape(h2 // 2, 2, w2 // 2, 2)
    cnt = vb.sum(axis=(1, 3))
    z2 = zb.sum(axis=(1, 3)) / np.maximum(cnt, 1)
    v2 = cnt > 0
    i = capture.intrinsics
    half = type(i)(width=w2 // 2, height=h2 // 2, fx=i.fx / 2, fy=i.fy / 2, ppx=(i.ppx - 0.5) / 2, ppy=(i.ppy - 0.5) / 2)
    n = _normals(z2.astype(np.float32), v2, type(capture)(color=capture.color, depth=capture.depth, intrinsics=half,
                                                          depth_scale=capture.depth_scale,
                                                          T_base_camera=capture.T_base_camera), sigma=0.75)
    cos_max = np.cos(np.radians(normal_angle))
    ok_u = np.ones(v2.shape, dtype=bool)
    ok_v = np.ones(v2.shape, dtype=bool)
    ok_u[:, :-1] = np.sum(n[:, :-1] * n[:, 1:], axis=-1) > cos_max
    ok_v[:-1] = np.sum(n[:-1] * n[1:], axis=-1) > cos_max
    c2 = ~(ok_u & ok_v)
    c2[:, 1:] |= ~ok_u[:, :-1]
    c2[1:] |= ~ok_v[:-1]
    full = np.zeros((h, w), dtype=bool)
    full[:h2, :w2] = np.repeat(np.repeat(c2, 2, axis=0), 2, axis=1)
    return full


def _background_plane(P: np.ndarray, valid: np.ndarray, prompt: tuple[int, int], noise: float,
                      rng: np.random.Generator) -> np.ndarray | None:
    """Pixels on the dominant plane of the image border (the table or fixture plate), or None
    when the border shows no such plane."""
    h, w = valid.shape
    b = max(2, min(h, w) // 40)
    ring = np.zeros_like(valid)
    ring[:b] = ring[-b:] = True
    ring[:, :b] = ring[:, -b:] = True
    pts = P[ring & valid]
    if len(pts) < 50:
        return None
    pts = pts[rng.choice(len(pts), size=min(len(pts), 4000), replace=False)]
    tol = max(0.001, 2.5 * noise)  # raw points against a candidate plane
    best, best_inl = None, 0
    for _ in range(150):
        a, bb, c = pts[rng.choice(len(pts), 3, replace=False)]
        e, f = bb - a, c - a  # their cross product, written out (np.cross costs more than the test)
        n = np.array([e[1] * f[2] - e[2] * f[1], e[2] * f[0] - e[0] * f[2], e[0] * f[1] - e[1] * f[0]], dtype=e.dtype)
        nn = np.linalg.norm(n)
        if nn < 1e-9:
            continue
        n /= nn
        inl = int((np.abs((pts - a) @ n) < tol).sum())
        if inl > best_inl:
            best, best_inl = (n, a), inl
    if best is None or best_inl < 0.6 * len(pts):
        return None
    n, a = best
    sel = pts[np.abs((pts - a) @ n) < tol]  # refine by least squares on the inliers
    c = sel.mean(axis=0)
    n = np.linalg.svd(sel - c, full_matrices=False)[2][2].astype(np.float32)
    dist = (P - c.astype(np.float32)) @ n
    # average the distance over a small window: the plane test then beats the pixel noise
    dist_s = _box_mean(np.where(valid, dist, np.float32(0)), valid, 2)
    tol_s = max(0.0008, 0.8 * noise)  # the 5x5 mean has a fifth of the pixel noise
    plane = valid & (np.abs(dist_s) < tol_s)
    # next to a step the window mixes part and plane: take the plane's own pixels there too
    near = valid & (np.abs(dist) < max(0.001, 3.0 * noise))
    return plane | (ndimage.binary_dilation(plane, iterations=3) & near)


def _box_mean(values: np.ndarray, valid: np.ndarray, r: int) -> np.ndarray:
    """Mean of the valid values in each (2r+1)^2 window (running sums along each axis)."""
    def box(a: np.ndarray) -> np.ndarray:
        for axis in (0, 1):
            pad = [(0, 0), (0, 0)]
            pad[axis] = (r + 1, r)
            c = np.cumsum(np.pad(a, pad), axis=axis, dtype=np.float64)
            n = a.shape[axis]
            hi = [slice(None), slice(None)]
            lo = [slice(None), slice(None)]
            hi[axis] = slice(2 * r + 1, 2 * r + 1 + n)
            lo[axis] = slice(0, n)
            a = c[tuple(hi)] - c[tuple(lo)]
        return a

    return (box(values) / np.maximum(box(valid.astype(np.float32)), 1e-6)).astype(np.float32)


def _fill_small_holes(mask: np.ndarray, max_pixels: int) -> np.ndarray:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return mask
    # holes lie inside the region's bounding box (grown by one, so the outside stays one piece)
    v0, v1 = max(rows[0] - 1, 0), min(rows[-1] + 2, mask.shape[0])
    u0, u1 = max(cols[0] - 1, 0), min(cols[-1] + 2, mask.shape[1])
    out = mask.copy()
    out[v0:v1, u0:u1] = _fill_small_holes_in(mask[v0:v1, u0:u1], max_pixels)
    return out


def _fill_small_holes_in(mask: np.ndarray, max_pixels: int) -> np.ndarray:
    holes = ~mask
    labels, n = ndimage.label(holes)
    if n == 0:
        return mask
    sizes = np.bincount(labels.ravel())
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    small = sizes <= max_pixels
    small[0] = False
    small[border] = False
    return mask | small[labels]


def _component_at(labels: np.ndarray, pixel: tuple[int, int]) -> np.ndarray:
    u, v = pixel
    label = labels[v, u]
    if label == 0:  # the prompt sits on an edge pixel: take the nearest labelled pixel
        _, (iv, iu) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
        label = labels[iv[v, u], iu[v, u]]
    return labels == label


def _nearest_region(labels: np.ndarray, pixel: tuple[int, int], min_size: int,
                    exclude: np.ndarray | None = None) -> int | None:
    """The label of the nearest region of at least ``min_size`` pixels that is not background-like
    (touching three or more image sides)."""
    u, v = pixel
    sizes = np.bincount(labels.ravel())
    best: tuple[float, int] | None = None
    biggest = 0
    for k in np.argsort(-sizes[1:])[:20] + 1:
        if sizes[k] < max(min_size, 0.1 * biggest):
            break
        ck = labels == k
        if exclude is not None and (ck & exclude).any() or _touching_sides(ck) >= 3:
            continue
        biggest = max(biggest, int(sizes[k]))
        vv, uu = np.nonzero(ck)
        d = float(np.min((vv - v) ** 2 + (uu - u) ** 2))
        if best is None or d < best[0]:
            best = (d, int(k))
    return None if best is None else best[1]


def _touching_sides(comp: np.ndarray) -> int:
    return int(comp[0].any()) + int(comp[-1].any()) + int(comp[:, 0].any()) + int(comp[:, -1].any())


def _links(z: np.ndarray, valid: np.ndarray, noise: float, depth_jump: float) -> tuple[np.ndarray, np.ndarray]:
    """Which neighbours (along u, along v) are depth-continuous: no jump bigger than the edge step
    and than the noise allows; the step allowed grows with distance, as depth noise does. A flank
    seen at 70 degrees or more steps by more than that between every two pixels, but evenly: a
    step that matches the steps on both sides of it (within the same allowance) is a slope, not an
    edge. (One side is not enough: a background seen at grazing incidence behind the part's rim
    steps as steeply as the jump onto it.)"""
    jump = max(depth_jump, 8.0 * noise)
    link_u = valid[:, 1:] & valid[:, :-1] & _continuous(np.diff(z, axis=1), jump * np.maximum(1.0, z[:, 1:] / 0.5),
                                                        valid[:, 1:] & valid[:, :-1], axis=1)
    link_v = valid[1:] & valid[:-1] & _continuous(np.diff(z, axis=0), jump * np.maximum(1.0, z[1:] / 0.5),
                                                  valid[1:] & valid[:-1], axis=0)
    return link_u, link_v


def _continuous(d: np.ndarray, allowed: np.ndarray, pair: np.ndarray, axis: int) -> np.ndarray:
    """|d| within ``allowed``, or d within ``allowed`` of the valid steps on both sides along ``axis``."""
    ok = np.abs(d) < allowed
    steep = ~ok & pair
    if not steep.any():
        return ok
    idx = np.nonzero(steep)  # few: edges and steep flanks only
    i = idx[axis]
    n = d.shape[axis]
    worst = np.zeros(len(i))
    for off in (-1, 1):
        j = i + off
        inside = (j >= 0) & (j < n)
        jj = np.clip(j, 0, n - 1)
        other = tuple(jj if k == axis else idx[k] for k in range(2))
        good = inside & pair[other]
        worst = np.where(good, np.maximum(worst, np.abs(d[idx] - d[other])), np.inf)
    out = ok.copy()
    out[idx] = worst < allowed[idx]
    return out


def _grow_back(comp: np.ndarray, link_u: np.ndarray, link_v: np.ndarray, allowed: np.ndarray, steps: int) -> np.ndarray:
    """Grow a region pixel by pixel across depth-continuous links only, within ``allowed``."""
    for _ in range(steps):
        grown = comp.copy()
        grown[:, 1:] |= comp[:, :-1] & link_u
        grown[:, :-1] |= comp[:, 1:] & link_u
        grown[1:] |= comp[:-1] & link_v
        grown[:-1] |= comp[1:] & link_v
        grown &= allowed
        if np.array_equal(grown, comp):
            break
        comp = grown
    return comp


def _segment_at(capture: Capture, prompt: tuple[int, int], params: SegmentParams, shown: tuple[int, int] | None = None
                ) -> tuple[np.ndarray, float, np.ndarray | None]:
    """The part's region at this capture's resolution: (mask, depth noise, background or None).
    ``shown`` is the prompt as the operator gave it (full-resolution pixels), for the log."""
    shown = prompt if shown is None else shown
    valid = capture.depth > 0
    P = camera_points(capture)
    z = P[..., 2]
    noise = estimate_noise(z, valid)
    u, v = prompt
    link_u, link_v = _links(z, valid, noise, params.depth_jump)
    edge = ~valid
    edge[:, 1:] |= ~link_u
    edge[:, :-1] |= ~link_u
    edge[1:] |= ~link_v
    edge[:-1] |= ~link_v
    crease = _creases(z, valid, capture, params.normal_angle)
    # normals are smoothed across depth steps, so creases only count away from them
    crease &= ~ndimage.binary_dilation(edge, iterations=6)

    blocked = edge | crease
    background = None
    if params.background_plane:
        background = _background_plane(P, valid, (u, v), noise, np.random.default_rng(0))
    min_part = max(50, int(0.002 * valid.size))
    if background is not None:
        labels, count = ndimage.label(~(blocked | background))
        if background[v, u]:
            # the prompt is on the table's plane: through a hole, past an edge, or the part is
            # itself flush with that plane; a part region off the plane nearby means the former
            best = _nearest_region(labels, (u, v), min_part)
            if best is None:
                background = None
            else:
                _log.warning("prompt on the background plane, using the nearest part region",
                             source=capture.source, prompt=shown)
                comp = labels == best
        if background is not None and not background[v, u]:
            comp = _component_at(labels, (u, v))
    if background is None:
        labels, count = ndimage.label(~blocked)
        comp = _component_at(labels, (u, v))
        if _touching_sides(comp) >= 3 and count > 1:
            # the prompt fell on the background (say through a hole): take the nearest part-like region
            best = _nearest_region(labels, (u, v), min_part, exclude=comp)
            if best is not None:
                _log.warning("prompt on background, using nearest part region", source=capture.source, prompt=shown)
                comp = labels == best
    # win back the pixels that edge and crease marking ate along the part's border, but only
    # across depth-continuous links and never onto the background plane
    allowed = valid if background is None else valid & ~background
    return _grow_back(comp, link_u, link_v, allowed, 3), noise, background


def _half(capture: Capture) -> Capture:
    """The capture at half resolution: 2x2 blocks, depth the mean of a block's valid pixels
    (a block needs three), intrinsics for the block centres."""
    h, w = capture.depth.shape
    h2, w2 = h // 2 * 2, w // 2 * 2
    d = capture.depth[:h2, :w2].astype(np.float32).reshape(h2 // 2, 2, w2 // 2, 2)
    n = (d > 0).sum(axis=(1, 3))
    depth = np.where(n >= 3, d.sum(axis=(1, 3)) / np.maximum(n, 1), 0).round().astype(np.uint16)
    i = capture.intrinsics
    intr = type(i)(width=w2 // 2, height=h2 // 2, fx=i.fx / 2, fy=i.fy / 2, ppx=(i.ppx - 0.5) / 2, ppy=(i.ppy - 0.5) / 2)
    return Capture(color=capture.color[:h2:2, :w2:2], depth=depth, intrinsics=intr, depth_scale=capture.depth_scale,
                   T_base_camera=capture.T_base_camera, source=capture.source)


def _full_size(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    out = np.zeros(shape, dtype=bool)
    up = np.repeat(np.repeat(mask, 2, axis=0), 2, axis=1)
    out[:up.shape[0], :up.shape[1]] = up
    return out


def segment_depth(capture: Capture, prompt: tuple[int, int] | None, params: SegmentParams) -> Segmentation:
    valid = capture.depth > 0
    if not valid.any():
        raise CaptureError(f"{capture.source}: the depth image holds no valid depth at all")
    u, v = _prompt_pixel(capture, prompt, valid)
    if capture.depth.size > 350_000:
        # large frames: find the region at half resolution, then put its border back on the
        # full-resolution pixels (the border follows full-resolution depth steps)
        half = _half(capture)
        hv = half.depth > 0
        hu, hw = min(u // 2, hv.shape[1] - 1), min(v // 2, hv.shape[0] - 1)
        if not hv[hw, hu]:
            hu, hw = _prompt_pixel(half, (hu, hw), hv)
        comp_h, _, bg_h = _segment_at(half, (hu, hw), params, shown=(u, v))
        z = capture.depth_m()
        noise = estimate_noise(z, valid)
        link_u, link_v = _links(z, valid, noise, params.depth_jump)
        comp = ndimage.binary_erosion(_full_size(comp_h, valid.shape) & valid, iterations=1)
        allowed = valid if bg_h is None else valid & ~_full_size(bg_h, valid.shape)
        comp = _grow_back(comp, link_u, link_v, allowed, 4)
    else:
        comp, noise, _ = _segment_at(capture, (u, v), params)
        z = capture.depth_m()
    pixel_area = float(np.median(z[comp]) / capture.intrinsics.fx) ** 2 if comp.any() else 1e-6
    comp = _fill_small_holes(comp, int(params.min_hole_area / max(pixel_area, 1e-12)))
    return _result(comp, (u, v), "depth", noise=noise)


def segment_kdtree(capture: Capture, prompt: tuple[int, int] | None, params: SegmentParams) -> Segmentation:
    """The reference design's growth: every point within ``kdtree_radius`` of the region joins it.
    Batched by frontier wave, so it costs one k-d tree query per wave, not one per point."""
    from scipy.spatial import cKDTree

    valid = capture.depth > 0
    u, v = _prompt_pixel(capture, prompt, valid)
    P = camera_points(capture)
    idx_img = np.flatnonzero(valid.ravel())
    pts = P.reshape(-1, 3)[idx_img]
    tree = cKDTree(pts)
    seed = int(np.searchsorted(idx_img, v * valid.shape[1] + u))
    taken = np.zeros(len(pts), dtype=bool)
    taken[seed] = True
    frontier = np.array([seed])
    while frontier.size:
        hits = tree.query_ball_point(pts[frontier], params.kdtree_radius, return_sorted=False)
        cand = np.unique(np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]))
        new = cand[~taken[cand]]
        taken[new] = True
        frontier = new
    mask = np.zeros(valid.size, dtype=bool)
    mask[idx_img[taken]] = True
    mask = mask.reshape(valid.shape)
    return _result(mask, (u, v), "kdtree", noise=estimate_noise(P[..., 2], valid))


def segment_sam(capture: Capture, prompt: tuple[int, int] | None, params: SegmentParams,
                predictor_factory: Callable[[SegmentParams], object] | None = None) -> Segmentation:
    """Segment Anything from the prompt point, intersected with the depth region: SAM sharpens the
    edges where depth alone cannot tell part from table, and a hole SAM paints over (it sees paint
    all around it) stays out because the depth region leaves it out."""
    valid = capture.depth > 0
    u, v = _prompt_pixel(capture, prompt, valid)
    predictor = (predictor_factory or _sam_predictor)(params)
    predictor.set_image(capture.color)  # type: ignore[attr-defined]
    masks, scores, logits = predictor.predict(  # type: ignore[attr-defined]
        point_coords=np.array([[u, v]], dtype=float), point_labels=np.array([1]), multimask_output=True
    )
    best = int(np.argmax(scores))
    sam_mask = np.asarray(masks[best], dtype=bool)
    stability = _stability_score(np.asarray(logits[best], dtype=float))
    depth_seg = segment_depth(capture, (u, v), SegmentParams(**{**params.__dict__, "method": "depth"}))
    mask = sam_mask & depth_seg.mask
    return _result(mask, (u, v), "sam", predicted_iou=float(scores[best]), stability_score=stability,
                   noise=depth_seg.noise)


def _stability_score(logits: np.ndarray, threshold: float = 0.0, offset: float = 1.0) -> float:
    """SAM's stability score: IoU of the mask thresholded at +offset and -offset."""
    hi = (logits > threshold + offset).sum()
    lo = (logits > threshold - offset).sum()
    return float(hi / lo) if lo else 0.0


def _sam_predictor(params: SegmentParams):
    from drivers.registry import require

    if not params.sam_checkpoint:
        raise CaptureError("perception.sam_checkpoint: SAM segmentation needs the path of a checkpoint file")
    sam = require("segment_anything")
    model = sam.sam_model_registry[params.sam_model](checkpoint=params.sam_checkpoint)
    return sam.SamPredictor(model)


def _result(mask: np.ndarray, prompt: tuple[int, int], method: str, **extra) -> Segmentation:
    vv, uu = np.nonzero(mask)
    bbox = (int(uu.min()), int(vv.min()), int(uu.max()), int(vv.max())) if vv.size else (0, 0, -1, -1)
    return Segmentation(mask=mask, prompt=prompt, method=method, area=int(vv.size), bbox=bbox, **extra)


METHODS = {"depth": segment_depth, "kdtree": segment_kdtree, "sam": segment_sam}


def segment(capture: Capture, prompt: tuple[int, int] | None = None, params: SegmentParams | None = None) -> Segmentation:
    params = params or SegmentParams()
    try:
        method = METHODS[params.method]
    except KeyError:
        raise CaptureError(f"unknown segmentation method {params.method!r}; known: {', '.join(METHODS)}") from None
    seg = method(capture, prompt, params)
    if seg.area == 0:
        raise CaptureError(f"{capture.source}: segmentation found no part under the prompt {seg.prompt}")
    return seg
