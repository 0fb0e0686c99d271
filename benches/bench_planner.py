"""Planner benchmark: plan quality on synthetic scenes against the true geometry, today's tiling
(``plan.exposure = "legacy"``) side by side with exact exposure on the same surface models, keep-out
zones scored ray by ray, deeply curved parts scanned with proposed views (against the truth and
against the measured points), and planning time as the tile count grows.

    .venv/bin/python benches/bench_planner.py [--quick] [--overlap 0.003] [--no-timing] [--no-quality] [--no-curved]

Columns: cover = true part area ablated in focus; off = rastered area that misses the part;
DOF = rastered part area out of focus; beam = worst angle between a tile's beam and the mean
true normal of the part area it rasters; inc = worst angle between a beam and the true normal
anywhere it ablates; r/part = rastered area (tile planes) over part area; band / excess = part
area rastered twice within the configured overlap band / beyond it, % of part area;
laser s/m2 = laser-on time per square metre of part at laser.raster_rate.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Point, Polygon, box

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cellctl.core import geometry
from cellctl.perception.pipeline import perceive
from cellctl.perception.surface import Surface
from cellctl.planning.keepout import KeepOut, cast_zones
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime import log
from cellctl.runtime.config import load_config
from fakes.plan_score import score
from fakes.scenes import Bump, Cylinder, Flat, Knee, Scene, fixture_pose, make_scene, render
from fakes.scenes import Surface as TrueSurface

SCENES = ["bent_coupon", "rotated_coupon", "saddle_panel", "steep_bend", "holes_panel", "l_panel", "ripple_coupon",
          "dome_panel", "hexagon_panel", "triangle_panel"]


@dataclass(frozen=True)
class Twist(TrueSurface):
    """z = k x y: a twisted panel."""

    k: float

    def height(self, x, y):
        return self.k * np.asarray(x) * np.asarray(y)

    def gradient(self, x, y):
        shape = np.broadcast(x, y).shape
        return np.broadcast_to(self.k * np.asarray(y), shape).copy(), np.broadcast_to(self.k * np.asarray(x), shape).copy()


def _rect(w: float, h: float) -> Polygon:
    return box(-w / 2, -h / 2, w / 2, h / 2)


def doc_parts() -> list[Scene]:
    """The parts docs/planning.md lists beyond the bench's scenes (those a scene can express)."""
    r90 = fixture_pose(spin=np.radians(90))
    return [
        Scene("disc", Flat(), Point(0, 0).buffer(0.12, quad_segs=64)),
        Scene("strip_50mm_70deg", Cylinder(0.8), _rect(0.3, 0.05), T_base_part=fixture_pose(spin=np.radians(70))),
        Scene("coupon_70x50mm", Flat(), _rect(0.07, 0.05)),
        Scene("twisted_panel", Twist(0.6), _rect(0.3, 0.22)),
        Scene("concave_cylinder", Cylinder(-0.5), _rect(0.3, 0.2)),
        Scene("cross_curved_cylinder", Cylinder(0.4), _rect(0.2, 0.3), T_base_part=r90),
        Scene("fixture_vertical", Cylinder(0.6), _rect(0.3, 0.2), T_base_part=fixture_pose(tilt=0.0)),
        Scene("fixture_60deg", Cylinder(0.6), _rect(0.3, 0.2), T_base_part=fixture_pose(tilt=np.radians(60))),
        Scene("bend_upside_down", Knee(-0.03, 0.06, np.radians(50)), box(-0.17, -0.1, 0.11, 0.1),
              T_base_part=fixture_pose(spin=np.pi)),
        Scene("plate_550x380mm", Flat(), _rect(0.55, 0.38), view_distance=0.7),
        Scene("dome_two_holes", Bump(0.025, 0.07), _rect(0.32, 0.24).difference(
            shapely.union_all([Point(-0.08, 0.05).buffer(0.015), Point(0.09, -0.06).buffer(0.012)]))),
    ]


def capture_of(scene: Scene):
    eye, target = scene.views()[0]
    return render(scene, geometry.look_at(eye, target, [0, 0, 1]))


def _row(name: str, label: str, s, plan, seconds: float, rate: float) -> str:
    A = s.ablate_area or s.part_area
    oof = s.out_of_focus_area / s.ablated_area * 100 if s.ablated_area else 0.0
    laser = s.ablated_area / rate / A
    return (f"{name:22s} {label:7s} {s.tiles:5d} {s.coverage * 100:7.2f} {s.off_part_fraction * 100:6.2f} {oof:5.2f} "
            f"{s.beam_vs_area_max_deg:6.2f} {s.incidence_max_deg:5.1f} {s.rastered_per_part:6.3f} "
            f"{s.double_band_area / A * 100:6.1f} {s.double_excess_area / A * 100:7.2f} {laser:8.0f} {seconds:6.2f}")


