"""A plan's figures against the measured points, so a wrong model cannot vouch for itself (#18.4)."""

from dataclasses import replace

import pytest
from shapely.geometry import box

from cellctl.perception.pipeline import perceive
from cellctl.planning.measured import measured_figures, with_measured_figures
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime.config import load_config
from fakes.plan_score import score
from fakes.scenes import make_scene, scene_capture


@pytest.fixture(scope="module")
def cfg():
    return load_config().config


@pytest.fixture(scope="module")
def coupon(cfg):
    scene = make_scene("bent_coupon")
    r = perceive([scene_capture(scene, width=640, height=480)], cfg.perception)
    return scene, r.surface


def test_a_good_plan_measures_as_planned(cfg, coupon):
    scene, surface = coupon
    plan = plan_surface(surface, PlanParams.from_config(cfg))
    f = measured_figures(plan.tiles, surface.cloud, plan.focal_length, plan.depth_of_field)
    assert f.coverage > 0.995 and f.out_of_focus_fraction == 0.0 and f.tiles_out_of_focus == ()
    assert f.worst_focus_error_m < plan.depth_of_field / 2
    assert f.off_part_fraction < 0.01
    assert len(f.tiles) == len([t for t in plan.tiles if t.pass_ == 1])
    m = with_measured_figures(plan, surface.cloud).metrics
    assert m["measured"]["coverage"] == round(f.coverage, 5) and m["measured"]["tiles_out_of_focus"] == 0
    assert m["measured_tiles_out_of_focus"] == []


def test_a_model_off_by_4_mm_is_caught_by_the_data(cfg, coupon):
    """Planned on a model 4 mm proud of the real part, the plan's own figures say all is in
    focus; the measured points say every tile misses its depth of field (by more than their
    noise allows)."""
    scene, surface = coupon
    T = scene.T_base_part.copy()
    T[:3, 3] += 0.004 * T[:3, 2]
    wrong = scene.with_pose(T).surface_model()
    plan = plan_surface(wrong, PlanParams.from_config(cfg))
    assert plan.metrics["worst_focus_error_m"] < plan.depth_of_field / 2 and plan.metrics["coverage"] > 0.99
    f = measured_figures(plan.tiles, surface.cloud, plan.focal_length, plan.depth_of_field)
    assert f.out_of_focus_fraction > 0.9 and f.coverage < 0.1
    assert f.worst_focus_error_m > 0.0035
    assert len(f.tiles_out_of_focus) == len(plan.tiles)


def test_a_model_wider_than_the_part_rasters_where_nothing_was_measured(cfg, coupon):
    scene, surface = coupon
    wider = replace(scene, outline=box(-0.19, -0.1, 0.19, 0.1))  # 40 mm of part that is not there, each side
    plan = plan_surface(wider.surface_model(), PlanParams.from_config(cfg))
    f = measured_figures(plan.tiles, surface.cloud, plan.focal_length, plan.depth_of_field)
    assert plan.metrics["off_part_fraction"] < 0.01  # the plan believes its outline
    extra = 2 * 0.04 / 0.38
    assert f.off_part_fraction == pytest.approx(extra, rel=0.25)


@pytest.mark.slow  # 7 s; the measured figures are also tested on a model proud of the part
def test_measured_figures_on_a_wrapped_part(cfg):
    scene = make_scene("half_cylinder")
    caps = [scene_capture(scene, width=640, height=480, view=k, views=3, seed=k) for k in range(3)]
    surface = perceive(caps, cfg.perception).surface
    plan = plan_surface(surface, PlanParams.from_config(cfg))
    f = measured_figures(plan.tiles, surface.cloud, plan.focal_length, plan.depth_of_field)
    # whatever this round's tiling does on a wrapped part, the data's figures are the truth's
    truth = score(plan, scene)
    assert f.coverage == pytest.approx(truth.coverage, abs=0.01)
    worst = max(f.tiles, key=lambda m: m.focus_error_p99)
    assert f.worst_focus_error_m == worst.focus_error_p99
    assert set(f.tiles_out_of_focus) == {m.id for m in f.tiles if m.focus_excess_p99 > plan.depth_of_field / 2}
