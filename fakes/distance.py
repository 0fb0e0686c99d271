"""Simulated distance sensors on the end effector: each reads the part's true surface (or the fixture
plate past its edge) along its beam from where the robot's flange truly is.

Faults: ``distance_no_reading`` (the sensor at ``sim.truth``'s faulty sensor reads nothing: no
return, as off a dark or steep spot), ``distance_stuck`` (it keeps the value it had when the fault
began) and, through the fixture, ``part_shifted``. The same model serves the in-process fake and
the Modbus I/O module simulator (fakes/modbus_distance_sim.py).
"""

from __future__ import annotations

import threading
import time
from typing import ClassVar

import numpy as np

from cellctl.calibration.standoff import SensorGeometry
from cellctl.core import geometry
from cellctl.core.errors import DeviceUnavailable
from cellctl.core.types import DistanceReading
from drivers.distance import DistanceOptions
from fakes.fixture import Fixture
from fakes.scenes import cast_rays
from fakes.world import FakeOptions, Faults, SimWorld

DISTANCE_FAULTS = ("distance_no_reading", "distance_stuck")


def flange_pose(world: SimWorld) -> np.ndarray | None:
    """Where the flange truly is: from the fake robot, or the emulated UR controller's own state."""
    robot = world.devices.get("robot")
    if robot is not None and hasattr(robot, "truth") and hasattr(robot, "T_flange_tool"):
        pose, _ = robot.truth()
        return geometry.pose_to_matrix(pose) @ geometry.invert(np.asarray(robot.T_flange_tool))
    emulator = world.devices.get("server:robot")
    if emulator is not None and getattr(emulator, "running", False):
        state = emulator.state()
        return geometry.pose_to_matrix(state["tcp_pose"]) @ geometry.invert(geometry.pose_to_matrix(state["tcp_offset"]))
    return None


class DistanceModel:
    """The sensors' physics in the simulated world; ``read()`` gives metres or None per sensor."""

    def __init__(self, world: SimWorld, sensors, faults: Faults) -> None:
        """``sensors``: the cell's ``[distance_sensors]`` (the config's section, or the drivers'
        ``SensorSetup``); the noise, the seed and the part's motion are the world's."""
        self.world = world
        self.geom = SensorGeometry.from_config(sensors)
        self.noise = world.sim.truth.distance_noise
        self.faults = faults
        self.fixture = Fixture.of(world)
        self.faulty = 0  # index of the sensor the faults affect (the first, unless a test says)
        self._rng = np.random.default_rng(world.sim.seed + 101)
        self._stuck_value: float | None = None
        self._lock = threading.Lock()

    def true_distances(self, T_base_flange: np.ndarray) -> np.ndarray:
        o, d = self.geom.rays(T_base_flange)
        scene = self.world.scene
        out = np.full(len(o), np.nan)
        for k in range(len(o)):
            t, _ = cast_rays(scene, o[k], d[k][None])
            out[k] = t[0]
        return out

    def read(self) -> tuple[float | None, ...]:
        T = flange_pose(self.world)
        if T is None:
            raise DeviceUnavailable("the simulated cell has no robot to hold the sensors", device="distance_sensors")
        true = self.true_distances(T)
        with self._lock:
            noisy = true + self._rng.normal(0.0, self.noise, true.shape) if self.noise > 0 else true.copy()
            values: list[float | None] = [float(x) if self.geom.in_range(float(x)) else None for x in noisy]
            if self.faults.active("distance_stuck"):
                if self._stuck_value is None:
                    self._stuck_value = values[self.faulty]
                values[self.faulty] = self._stuck_value
            else:
                self._stuck_value = None
            if self.faults.active("distance_no_reading"):
                values[self.faulty] = None
        return tuple(values)


class FakeDistanceOptions(FakeOptions, DistanceOptions):
    """The world, and the cell's sensor set-up (``[distance_sensors]``) the beams are cast from."""

    CELL_SETTINGS: ClassVar = {**FakeOptions.CELL_SETTINGS, **DistanceOptions.CELL_SETTINGS}


class FakeDistanceSensors:
    Options = FakeDistanceOptions

    def __init__(self, url, options: FakeDistanceOptions | None, ctx) -> None:
        self.options = options or FakeDistanceOptions()
        self.world = SimWorld.of(ctx, self.options.world)
        self.faults = Faults(self.world.clock, "distance_sensors", DISTANCE_FAULTS)
        self.model = DistanceModel(self.world, self.options.setup, self.faults)
        self.names = self.model.geom.names
        self.world.register("distance_sensors", self)

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def read(self) -> DistanceReading:
        return DistanceReading(self.model.read(), time.monotonic())
