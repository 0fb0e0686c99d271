"""Standoff checks against the simulated part's truth: the pure check and correction, with the fake
distance sensors reading the part where it really is after it was bumped."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.calibration.standoff import (
    SensorGeometry,
    StandoffWatch,
    check_tile,
    correct,
    expected_on_local,
    expected_on_plane,
    expected_on_surface,
    local_surface,
    stuck_sensors,
)
from cellctl.core import geometry
from cellctl.planning.planner import PlanParams, plan_surface
from cellctl.runtime.config import load_config
from fakes.compose import open_configured, sim_context
from fakes.fixture import Fixture
from fakes.scenes import cast_rays


class Cell:
    """A fake robot and distance sensors in one simulated world, with the plan of the part as scanned."""

    def __init__(self, overrides=()):
        self.config = load_config(None, ["sim.time_scale=0", "sim.scene=bent_coupon", *overrides]).config
        ctx = sim_context(self.config)
        self.robot = open_configured("robot", self.config, ctx)
        self.sensors = open_configured("distance_sensors", self.config, ctx)
        self.world = self.sensors.world
        self.fixture = Fixture.of(self.world)
        self.robot.set_tool(self.config.T_flange_laser, 1.0)
        self.geom = SensorGeometry.from_config(self.config.distance_sensors)
        self.surface = self.world.scene.surface_model()  # the model the plan was made on, before any bump
        self.plan = plan_surface(self.surface, PlanParams.from_config(self.config))
        lim = self.config.limits.touch_up
        self.touch_up = (lim.standoff, lim.angle)

    def standoff(self, tile) -> float:
        return self.plan.focal_length + tile.focus_offset

    def settle(self, pose):
        self.robot.move_linear(pose, 0.25, 1.2)
        return self.robot.read_state().tcp_pose

    def check(self, tile, watch: StandoffWatch | None = None):
        actual = self.settle(tile.pose)
        reading = self.sensors.read().distances
        fn = lambda T: expected_on_surface(self.surface, self.geom, T)
        if watch is not None:
            return watch.check(tile.id, tile.pose, self.standoff(tile), actual, self.config.T_flange_laser, reading,
                               fn, *self.touch_up)
        T_flange = geometry.pose_to_matrix(actual) @ geometry.invert(self.config.T_flange_laser)
        return check_tile(tile.id, tile.pose, self.standoff(tile), actual, self.config.T_flange_laser, reading,
                          fn(T_flange), self.geom, *self.touch_up)

    def true_focus(self, pose, tile) -> tuple[float, float]:
        """(metres the true surface is off the tile's planned standoff, beam angle off the true normal
        in degrees) of the laser at ``pose``."""
        T = geometry.pose_to_matrix(pose)
        t, on = cast_rays(self.world.scene, T[:3, 3], T[:3, 2][None])
        assert on[0]
        p = T[:3, 3] + t[0] * T[:3, 2]
        n = self.world.scene.normal_at_base(p[None])[0]
        return float(t[0] - self.standoff(tile)), float(np.degrees(np.arccos(np.clip(-n @ T[:3, 2], -1, 1))))


@pytest.fixture(scope="module")
def cell():
    return Cell()


def _tiles(plan, k=None):
    tiles = [t for t in plan.tiles if t.pass_ == 1]
    return tiles if k is None else tiles[::max(1, len(tiles) // k)]


def test_on_the_part_as_scanned_every_tile_checks_out(cell):
    for tile in _tiles(cell.plan, 12):
        c = cell.check(tile)
        assert c.ok, c.refused
        assert abs(c.error) < 0.0001 and c.tilt < 0.25 and len(c.used) >= 2
        # the focal point stays where it was planned; the beam may turn by the sensors' noise
        f = [geometry.pose_to_matrix(p) @ np.r_[0, 0, cell.standoff(tile), 1] for p in (c.corrected_pose, tile.pose)]
        assert np.linalg.norm(f[0] - f[1]) < 0.0001
        assert np.degrees(geometry.pose_distance(c.corrected_pose, tile.pose)[1]) < 0.25
        j = c.journal()
        assert j["standoff_m"] == pytest.approx(cell.standoff(tile), abs=1e-4) and j["corrected"]


def test_part_shifted_3mm_along_the_beam_no_tile_fires_out_of_focus(cell):
    cell.fixture.faults.inject("part_shifted")  # sim.truth.part_shift: 3 mm away along the part's normal
    try:
        dof = cell.config.laser.depth_of_field
        for tile in _tiles(cell.plan):
            defocus, _ = cell.true_focus(tile.pose, tile)
            assert abs(defocus) > dof / 2  # fired as planned, this tile would be out of focus
            c = cell.check(tile)
            assert not c.ok and "further away than planned" in c.refused and tile.id in c.refused
            assert c.error == pytest.approx(defocus, abs=0.0003)
    finally:
        cell.fixture.faults.clear()


@pytest.mark.parametrize("shift", [[0.0, 0.0, -0.001, 0.0, 0.0, 0.0], [0.0004, 0.0, 0.0008, 0.002, -0.003, 0.0]])
def test_a_small_bump_is_corrected_and_every_tile_fires_in_focus(shift):
    cell = Cell([f"sim.truth.part_shift={shift}"])
    cell.fixture.faults.inject("part_shifted")
    worst = 0.0
    for tile in _tiles(cell.plan):
        before, _ = cell.true_focus(tile.pose, tile)
        c = cell.check(tile)
        assert c.ok, c.refused
        defocus, angle = cell.true_focus(c.corrected_pose, tile)
        worst = max(worst, abs(defocus))
        assert abs(defocus) < 0.00015 and angle < 0.3, (tile.id, before, defocus, angle)
    assert worst < 0.00015


def test_a_tilted_part_fires_the_tiles_within_touch_up_and_refuses_the_rest():
    # the part turned 0.6 degrees about an axis along one of its edges: 0 to ~3 mm off across it
    cell = Cell(["sim.truth.part_shift=[0.0, 0.0, -0.0016, 0.0, 0.0105, 0.0]"])
    cell.fixture.faults.inject("part_shifted")
    fired = refused = 0
    for tile in _tiles(cell.plan):
        before, _ = cell.true_focus(tile.pose, tile)
        c = cell.check(tile)
        if c.ok:
            fired += 1
            assert abs(cell.true_focus(c.corrected_pose, tile)[0]) < 0.00015
            assert abs(before) < cell.touch_up[0] + 0.0003
        else:
            refused += 1
            assert abs(before) > cell.touch_up[0] - 0.0003, (tile.id, before, c.refused)
    assert fired > 3 and refused > 3


def test_a_sensor_reading_nothing_is_named(cell):
    cell.sensors.inject("distance_no_reading")
    try:
        c = cell.check(_tiles(cell.plan)[0])
        assert not c.ok and "distance sensor A reads nothing" in c.refused
    finally:
        cell.sensors.faults.clear()


def test_a_stuck_sensor_is_found_after_a_few_tiles(cell):
    watch = StandoffWatch(cell.geom, count=cell.config.distance_sensors.stuck_readings)
    tiles = _tiles(cell.plan)
    for t in tiles[:2]:
        assert cell.check(t, watch).ok
    cell.sensors.inject("distance_stuck")
    try:
        results = [cell.check(t, watch) for t in tiles[2:8]]
    finally:
        cell.sensors.faults.clear()
    refused = [r.refused for r in results]
    # the first stuck readings are the sensor's last true value; four in a row while the arm moved give it away
    assert refused[:3] == [None, None, None]
    assert all(r and "distance sensor A is stuck" in r for r in refused[3:]), refused


def test_the_correction_puts_the_focal_point_on_the_measured_plane():
    pose = geometry.matrix_to_pose(geometry.pose_to_matrix([0.4, 0.1, 0.5, 0.1, 3.0, 0.2]))
    s0, err, gx, gy = 0.254, 0.0009, 0.01, -0.015
    new = geometry.pose_to_matrix(correct(pose, s0, err, gx, gy))
    T = geometry.pose_to_matrix(pose)
    local = geometry.invert(T) @ new
    focal = local[:3, 3] + s0 * local[:3, 2]
    assert focal == pytest.approx([0.0, 0.0, s0 + err], abs=1e-9)
    z = local[:3, 2]
    assert np.cross(z, np.array([-gx, -gy, 1.0]) / np.linalg.norm([-gx, -gy, 1.0])) == pytest.approx([0, 0, 0], abs=1e-9)


def test_plane_expectations_and_a_stuck_reading_need_a_change_to_be_seen():
    geom = SensorGeometry(("A", "B", "C"), np.array([[0.04, 0, 0.1], [-0.02, 0.035, 0.1], [-0.02, -0.035, 0.1]]),
                          np.array([[0, 0, 1.0]] * 3))
    e = expected_on_plane(geom, np.eye(4), [0, 0, 0.35], [0, 0, -1])
    assert e == pytest.approx((0.25, 0.25, 0.25))
    same = ((0.25, 0.25, 0.25), (0.25, 0.25, 0.25), (0.0, 0.0, 0.0))
    assert stuck_sensors([same] * 5, geom.names) == []  # the arm did not move: nothing to tell
    hist = [((0.25, 0.2 + k * 0.001, 0.25), (0.25 + k * 0.001, 0.2 + k * 0.001, 0.25)) for k in range(5)]
    assert stuck_sensors(hist, geom.names) == ["A"]


def test_the_plan_alone_expects_what_the_surface_model_does(cell):
    """After a restart the surface model is gone; the tiles' neighbourhood in the plan stands in."""
    from cellctl.calibration.standoff import expected_on_local, local_surface

    worst = worst_plane = 0.0
    for tile in _tiles(cell.plan):
        T_flange = tile.T_base_tool() @ geometry.invert(cell.config.T_flange_laser)
        exact = expected_on_surface(cell.surface, cell.geom, T_flange)
        local = expected_on_local(local_surface(cell.plan, tile), cell.geom, T_flange)
        flat = expected_on_plane(cell.geom, T_flange, tile.waypoint, tile.normal)
        for e, lo, fl in zip(exact, local, flat):
            assert (e is None) == (lo is None)
            if e is not None:
                worst = max(worst, abs(e - lo))
                worst_plane = max(worst_plane, abs(e - fl))
    assert worst < 0.00005, worst
    # the tangent plane alone is off by the bend's sag at the spots
    assert worst_plane > 10 * worst and worst_plane > 0.0001


@pytest.mark.parametrize("tile_size", [0.05, 0.09])
def test_the_plan_alone_expects_what_the_model_expects_even_with_few_neighbours(tile_size):
    """After a restart the standoff check has only plan.json: a tile's neighbourhood fitted from its
    neighbours' waypoints and beams must expect the sensors' distances the surface model does, also
    at a corner tile of a plan of big tiles, with three neighbours."""
    from fakes.scenes import make_scene

    config = load_config(None, [f"laser.tile_size={tile_size}", "plan.overlap=0.003"]).config
    surface = make_scene("bent_coupon").surface_model()
    plan = plan_surface(surface, PlanParams.from_config(config))
    geom = SensorGeometry.from_config(config.distance_sensors)
    worst = 0.0
    for t in plan.tiles:
        T = geometry.pose_to_matrix(t.pose) @ geometry.invert(config.T_flange_laser)
        a = np.array(expected_on_surface(surface, geom, T), dtype=float)
        b = np.array(expected_on_local(local_surface(plan, t), geom, T), dtype=float)
        worst = max(worst, float(np.nanmax(np.abs(a - b))))
    assert worst < 0.0002, worst  # well inside the 1.5 mm touch-up limit
