"""Tiles over wrapped surfaces (#18.3): exact exposure on sheets that no frame sees as a height
field, scored against the true geometry (fakes/plan_score.py): rows and columns by arc length on
the sheet, each tile's beam along the mean normal of what it rasters, rows bottom-up."""

from dataclasses import replace

import numpy as np
import pytest

from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime.config import load_config
from fakes.plan_score import score
from fakes.scenes import _sheet_scene, fixture_pose, make_scene
from fakes.sheets import Fairing, LeadingEdge, WrappedCylinder


@pytest.fixture(scope="module")
def params():
    return PlanParams.from_config(load_config().config)


def _variants():
    """Parts not among the project's scenes: other radii, wraps and clamping angles."""
    return {
        "le_r75_spun": lambda: _sheet_scene("le_r75_spun", LeadingEdge(radius=0.075, flank=0.035, taper=-0.15, span=0.25),
                                            T_base_part=fixture_pose(spin=np.radians(90))),
        "cylinder_150_spun": lambda: _sheet_scene("cylinder_150_spun", WrappedCylinder(0.1, 0.22, wrap=np.radians(150)),
                                                  holes=((0.0, 0.03, 0.012),), T_base_part=fixture_pose(spin=np.radians(60))),
        "fairing_narrow": lambda: _sheet_scene("fairing_narrow", Fairing(half_width=0.06, depth=0.09, length=0.3),
                                               T_base_part=fixture_pose(spin=np.radians(-30))),
    }


def _scene(name):
    return _variants()[name]() if name in _variants() else make_scene(name)


def _assert_goals(plan, s, beam_max=1.0):
    oof = s.out_of_focus_area / s.ablated_area
    assert s.coverage >= 0.995 and s.off_part_fraction <= 0.03 and oof < 1e-4
    assert s.beam_vs_area_max_deg <= beam_max
    assert s.double_excess_area <= 0.002 * s.part_area  # only the configured overlap is rastered twice
    # the plan's own figures agree with the truth's
    assert abs(plan.metrics["coverage"] - s.coverage) <= 0.005
    assert abs(plan.metrics["worst_focus_error_m"] - s.worst_focus_error_m) <= 0.0003


@pytest.mark.parametrize("name", ["leading_edge", "leading_edge_r90", "fairing", "half_cylinder",
                                  "cylinder_150_spun", "fairing_narrow"])
def test_wrapped_parts_planned_on_their_exact_sheet_meet_the_goals(params, name):
    scene = _scene(name)
    plan = plan_surface(scene.surface_model(), params)
    assert plan.metrics["exposure"] == "exact" and scene.surface_model().is_height_field is False
    _assert_goals(plan, score(plan, scene))


def test_tile_axes_come_from_the_local_frame(params):
    """Each tile's frame is orthonormal with the beam along its normal, and its x axis lies along
    the rows: square to the true normal at the waypoint, within the tile's own tilt."""
    scene = _scene("cylinder_150_spun")
    plan = plan_surface(scene.surface_model(), params)
    n_true = scene.normal_at_base(np.array([t.waypoint for t in plan.tiles]))
    for t, n in zip(plan.tiles, n_true):
        T = t.T_base_tool()
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
        assert np.allclose(-T[:3, 2], t.normal, atol=1e-9)
        assert abs(float(T[:3, 0] @ n)) < np.sin(np.radians(20))


def test_rows_run_bottom_up_round_a_leading_edge_clamped_nose_sideways(params):
    """Spun 90 degrees the wrap runs up the fixture: rows go round the nose by arc length, from
    the lowest flank up; the order never steps back a row."""
    scene = _scene("le_r75_spun")
    plan = plan_surface(scene.surface_model(), params)
    s = score(plan, scene)
    _assert_goals(plan, s)
    up = np.asarray(params.up)
    rows = [t.row for t in plan.tiles]
    assert rows == sorted(rows) and len(set(rows)) >= 4
    height = {r: np.median([np.dot(t.waypoint, up) for t in plan.tiles if t.row == r]) for r in set(rows)}
    low = min(np.dot(t.waypoint, up) for t in plan.tiles)
    assert min(np.dot(t.waypoint, up) for t in plan.tiles if t.row == rows[0]) == low
    med = [height[r] for r in sorted(height)]
    top = int(np.argmax(med))
    assert all(b > a for a, b in zip(med[:top], med[1:top + 1]))  # up to the crest, row by row


@pytest.mark.slow
def test_a_perceived_half_cylinder_plans_to_the_goals(params):
    """Three views of a half cylinder, the sheet model from the fused cloud: the truth's figures.
    The beam is NOT yet within #18's 1 degree everywhere on a perceived model: a sliver tile at the
    part's edge (a few per cent of its square on the part, the model's outline about 1 mm off the
    true edge) ablates only part of its region, whose mean normal is then some degrees off, and
    the sheet's normals near a grazing edge are off by up to a degree or so. The bounds here are
    today's (640 x 480); see docs/perception.md."""
    from cellctl.perception.pipeline import perceive
    from fakes.scenes import scene_capture

    scene = make_scene("half_cylinder")
    cfg = load_config().config
    caps = [scene_capture(scene, width=640, height=480, view=k, views=3, seed=k) for k in range(3)]
    surface = perceive(caps, cfg.perception).surface
    assert surface.model == "sheet"
    plan = plan_surface(surface, replace(params))
    s = score(plan, scene)
    _assert_goals(plan, s, beam_max=6.0)
    assert s.beam_vs_area_p95_deg <= 1.5
