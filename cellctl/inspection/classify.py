"""Every surface point of the part, judged from colour: which layer of the stack is on top.

The part's surface model is divided into texels (``inspect.texel``, 1 mm) in its own (u, v). Each
texel is cast into every capture (pinhole model, the capture's pose); it counts as seen where the
depth there agrees with the model (so the fixture behind an edge, or something in front of the
part, is never read as paint) and the view is not too oblique. Its colour is that of the nearest
pixel that agrees (interpolating would blur residue edges by another pixel).

Shading: a texel's colour is its layer's reference (sRGB under the cell's light, seen head on)
scaled in linear RGB by how much light reaches the camera from it. With the part's own first scan
(``before``, the top layer everywhere) that factor is measured per texel; without it, it is
modelled as ``a + b * cos`` of the angle between the normal and the ray to the camera (a light on
the camera), started from Lambert's ``cos`` and fitted to the texels' own best classes. The same
scan refines the top layer's reference to the paint actually on the part.

Classification is in CIELAB against every reference scaled by the texel's shading: the nearest
wins, with a margin toward paint: a texel goes to the layer below only when it is at least
``color_margin`` (scaled like every colour difference by the cube root of the shading) nearer to
it than to the paint still expected (leaving paint costs a failed part;
an extra pass over a few texels costs seconds). A colour far from every reference
(``max_delta_e``) is ``unknown`` and counted as paint.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from cellctl.core import geometry
from cellctl.core.types import Capture
from cellctl.inspection.color import delta_e, linear_to_lab, linear_to_srgb, scaled_lab, srgb_to_linear

REMAINS, EXPOSED, SUBSTRATE, UNSEEN = 0, 1, 2, -1
_LINEAR = srgb_to_linear(np.arange(256.0))  # sRGB 8-bit value -> linear, looked up per channel
CATEGORY_NAMES = {REMAINS: "remains", EXPOSED: "next layer exposed", SUBSTRATE: "substrate", UNSEEN: "not seen"}


@dataclass(frozen=True)
class InspectParams:
    texel: float = 0.001
    color_margin: float = 6.0
    max_delta_e: float = 35.0
    max_view_angle: float = 70.0  # degrees
    depth_tolerance: float = 0.004
    min_area: float = 4e-6
    margin: float = 0.002
    substrate_margin: float = 0.001
    seam_overlap: float = 0.002
    max_rework_passes: int = 3
    learn_from_before: bool = True

    @classmethod
    def from_config(cls, config) -> "InspectParams":
        i = config.inspect
        return cls(texel=i.texel, color_margin=i.color_margin, max_delta_e=i.max_delta_e,
                   max_view_angle=i.max_view_angle, depth_tolerance=i.depth_tolerance, min_area=i.min_area,
                   margin=i.margin, substrate_margin=min(i.substrate_margin, i.margin), seam_overlap=i.seam_overlap,
                   max_rework_passes=i.max_rework_passes, learn_from_before=i.learn_from_before)


@dataclass(frozen=True, eq=False)
class References:
    """The colour of each layer of the stack, top first, then the substrate (sRGB 0-255)."""

    names: tuple[str, ...]  # layer names then "substrate"
    srgb: np.ndarray  # (K, 3)

    @property
    def layers(self) -> int:
        return len(self.names) - 1

    @property
    def linear(self) -> np.ndarray:
        return srgb_to_linear(self.srgb)

    @classmethod
    def from_stack(cls, config, stack: str) -> "References":
        st = config.stacks[stack]
        sub = st.substrate_color or config.inspect.substrate_color
        return cls(tuple(layer.name for layer in st.layers) + ("substrate",),
                   np.array([layer.color for layer in st.layers] + [sub], dtype=float))

    def index(self, layer: str) -> int:
        try:
            return self.names.index(layer)
        except ValueError:
            raise ValueError(f"no layer {layer!r} in the stack; layers: {', '.join(self.names[:-1])}") from None


@dataclass(frozen=True, eq=False)
class TexelGrid:
    """Texels over the surface model's outline: centres in (u, v), on the part in the base frame."""

    u0: float
    v0: float
    step: float
    shape: tuple[int, int]  # (rows along v, columns along u)
    flat: np.ndarray  # (N,) indices into the (rows, cols) raster of the texels on the part
    uv: np.ndarray  # (N, 2)
    p_base: np.ndarray  # (N, 3)
    n_base: np.ndarray  # (N, 3)
    area: np.ndarray  # (N,) surface area, m^2

    @classmethod
    def build(cls, surface, step: float) -> "TexelGrid":
        minx, miny, maxx, maxy = surface.domain.bounds
        nu = max(1, int(np.ceil((maxx - minx) / step)))
        nv = max(1, int(np.ceil((maxy - miny) / step)))
        gu, gv = np.meshgrid(minx + (np.arange(nu) + 0.5) * step, miny + (np.arange(nv) + 0.5) * step)
        inside = shapely.contains_xy(surface.domain, gu, gv)
        flat = np.flatnonzero(inside)
        u, v = gu.ravel()[flat], gv.ravel()[flat]
        gx, gy = surface.field.gradient(u, v)
        area = step * step * np.sqrt(1 + gx**2 + gy**2)
        return cls(minx, miny, step, (nv, nu), flat, np.stack([u, v], 1), surface.point(u, v), surface.normal(u, v), area)

    def raster(self, values: np.ndarray, fill=0) -> np.ndarray:
        """Per-texel ``values`` as a (rows, cols) image over the grid (``fill`` off the part)."""
        out = np.full(self.shape[0] * self.shape[1], fill, dtype=np.asarray(values).dtype)
        out[self.flat] = values
        return out.reshape(self.shape)