HEADER = (f"{'scene':22s} {'method':7s} {'tiles':>5s} {'cover%':>7s} {'off%':>6s} {'DOF%':>5s} {'beam':>6s} {'inc':>5s} "
          f"{'r/part':>6s} {'band%':>6s} {'excess%':>7s} {'laser':>8s} {'plan s':>6s}")


def quality(cfg, quick: bool, overlap: float, extra: bool) -> None:
    base = replace(PlanParams.from_config(cfg), overlap=overlap)
    rate = base.raster_rate
    print(f"\n== plan quality against the true geometry (1024 x 768 capture, 0.5 mm depth noise; tile "
          f"{base.tile_size * 1000:g} mm, overlap {overlap * 1000:g} mm, DOF {base.depth_of_field * 1000:g} mm, "
          f"raster rate {rate:g} m2/s) ==")
    print("beam / inc in degrees, laser in s per m2 of part; legacy = today's tiling, exact = exact exposure")
    print(HEADER)
    scenes = [make_scene(n) for n in (SCENES[:3] if quick else SCENES)] + ([] if quick or not extra else doc_parts())
    worst = {"excess": 0.0, "beam": 0.0, "cover": 1.0, "off": 0.0, "oof": 0.0, "laser_ratio": 0.0, "double": 0.0}
    for scene in scenes:
        surface = perceive([capture_of(scene)], cfg.perception).surface
        res = {}
        for label in ("legacy", "exact"):
            t0 = time.perf_counter()
            plan = plan_surface(surface, replace(base, exposure=label))
            dt = time.perf_counter() - t0
            s = score(plan, scene)
            res[label] = s
            print(_row(scene.name, label, s, plan, dt, rate))
        e, g = res["exact"], res["legacy"]
        A = e.ablate_area
        ratio = (e.ablated_area / e.ablate_area) / (g.ablated_area / g.ablate_area)
        print(f"{'':22s} exact/legacy laser-on time per m2: {ratio:.3f} ({(1 - ratio) * 100:.1f} % less)")
        worst["excess"] = max(worst["excess"], e.double_excess_area / A)
        worst["double"] = max(worst["double"], e.double_area / A)
        worst["beam"] = max(worst["beam"], e.beam_vs_area_max_deg)
        worst["cover"] = min(worst["cover"], e.coverage)
        worst["off"] = max(worst["off"], e.off_part_fraction)
        worst["oof"] = max(worst["oof"], e.out_of_focus_area)
        worst["laser_ratio"] = max(worst["laser_ratio"], ratio)
    print(f"exact, worst over {len(scenes)} scenes: coverage {worst['cover'] * 100:.2f} %, off part {worst['off'] * 100:.2f} %, "
          f"out of focus {worst['oof'] * 1e6:.1f} mm2, double exposed {worst['double'] * 100:.1f} %, excess "
          f"{worst['excess'] * 100:.2f} % of part, beam {worst['beam']:.2f} deg, laser-on time "
          f"{(1 - worst['laser_ratio']) * 100:.1f} % below legacy at least")


def _zones_for(scene: Scene) -> list[Polygon]:
    """Two zones on the true part (its frame): a rivet-sized disc and a data plate near an edge."""
    c = scene.outline.representative_point()
    minx, miny, maxx, maxy = scene.outline.bounds
    rivet = Point(c.x + 0.3 * (maxx - c.x), c.y).buffer(0.012, quad_segs=16)
    plate = box(minx + 0.02, miny + 0.015, minx + 0.07, miny + 0.045)
    return [z.intersection(scene.outline.buffer(0.01)) for z in (rivet, plate)]


def _to_pixels(scene: Scene, capture, zone: Polygon) -> list[list[float]]:
    ring = np.asarray(zone.exterior.coords)[:-1]
    z = scene.surface.height(ring[:, 0], ring[:, 1])
    p_base = geometry.transform_points(scene.T_base_part, np.stack([ring[:, 0], ring[:, 1], z], 1))
    p_cam = geometry.transform_points(geometry.invert(capture.T_base_camera), p_base)
    i = capture.intrinsics
    return [[float(i.fx * x / w + i.ppx), float(i.fy * y / w + i.ppy)] for x, y, w in p_cam]


