"""True geometry that is no height field: sheets, their exact rays, their renders and scores."""

import numpy as np
import pytest

from cellctl.core import geometry
from cellctl.planning.plan import Plan, Tile
from fakes.plan_score import score
from fakes.scenes import SheetScene, make_scene, render, scene_capture
from fakes.sheets import Fairing, LeadingEdge, WrappedCylinder


@pytest.mark.parametrize("sheet", [LeadingEdge(radius=0.06, taper=0.2), Fairing(), WrappedCylinder(0.08, 0.3)])
def test_sheet_normals_point_out_and_derivatives_are_the_maps(sheet):
    s0, s1, t0, t1 = sheet.bounds
    rng = np.random.default_rng(0)
    s, t = rng.uniform(s0, s1, 200), rng.uniform(t0, t1, 200)
    ds, dt = sheet.derivatives(s, t)
    h = 1e-5
    assert np.allclose(ds, (sheet.point(s + h, t) - sheet.point(s - h, t)) / (2 * h), atol=1e-5)
    assert np.allclose(dt, (sheet.point(s, t + h) - sheet.point(s, t - h)) / (2 * h), atol=1e-5)
    assert sheet.normal(np.array(0.0), np.array(0.0))[2] > 0.99  # the apex faces the robot (+z)


def test_leading_edge_flanks_turn_to_the_nose_angle():
    le = LeadingEdge(radius=0.06, nose_angle=np.radians(70.0), flank=0.05)
    s0, s1, _, _ = le.bounds
    n = le.normal(np.array([s0 + 0.01, 0.0, s1 - 0.01]), np.zeros(3))
    assert np.degrees(np.arccos(n[:, 2])) == pytest.approx([70.0, 0.0, 70.0], abs=1e-6)
    # the arc's own radius: the apex's curvature is 1 / radius
    s = np.array([-1e-3, 0.0, 1e-3])
    p = le.point(s, np.zeros(3))
    k = np.linalg.norm(p[0] - 2 * p[1] + p[2]) / 1e-6
    assert k == pytest.approx(1 / 0.06, rel=1e-3)


def test_first_hits_are_exact_and_the_near_wall_hides_the_far_one():
    scene = make_scene("half_cylinder")
    c = scene.caster
    # straight through the cylinder sideways, just below its apex: two crossings, the near one counts
    o = np.array([[0.5, 0.01, -0.02], [-0.5, 0.01, -0.02]])
    d = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    t, st = c.cast(o, d)
    hit = o + t[:, None] * d
    R = scene.surface.radius
    x_expected = np.sqrt(R * R - (R - 0.02) ** 2)
    assert hit[:, 0] == pytest.approx([x_expected, -x_expected], abs=1e-9)
    assert np.allclose(scene.surface.point(st[:, 0], st[:, 1]), hit, atol=1e-9)
    # a ray through the hole in its wall (no part there) meets the inside of the far wall
    q = scene.surface.point(np.array(0.02), np.array(-0.05))
    far = scene.surface.point(np.array(-R * np.radians(60.0)), np.array(-0.05))
    d = (far - q) / np.linalg.norm(far - q)
    t, st = c.cast((q - 0.3 * d)[None, :], d[None, :])
    assert t[0] == pytest.approx(0.3 + np.linalg.norm(far - q), abs=1e-8)
    assert st[0] == pytest.approx([-R * np.radians(60.0), -0.05], abs=1e-8)


def test_a_side_view_of_a_wrapped_part_sees_one_flank_and_not_the_other():
    scene = make_scene("half_cylinder")
    cap = scene_capture(scene, width=320, height=240, view=2, views=3, depth_noise=0.0)
    i = cap.intrinsics
    v, u = np.nonzero(cap.depth > 0)
    z = cap.depth[v, u] * cap.depth_scale
    p_cam = np.stack([(u - i.ppx) / i.fx * z, (v - i.ppy) / i.fy * z, z], axis=1)
    p = geometry.transform_points(cap.T_base_camera, p_cam)
    on = scene.on_part(p, 0.001)
    st = scene.closest(p[on])
    a = np.degrees(st[:, 0] / scene.surface.radius)  # angle round the cylinder from the apex
    outside = np.sum(scene.normal_at_base(p[on]) * (cap.T_base_camera[:3, 3] - p[on]), axis=1) > 0
    assert a[outside].max() > 85.0, "the flank turned toward this view is seen to its edge"
    assert a[outside].min() > -30.0, "the far flank, past the limb, is hidden behind the part"
    inner = a[~outside]  # seen from inside: the far wall, through the hole in the near one
    assert inner.size > 0 and inner.max() < -30.0
    assert np.abs(scene.distance_to_part(p[on])).max() < 0.0003  # depth quantisation only


