"""A whole multi-layer job on the simulated paint, without robot or clock: scan, plan, fire every
tile in the coating model, rescan, inspect, rework, next layer; scored against the paint's truth.

This is what the supervisor does per layer and pass (docs/inspection.md), reduced to the pure
steps, for the benchmark and the tests: the coating model (fakes/coating.py) is the ground truth,
the renderer shows it to the same inspection code the cell runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely

from cellctl.inspection.classify import EXPOSED, REMAINS, SUBSTRATE, InspectParams, References, calibrate, observe
from cellctl.inspection.rework import inspect_pass, inspection_grid, max_clip_vertices, plan_digest
from cellctl.perception.pipeline import perceive
from cellctl.planning.planner import PlanParams, plan_surface
from fakes.coating import CoatingState, Variation, shot_from
from fakes.scenes import Scene, make_scene, scene_capture


@dataclass
class PassRecord:
    layer: str
    pass_: int
    tiles: int
    rastered_m2: float  # sum of the tiles' rastered part area (overlaps count twice)
    rastered_union_m2: float  # part area the pass rastered at least once
    bare_rastered_m2: float  # part area already bare substrate when the pass began that it rastered
    remaining_after_m2: float  # true area where this layer (or one above it) remains after the pass
    paint_after_m2: float  # true area where any paint remains after the pass
    rework_region_m2: float = 0.0  # the classified residue grown by the margin this pass covered (0: first pass)
    planned_residue_m2: float = 0.0  # classified residue the pass was planned on
    true_residue_m2: float = 0.0  # true residue when the pass was planned (this layer or above)
    true_residue_covered: float = 1.0  # ... share of it the pass rastered
    accuracy: float | None = None  # share of the part judged right after the pass
    inspect_s: float = 0.0  # capture to rework plan, seconds
    timings: dict[str, float] = field(default_factory=dict)
    fired: Any = None  # the plan this pass fired
    result: Any = None  # the inspection after it (cellctl.inspection.rework.PassResult)


@dataclass
class LoopResult:
    scene: str
    part_area_m2: float
    passes: list[PassRecord]
    final_paint_m2: float
    final_paint_fraction: float
    bare_rastered_fraction: float
    scan_s: float  # first scan: render and perception
    plan_s: float
    residue_left: dict[str, float]  # layer -> true area left at the end

    def summary(self) -> dict[str, Any]:
        passes = [{k: v for k, v in p.__dict__.items() if k not in ("fired", "result")} for p in self.passes]
        return {"scene": self.scene, "part_area_m2": self.part_area_m2, "final_paint_fraction": self.final_paint_fraction,
                "bare_rastered_fraction": self.bare_rastered_fraction, "passes": passes}


def _category(top: np.ndarray, layer: int, n: int) -> np.ndarray:
    out = np.full(top.shape, -1)
    out[(top >= 0) & (top <= layer)] = REMAINS
    out[(top > layer) & (top < n)] = EXPOSED
    out[top == n] = SUBSTRATE
    return out


def accuracy(coating: CoatingState, surface, c, layer: int | None = None) -> float:
    """Share of the true part's area whose category (this layer or above remains, a layer below
    exposed, substrate) the classification ``c`` got right. Each judged point is compared with the
    truth at that very point of the part; part area no judged point stands for (outside the
    outline perception found, say) and points not seen count as wrong."""
    n = len(coating.spec.layers)
    g = c.grid
    local = coating.scene.to_part(g.p_base)
    i, j = coating.at(local[:, 0], local[:, 1])
    on = shapely.contains_xy(coating.scene.outline, local[:, 0], local[:, 1])
    truth = _category(coating.top_layer()[i, j], c.layer if layer is None else layer, n)
    right = float(g.area[on & (c.category == truth)].sum())
    # the grid's areas come from the surface model: where they sum to more than the true part, the
    # judged points stand for all of it; where to less, the rest of the part was not judged
    return right / max(float(g.area[on].sum()), coating.part_area())


def _fire(coating: CoatingState, plan, recipe, nominal: float) -> tuple[np.ndarray, float]:
    """Raster every tile; returns per-texel raster counts and the summed rastered area."""
    count = np.zeros(coating.inside.shape, dtype=np.int32)
    total = 0.0
    for t in plan.tiles:
        shot = shot_from(t.T_base_tool(), t.size, t.clip, recipe.passes, recipe, nominal, plan.focal_length,
                         plan.depth_of_field)
        ii, jj, _ = coating.raster_mask(shot)
        np.add.at(count, (ii, jj), 1)
        total += coating.apply(shot).rastered_m2
    return count, total


def run_layers(config, scene: str | Scene = "layered_panel", stack: str | None = None, *, width: int = 1024,
               height: int = 768, noise: float = 0.0005, seed: int = 0, use_before: bool = True,
               variation: Variation | None = None, say=None) -> LoopResult:
    """The whole job on ``scene`` with ``stack`` (default process.stack, else the first stack)."""
    say = say or (lambda s: None)
    scene = make_scene(scene) if isinstance(scene, str) else scene
    if scene.coating is None:
        raise ValueError(f"scene {scene.name} carries no paint stack")
    stack = stack or config.process.stack or next(iter(config.stacks))
    recipes = config.stack_recipes(stack)
    refs = References.from_stack(config, stack)
    ip = InspectParams.from_config(config)
    pp = PlanParams.from_config(config)
    nominal = config.laser_limits.nominal_power
    coating = CoatingState(scene, scene.coating, variation or Variation.from_config(config.sim))
    n = len(coating.spec.layers)
    part_area = coating.part_area()
    k_seed = [seed]

    def capture():
        k_seed[0] += 1
        return scene_capture(scene, width=width, height=height, depth_noise=noise, seed=k_seed[0], coating=coating)

    t0 = time.perf_counter()
    before = capture()
    per = perceive([before], config.perception)
    surface = per.surface
    t1 = time.perf_counter()
    plan = plan_surface(surface, pp)
    t2 = time.perf_counter()
    grid = inspection_grid(surface, ip, pp)
    before_obs = calibrate(observe(grid, [before], ip), refs, ip) if use_before else None
    follows = {"plan": "plan.json", "sha256": plan_digest(plan)}
    records: list[PassRecord] = []
    last = before
    for k, recipe in enumerate(recipes):
        p = 1
        pending_region = pending_residue = 0.0
        if k > 0:
            r = inspect_pass(surface, [last], refs, k, ip, pp, pass_=0, follows=follows, grid=grid,
                             before_obs=before_obs, recipe=recipe.id, max_vertices=max_clip_vertices(config))
            plan = r.plan
            pending_region, pending_residue = r.residue.rework_area, r.residue.residue_area
        while plan is not None:
            top0 = coating.top_layer()
            bare0 = top0 == n
            true_res = (top0 >= 0) & (top0 <= k)
            count, total = _fire(coating, plan, recipe, nominal)
            hit = count > 0
            top1 = coating.top_layer()
            rec = PassRecord(
                layer=refs.names[k], pass_=p, tiles=len(plan.tiles), rastered_m2=total,
                rastered_union_m2=coating.area_where(hit), bare_rastered_m2=coating.area_where(hit & bare0),
                remaining_after_m2=coating.area_where((top1 >= 0) & (top1 <= k)),
                paint_after_m2=coating.area_where((top1 >= 0) & (top1 < n)),
                rework_region_m2=pending_region, planned_residue_m2=pending_residue,
                true_residue_m2=coating.area_where(true_res),
                true_residue_covered=(coating.area_where(true_res & hit) / coating.area_where(true_res)
                                      if coating.area_where(true_res) > 0 else 1.0))
            last = capture()
            t3 = time.perf_counter()
            r = inspect_pass(surface, [last], refs, k, ip, pp, pass_=p, follows=follows, grid=grid,
                             before_obs=before_obs, recipe=recipe.id, max_vertices=max_clip_vertices(config))
            rec.inspect_s = time.perf_counter() - t3
            rec.timings = r.timings
            rec.fired, rec.result = plan, r
            rec.accuracy = accuracy(coating, surface, r.residue.classification)
            records.append(rec)
            say(f"{refs.names[k]} pass {p}: {rec.tiles} tiles, left {rec.remaining_after_m2 / part_area * 100:.2f} %, "
                f"accuracy {rec.accuracy * 100:.2f} %, inspect {rec.inspect_s:.2f} s")
            plan, p = r.plan, p + 1
            pending_region, pending_residue = r.residue.rework_area, r.residue.residue_area
    top = coating.top_layer()
    paint = coating.area_where((top >= 0) & (top < n))
    left = {layer.name: coating.area_where(top == i) for i, layer in enumerate(coating.spec.layers)}
    return LoopResult(scene.name, part_area, records, paint, paint / part_area,
                      sum(r.bare_rastered_m2 for r in records) / part_area, t1 - t0, t2 - t1, left)




def run_repeat(config, scene: str | Scene = "layered_panel", stack: str | None = None, repeats: int = 1,
               variation: Variation | None = None) -> LoopResult:
    """Today's way, for comparison: each layer's recipe over the whole plan ``repeats`` times, with
    nothing looking at the result (the plan from the exact surface: only the firing differs)."""
    scene = make_scene(scene) if isinstance(scene, str) else scene
    stack = stack or config.process.stack or next(iter(config.stacks))
    recipes = config.stack_recipes(stack)
    coating = CoatingState(scene, scene.coating, variation or Variation.from_config(config.sim))
    n = len(coating.spec.layers)
    plan = plan_surface(scene.surface_model(), PlanParams.from_config(config))
    records = []
    for k, recipe in enumerate(recipes):
        for p in range(1, repeats + 1):
            bare0 = coating.top_layer() == n
            count, total = _fire(coating, plan, recipe, config.laser_limits.nominal_power)
            top1 = coating.top_layer()
            records.append(PassRecord(config.stacks[stack].layers[k].name, p, len(plan.tiles), total,
                                      coating.area_where(count > 0),
                                      coating.area_where((count > 0) & bare0),
                                      coating.area_where((top1 >= 0) & (top1 <= k)),
                                      coating.area_where((top1 >= 0) & (top1 < n))))
    top = coating.top_layer()
    paint = coating.area_where((top >= 0) & (top < n))
    area = coating.part_area()
    left = {layer.name: coating.area_where(top == i) for i, layer in enumerate(coating.spec.layers)}
    return LoopResult(scene.name, area, records, paint, paint / area, sum(r.bare_rastered_m2 for r in records) / area,
                      0.0, 0.0, left)
