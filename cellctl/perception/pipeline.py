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
from cellctl.perception.measured import MeasuredCloud
from cellctl.perception.outline import outline_from_mask
from cellctl.perception.segment import Segmentation, SegmentParams, segment
from cellctl.perception.surface import Surface, fit_surface, principal_frame

# Beyond this angle between the measured normals and the height field's axis (at the 99.5th
# percentile) a height field stretches a tight radius past what its knots follow: ``auto`` fits a
# sheet. The steepest of today's height-field parts (a 50 degree flange) stays well inside it.
HEIGHT_FIELD_MAX_SLOPE = 60.0  # degrees
# The local fit gate refuses a model whose systematic residual exceeds ``fit_tolerance`` over at
# least this much surface (two 10 mm cells: not one cell's chance, well under a tile).
LOCAL_MISFIT_MIN_AREA = 2e-4  # m^2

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
    surface: Surface  # or a SheetSurface (cellctl.perception.sheet) for a part that is no height field
    views: list[View]
    cloud: np.ndarray  # fused cloud, base frame
    timings: dict[str, float] = field(default_factory=dict)
    measured: MeasuredCloud | None = None  # every view's points with normals and footprints (also surface.cloud)


def _view_cloud(capture: Capture, seg: Segmentation, p) -> cloud.BlockCloud:
    bc = cloud.block_cloud_full(capture, seg.mask, p.voxel_size, p.outlier_std_ratio, erode=1)
    if len(bc.points) < 100:
        raise CaptureError(f"{capture.source}: only {len(bc.points)} points on the part after outlier removal")
    R = capture.T_base_camera[:3, :3]
    return replace(bc, points=cloud.to_base(capture, bc.points), normals=bc.normals @ R.T)


def fit_model(points: np.ndarray, normals: np.ndarray, toward: np.ndarray, p):
    """The surface model ``perception.surface_model`` names. ``auto``: the P-spline height field
    where the part is one (every part that was planned before), else the sheet."""
    model = p.surface_model
    if model in ("spline", "poly3"):
        return fit_surface(points, toward, model, p.knot_spacing, p.smoothing)
    from cellctl.perception.sheet import fit_sheet

    if model == "sheet":
        return fit_sheet(points, normals, p.sheet_knot_spacing, p.smoothing)
    z = principal_frame(points, toward)[:3, 2]
    beyond = np.degrees(np.arccos(np.clip(normals @ z, -1.0, 1.0))) > HEIGHT_FIELD_MAX_SLOPE + 5.0
    if beyond.mean() > 0.05:  # plainly no height field (the measured normals alone tell): none to try
        _log.info("the part is no height field: fitting a sheet", reason=f"{beyond.mean():.0%} of the measured "
                  f"normals turn more than {HEIGHT_FIELD_MAX_SLOPE + 5.0:.0f} deg from the cloud's axis")
        return fit_sheet(points, normals, p.sheet_knot_spacing, p.smoothing)
    hf = fit_surface(points, toward, "spline", p.knot_spacing, p.smoothing)
    why = height_field_problem(hf, points, normals, p)
    if why is None:
        return hf
    _log.info("the part is no height field: fitting a sheet", reason=why)
    return fit_sheet(points, normals, p.sheet_knot_spacing, p.smoothing)


def height_field_problem(surface: Surface, points: np.ndarray, normals: np.ndarray, p) -> str | None:
    """Why a height field will not do for this part (None when it will): flanks steeper than
    ``HEIGHT_FIELD_MAX_SLOPE`` from its axis over more than ``LOCAL_MISFIT_MIN_AREA`` (there a
    height field stretches a radius past what its knots follow and its normals go off by
    degrees), or a systematic misfit anywhere."""
    steep = steep_problem(surface, points)
    return steep if steep is not None else local_misfit_problem(surface, p)


def steep_problem(surface: Surface, points: np.ndarray, cell: float = 0.005) -> str | None:
    """Where the part, under the measured points, turns further from a height field's axis than it
    can follow (the model's own slope: smooth, whatever the sensor's noise)."""
    uv_all = surface.to_local(points)[:, :2]
    gu, gv = surface.field.gradient(uv_all[:, 0], uv_all[:, 1])
    angle = np.degrees(np.arctan(np.hypot(gu, gv)))
    steep = angle > HEIGHT_FIELD_MAX_SLOPE
    if not steep.any():
        return None
    uv = uv_all[steep]
    cells, inv = np.unique(np.floor(uv / cell).astype(np.int64), axis=0, return_inverse=True)
    # surface per (u, v) cell: the projected cell over the cosine of the slope there
    cos = np.maximum(np.cos(np.radians(angle[steep])), 0.05)
    area = float(cell * cell * (np.bincount(inv.ravel(), weights=1.0 / cos) / np.bincount(inv.ravel())).sum())
    if area < LOCAL_MISFIT_MIN_AREA:
        return None
    at = ", ".join(f"{c:.3f}" for c in points[steep][np.argmax(angle[steep])])
    return (f"part turning up to {angle.max():.0f} deg from the height field's axis over {area * 1e4:.0f} cm^2 "
            f"(more than {HEIGHT_FIELD_MAX_SLOPE:.0f} deg) near ({at}) m (base frame)")


