"""Rework plans from an inspection, scored against the simulated paint: they cover the true
residue, raster little more than residue plus margin, and stop when nothing is left or the
layer's passes are used up."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from cellctl.inspection.rework import fit_clip, inspect_pass, plan_digest, reduce_outward, rework_plan, trim_overlaps
from cellctl.planning.plan import plan_from_json
from fakes.coating import fire_plan, shot_from


def rastered(coating, plan, recipe, nominal):
    hit = np.zeros(coating.inside.shape, dtype=np.int32)
    for t in plan.tiles:
        ii, jj, _ = coating.raster_mask(shot_from(t.T_base_tool(), t.size, t.clip, 1, recipe, nominal,
                                                  plan.focal_length, plan.depth_of_field))
        np.add.at(hit, (ii, jj), 1)
    return hit


@pytest.fixture(scope="module")
def inspected(fired):
    follows = {"plan": "plan.json", "sha256": plan_digest(fired.plan)}
    return inspect_pass(fired.surface, [fired.after], fired.refs, 0, fired.ip, fired.pp, pass_=1,
                        follows=follows, grid=fired.grid, before_obs=fired.before_obs, recipe="topcoat_std@1")


def test_the_rework_plan_is_a_plan_file_that_says_what_it_follows(fired, inspected):
    plan = inspected.plan
    assert plan is not None and not inspected.final
    assert plan.kind == "rework" and plan.follows["sha256"] == plan_digest(fired.plan)
    assert all(t.id.startswith("L0P2.") for t in plan.tiles)
    assert plan.meta["layer"] == "topcoat" and plan.meta["pass"] == 2 and plan.meta["recipe"] == "topcoat_std@1"
    again = plan_from_json(plan.to_json())
    assert again.kind == "rework" and again.follows == plan.follows and len(again.tiles) == len(plan.tiles)
    # the plan carries the part's outline, so the next inspection judges the whole part again
    assert shapely.Polygon(np.asarray(plan.outline[0])[:, :2]).area == pytest.approx(
        shapely.Polygon(np.asarray(fired.plan.outline[0])[:, :2]).area, rel=1e-3)


def test_it_covers_the_true_residue_and_rasters_little_else(fired, inspected):
    c, recipe = fired.coating, fired.config.recipes["topcoat_std"].laser_recipe("topcoat_std")
    hit = rastered(c, inspected.plan, recipe, 100.0) > 0
    top = c.top_layer()
    residue = top == 0
    assert c.area_where(residue) > 0.03 * c.part_area()
    covered = c.area_where(residue & hit) / c.area_where(residue)
    assert covered >= 0.995
    region = inspected.residue.rework_area
    assert inspected.plan.metrics["ablated_area_m2"] <= 1.5 * region
    assert max(len(t.clip) for t in inspected.plan.tiles if t.clip) <= 32  # what the scan head holds
    # what it rasters beyond residue plus margin (plus the planner's edge margin and a texel)
    reach = fired.ip.margin + fired.pp.edge_margin + 1.5 * fired.ip.texel
    far = hit & ~_near(c, fired.scene, residue, reach)
    assert c.area_where(far) <= 0.01 * c.area_where(hit)


def _near(c, scene, mask, distance):
    from scipy import ndimage

    d = ndimage.distance_transform_edt(~mask) * c.texel
    return d <= distance


def test_trimming_keeps_every_texel_of_the_region_under_a_tile(fired, inspected):
    res = inspected.residue
    untrimmed = rework_plan(fired.surface, res, fired.pp, follows={}, layer="topcoat", layer_index=0, pass_=2,
                            trim=False)
    trimmed = trim_overlaps(untrimmed, fired.surface, res.classification.grid, res.rework, fired.pp.overlap)
    # the planner's own partition already clips shared edges to the overlap (#14): trimming only
    # takes off what scattered residue adds, and never adds area
    assert sum(t.area for t in trimmed.tiles) <= sum(t.area for t in untrimmed.tiles) + 1e-9
    g = res.classification.grid
    inside = shapely.contains_xy(res.rework.buffer(-fired.ip.texel), g.uv[:, 0], g.uv[:, 1])
    held = np.zeros(len(g.uv), bool)
    for t in trimmed.tiles:
        T = t.T_base_tool()
        d = g.p_base - np.asarray(t.waypoint)
        x, y = d @ T[:3, 0], d @ T[:3, 1]
        poly = shapely.box(-t.size / 2, -t.size / 2, t.size / 2, t.size / 2) if t.clip is None else shapely.Polygon(t.clip)
        held |= shapely.contains_xy(poly.buffer(1e-6), x, y)
    assert held[inside].all()


def test_after_the_rework_nothing_is_left_and_the_loop_ends(fired, inspected):
    c = fired.coating.copy()
    recipe = fired.config.recipes["topcoat_std"].laser_recipe("topcoat_std")
    fire_plan(c, inspected.plan, recipe, 100.0)
    left = c.area_where(c.top_layer() == 0) / c.part_area()
    assert left < 0.002
    from fakes.scenes import scene_capture

    cap = scene_capture(fired.scene, width=640, height=480, seed=5, coating=c)
    r = inspect_pass(fired.surface, [cap], fired.refs, 0, fired.ip, fired.pp, pass_=2, follows={},
                     grid=fired.grid, before_obs=fired.before_obs)
    assert r.residue.residue_area <= 0.003 * r.residue.part_area
    assert r.final == (r.plan is None)
    # past the last pass: whatever is judged left is reported, never planned
    last = inspect_pass(fired.surface, [fired.after], fired.refs, 0, fired.ip, fired.pp,
                        pass_=fired.ip.max_rework_passes + 1, follows={}, grid=fired.grid, before_obs=fired.before_obs)
    assert last.final and last.plan is None and last.residue.residue_area > 0.03 * last.residue.part_area


def test_the_next_layers_first_pass_covers_what_is_left_of_it(fired):
    r = inspect_pass(fired.surface, [fired.after], fired.refs, 1, fired.ip, fired.pp, pass_=0, follows={},
                     grid=fired.grid, before_obs=fired.before_obs)
    assert r.plan is not None and r.plan.meta["layer"] == "primer" and r.plan.meta["pass"] == 1
    assert r.residue.residue_area > 0.9 * r.residue.part_area  # topcoat residue and primer: nearly all of it
    assert all(t.id.startswith("L1P1.") for t in r.plan.tiles)


def test_clip_polygons_are_reduced_outward_to_the_corners_a_head_holds():
    rng = np.random.default_rng(4)
    a = np.sort(rng.uniform(0, 2 * np.pi, 90))
    r = 0.012 + 0.006 * rng.uniform(0, 1, 90)  # a ragged blob of 90 corners
    ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    blob = shapely.Polygon(ring)
    assert blob.is_valid
    small = shapely.Polygon(reduce_outward(ring, 24))
    assert len(small.exterior.coords) - 1 <= 24 and small.is_valid
    assert small.buffer(1e-12).covers(blob)
    hull = blob.convex_hull
    assert small.area <= hull.area + 1e-12  # never worse than the hull
    square = shapely.box(-0.025, -0.025, 0.025, 0.025)
    dot = shapely.Point(0.02, 0.02).buffer(0.003, quad_segs=16)
    two = shapely.union_all([blob, dot])
    fitted = fit_clip(two, square, 32, 0.001)
    assert fitted.buffer(1e-9).covers(two) and fitted.within(square.buffer(1e-9))
    from cellctl.planning.planner import keyhole

    assert len(keyhole(fitted)) <= 32
    assert fitted.area <= 1.01 * shapely.union_all([blob.convex_hull, dot.convex_hull]).area  # two pieces kept
