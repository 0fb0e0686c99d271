"""Re-registration of a re-clamped part against the simulated world's truth."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.calibration.errors import RegistrationRefused
from cellctl.calibration.reregister import move_tiles, register_plan
from cellctl.core import geometry
from cellctl.perception.pipeline import perceive
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime.config import load_config
from fakes.compose import open_configured
from fakes.fixture import Fixture
from fakes.scenes import L515_DEPTH_SCALE, intrinsics_for, make_scene, render

# re-clamped overnight: 10 mm across and along the fixture, 3 degrees about the part's normal and a little tilt
RECLAMP = geometry.pose_to_matrix([0.007, -0.0065, 0.0025, 0.004, -0.006, np.radians(3.0)])


def _scan(config, camera):
    caps = [camera.capture(geometry.look_at(v.eye, v.target, config.up), 5.0) for v in config.camera.views]
    return perceive(caps, config.perception)


@pytest.fixture(scope="module", params=["bent_coupon", pytest.param("holes_panel", marks=pytest.mark.slow)])
def job(request):
    config = load_config(None, [f"sim.scene={request.param}", "sim.depth_noise=0.0005"]).config
    camera = open_configured("camera", config)
    world = camera.world
    first = _scan(config, camera)
    plan = plan_surface(first.surface, PlanParams.from_config(config))
    T_part_before = world.scene.T_base_part.copy()
    Fixture.of(world).reclamp(RECLAMP)
    second = _scan(config, camera)
    T_true = world.scene.T_base_part @ geometry.invert(T_part_before)  # base frame: where each part point went
    return config, plan, second, T_true


def test_every_remaining_tile_lands_within_half_a_millimetre_of_where_it_belongs(job):
    config, plan, scan, T_true = job
    moved_mm = np.linalg.norm(RECLAMP[:3, 3]) * 1000
    assert moved_mm == pytest.approx(10.0, abs=0.3)
    done = {(t.id, t.pass_) for t in plan.tiles[:8]}
    reg = register_plan(plan, scan.surface)
    moved = move_tiles(plan, reg, done)
    assert reg.rotation == pytest.approx(3.0, abs=0.4) and reg.fitness > 0.95
    worst = 0.0
    for old, new in zip(plan.tiles, moved.tiles):
        if (old.id, old.pass_) in done:
            assert new == old  # done tiles keep their record
            continue
        # where the tile's point on the part went, and where its focal point must now be
        belongs = geometry.transform_points(T_true, np.array([old.waypoint]))[0]
        worst = max(worst, float(np.linalg.norm(np.array(new.waypoint) - belongs)))
        f_old = old.T_base_tool() @ np.r_[0, 0, plan.focal_length + old.focus_offset, 1]
        f_new = new.T_base_tool() @ np.r_[0, 0, plan.focal_length + old.focus_offset, 1]
        assert np.linalg.norm(f_new[:3] - (T_true @ f_old)[:3]) < 0.0005
        beam = np.degrees(np.arccos(np.clip(new.T_base_tool()[:3, 2] @ (T_true[:3, :3] @ old.T_base_tool()[:3, 2]), -1, 1)))
        assert beam < 0.1
    assert worst < 0.0005, f"{worst * 1000:.3f} mm"
    assert moved.meta["reregistration"]["fitness"] == pytest.approx(reg.fitness, abs=1e-4)
    # without re-registration every remaining tile would be off by millimetres
    off = [np.linalg.norm(np.array(t.waypoint) - geometry.transform_points(T_true, np.array([t.waypoint]))[0])
           for t in plan.tiles]
    assert min(off) > 0.003


def test_another_part_is_refused_by_name(job):
    config, plan, _, _ = job
    other = make_scene("hexagon_panel")
    cap = render(other, geometry.look_at(config.camera.views[0].eye, config.camera.views[0].target, config.up),
                 intrinsics_for(config.camera.width, config.camera.height), L515_DEPTH_SCALE, 0.0005)
    scan = perceive([cap], config.perception)
    with pytest.raises(RegistrationRefused, match="re-registration refused: .* is it the same part"):
        register_plan(plan, scan.surface)