@dataclass(frozen=True, eq=False)
class Observation:
    """What the captures show of each texel: its colour (linear RGB), whether any view saw it, the
    cosine between its normal and the ray to the camera that saw it best, and that camera."""

    linear: np.ndarray  # (N, 3)
    seen: np.ndarray  # (N,) bool
    cos: np.ndarray  # (N,)
    view: np.ndarray  # (N,) index of the capture used, -1 none
    poses: tuple[np.ndarray, ...]  # T_base_camera of each capture


def observe(grid: TexelGrid, captures: Sequence[Capture], params: InspectParams) -> Observation:
    N = len(grid.uv)
    best_cos = np.full(N, -1.0)
    colour = np.zeros((N, 3))
    view = np.full(N, -1, dtype=np.int64)
    min_cos = np.cos(np.radians(params.max_view_angle))
    for k, cap in enumerate(captures):
        lin, cos, ok = _sample(grid, cap, params, min_cos)
        better = ok & (cos > best_cos)
        best_cos[better] = cos[better]
        colour[better] = lin[better]
        view[better] = k
    seen = view >= 0
    return Observation(colour, seen, np.where(seen, best_cos, 0.0), view, tuple(c.T_base_camera for c in captures))


def _sample(grid: TexelGrid, cap: Capture, params: InspectParams, min_cos: float):
    """Colour of each texel in one capture, from the pixels around it whose depth agrees."""
    T = cap.T_base_camera
    p_cam = geometry.transform_points(geometry.invert(T), grid.p_base)
    to_cam = T[:3, 3] - grid.p_base
    cos = np.einsum("ij,ij->i", grid.n_base, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-12)
    i = cap.intrinsics
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = i.fx * p_cam[:, 0] / z + i.ppx
        y = i.fy * p_cam[:, 1] / z + i.ppy
    H, W = cap.depth.shape
    ok = (z > 0.05) & (cos >= min_cos) & (x >= 0) & (y >= 0) & (x <= W - 1) & (y <= H - 1)
    x0 = np.clip(np.floor(np.nan_to_num(x)).astype(np.int64), 0, W - 2)
    y0 = np.clip(np.floor(np.nan_to_num(y)).astype(np.int64), 0, H - 2)
    fx, fy = np.clip(np.nan_to_num(x) - x0, 0, 1), np.clip(np.nan_to_num(y) - y0, 0, 1)
    # the nearest of the four pixels around the point whose depth agrees with the model: no blur added
    # to the sensor's own (bilinear weights would smear a residue edge over a pixel more)
    best_w = np.zeros(len(z))
    wsum = np.zeros(len(z))
    lin = np.zeros((len(z), 3))
    for dy, dx, w in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        d = cap.depth[y0 + dy, x0 + dx].astype(np.float64) * cap.depth_scale
        agree = (d > 0) & (np.abs(d - z) <= params.depth_tolerance)
        w = np.where(agree, w, 0.0)
        take = w > best_w
        lin[take] = _LINEAR[cap.color[y0[take] + dy, x0[take] + dx]]
        best_w = np.maximum(best_w, w)
        wsum += w
    ok &= wsum > 0.25  # most of the point's neighbourhood is the part's surface, not what lies behind it
    return lin, cos, ok


