"""Planner benchmark: plan quality on synthetic scenes against the true geometry, side by side
with the reference design's method; deeply curved parts scanned with proposed views, against the
truth and against the measured points; and planning time as the tile count grows.

    .venv/bin/python benches/bench_planner.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from shapely.geometry import box

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benches.reference import reference_plan  # noqa: E402
from cellctl import geometry, log  # noqa: E402
from cellctl.config import load_config  # noqa: E402
from cellctl.perception.pipeline import perceive  # noqa: E402
from cellctl.perception.surface import Surface  # noqa: E402
from cellctl.planning.planner import PlanParams, plan_surface  # noqa: E402
from fakes.plan_score import score  # noqa: E402
from fakes.scenes import Cylinder, Scene, fixture_pose, make_scene, render  # noqa: E402

SCENES = ["bent_coupon", "rotated_coupon", "saddle_panel", "steep_bend", "holes_panel", "l_panel", "ripple_coupon"]


def quality(cfg, quick: bool) -> None:
    params = PlanParams.from_config(cfg)
    header = f"{'scene':16s} {'method':10s} {'tiles':>5s} {'cover %':>8s} {'off part %':>10s} {'out of DOF %':>12s} {'beam max deg':>12s}"
    print("\n== plan quality against the true geometry (tile 50 mm, overlap 5 mm, DOF 4 mm) ==")
    print(header)
    rows = {}
    for name in SCENES[:3] if quick else SCENES:
        scene = make_scene(name)
        eye, target = scene.views()[0]
        cap = render(scene, geometry.look_at(eye, target, [0, 0, 1]))
        ours = plan_surface(perceive([cap], cfg.perception).surface, params)
        plain = plan_surface(perceive([cap], cfg.perception).surface,
                             PlanParams(**{**params.__dict__, "clip": False}))
        ref = reference_plan(cap, params.tile_size, params.overlap, params.focal_length, params.depth_of_field)
        for label, plan in (("cellctl", ours), ("plain sq.", plain), ("reference", ref)):
            s = score(plan, scene)
            oof = s.out_of_focus_area / s.ablated_area * 100 if s.ablated_area else 0.0
            print(f"{name:16s} {label:10s} {s.tiles:5d} {s.coverage * 100:8.2f} {s.off_part_fraction * 100:10.2f} "
                  f"{oof:12.2f} {s.beam_error_max_deg:12.2f}")
            rows[(name, label)] = s
    if ("rotated_coupon", "cellctl") in rows:
        a, r = rows[("bent_coupon", "cellctl")].tiles, rows[("rotated_coupon", "cellctl")].tiles
        print(f"rotated 30 deg needs {r} tiles, aligned {a}: {'OK' if r <= a else 'MORE'}")


CURVED = ["leading_edge", "leading_edge_r90", "fairing", "half_cylinder"]


def curved(cfg, quick: bool) -> None:
    """Deeply curved parts (#18): scanned with the scene's views plus the views the seen report
    proposes (as the supervisor takes them), planned with today's tiling, scored against the truth,
    beside the plan's own figures and its figures against the measured points."""
    from cellctl.perception.views import ViewParams, plan_views
    from cellctl.planning.measured import measured_figures
    from fakes.scenes import SHEET_VIEWS, intrinsics_for

    params = PlanParams.from_config(cfg)
    vp = ViewParams(**{**ViewParams.from_config(cfg).__dict__, "workspace_min": None, "workspace_max": None})
    print("\n== deeply curved parts: truth | the plan's own figures | against the measured points ==")
    print(f"{'scene':16s} {'views':>5s} {'tiles':>5s} {'cover %':>8s} {'off part %':>10s} {'out of DOF %':>12s} "
          f"{'beam/ablated deg':>16s} {'twice %':>7s} | {'cover %':>7s} {'focus mm':>8s} | {'cover %':>7s} "
          f"{'focus p99 mm':>12s} {'off %':>6s} {'tiles oof':>9s}")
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
        plan = plan_surface(r.surface, params)
        s = score(plan, scene)
        mf = measured_figures(plan.tiles, r.surface.cloud, plan.focal_length, plan.depth_of_field)
        m = plan.metrics
        oof = s.out_of_focus_area / s.ablated_area * 100 if s.ablated_area else 0.0
        print(f"{name:16s} {len(caps):5d} {s.tiles:5d} {s.coverage * 100:8.2f} {s.off_part_fraction * 100:10.2f} "
              f"{oof:12.2f} {s.beam_vs_ablated_max_deg:16.2f} {s.ablated_twice_fraction * 100:7.1f} | "
              f"{m['coverage'] * 100:7.2f} {m['worst_focus_error_m'] * 1000:8.2f} | {mf.coverage * 100:7.2f} "
              f"{mf.worst_focus_error_m * 1000:12.2f} {mf.off_part_fraction * 100:6.2f} {len(mf.tiles_out_of_focus):9d}")


def panel(width: float, height: float) -> Surface:
    """A gently curved panel's exact surface model (radius 3 m), for timing the planner alone."""
    scene = Scene("panel", Cylinder(3.0), box(-width / 2, -height / 2, width / 2, height / 2), T_base_part=fixture_pose())
    return scene.surface_model()


def timing(cfg, quick: bool) -> None:
    params = PlanParams(**{**PlanParams.from_config(cfg).__dict__, "workspace_min": None, "workspace_max": None,
                           "gap_fill": True})
    print("\n== planning time from the surface model (tile 50 mm) ==")
    print(f"{'panel':>14s} {'tiles':>7s} {'seconds':>8s} {'ms/tile':>8s}")
    sizes = [(0.5, 0.5), (1.0, 1.0), (2.0, 1.0), (4.0, 2.0)] + ([] if quick else [(6.0, 3.5), (8.0, 4.5)])
    base = None
    for w, h in sizes:
        surf = panel(w, h)
        t0 = time.perf_counter()
        plan = plan_surface(surf, params)
        dt = time.perf_counter() - t0
        n = len(plan.tiles)
        base = base or dt / n
        print(f"{w:5.1f} x {h:4.1f} m {n:7d} {dt:8.2f} {dt / n * 1000:8.3f}  (x{dt / n / base:.2f} per tile vs smallest)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    log.configure("error", "console")
    cfg = load_config().config
    quality(cfg, args.quick)
    curved(cfg, args.quick)
    timing(cfg, args.quick)


if __name__ == "__main__":
    main()
