"""The planner on synthetic scenes with known geometry, scored against the truth."""

from dataclasses import replace

import numpy as np
import pytest
import shapely

from cellctl.core import geometry
from cellctl.core.errors import PlanError
from cellctl.perception.pipeline import perceive
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime.config import load_config
from fakes.plan_score import score
from fakes.scenes import make_scene, rotate_scene, scene_capture


@pytest.fixture(scope="module")
def params():
    return PlanParams.from_config(load_config().config)


@pytest.fixture(scope="module")
def planned(params):
    cache = {}

    def get(name, **changes):
        key = (name, tuple(sorted(changes.items())))
        if key not in cache:
            scene = make_scene(name)
            cache[key] = (scene, plan_surface(scene.surface_model(), replace(params, **changes)))
        return cache[key]

    return get


SCENES = ["bent_coupon", "rotated_coupon", "saddle_panel", "steep_bend", "holes_panel", "l_panel", "dome_panel"]


@pytest.mark.parametrize("name", SCENES)
def test_plan_meets_the_targets_against_the_true_part(planned, params, name):
    scene, plan = planned(name)
    s = score(plan, scene)
    assert s.coverage >= 0.995, s
    assert s.off_part_fraction <= 0.03, s
    assert s.out_of_focus_area == 0.0, s
    assert s.beam_vs_area_max_deg <= 1.0, s
    assert all(t.focus_error <= params.depth_of_field / 2 for t in plan.tiles)


@pytest.mark.parametrize("name", ["hexagon_panel", "triangle_panel"])
def test_tiles_centred_off_a_pointed_part_keep_the_beam_on_the_true_normal(params, name):
    """Past a corner the fitted model has no data under the tile centre: the planner carries the
    part's curvature out from the paint under the tile, rather than trusting the model there."""
    scene = make_scene(name)
    surface = perceive([scene_capture(scene)], load_config().config.perception).surface
    plan = plan_surface(surface, params)
    local = scene.to_part(np.array([t.waypoint for t in plan.tiles]))
    assert not shapely.contains_xy(scene.outline, local[:, 0], local[:, 1]).all()  # some centres are off it
    s = score(plan, scene)
    assert s.beam_vs_area_max_deg <= 0.8, s
    assert s.coverage >= 0.995 and s.off_part_fraction <= 0.03, s


def test_rotated_part_takes_no_more_tiles(planned, params):
    scene = make_scene("bent_coupon")
    aligned = planned("bent_coupon")[1]
    for deg in (30, 45, 60):
        turned = plan_surface(rotate_scene(scene, deg).surface_model(), params)
        assert len(turned.tiles) <= len(aligned.tiles), deg


def test_pitch_is_measured_along_the_surface(planned, params):
    """On the steep flange the tiles keep their pitch along the surface, not in projection."""
    scene, plan = planned("steep_bend")
    flange = [t for t in plan.tiles if t.size == params.tile_size and scene.to_part(np.array([t.waypoint]))[0, 0] > 0.04]
    assert len(flange) >= 4
    rows = {}
    for t in flange:
        rows.setdefault(t.row, []).append(np.array(t.waypoint))
    gaps = [np.linalg.norm(a - b) for pts in rows.values() for a, b in zip(pts, pts[1:])]
    assert gaps and max(gaps) <= params.pitch + 1e-3


def test_holes_get_clip_polygons_that_leave_them_out(planned):
    scene, plan = planned("holes_panel")
    clipped = [t for t in plan.tiles if t.clip is not None]
    assert clipped
    hole_centre_local = np.array([[-0.05, 0.03, float(scene.surface.height(np.array(-0.05), np.array(0.03)))]])
    hole_centre = geometry.transform_points(scene.T_base_part, hole_centre_local)[0]
    from matplotlib.path import Path

    for t in plan.tiles:
        T = t.T_base_tool()
        c = T[:3, 3] + plan.focal_length * T[:3, 2]
        x, y = (hole_centre - c) @ T[:3, 0], (hole_centre - c) @ T[:3, 1]
        if abs(x) <= t.size / 2 and abs(y) <= t.size / 2:
            assert t.clip is not None, f"{t.id} covers the hole with a plain square"
            assert not Path(np.array(t.clip)).contains_point((x, y)), f"{t.id} rasters the hole"


def test_fixed_pattern_heads_get_plain_squares_and_the_metrics_say_so(planned):
    scene, plain = planned("holes_panel", clip=False)
    assert all(t.clip is None for t in plain.tiles)
    assert plain.metrics["exposure"] == "legacy"  # a plain square cannot be cut to its cell
    clipped = planned("holes_panel", exposure="legacy")[1]
    assert plain.metrics["off_part_fraction"] > 0.02
    assert clipped.metrics["off_part_fraction"] == 0.0
    assert plain.metrics["off_part_fraction_plain_squares"] == pytest.approx(clipped.metrics["off_part_fraction_plain_squares"], abs=0.01)
    assert score(plain, scene).off_part_fraction > 0.02 > score(clipped, scene).off_part_fraction