@dataclass(frozen=True, eq=False)
class Classification:
    """The top layer judged at each texel and what that means for the layer being stripped."""

    grid: TexelGrid
    refs: References  # as used (the top layer's refined from the first scan where given)
    layer: int  # index of the layer being stripped
    top: np.ndarray  # (N,) index into refs: 0.. layers-1 paint, layers = substrate; -1 not seen
    category: np.ndarray  # (N,) REMAINS | EXPOSED | SUBSTRATE | UNSEEN
    unknown: np.ndarray  # (N,) bool: far from every reference, counted as paint
    delta_e: np.ndarray  # (N, K)
    shading: np.ndarray  # (N,)
    shading_from: str  # where the shading came from: "first scan", or a model fitted to one

    def area(self, category: int) -> float:
        return float(self.grid.area[self.category == category].sum())


def _lab(lin: np.ndarray) -> np.ndarray:
    return linear_to_lab(np.clip(lin, 0.0, None))


def _same_views(a: Sequence[np.ndarray], b: Sequence[np.ndarray], tol: float = 0.005) -> bool:
    if len(a) != len(b):
        return False
    for Ta, Tb in zip(a, b):
        dp, dang = geometry.pose_distance(geometry.matrix_to_pose(Ta), geometry.matrix_to_pose(Tb))
        if dp > tol or dang > 1.0:
            return False
    return True


def _fit_cos(cos: np.ndarray, s: np.ndarray, keep: np.ndarray) -> tuple[float, float]:
    """s ~ a + b cos by least squares over ``keep``, twice, the worst fifth dropped the second time."""
    a, b = 0.0, 1.0
    idx = np.flatnonzero(keep & np.isfinite(s))
    for _ in range(2):
        if idx.size < 10:
            return a, b
        A = np.stack([np.ones(idx.size), cos[idx]], 1)
        if np.ptp(cos[idx]) < 0.02:  # hardly any spread: a constant factor
            a, b = float(np.median(s[idx])), 0.0
        else:
            (a, b), *_ = np.linalg.lstsq(A, s[idx], rcond=None)
        r = np.abs(s[idx] - (a + b * cos[idx]))
        idx = idx[r <= np.quantile(r, 0.8)]
    return float(a), float(b)


