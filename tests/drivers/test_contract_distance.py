"""One contract for the DistanceSensors Protocol: the in-memory fake, the Modbus analog input module
driver on its simulator, and the RTDE analog input driver on the emulated UR controller."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from cellctl.calibration.standoff import SensorGeometry
from cellctl.core import geometry
from cellctl.core.errors import DeviceError, DeviceUnavailable
from cellctl.runtime.config import load_config
from drivers.base import DistanceSensors
from fakes.compose import open_configured, sim_context
from fakes.scenes import cast_rays
from fakes.testing import wait_for
from fakes.world import SimClock, SimWorld


def _over_part(world, config):
    """The laser tool 254 mm out along the part's normal at its centre: the sensors see the part."""
    scene = world.scene
    c, n = scene.centre_base(), scene.normal_base()
    T_tool = geometry.frame_from_z_x(c + n * config.laser.focal_length, -n, [0.0, 1.0, 0.0])
    return T_tool @ geometry.invert(config.T_flange_laser)


def _truth(world_scene, geom, T_flange):
    o, d = geom.rays(T_flange)
    return np.array([cast_rays(world_scene, o[k], d[k][None])[0][0] for k in range(len(o))])


@pytest.fixture(params=["fake", "modbus", "rtde"])
def sensors(request):
    kind = request.param
    if kind == "rtde":
        from fakes.ur_controller import URControllerEmulator

        config = load_config(None, ["devices.distance_sensors=rtde://127.0.0.11", "sim.truth.distance_noise=0"]).config
        world = SimWorld.build(config.sim, SimClock(1.0))
        emu = URControllerEmulator(config, world, host="127.0.0.11")
        emu.start()
        dev = open_configured("distance_sensors", config)
        try:
            dev.connect()
            st = emu.state()
            T_flange = geometry.pose_to_matrix(st["tcp_pose"]) @ geometry.invert(geometry.pose_to_matrix(st["tcp_offset"]))
            # the emulated arm holds still at home: bring a flat part under it instead
            from fakes.scenes import make_scene

            T_part = np.eye(4)
            T_part[:3, 3] = T_flange[:3, 3] - [0.0, 0.0, 0.36]
            emu.set_analog(T_base_part=T_part)
            scene = make_scene(config.sim.scene).with_pose(T_part)

            def no_target():
                emu.set_analog(override={"tool_analog_input0": 0.0})

            yield SimpleNamespace(dev=dev, geom=SensorGeometry.from_config(config.distance_sensors),
                                  truth=lambda: _truth(scene, SensorGeometry.from_config(config.distance_sensors), T_flange),
                                  no_target=no_target, cut=emu.stop, tol=2e-5)
        finally:
            dev.close()
            emu.stop()
        return
    config = load_config(None, ["sim.time_scale=0", "devices.distance_sensors=fake://"]).config
    ctx = sim_context(config)
    robot = open_configured("robot", config, ctx)
    world = ctx.shared["sim_world"]
    robot.set_tool(config.T_flange_laser, 1.0)
    T_flange = _over_part(world, config)
    robot.move_linear(geometry.matrix_to_pose(T_flange @ config.T_flange_laser), 0.25, 1.2)
    geom = SensorGeometry.from_config(config.distance_sensors)
    if kind == "fake":
        dev = open_configured("distance_sensors", config, ctx)  # the same simulated world as the robot
        dev.connect()
        yield SimpleNamespace(dev=dev, geom=geom, truth=lambda: _truth(world.scene, geom, T_flange),
                              no_target=lambda: dev.inject("distance_no_reading"), cut=None, tol=1e-4)
        dev.close()
        return
    from fakes.modbus_distance_sim import ModbusDistanceSimulator

    sim = ModbusDistanceSimulator(config, world, port=0)
    sim.start()
    try:
        cfg = load_config(None, ["sim.time_scale=0", f"devices.distance_sensors={sim.url()}"]).config
        dev = open_configured("distance_sensors", cfg)
        dev.connect()
        try:
            yield SimpleNamespace(dev=dev, geom=geom, truth=lambda: _truth(world.scene, geom, T_flange),
                                  no_target=lambda: sim.inject("distance_no_reading"),
                                  cut=lambda: sim.inject("distance_link_down"), tol=1e-4)
        finally:
            dev.close()
    finally:
        sim.stop()


def test_it_is_the_protocol(sensors):
    assert isinstance(sensors.dev, DistanceSensors)


def test_it_reads_the_true_surface_along_each_beam(sensors):
    truth = sensors.truth()
    assert np.all(np.isfinite(truth)) and np.all((truth > 0.2) & (truth < 0.3))
    t0 = time.monotonic()
    r = sensors.dev.read()
    assert len(r.distances) == 3 and r.timestamp >= t0
    assert np.allclose(np.array(r.distances, dtype=float), truth, atol=sensors.tol)


def test_a_sensor_without_a_target_reads_nothing(sensors):
    sensors.no_target()
    assert wait_for(lambda: sensors.dev.read().distances[0] is None, 3.0)
    r = sensors.dev.read()
    assert r.distances[1] is not None and r.distances[2] is not None


def test_a_lost_link_is_a_device_error(sensors):
    if sensors.cut is None:
        pytest.skip("the in-memory fake has no link")
    sensors.cut()

    def failing() -> bool:
        try:
            sensors.dev.read()
            return False
        except DeviceError:
            return True

    assert wait_for(failing, 10.0)
    with pytest.raises((DeviceUnavailable, DeviceError)):
        sensors.dev.read()
