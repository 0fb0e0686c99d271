"""``none://``: no separate laser source, for scan heads that switch their own source; no distance
sensors, for an end effector without them."""

from __future__ import annotations

import time

from cellctl.core.types import DistanceReading, LaserRecipe, RecipeReadback, SourceState


class NoLaserSource:
    """Reports what the scan head's source is told; the scan head's own state is what counts."""

    Options = None

    def __init__(self, url, options, ctx) -> None:
        self._power = 0.0
        self._emission = False

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def set_power(self, fraction: float) -> None:
        self._power = fraction

    def emission_on(self) -> None:
        self._emission = True

    def emission_off(self) -> None:
        self._emission = False

    def aiming_beam(self, on: bool) -> None:
        pass

    def read_state(self) -> SourceState:
        return SourceState(
            emission=self._emission,
            power_setpoint=self._power,
            output_power=0.0,
            aiming_beam=False,
            fault=None,
            timestamp=time.monotonic(),
        )

    def write_recipe(self, recipe: LaserRecipe) -> RecipeReadback:
        """No source to hold the pulse settings: the power is what this reports back."""
        self._power = recipe.power
        return RecipeReadback(device="laser_source", recipe=recipe.id, values={"power": recipe.power},
                              timestamp=time.monotonic())


class NoDistanceSensors:
    """An end effector without distance sensors: every reading is empty, and the standoff check is
    the supervisor's to skip (``devices.distance_sensors = "none://"``)."""

    Options = None

    def __init__(self, url, options, ctx) -> None:
        pass

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def read(self) -> DistanceReading:
        return DistanceReading((), time.monotonic())