def keepouts(cfg, quick: bool, overlap: float) -> None:
    base = replace(PlanParams.from_config(cfg), overlap=overlap)
    margin = cfg.plan.keepout_margin
    print(f"\n== keep-out zones (a 24 mm disc drawn in the capture's pixels, a 50 x 30 mm plate in the base frame; margin "
          f"{margin * 1000:g} mm), scored ray by ray against the true part ==")
    print(f"{'scene':22s} {'method':17s} {'tiles':>5s} {'in zones mm2':>12s} {'cover rest %':>12s}")
    for name in (SCENES[:2] if quick else ["bent_coupon", "saddle_panel", "holes_panel", "l_panel", "dome_panel"]):
        scene = make_scene(name)
        cap = capture_of(scene)
        p = perceive([cap], cfg.perception)
        zones = _zones_for(scene)
        ring = np.asarray(zones[1].exterior.coords)[:-1]
        pts = geometry.transform_points(scene.T_base_part, np.stack(
            [ring[:, 0], ring[:, 1], scene.surface.height(ring[:, 0], ring[:, 1])], 1))
        given = [KeepOut(0, capture=0, pixels=tuple(map(tuple, _to_pixels(scene, cap, zones[0])))),
                 KeepOut(1, points=tuple(map(tuple, pts.tolist())))]
        on_surface = cast_zones(given, p.surface, [v.capture for v in p.views], margin)
        for label, exposure, z in (("legacy (no zones)", "legacy", ()), ("legacy", "legacy", on_surface),
                                   ("exact", "exact", on_surface)):
            plan = plan_surface(p.surface, replace(base, exposure=exposure), keepouts=z)
            s = score(plan, scene, keepouts=zones, keepout_margin=margin)
            print(f"{name:22s} {label:17s} {s.tiles:5d} {s.keepout_violation_area * 1e6:12.1f} "
                  f"{s.coverage_outside_keepouts * 100:12.2f}")


CURVED = ["leading_edge", "leading_edge_r90", "fairing", "half_cylinder"]


def curved(cfg, quick: bool, overlap: float) -> None:
    """Deeply curved parts (#18): scanned with the scene's views plus the views the seen report
    proposes (as the supervisor takes them), planned with today's tiling (legacy) and exact
    exposure, beside the reference design's plan from the first capture; each scored against the
    truth, beside the plan's own figures and its figures against the measured points."""
    from benches.reference import reference_plan
    from cellctl.perception.views import ViewParams, plan_views
    from cellctl.planning.measured import measured_figures
    from fakes.scenes import SHEET_VIEWS, intrinsics_for

    base = replace(PlanParams.from_config(cfg), overlap=overlap)
    vp = replace(ViewParams.from_config(cfg), workspace_min=None, workspace_max=None)
    print(f"\n== deeply curved parts (1024 x 768 captures, 0.5 mm depth noise; tile {base.tile_size * 1000:g} mm, "
          f"overlap {overlap * 1000:g} mm, DOF {base.depth_of_field * 1000:g} mm): truth | the plan's own figures | "
          "against the measured points ==")
    print("goals: cover >= 99.5, off <= 3, DOF 0, beam <= 1 deg; own cover within 0.5 % and worst focus within "
          "0.3 mm of the truth's; reference = the reference design's plan from the first capture")
    print(f"{'scene':17s} {'views':>5s} {'method':9s} {'tiles':>5s} {'cover%':>7s} {'off%':>6s} {'DOF%':>5s} "
          f"{'beam':>5s} {'beam95':>6s} {'inc':>5s} {'r/part':>6s} {'excess%':>7s} {'focus':>5s} | {'cover%':>7s} "
          f"{'focus':>5s} | {'cover%':>7s} {'p99':>5s} {'off%':>5s} {'oof':>3s}")
    for name in CURVED[:2] if quick else CURVED:
        scene = make_scene(name)
        n = SHEET_VIEWS.get(name, 1)
        caps = [render(scene, geometry.look_at(e, t, [0, 0, 1]), seed=k) for k, (e, t) in enumerate(scene.views(n))]
        for rnd in range(3):
            r = perceive(caps, cfg.perception)
            try:
                vplan = plan_views(r.surface, [v.capture for v in r.views], vp)
            except Exception as exc:
                print(f"{name}: {exc}")
                break
            if not vplan.proposals:
                break
            caps += [render(scene, p.T_base_camera, intrinsics_for(1024, 768), seed=10 * rnd + k + 5)
                     for k, p in enumerate(vplan.proposals)]
        plans = [("reference", reference_plan(caps[0], base.tile_size, overlap, base.focal_length,
                                              base.depth_of_field))]
        plans += [(label, plan_surface(r.surface, replace(base, exposure=label))) for label in ("legacy", "exact")]
        for label, plan in plans:
            s = score(plan, scene)
            m = plan.metrics
            oof = s.out_of_focus_area / s.ablated_area * 100 if s.ablated_area else 0.0
            excess = s.double_excess_area / s.part_area * 100
            own = (f"{m['coverage'] * 100:7.2f} {m['worst_focus_error_m'] * 1000:5.2f}" if "coverage" in m
                   else f"{'-':>7s} {'-':>5s}")
            if label == "reference":
                meas = f"{'-':>7s} {'-':>5s} {'-':>5s} {'-':>3s}"
            else:
                mf = measured_figures(plan.tiles, r.surface.cloud, plan.focal_length, plan.depth_of_field)
                meas = (f"{mf.coverage * 100:7.2f} {mf.worst_focus_error_m * 1000:5.2f} {mf.off_part_fraction * 100:5.2f} "
                        f"{len(mf.tiles_out_of_focus):3d}")
            print(f"{name:17s} {len(caps):5d} {label:9s} {s.tiles:5d} {s.coverage * 100:7.2f} "
                  f"{s.off_part_fraction * 100:6.2f} {oof:5.2f} {s.beam_vs_area_max_deg:5.2f} "
                  f"{s.beam_vs_area_p95_deg:6.2f} {s.incidence_max_deg:5.1f} {s.rastered_per_part:6.3f} {excess:7.2f} "
                  f"{s.worst_focus_error_m * 1000:5.2f} | {own} | {meas}")