def _project(o: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The scale of reference ``r`` (3,) or (N, 3) that best explains ``o`` (N, 3), linear RGB."""
    r = np.broadcast_to(r, o.shape)
    return np.einsum("ij,ij->i", o, r) / np.maximum(np.einsum("ij,ij->i", r, r), 1e-12)


@dataclass(frozen=True, eq=False)
class Calibration:
    """What the part's own first scan says, once per job: the top layer's colour as it is on this
    part, the light each texel returns (as a factor on the references), and a + b cos fitted to it."""

    linear: np.ndarray  # (K, 3) references, linear RGB, the top layer's refined
    shading: np.ndarray  # (N,)
    seen: np.ndarray  # (N,) bool
    a: float
    b: float
    poses: tuple[np.ndarray, ...]
    usable: bool


def calibrate(before: Observation, refs: References, params: InspectParams) -> Calibration:
    lin = refs.linear.copy()
    ok = before.seen
    usable = params.learn_from_before and int(ok.sum()) >= 10
    if not usable:
        return Calibration(lin, np.ones(len(ok)), np.zeros(len(ok), bool), 0.0, 1.0, before.poses, False)
    # the paint on this part, not the config's idea of it: the top layer's reference refined
    s_b = _project(before.linear[ok], lin[0])
    lin[0] = np.median(before.linear[ok] / np.maximum(s_b, 1e-6)[:, None], axis=0)
    shading = _project(before.linear, lin[0])
    a, b = _fit_cos(before.cos, shading, ok)
    return Calibration(lin, shading, ok.copy(), a, b, before.poses, True)


def classify(grid: TexelGrid, obs: Observation, refs: References, layer: int, params: InspectParams,
             before: "Observation | Calibration | None" = None) -> Classification:
    """Judge every texel; ``layer`` is the index of the layer the last pass was stripping; ``before``
    the first scan's observation on the same grid, or its calibration (computed once per job)."""
    lin_refs = refs.linear.copy()
    K = len(lin_refs)
    seen = obs.seen
    lab_obs = _lab(obs.linear)

    def distances(shade: np.ndarray) -> np.ndarray:
        return delta_e(lab_obs[:, None, :], scaled_lab(np.clip(shade, 0.0, None), lin_refs))

    cal = before if isinstance(before, Calibration) else (
        calibrate(before, refs, params) if before is not None else None)
    if cal is not None and cal.usable:
        lin_refs = cal.linear.copy()
        if _same_views(cal.poses, obs.poses):  # the same light on the same texel: measured
            shading = np.where(cal.seen, cal.shading, cal.a + cal.b * obs.cos)
            shading_from = "first scan"
        else:
            shading = cal.a + cal.b * obs.cos
            shading_from = "a + b cos fitted to the first scan"
    else:
        shading = np.clip(obs.cos, 0.05, None)  # Lambert with the light on the camera, then fitted
        for _ in range(2):
            best = np.argmin(distances(shading), axis=1)
            a, b = _fit_cos(obs.cos, _project(obs.linear, lin_refs[best]), seen)
            shading = a + b * obs.cos
        shading_from = "a + b cos fitted to this capture"
    shading = np.clip(shading, 0.02, None)
    de = distances(shading)
    top = np.argmin(de, axis=1)
    # the margin toward paint: the layer below only when clearly nearer than the paint expected
    paint = np.arange(K) <= layer
    de_paint = np.where(paint[None, :], de, np.inf)
    best_paint = np.argmin(de_paint, axis=1)
    # the margin is a colour difference under the references' light; where less light comes back every
    # difference shrinks with it (L*, a*, b* go with the cube root of the light), and so does the margin
    margin = params.color_margin * np.cbrt(np.clip(shading, 0.0, 1.0))
    near_paint = de_paint[np.arange(len(top)), best_paint] - de[np.arange(len(top)), top] < margin
    top = np.where(~paint[top] & near_paint, best_paint, top)
    unknown = seen & (de.min(axis=1) > params.max_delta_e)
    top = np.where(unknown, np.minimum(top, layer), top)
    top = np.where(seen, top, -1)
    category = np.full(len(top), UNSEEN)
    category[seen & (top <= layer)] = REMAINS
    category[seen & (top > layer) & (top < K - 1)] = EXPOSED
    category[seen & (top == K - 1)] = SUBSTRATE
    used = References(refs.names, np.clip(np.round(linear_to_srgb(lin_refs)), 0, 255))
    return Classification(grid, used, layer, top, category, unknown, de, shading, shading_from)
