import numpy as np
import pytest

from cellctl.core import geometry
from cellctl.core.errors import CaptureError
from cellctl.perception import cloud


def test_deprojection_is_the_pinhole_model(capture_of):
    scene, cap = capture_of("flat_coupon", 320, 240, noise=0.0)
    mask = np.zeros(cap.depth.shape, dtype=bool)
    mask[120, 160] = mask[100, 200] = True
    pts = cloud.deproject(cap, mask, erode=0)
    i = cap.intrinsics
    for (x, y, z), (u, v) in zip(pts, [(200, 100), (160, 120)]):
        assert z == pytest.approx(cap.depth[v, u] * cap.depth_scale)
        assert x == pytest.approx((u - i.ppx) / i.fx * z) and y == pytest.approx((v - i.ppy) / i.fy * z)
    base = cloud.to_base(cap, pts)
    local = scene.to_part(base)
    assert np.abs(local[:, 2] - scene.surface.height(local[:, 0], local[:, 1])).max() < 0.0005


def test_outlier_removal_drops_speckle_and_counts_it(capture_of):
    from cellctl.perception.segment import segment

    scene, cap = capture_of("ripple_coupon", 640, 480)
    pts, report = cloud.block_cloud(cap, segment(cap).mask, 0.002)
    assert report.before == len(pts) + report.removed and report.removed > 0
    local = scene.to_part(cloud.to_base(cap, pts))
    off = np.abs(local[:, 2] - scene.surface.height(local[:, 0], local[:, 1]))
    assert off.max() < 0.003, "speckle 5-30 mm off the paint is gone"


def test_outlier_removal_keeps_sparse_oblique_areas(capture_of):
    """A flange at 50 degrees has fewer points per area; it must not be thinned as outliers."""
    from cellctl.perception.segment import segment

    scene, cap = capture_of("steep_bend", 640, 480)
    mask = segment(cap).mask
    pts, report = cloud.block_cloud(cap, mask, 0.002)
    assert report.removed < 0.03 * report.before
    x = scene.to_part(cloud.to_base(cap, pts))[:, 0]
    pixels = scene.to_part(cloud.to_base(cap, cloud.deproject(cap, mask)))[:, 0]
    # blocks are pixel blocks: the far flange keeps the share of the cloud its pixels have
    assert (x > 0.08).mean() > 0.9 * (pixels > 0.08).mean()


def test_voxel_downsample_averages():
    pts = np.array([[0.0001, 0.0001, 0.0], [0.0003, 0.0001, 0.0], [0.0105, 0.0, 0.0]])
    out = cloud.voxel_downsample(pts, 0.001)
    assert len(out) == 2
    assert np.allclose(sorted(out[:, 0]), [0.0002, 0.0105])


@pytest.mark.parametrize("scene_name, pinned", [("dome_panel", True), ("bent_coupon", False)])
def test_icp_refines_a_view_off_by_millimetres(capture_of, scene_name, pinned):
    """A dome pins all six degrees of freedom; a cylinder lets ICP slide along its axis, where the
    robot's pose must stay. Either way the fused views lie on the surface again."""
    from cellctl.perception.segment import segment

    scene, a = capture_of(scene_name, 320, 240, view=0, views=2)
    _, b = capture_of(scene_name, 320, 240, view=1, views=2)
    clouds = [cloud.to_base(c, cloud.deproject(c, segment(c).mask)) for c in (a, b)]
    dT = geometry.pose_to_matrix([0.003, -0.002, 0.002, 0.004, -0.003, 0.002])
    moved = geometry.transform_points(dT, clouds[1])
    regs = cloud.register_views([clouds[0], moved], max_distance=0.01, min_fitness=0.5)
    fixed = geometry.transform_points(regs[1].T_correction, moved)

    def off_surface(p):
        loc = scene.to_part(p)
        return float(np.median(np.abs(loc[:, 2] - scene.surface.height(loc[:, 0], loc[:, 1]))))

    assert regs[1].fitness > 0.9 and regs[1].rmse < 0.002
    floor = off_surface(clouds[1])  # the view where the robot really was: sensor noise only
    assert off_surface(moved) > 1.3 * floor
    assert off_surface(fixed) < 1.15 * floor
    before = np.median(np.linalg.norm(moved - clouds[1], axis=1))
    after = np.median(np.linalg.norm(fixed - clouds[1], axis=1))
    if pinned:
        assert after < 0.25 * before, (before, after)
    else:
        assert after < 1.2 * before, "an unobservable slide must not make the robot's pose worse"


def test_view_that_does_not_register_is_an_error_naming_it(capture_of):
    _, a = capture_of("bent_coupon", 320, 240)
    from cellctl.perception.segment import segment

    c0 = cloud.to_base(a, cloud.deproject(a, segment(a).mask))
    far = c0 + np.array([0.5, 0.0, 0.0])
    with pytest.raises(CaptureError, match=r"views/1: view does not register .*ICP fitness 0.00"):
        cloud.register_views([c0, far], 0.01, 0.5, ["views/0", "views/1"])


def test_grid_normals_and_footprints(capture_of):
    """Each block's normal (from the plane of the blocks around it) points out of the part, toward
    its camera, along the true normal; its footprint stretches with the incidence."""
    from cellctl.perception.segment import segment

    scene, cap = capture_of("steep_bend", 640, 480)
    bc = cloud.block_cloud_full(cap, segment(cap).mask, 0.002)
    assert len(bc.points) == len(bc.normals) == len(bc.footprint) == len(bc.area)
    p = cloud.to_base(cap, bc.points)
    n = bc.normals @ cap.T_base_camera[:3, :3].T
    ang = np.degrees(np.arccos(np.clip(np.sum(n * scene.normal_at_base(p), axis=1), -1.0, 1.0)))
    assert np.percentile(ang, 90) < 3.0
    x = scene.to_part(p)[:, 0]
    flat, flange = bc.footprint[x < -0.06], bc.footprint[x > 0.06]  # flange at 50 degrees
    assert np.median(flange) > 1.3 * np.median(flat)
    assert 0.0001 < bc.noise < 0.001
