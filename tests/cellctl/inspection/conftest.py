"""A layered panel scanned, planned and fired once with the topcoat recipe: the state every
inspection test starts from, with the simulated paint as ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from cellctl.inspection.classify import InspectParams, References, TexelGrid, observe
from cellctl.inspection.rework import inspection_grid
from cellctl.perception.pipeline import perceive
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime.config import load_config
from fakes.coating import CoatingState, Variation, fire_plan
from fakes.scenes import make_scene, scene_capture

# The goals (>= 99 % judged right, docs/inspection.md) are for the L515's 1024 x 768 and are checked
# there by the slow loop test and benches/bench_inspection.py; at 640 x 480 (1.1 mm pixels for 1 mm
# texels) these tests run in a third of the time and hold the classification to 98.5 %.
W, H = 640, 480


@dataclass
class Fired:
    config: object
    scene: object
    coating: CoatingState
    before: object
    after: object
    surface: object
    plan: object
    refs: References
    ip: InspectParams
    pp: PlanParams
    grid: TexelGrid
    before_obs: object

    def capture(self, seed: int = 7, **kw):
        return scene_capture(self.scene, width=W, height=H, seed=seed, coating=self.coating, **kw)


def fired_state(scene_name: str = "layered_panel", perceived: bool = True) -> Fired:
    """``perceived``: plan and inspect on the surface perception makes of the first scan, as the
    cell does. The scene's exact surface is quicker but lays the texels in the part's own frame,
    on the simulated paint's 1 mm grid (or half a texel off it): an alignment no real part has."""
    config = load_config().config
    scene = make_scene(scene_name)
    coating = CoatingState(scene, scene.coating, Variation.from_config(config.sim))
    before = scene_capture(scene, width=W, height=H, seed=1, coating=coating)
    surface = perceive([before], config.perception).surface if perceived else scene.surface_model()
    pp = PlanParams.from_config(config)
    plan = plan_surface(surface, pp)
    recipe = config.recipes["topcoat_std"].laser_recipe("topcoat_std")
    fire_plan(coating, plan, recipe, config.laser_limits.nominal_power)
    after = scene_capture(scene, width=W, height=H, seed=2, coating=coating)
    ip = InspectParams.from_config(config)
    grid = inspection_grid(surface, ip, pp)
    return Fired(config, scene, coating, before, after, surface, plan, References.from_stack(config, "aero_3layer"),
                 ip, pp, grid, observe(grid, [before], ip))


@pytest.fixture(scope="session")
def fired() -> Fired:
    return fired_state()