def panel(width: float, height: float) -> Surface:
    """A gently curved panel's exact surface model (radius 3 m, or its width for a larger one: a
    fuselage skin, not a half-pipe), for timing the planner alone."""
    radius = max(3.0, width, height)
    scene = Scene("panel", Cylinder(radius), box(-width / 2, -height / 2, width / 2, height / 2),
                  T_base_part=fixture_pose())
    return scene.surface_model()


def timing(cfg, quick: bool, overlap: float, repeat: int) -> None:
    params = replace(PlanParams.from_config(cfg), workspace_min=None, workspace_max=None, overlap=overlap,
                     max_tiles=200_000)
    pitch = params.pitch
    targets = [150, 1000, 5000] + ([] if quick else [20000])
    print(f"\n== planning time from the surface model (tile {params.tile_size * 1000:g} mm, overlap {overlap * 1000:g} mm; "
          f"legacy and exact on the same panel, alternating, best of {repeat}: the machine is shared; cpu = the "
          f"process's CPU seconds, what a quiet machine would take) ==")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'panel':>14s} {'method':>7s} {'tiles':>7s} {'seconds':>8s} {'cpu s':>7s} {'ms/tile':>8s} {'growth':>7s}  "
          "exact/legacy (wall, cpu)")
    plan_surface(panel(0.3, 0.3), params)  # imports and first calls out of the way
    first: dict[str, float] = {}
    for n in targets:
        side = float(np.sqrt(n)) * pitch
        surf = panel(side, side)
        best = {"legacy": np.inf, "exact": np.inf}
        cpu = {"legacy": np.inf, "exact": np.inf}
        count = {}
        for _ in range(repeat if n <= 5000 else max(1, repeat - 1)):
            for label in ("legacy", "exact"):
                t0, c0 = time.perf_counter(), time.process_time()
                plan = plan_surface(surf, replace(params, exposure=label))
                best[label] = min(best[label], time.perf_counter() - t0)
                cpu[label] = min(cpu[label], time.process_time() - c0)
                count[label] = len(plan.tiles)
        for label in ("legacy", "exact"):
            dt, k = best[label], count[label]
            first.setdefault(label, cpu[label] / k)
            print(f"{side:5.2f} x {side:4.2f} m {label:>7s} {k:7d} {dt:8.2f} {cpu[label]:7.2f} {cpu[label] / k * 1000:8.3f} "
                  f"{cpu[label] / k / first[label]:6.2f}x" + (
                      f"  {best['exact'] / best['legacy']:.2f}, {cpu['exact'] / cpu['legacy']:.2f}" if label == "exact" else ""))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--overlap", type=float, default=0.003, help="plan.overlap for every run (default 3 mm)")
    ap.add_argument("--no-quality", action="store_true")
    ap.add_argument("--no-timing", action="store_true")
    ap.add_argument("--no-curved", action="store_true", help="skip the deeply curved parts (#18)")
    ap.add_argument("--no-extra", action="store_true", help="skip the docs/planning.md parts")
    ap.add_argument("--repeat", type=int, default=3, help="timing: best of this many runs (default 3)")
    args = ap.parse_args()
    log.configure("error", "console")
    cfg = load_config().config
    if not args.no_quality:
        quality(cfg, args.quick, args.overlap, not args.no_extra)
        keepouts(cfg, args.quick, args.overlap)
    if not args.no_curved:
        curved(cfg, args.quick, args.overlap)
    if not args.no_timing:
        timing(cfg, args.quick, args.overlap, args.repeat)


if __name__ == "__main__":
    main()