@pytest.mark.parametrize("exposure", ["exact", "legacy"])
def test_tight_bend_splits_tiles_until_they_are_in_focus(planned, params, exposure):
    scene, plan = planned("steep_bend", depth_of_field=0.002, exposure=exposure)
    split = [t for t in plan.tiles if t.size < params.tile_size]
    assert split, "the 60 mm radius knee cannot hold a 50 mm tile within 2 mm of depth"
    assert all("." in t.id for t in split)
    assert max(t.focus_error for t in plan.tiles) <= 0.001
    s = score(plan, scene)
    assert s.out_of_focus_area == 0.0 and s.coverage >= 0.995, s
    if exposure == "exact":  # the children partition their parent's cell: still no excess
        assert s.double_excess_area <= 0.02 * s.part_area, s


def test_unsplittable_tiles_are_reported_not_kept(planned, params):
    scene, plan = planned("steep_bend", clip=False)
    assert plan.rejected and all("not plannable" in r.reason for r in plan.rejected)
    assert max(t.focus_error for t in plan.tiles) <= params.depth_of_field / 2


def test_operation_points_and_beam_axes(planned, params):
    scene, plan = planned("dome_panel")
    for t in plan.tiles:
        T = t.T_base_tool()
        z = T[:3, 2]
        assert np.allclose(z, -np.array(t.normal), atol=1e-9)
        centre = T[:3, 3] + params.focal_length * z
        assert np.linalg.norm(centre - (np.array(t.waypoint) + t.focus_offset * np.array(t.normal))) < 1e-9
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)


def rows_and_order(plan):
    up = np.array([0.0, 0.0, 1.0])
    heights = {}
    for t in plan.tiles:
        heights.setdefault(t.row, []).append(np.dot(t.waypoint, up))
    return {r: np.mean(h) for r, h in heights.items()}


@pytest.mark.parametrize("name", ["bent_coupon", "rotated_coupon", "l_panel"])
def test_rows_go_bottom_up_starting_bottom_left(planned, name):
    scene, plan = planned(name)
    rows = [t.row for t in plan.tiles]
    assert rows == sorted(rows), "rows run from the lowest to the highest"
    height = rows_and_order(plan)
    ordered = [height[r] for r in sorted(height)]
    assert ordered == sorted(ordered)
    first_row = [t for t in plan.tiles if t.row == plan.tiles[0].row]
    right = np.mean([t.T_base_tool()[:3, 0] for t in plan.tiles], axis=0)
    xs = [np.dot(t.waypoint, right) for t in first_row]
    assert xs[0] == min(xs), "the first tile is the left end of the bottom row as the laser sees it"


def test_serpentine_and_raster(planned, params):
    _, snake = planned("bent_coupon")
    _, raster = planned("bent_coupon", order="raster")
    right = np.mean([t.T_base_tool()[:3, 0] for t in snake.tiles], axis=0)

    def directions(plan):
        out = []
        for r in sorted({t.row for t in plan.tiles}):
            xs = [np.dot(t.waypoint, right) for t in plan.tiles if t.row == r]
            out.append(np.sign(xs[-1] - xs[0]))
        return out

    assert directions(snake)[:4] == [1, -1, 1, -1]
    assert set(directions(raster)) == {1}

    def travel(plan):
        p = np.array([t.waypoint for t in plan.tiles])
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    assert travel(snake) < travel(raster)


def test_passes_repeat_the_order(planned):
    _, one = planned("bent_coupon")
    _, three = planned("bent_coupon", passes=3)
    n = len(one.tiles)
    assert len(three.tiles) == 3 * n
    assert [t.id for t in three.tiles[:n]] == [t.id for t in three.tiles[n:2 * n]]
    assert [t.pass_ for t in three.tiles[::n]] == [1, 2, 3]


def test_workspace_box_rejects_tiles_by_id(params):
    scene = make_scene("bent_coupon")
    surface = scene.surface_model()
    full = plan_surface(surface, params)
    zmid = float(np.median([t.pose[2] for t in full.tiles]))
    cut = plan_surface(surface, replace(params, workspace_max=(1.2, 1.2, zmid)))
    assert 0 < len(cut.rejected) < len(full.tiles)
    assert all(r.reason.startswith("unreachable: operation point") for r in cut.rejected)
    assert {r.id for r in cut.rejected}.isdisjoint({t.id for t in cut.tiles})
    assert all(t.pose[2] <= zmid for t in cut.tiles)


def test_robot_reach_check_is_used(params):
    scene = make_scene("bent_coupon")
    reach = lambda pose: "beyond the reach" if pose[1] > 0.05 else None
    plan = plan_surface(scene.surface_model(), params, reach=reach)
    assert plan.rejected and all("beyond the reach" in r.reason for r in plan.rejected)
    assert all(t.pose[1] <= 0.05 for t in plan.tiles)


def test_no_plannable_tile_is_refused(params):
    scene = make_scene("bent_coupon")
    with pytest.raises(PlanError, match="no plannable tile"):
        plan_surface(scene.surface_model(), params, reach=lambda pose: "out of reach")


def test_metrics_are_reported(planned, params):
    scene, plan = planned("l_panel")
    m = plan.metrics
    for key in ("coverage", "off_part_fraction", "ablated_twice_fraction", "worst_focus_error_m", "tiles_per_ideal",
                "part_area_m2", "off_part_fraction_plain_squares"):
        assert key in m
    assert m["part_area_m2"] == pytest.approx(scene.outline.area, rel=0.01)
    assert m["coverage"] >= 0.995
    assert 1.0 <= m["tiles_per_ideal"] < 1.5
