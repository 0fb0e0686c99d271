"""From captures to a surface model: segment, deproject, clean, fuse, fit, outline."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
import structlog

from cellctl.core import geometry
from cellctl.core.errors import CaptureError, PlanError
from cellctl.core.types import Capture
from cellctl.perception import cloud
from cellctl.perception.outline import outline_from_mask
from cellctl.perception.segment import Segmentation, SegmentParams, segment
from cellctl.perception.surface import Surface, fit_surface

_log = structlog.get_logger(__name__)


@dataclass(frozen=True, eq=False)
class View:
    capture: Capture
    segmentation: Segmentation
    points_base: np.ndarray  # cleaned, in the base frame after registration
    outliers: cloud.OutlierReport
    registration: cloud.Registration | None = None


@dataclass(frozen=True, eq=False)
class Perception:
    surface: Surface
    views: list[View]
    cloud: np.ndarray  # fused cloud, base frame
    timings: dict[str, float] = field(default_factory=dict)


def _view_cloud(capture: Capture, seg: Segmentation, p) -> tuple[np.ndarray, cloud.OutlierReport]:
    pts, report = cloud.block_cloud(capture, seg.mask, p.voxel_size, p.outlier_std_ratio, erode=1)
    pts = cloud.to_base(capture, pts)
    if len(pts) < 100:
        raise CaptureError(f"{capture.source}: only {len(pts)} points on the part after outlier removal")
    return pts, report


def perceive(captures: Sequence[Capture], p, prompts: Sequence[tuple[int, int] | None] | None = None) -> Perception:
    """``p`` is the config's [perception] section; ``prompts`` one pixel per capture (or None)."""
    if not captures:
        raise CaptureError("no capture to build a surface from")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    params = SegmentParams.from_config(p)
    prompts = list(prompts) if prompts is not None else [None] * len(captures)
    segs = [segment(c, pr, params) for c, pr in zip(captures, prompts)]
    t1 = time.perf_counter()
    timings["segment"] = t1 - t0

    clouds, reports = zip(*[_view_cloud(c, s, p) for c, s in zip(captures, segs)])
    clouds = list(clouds)
    t2 = time.perf_counter()
    timings["cloud"] = t2 - t1

    registrations: list[cloud.Registration | None] = [None] * len(captures)
    views_captures = list(captures)
    if len(captures) > 1:
        regs = cloud.register_views(clouds, p.icp_max_distance, p.icp_min_fitness, [c.source for c in captures])
        for r in regs:
            clouds[r.view] = geometry.transform_points(r.T_correction, clouds[r.view])
            c = views_captures[r.view]
            views_captures[r.view] = replace(c, T_base_camera=r.T_correction @ c.T_base_camera)
            registrations[r.view] = r
    t3 = time.perf_counter()
    timings["fuse"] = t3 - t2

    merged = np.vstack(clouds)
    if len(captures) > 1:
        merged = cloud.voxel_downsample(merged, p.voxel_size)
    toward = np.mean([c.T_base_camera[:3, 3] for c in views_captures], axis=0)
    surface = fit_surface(merged, toward, p.surface_model, p.knot_spacing, p.smoothing)
    t4 = time.perf_counter()
    timings["fit"] = t4 - t3

    outlines = [outline_from_mask(c, s.mask, surface) for c, s in zip(views_captures, segs)]
    domain = shapely.union_all(outlines)
    if domain.is_empty or domain.area <= 0:
        raise CaptureError("the part's outline is empty: nothing was segmented")
    surface = replace(surface, domain=domain)
    timings["outline"] = time.perf_counter() - t4
    timings["total"] = time.perf_counter() - t0
    removed = sum(r.removed for r in reports)
    _log.info("surface model built", model=surface.model, views=len(captures), points=len(merged),
              outliers_removed=removed, rms_mm=round(surface.fit.rms * 1000, 3),
              max_mm=round(surface.fit.max * 1000, 3), area_m2=round(domain.area, 5),
              seconds=round(timings["total"], 3))
    views = [View(c, s, pts, r, reg) for c, s, pts, r, reg in zip(views_captures, segs, clouds, reports, registrations)]
    return Perception(surface=surface, views=views, cloud=merged, timings=timings)


def check_fit(surface: Surface, p) -> None:
    """Refuse to plan on a surface the cloud does not support. The test is on the residual's
    systematic part (the model failing to follow the part), not on sensor noise, and on the
    99.9th percentile rather than one stray point."""
    fit = surface.fit
    if fit.misfit > p.fit_tolerance:
        raise PlanError(
            f"surface fit misfit {fit.misfit * 1000:.2f} mm RMS (residual {fit.rms * 1000:.2f} mm RMS) exceeds "
            f"perception.fit_tolerance {p.fit_tolerance * 1000:.2f} mm ({surface.model} model): the model cannot "
            "follow the part's shape"
        )
    if fit.p999 > p.max_residual:
        raise PlanError(
            f"surface fit residual {fit.p999 * 1000:.2f} mm at the 99.9th percentile exceeds perception.max_residual "
            f"{p.max_residual * 1000:.2f} mm ({surface.model} model): something off the part is in the cloud"
        )