def local_misfit_problem(surface, p) -> str | None:
    """Where the model leaves a systematic residual over ``fit_tolerance`` (None when nowhere)."""
    local = surface.fit.local
    if local is None:
        return None
    worst, area, at = local.worst(p.fit_tolerance)
    if area < LOCAL_MISFIT_MIN_AREA:
        return None
    where = ", ".join(f"{c:.3f}" for c in at)
    return (f"systematic residual up to {worst * 1000:.2f} mm over {area * 1e4:.1f} cm^2 near ({where}) m "
            f"(base frame), more than perception.fit_tolerance {p.fit_tolerance * 1000:.2f} mm")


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

    blocks = [_view_cloud(c, s, p) for c, s in zip(captures, segs)]
    clouds = [b.points for b in blocks]
    normals = [b.normals for b in blocks]
    reports = [b.report for b in blocks]
    t2 = time.perf_counter()
    timings["cloud"] = t2 - t1

    registrations: list[cloud.Registration | None] = [None] * len(captures)
    views_captures = list(captures)
    if len(captures) > 1:
        regs = cloud.register_views(clouds, p.icp_max_distance, p.icp_min_fitness, [c.source for c in captures],
                                    normals=normals)
        for r in regs:
            clouds[r.view] = geometry.transform_points(r.T_correction, clouds[r.view])
            normals[r.view] = normals[r.view] @ r.T_correction[:3, :3].T
            c = views_captures[r.view]
            views_captures[r.view] = replace(c, T_base_camera=r.T_correction @ c.T_base_camera)
            registrations[r.view] = r
    t3 = time.perf_counter()
    timings["fuse"] = t3 - t2

    merged, merged_n = np.vstack(clouds), np.vstack(normals)
    if len(captures) > 1:
        merged, merged_n = cloud.voxel_downsample_with(merged, p.voxel_size, merged_n, unit=(0,))
    measured = MeasuredCloud.from_views(clouds, normals, [b.footprint for b in blocks], [b.area for b in blocks],
                                        [c.T_base_camera[:3, 3] for c in views_captures], [b.noise for b in blocks])
    toward = np.mean([c.T_base_camera[:3, 3] for c in views_captures], axis=0)
    surface = fit_model(merged, merged_n, toward, p)
    t4 = time.perf_counter()
    timings["fit"] = t4 - t3

    outlines = [outline_from_mask(c, s.mask, surface) for c, s in zip(views_captures, segs)]
    domain = shapely.union_all(outlines)
    if domain.is_empty or domain.area <= 0:
        raise CaptureError("the part's outline is empty: nothing was segmented")
    surface = replace(surface, domain=domain, cloud=measured)
    timings["outline"] = time.perf_counter() - t4
    timings["total"] = time.perf_counter() - t0
    removed = sum(r.removed for r in reports)
    _log.info("surface model built", model=surface.model, views=len(captures), points=len(merged),
              outliers_removed=removed, rms_mm=round(surface.fit.rms * 1000, 3),
              max_mm=round(surface.fit.max * 1000, 3), area_m2=round(domain.area, 5),
              seconds=round(timings["total"], 3))
    views = [View(c, s, pts, r, reg) for c, s, pts, r, reg in zip(views_captures, segs, clouds, reports, registrations)]
    return Perception(surface=surface, views=views, cloud=merged, timings=timings, measured=measured)


def check_fit(surface: Surface, p) -> None:
    """Refuse to plan on a surface the cloud does not support. The test is on the residual's
    systematic part (the model failing to follow the part), not on sensor noise, and on the
    99.9th percentile rather than one stray point; and cell by cell, so a model that fits the
    flat middle of a part but not its flanks is refused too."""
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
    if surface.is_height_field and surface.cloud is not None:
        steep = steep_problem(surface, surface.cloud.points)
        if steep is not None:
            raise PlanError(f"surface model is a height field over a {steep}: its normals cannot be held to the "
                            f"beam's tolerance there ({surface.model} model); use perception.surface_model = "
                            "\"auto\" or \"sheet\"")
    local = local_misfit_problem(surface, p)
    if local is not None:  # a flank or a tight radius the model does not follow, however small on average
        raise PlanError(f"surface fit leaves a {local} ({surface.model} model): the model cannot follow the part "
                        "there (a steep flank or a tight radius); try perception.surface_model = \"auto\" or \"sheet\"")
