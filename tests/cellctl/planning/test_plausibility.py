"""Geometry that cannot be right is refused, in one line naming the capture or the key; sizes
that would cost minutes and gigabytes are refused before the work starts."""

import time
from dataclasses import replace

import numpy as np
import pytest
from shapely.geometry import box

from cellctl.core.errors import ConfigError, PlanError
from cellctl.planning import plausibility
from cellctl.planning.from_captures import plan_captures
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime.config import load_config
from fakes.scenes import Cylinder, Scene, fixture_pose, make_scene, scene_capture


@pytest.fixture(scope="module")
def cfg():
    return load_config().config


@pytest.fixture(scope="module")
def capture():
    return scene_capture(make_scene("bent_coupon"), width=640, height=480)


def test_a_plausible_scan_plans(cfg, capture):
    done = plan_captures([capture], cfg)
    assert len(done.plan.tiles) > 10


def test_an_identity_camera_pose_is_refused(cfg, capture):
    """The field trial: an identity T_base_camera planned 42 tiles with beams pointing up at the robot base."""
    bad = replace(capture, T_base_camera=np.eye(4))
    with pytest.raises(PlanError, match=r"^capture 0 .*keep_clear_radius.*T_base_camera is the identity") as err:
        plan_captures([bad], cfg)
    assert "\n" not in str(err.value)


def test_a_depth_scale_that_puts_the_part_out_of_range_is_named(cfg, capture):
    for scale in (capture.depth_scale * 1000, capture.depth_scale / 100):
        with pytest.raises(PlanError, match=r"capture 0 .*outside its rated range 0.25-9 m "
                                            r"\(camera.min_depth, camera.max_depth\): check the capture's depth_scale"):
            plan_captures([replace(capture, depth_scale=scale)], cfg)


def test_a_part_behind_the_camera_is_refused(cfg, capture):
    surface = plan_captures([capture], cfg).perception.surface
    turned = capture.T_base_camera @ np.diag([-1.0, 1.0, -1.0, 1.0])  # looking the other way
    with pytest.raises(PlanError, match=r"capture 0 .*lies behind the camera"):
        plausibility.check_part(surface, [replace(capture, T_base_camera=turned)], cfg.camera)


def test_beams_far_from_the_cameras_line_of_sight_are_refused(cfg, capture):
    plan = plan_captures([capture], cfg).plan
    # the same plan seen from a camera off to the side of the part, looking along its surface
    T = capture.T_base_camera.copy()
    side = np.array(plan.tiles[0].waypoint) + np.array([0.0, 0.6, 0.0])
    T[:3, 3] = side
    with pytest.raises(PlanError, match=r"tile r\d\dc\d\d.*deg from capture 0's line of sight.*plan.max_view_angle"):
        plausibility.check_plan(plan, cfg.limits, cfg.plan.max_view_angle, [replace(capture, T_base_camera=T)])
    plausibility.check_plan(plan, cfg.limits, cfg.plan.max_view_angle, [capture])  # as captured: fine


def test_operation_points_in_the_keep_clear_column_are_refused(cfg):
    # a part right over the robot base, facing up
    scene = Scene("over_base", Cylinder(0.6), box(-0.15, -0.1, 0.15, 0.1),
                  T_base_part=fixture_pose(centre=np.array([0.05, 0.0, 0.3]), tilt=np.radians(90)))
    plan = plan_surface(scene.surface_model(), PlanParams.from_config(cfg))
    with pytest.raises(PlanError, match=r"tile r\d\dc\d\d: its operation point .* inside limits.keep_clear_radius"):
        plausibility.check_plan(plan, cfg.limits, cfg.plan.max_view_angle)


def test_a_tile_larger_than_the_scan_heads_field_is_refused_by_config_check():
    with pytest.raises(ConfigError, match=r"laser: tile_size \(50 m\) is larger than max_field \(0.1 m\).*"
                                          r"laser.tile_size and laser.max_field are metres"):
        load_config(overrides=["laser.tile_size=50"])
    assert load_config(overrides=["laser.tile_size=0.08"]).config.laser.tile_size == 0.08


def test_a_part_needing_too_many_tiles_is_refused_at_once(cfg):
    """Millimetres typed for metres elsewhere (a tiny tile, a huge part): refused in well under a
    second, naming plan.max_tiles, not after minutes and gigabytes."""
    params = replace(PlanParams.from_config(cfg), tile_size=0.005, overlap=0.001)
    big = Scene("big", Cylinder(3.0), box(-1.0, -1.0, 1.0, 1.0)).surface_model()
    t0 = time.perf_counter()
    with pytest.raises(PlanError, match=r"needs 250000 tiles of 5 mm .* more than plan.max_tiles \(20000\)"):
        plan_surface(big, params)
    assert time.perf_counter() - t0 < 1.0
    # and the ceiling is the config's
    small = replace(PlanParams.from_config(cfg), max_tiles=10)
    with pytest.raises(PlanError, match=r"plan.max_tiles \(10\)"):
        plan_surface(make_scene("bent_coupon").surface_model(), small)


def test_the_cli_refuses_an_identity_pose_in_one_line(tmp_path, capsys, capture):
    from cellctl.cli import main
    from drivers.capture_folder import write_capture

    write_capture(replace(capture, T_base_camera=np.eye(4)), tmp_path / "cap")
    assert main(["plan", "--capture", str(tmp_path / "cap"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cellctl: error: capture 0") and "T_base_camera" in err and "\n" not in err
