"""The driver registry: real drivers from its table, fakes from entry points, options validated
as given, and the cell-wide settings a driver needs composed on the config side only."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from cellctl.core.clock import Clock
from cellctl.core.errors import ConfigError
from cellctl.runtime.config import driver_options, load_config
from drivers import registry
from drivers.registry import DriverContext, OptionsError, open_device
from fakes.world import SimClock, SimWorld, WorldSettings

DRIVERS = Path(registry.__file__).resolve().parent


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_drivers_import_neither_the_config_nor_the_fakes():
    for path in DRIVERS.rglob("*.py"):
        imported = _imports(path)
        assert not any(n.startswith(("cellctl.runtime", "fakes")) for n in imported), (path, imported)
        assert "fakes." not in path.read_text(), f"{path} names a fake"


def test_fakes_come_from_entry_points_and_real_drivers_from_the_table():
    for kind in registry.DEVICE_KINDS:
        schemes = registry.drivers_for(kind)
        assert schemes["fake"].startswith("fakes."), kind
        assert set(registry.DRIVERS[kind]) <= set(schemes)
    cls = registry.driver_class("robot", registry.parse_url("fake://"))
    assert cls.__module__ == "fakes.robot" and cls.__name__ == "FakeRobot"
    assert registry.driver_class("robot", registry.parse_url("ur-rtde://10.0.0.2")).__name__ == "URRobot"


def test_open_device_validates_the_options_it_is_given():
    with pytest.raises(OptionsError, match=r"driver\.robot\.reach") as bad:
        open_device("robot", "fake://", {"reach": -1}, DriverContext())
    assert bad.value.error["loc"] == ("driver", "robot", "reach")
    with pytest.raises(OptionsError, match="nope"):
        open_device("enclosure", "modbus-tcp://127.0.0.1", {"nope": 1}, DriverContext())
    with pytest.raises(ConfigError, match="takes no options"):
        open_device("camera", "capture://caps", {"fps": 3}, DriverContext())


def test_cell_wide_settings_reach_each_driver_through_its_options():
    config = load_config(None, ['devices.robot="ur-rtde://10.0.0.2"', 'devices.enclosure="modbus-tcp://10.0.0.5"',
                                'devices.camera="realsense://f1230450"', "interlocks.heartbeat_rate=20",
                                "camera.width=640", "camera.height=480", "limits.max_speed=0.5",
                                "driver.robot.command_timeout=1.5"]).config
    options = driver_options(config)
    assert options["enclosure"]["heartbeat_rate"] == 20
    assert options["robot"]["command_timeout"] == 1.5, "the driver table is kept"
    assert options["robot"]["limits"]["max_speed"] == 0.5 and "workspace_min" not in options["robot"]["limits"]
    assert np.allclose(options["robot"]["T_flange_tool"], config.T_flange_laser)
    assert (options["camera"]["width"], options["camera"]["height"]) == (640, 480)
    ctx = DriverContext()
    enclosure = open_device("enclosure", config.devices.enclosure, options["enclosure"], ctx)
    assert math.isclose(enclosure.heartbeat_period, 1 / 20)
    robot = open_device("robot", config.devices.robot, options["robot"], ctx)
    assert robot.limits.max_speed == 0.5 and np.allclose(robot.T_flange_tool, config.T_flange_laser)


def test_a_cell_wide_setting_has_one_home():
    with pytest.raises(ConfigError, match=r"heartbeat_rate: set for the whole cell by interlocks\.heartbeat_rate"):
        load_config(None, ['devices.enclosure="modbus-tcp://10.0.0.5"', "driver.enclosure.heartbeat_rate=5"])
    with pytest.raises(ConfigError, match=r"driver\.robot\.world: set for the whole cell by sim"):
        load_config(None, ["driver.robot.world={scene='flat_panel'}"])


def test_the_fakes_share_the_world_the_composer_hands_them():
    clock = SimClock(0.5)
    assert isinstance(clock, Clock) and clock.real(2.0) == 1.0
    world = SimWorld.build(WorldSettings(scene="flat_panel", time_scale=0.5), clock)
    ctx = DriverContext(Path("."), clock, {"sim_world": world})
    config = load_config(None).config
    options = driver_options(config)
    robot = open_device("robot", "fake://", options["robot"], ctx)
    laser = open_device("laser", "fake://", options["laser"], ctx)
    assert robot.world is world and laser.world is world and world.devices["robot"] is robot
    assert laser.tile_time == config.laser.tile_time and laser.tile_size == config.laser.tile_size
    # without one, the first fake builds it from its options ([sim]) on the context's SimClock
    ctx = DriverContext(Path("."), clock, {})
    camera = open_device("camera", "fake://", options["camera"], ctx)
    assert ctx.shared["sim_world"] is camera.world and camera.world.clock is clock
    assert camera.world.sim.scene == config.sim.scene


def test_the_distance_sensors_are_told_the_cells_sensor_setup_and_nothing_else():
    config = load_config(None, ['devices.distance_sensors="modbus-tcp://10.0.0.6"', "distance_sensors.max_range=0.3"]).config
    options = driver_options(config)
    setup = options["distance_sensors"]["setup"]
    assert [s["name"] for s in setup["sensors"]] == [s.name for s in config.distance_sensors.sensors]
    assert setup["max_range"] == 0.3 and "stuck_readings" not in setup, "the supervisor's own key stays with it"
    ctx = DriverContext()
    dev = open_device("distance_sensors", config.devices.distance_sensors, options["distance_sensors"], ctx)
    assert (dev.min_range, dev.max_range) == (config.distance_sensors.min_range, 0.3)
    two = {**options["distance_sensors"], "channels": [{"value": {"table": "input_register", "address": k}} for k in (0, 1)]}
    with pytest.raises(ConfigError, match="2 channels for 3 sensors"):
        open_device("distance_sensors", config.devices.distance_sensors, two, ctx)
    with pytest.raises(ConfigError, match=r"driver\.distance_sensors\.setup: set for the whole cell by distance_sensors"):
        load_config(None, ['devices.distance_sensors="modbus-tcp://10.0.0.6"', "driver.distance_sensors.setup={}"])
    # the fake casts its beams from the same set-up, in the world the composer hands it
    world = SimWorld.build(load_config(None).config.sim, SimClock(0.0))
    fake = open_device("distance_sensors", "fake://", driver_options(load_config(None).config)["distance_sensors"],
                       DriverContext(Path("."), world.clock, {"sim_world": world}))
    assert fake.world is world and fake.names == tuple(s.name for s in config.distance_sensors.sensors)
