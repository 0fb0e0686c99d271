"""Planner benchmark: plan quality on synthetic scenes against the true geometry, side by side
with the reference design's method, and planning time as the tile count grows.

    .venv/bin/python benches/bench_planner.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from shapely.geometry import box

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benches.reference import reference_plan
from cellctl.core import geometry
from cellctl.perception.pipeline import perceive
from cellctl.perception.surface import Surface
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime import log
from cellctl.runtime.config import load_config
from fakes.plan_score import score
from fakes.scenes import Cylinder, Scene, fixture_pose, make_scene, render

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
    timing(cfg, args.quick)


if __name__ == "__main__":
    main()
