"""What the distance sensor drivers are told of the cell's ``[distance_sensors]`` section: the
sensors (how many, where, where they look), their measuring range and the read deadline. Whoever
composes the cell fills it in (``CELL_SETTINGS``); it is never set in ``[driver.distance_sensors]``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field, model_validator

Vec3 = tuple[float, float, float]


class Sensor(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    position: Vec3  # where the beam leaves the sensor, flange frame, metres
    direction: Vec3  # the beam, flange frame, unit


class SensorSetup(BaseModel):
    """The part of ``[distance_sensors]`` the drivers read by (the config validates the section)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    sensors: tuple[Sensor, ...] = ()  # in the order readings are given; empty: none listed
    min_range: float = Field(0.05, gt=0)  # metres: the sensors' measuring range
    max_range: float = Field(0.40, gt=0)
    read_timeout: float = Field(0.5, gt=0)

    @model_validator(mode="after")
    def _range(self) -> "SensorSetup":
        if self.min_range >= self.max_range:
            raise ValueError("min_range must be below max_range")
        return self


class DistanceOptions(BaseModel):
    """Options every distance sensor driver takes: the cell's sensor set-up, as ``setup``."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    CELL_SETTINGS: ClassVar[Mapping[str, str]] = {"setup": "distance_sensors"}
    setup: SensorSetup = SensorSetup()

    def check_channels(self, channels: int) -> None:
        """A channel per sensor, where the cell lists its sensors."""
        sensors = self.setup.sensors
        if sensors and channels != len(sensors):
            from cellctl.core.errors import ConfigError

            raise ConfigError(f"driver.distance_sensors: {channels} channels for {len(sensors)} sensors "
                              "in [distance_sensors]")