def test_the_renderer_still_renders_height_field_scenes_as_it_did():
    """A sheet scene is a Scene; the height-field path must not have moved."""
    scene = make_scene("bent_coupon")
    assert not isinstance(scene, SheetScene)
    eye, target = scene.views()[0]
    cap = render(scene, geometry.look_at(eye, target, (0, 0, 1)), depth_noise=0.0)
    v, u = np.nonzero(cap.depth > 0)
    i = cap.intrinsics
    z = cap.depth[v, u] * cap.depth_scale
    p = geometry.transform_points(cap.T_base_camera, np.stack([(u - i.ppx) / i.fx * z, (v - i.ppy) / i.fy * z, z], 1))
    on = scene.on_part(p, 0.001)
    assert on.sum() > 100_000 and np.abs(scene.distance_to_part(p[on])).max() < 0.0003


def _tile_at_apex(scene, size=0.05, tilt_deg=0.0, focal=0.2):
    """One tile over the half cylinder's apex, its focal plane through the apex, tilted about the
    cylinder's axis."""
    a = np.radians(tilt_deg)
    n_part = np.array([np.sin(a), 0.0, np.cos(a)])
    T_part = geometry.frame_from_z_x(np.zeros(3), -n_part, [1.0, 0.0, 0.0])
    T_part[:3, 3] = focal * n_part  # the operation point: a focal length out along the normal
    T = scene.T_base_part @ T_part
    wp = tuple(geometry.transform_points(scene.T_base_part, np.zeros((1, 3)))[0])
    tile = Tile(id="r00c00", row=0, col=0, pass_=1, size=size, waypoint=wp,
                normal=tuple(scene.T_base_part[:3, :3] @ n_part), pose=geometry.matrix_to_pose(T))
    return Plan(focal_length=focal, depth_of_field=0.004, tile_size=size, overlap=0.005, surface={},
                tiles=(tile,))


def test_scoring_a_tile_on_a_wrapped_part_against_the_truth():
    scene = make_scene("half_cylinder")
    R, dof = scene.surface.radius, 0.004
    s = score(_tile_at_apex(scene), scene, spacing=0.001, raster=0.001)
    # in focus where the cylinder stays within dof/2 of the plane through its apex
    x_focus = np.sqrt(R * R - (R - dof / 2) ** 2)
    arc = 2 * R * np.arcsin(x_focus / R)
    assert s.coverage * s.part_area == pytest.approx(arc * 0.05, rel=0.03)
    assert s.out_of_focus_area == pytest.approx((0.05 - 2 * x_focus) * 0.05, rel=0.05)
    assert s.off_part_fraction == pytest.approx(0.0, abs=1e-9)
    assert s.beam_vs_ablated_max_deg < 0.05  # symmetric about the apex: the mean normal is the apex's


def test_a_tilted_beam_is_scored_against_the_mean_normal_of_what_it_ablates():
    scene = make_scene("half_cylinder")
    s = score(_tile_at_apex(scene, tilt_deg=5.0), scene, spacing=0.001, raster=0.001)
    assert s.beam_error_max_deg == pytest.approx(5.0, abs=0.05)  # at the waypoint
    # the patch it ablates is all but symmetric about the apex: its mean normal is the apex's
    assert s.beam_vs_ablated_max_deg == pytest.approx(5.0, abs=0.2)


def test_double_exposure_counts_overlapping_tiles():
    scene = make_scene("half_cylinder")
    one = _tile_at_apex(scene)
    two = Plan(**{**one.__dict__, "tiles": one.tiles + (one.tiles[0],)})
    s1, s2 = score(one, scene), score(two, scene)
    assert s1.ablated_twice_fraction == 0.0 and s1.exposures_mean == pytest.approx(1.0)
    assert s2.ablated_twice_fraction == pytest.approx(s1.coverage, rel=1e-6)
    # (each tile's raster rays are stratified at random, so its ray count varies by a few)
    assert s2.exposures_mean == pytest.approx(2.0) and s2.rasters_per_part_area == pytest.approx(2 * s1.rasters_per_part_area, rel=0.02)
