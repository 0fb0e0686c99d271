"""Exact exposure: every point of the part rastered once, plus the configured overlap band, and
each tile's beam along what it rasters; scored against the true geometry."""

from dataclasses import replace

import numpy as np
import pytest

from cellctl.planning import partition
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime.config import load_config
from fakes.plan_score import score
from fakes.scenes import make_scene


@pytest.fixture(scope="module")
def params():
    # the setting: 50 mm tiles, 3 mm overlap
    return replace(PlanParams.from_config(load_config().config), overlap=0.003)


@pytest.fixture(scope="module")
def planned(params):
    cache = {}

    def get(name, **changes):
        key = (name, tuple(sorted(changes.items())))
        if key not in cache:
            scene = make_scene(name)
            plan = plan_surface(scene.surface_model(), replace(params, **changes))
            cache[key] = (scene, plan, score(plan, scene))
        return cache[key]

    return get


SCENES = ["bent_coupon", "saddle_panel", "steep_bend", "holes_panel", "l_panel", "dome_panel"]


@pytest.mark.parametrize("name", SCENES)
def test_only_the_configured_overlap_is_rastered_twice(planned, name):
    scene, plan, s = planned(name)
    assert s.double_excess_area <= 0.02 * s.part_area, s
    assert s.double_area <= 0.15 * s.part_area, s
    assert s.coverage >= 0.995 and s.off_part_fraction <= 0.03 and s.out_of_focus_area == 0.0, s
    # the plan says the same of itself, against its own model
    m = plan.metrics
    assert m["exposure"] == "exact"
    assert m["double_exposed_excess_fraction"] <= 0.02
    assert m["double_exposed_band_fraction"] == pytest.approx(s.double_band_area / s.part_area, abs=0.03)


@pytest.mark.parametrize("name", ["bent_coupon", "holes_panel"])
def test_todays_tiling_rasters_far_more_than_the_overlap(planned, name):
    """The baseline the goals are measured against: flush rows overlap by much more than 3 mm."""
    _, _, legacy = planned(name, exposure="legacy")
    _, _, exact = planned(name)
    assert legacy.double_excess_area > 0.1 * legacy.part_area
    # laser-on time follows the rastered area: at least 20 % less
    assert exact.rastered_per_part <= 0.8 * legacy.rastered_per_part, (exact.rastered_per_part, legacy.rastered_per_part)


def test_inner_tiles_are_plain_squares_one_pitch_apart(planned, params):
    scene, plan, _ = planned("l_panel")  # flat: the arc length is the distance
    plain = [t for t in plan.tiles if t.clip is None]
    assert len(plain) >= 10
    assert all(t.size == pytest.approx(params.tile_size) for t in plain)
    by_row = {}
    for t in plan.tiles:
        by_row.setdefault(t.row, []).append(t)
    gaps = [np.linalg.norm(np.subtract(a.waypoint, b.waypoint)) for row in by_row.values()
            for a, b in zip(row, row[1:]) if a.clip is None and b.clip is None]
    assert gaps and np.allclose(gaps, params.pitch, atol=1e-4)


def test_laser_time_and_raster_areas_in_the_plan(planned, params):
    _, plan, s = planned("holes_panel")
    m = plan.metrics
    rastered = sum(t.raster_area for t in plan.tiles if t.pass_ == 1)
    assert m["rastered_area_m2"] == pytest.approx(rastered, rel=1e-4)
    assert m["rastered_area_m2"] == pytest.approx(s.ablated_area, rel=0.02)  # what the true raster sweeps
    assert m["laser_on_s"] == pytest.approx(rastered * params.passes / params.raster_rate, rel=1e-3)
    clipped = [t for t in plan.tiles if t.clip is not None]
    assert clipped and all(t.raster_area < t.size**2 for t in clipped)
    assert all(t.raster_area == pytest.approx(t.size**2) for t in plan.tiles if t.clip is None)


@pytest.mark.parametrize("name", ["dome_panel", "saddle_panel", "steep_bend", "hexagon_panel", "triangle_panel"])
def test_beam_along_the_mean_normal_of_what_the_tile_rasters(planned, name):
    scene, plan, s = planned(name)
    assert s.beam_vs_area_max_deg <= 1.0, s
    # and the focal plane midway across what it rasters: nothing out of focus
    assert s.out_of_focus_area == 0.0


def test_edge_tiles_of_a_dome_take_the_beam_of_their_own_area(planned):
    """Today an edge tile's beam follows the normal at its centre, off the area it ablates."""
    _, _, legacy = planned("dome_panel", exposure="legacy")
    _, _, exact = planned("dome_panel")
    assert exact.beam_vs_area_max_deg < 0.5 * legacy.beam_vs_area_max_deg


def test_cells_partition_the_part(params):
    """The ungrown cells tile the part with no gap and no overlap; grown, they overlap by the band."""
    scene = make_scene("saddle_panel")
    surf = scene.surface_model()
    s_dir, t_dir = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    grid = partition.build_grid(surf, surf.domain, params.tile_size, s_dir, t_dir)
    cells, _ = partition.lay_cells(grid, surf.domain, params.tile_size, params.overlap)
    import shapely

    own = shapely.intersection(partition.grid_polygons(grid, cells, 0.0), surf.domain)
    area = float(surf.domain.area)
    assert float(shapely.area(own).sum()) == pytest.approx(area, rel=2e-3)  # no overlap
    assert shapely.union_all(own).area == pytest.approx(area, rel=2e-3)  # no gap
    grown = shapely.intersection(partition.grid_polygons(grid, cells, params.overlap / 2), surf.domain)
    extra = float(shapely.area(grown).sum()) - area
    assert 0.08 * area < extra < 0.15 * area  # the band: overlap / pitch of each shared edge
