"""The scan head and the laser source in process: the behaviour models of ``fakes.models``
(``ScanHead``, ``LaserSourceModel``) behind the Laser and LaserSource Protocols.

A fired tile takes the pattern's raster time (its area times its passes over ``laser.raster_rate``);
emission needs the hardwired laser enable that the simulated enclosure grants, so a door opened
mid-tile interrupts the tile even if the software did nothing. The Modbus and serial simulators
serve the same models to the real drivers.
On a scene with a paint stack, the raster (all of it, or the part done before it was cut short)
ablates the simulated paint with the recipe the scan head and the source hold (fakes/coating.py).

Recipes: ``write_recipe`` sets the fields each model holds and reads them back; the faults
``head_recipe_mismatch`` (the head clamps its scan speed 10 % low) and ``recipe_mismatch`` (the
source takes power and repetition rate 10 % low) make the read-back differ, and then, as the real
drivers do, the adapter refuses to arm (emission on, for the source) until a recipe reads back right.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, ClassVar

from pydantic import Field

from cellctl.core import geometry
from cellctl.core.errors import DeviceFault, DeviceTimeout, RecipeMismatch
from cellctl.core.types import (
    HEAD_RECIPE_FIELDS,
    SOURCE_RECIPE_FIELDS,
    LaserRecipe,
    LaserState,
    RecipeReadback,
    SourceState,
    TilePattern,
    check_readback,
)
from fakes.coating import shot_from
from fakes.models.scanhead import RESULTS, SCANHEAD_FAULTS, ScanHead
from fakes.models.source import SOURCE_DEFAULTS, LaserSourceModel
from fakes.world import FakeOptions, Faults, SimWorld

LASER_FAULTS: tuple[str, ...] = tuple(SCANHEAD_FAULTS)
# the in-process line cannot garble or unplug
SOURCE_FAULTS: tuple[str, ...] = ("source_fault", "source_no_reply", "recipe_mismatch")


def _latched(bad: dict[str, str], device: str, what: str) -> None:
    """A device whose last recipe read back wrong refuses to arm, as the real drivers do."""
    if bad:
        raise RecipeMismatch(f"cannot {what}: {next(iter(bad.values()))}", device=device)


@dataclass
class Shot:
    """Ground truth of one emission: when the beam came on and off, and the world as it was then."""

    start: float  # real monotonic instant
    pattern: TilePattern
    truth: dict[str, Any] = field(default_factory=dict)  # SimWorld.truth() at the start
    end: float | None = None
    completed: bool = False  # the raster ran to its end (not cut short)

    @property
    def pose(self) -> tuple[float, ...] | None:
        return self.truth.get("pose")


class FakeLaserOptions(FakeOptions):
    CELL_SETTINGS: ClassVar = {**FakeOptions.CELL_SETTINGS, "tile_time": "laser.tile_time", "tile_size": "laser.tile_size",
                               "focal_length": "laser.focal_length", "depth_of_field": "laser.depth_of_field",
                               "raster_rate": "laser.raster_rate"}
    tile_time: float = Field(2.0, gt=0)  # simulated seconds one full tile takes
    tile_size: float = Field(0.05, gt=0)  # metres, the side of a full tile
    raster_rate: float | None = Field(None, gt=0)  # m^2 per second per pass; unset: tile_size^2 / tile_time
    focal_length: float = Field(0.254, gt=0)  # metres: where the simulated paint sees the beam in focus
    depth_of_field: float = Field(0.004, gt=0)


class FakeLaserSourceOptions(FakeOptions):
    CELL_SETTINGS: ClassVar = {**FakeOptions.CELL_SETTINGS, "nominal_power": "laser_limits.nominal_power"}
    nominal_power: float = Field(100.0, gt=0)  # watts at full set-point


# what a refused command says, by command and result (the Modbus driver words the same results)
_REFUSALS: dict[str, str] = {"load": "cannot load the pattern", "arm": "cannot arm", "fire": "cannot fire",
                             "reset_fault": "cannot reset the fault"}


class FakeLaser:
    """The scan head in process: ``fakes.models.scanhead.ScanHead`` behind the Laser Protocol,
    with the ground truth fault runs check (``shots``, ``off_commands``)."""

    Options = FakeLaserOptions

    def __init__(self, url, options: FakeLaserOptions | None, ctx) -> None:
        self.options = options or FakeLaserOptions()
        self.world = SimWorld.of(ctx, self.options.world)
        self.clock = self.world.clock
        self.tile_time = self.options.tile_time
        self.tile_size = self.options.tile_size
        self.faults = Faults(self.clock, "laser", LASER_FAULTS)
        self.head = ScanHead(self.faults, self.clock, self.world.laser_enable, self.tile_time, self.tile_size,
                             on_fire=self._beam_on, on_end=self._beam_off, raster_rate=self.options.raster_rate)
        self.shots: list[Shot] = []  # every emission with the world's state at its start
        self._new_shot: Shot | None = None  # the shot fire() just started, for the world's observers
        self.off_commands: list[float] = []  # instants emission_off() was called (answered or not)
        self.focal_length = self.options.focal_length
        self.depth_of_field = self.options.depth_of_field
        self.recipe_id: str | None = None
        self.recipes_written: list[RecipeReadback] = []
        self._bad: dict[str, str] = {}  # field -> why the last write read back wrong
        self._source_at_fire: tuple[float, float, float, bool] = (0.0, 0.0, 0.0, False)
        self.world.register("laser", self)

    @property
    def fired(self) -> list[TilePattern]:
        return self.head.fired

    @property
    def emission_log(self) -> list[tuple[float, float | None]]:
        return self.head.emission_log

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def connect(self) -> None:
        self._reply()

    def close(self) -> None:
        self.emission_off()

    def load_pattern(self, pattern: TilePattern) -> None:
        self._command("load", pattern)

    def write_recipe(self, recipe: LaserRecipe) -> RecipeReadback:
        self._reply()
        result = self.head.execute("set_recipe", recipe.values(HEAD_RECIPE_FIELDS))
        if result != "ok":
            raise DeviceFault(f"cannot take recipe {recipe.id}: {RESULTS[result]}", device="laser")
        try:
            rb = check_readback(recipe, dict(self.head.recipe), device="laser")
        except RecipeMismatch as exc:
            self._bad = {exc.field: str(exc)}
            raise
        self._bad = {}
        self.recipe_id = recipe.id
        self.recipes_written.append(rb)
        return rb

    @property
    def recipe(self) -> dict[str, float]:
        """What the head holds and rasters with (SI units)."""
        return self.head.recipe

    def arm(self) -> None:
        self._reply()
        _latched(self._bad, "laser", "arm")
        self._command("arm")

    def fire(self) -> None:
        self._command("fire")
        shot = self._new_shot
        if shot is not None:
            self._new_shot = None
            self.world.notify_emission(shot)  # outside the model's lock: an observer may read the world

    def emission_off(self) -> None:
        self.off_commands.append(self.clock.now())
        self._reply()
        self.head.execute("stop")

    def reset_fault(self) -> None:
        self._command("reset_fault")

    def read_state(self) -> LaserState:
        self._reply()
        head = self.head
        with head._lock:
            head.update()
            return LaserState(
                enabled=self.world.laser_enable(),
                armed=head.armed,
                emitting=head.emitting_now,
                busy=head.emitting_now,
                tile_done=head.tile_done,
                fault=head.fault_text(),
                timestamp=self.clock.now(),
            )

    def emitting(self) -> bool:
        """Ground truth for tests: is the beam on right now (no fault can hide it)."""
        return self.head.emitting()

    # --- adapter ---------------------------------------------------------------------------------
    def _command(self, name: str, pattern: TilePattern | None = None) -> None:
        self._reply()
        result = self.head.execute(name, pattern)
        if result != "ok":
            detail = f" ({self.head.fault_text()})" if result == "fault" and self.head.fault_code else ""
            raise DeviceFault(f"{_REFUSALS.get(name, name)}: {RESULTS[result]}{detail}", device="laser")

    def _reply(self) -> None:
        if self.faults.active("laser_no_reply"):
            # no answer at all: the scan head keeps doing what it did, which may be emitting
            raise DeviceTimeout("no reply from the scan head controller", device="laser")

    def _beam_on(self, pattern: TilePattern, t0: float) -> None:
        shot = Shot(t0, pattern, self.world.truth())
        self.shots.append(shot)
        self._new_shot = shot
        self._source_at_fire = self._source_now()

    def _beam_off(self, t: float, completed: bool) -> None:
        if self.shots and self.shots[-1].end is None:
            shot = self.shots[-1]
            run = self.clock.real(self.head.fire_duration)
            fraction = 1.0 if completed else (min(1.0, max(0.0, (t - shot.start) / run)) if run > 0 else 0.0)
            self._ablate(shot, fraction)
        if self.shots and self.shots[-1].end is None:
            self.shots[-1].end = t
            self.shots[-1].completed = completed

    def _source_now(self) -> tuple[float, float, float, bool]:
        """(power fraction, prf, nominal watts, emission on) of the source as the beam comes on."""
        source = self.world.devices.get("laser_source")
        if source is None:
            return 1.0, SOURCE_DEFAULTS["prf"], 100.0, True
        held = getattr(source, "recipe", None) or SOURCE_DEFAULTS
        power = source.power_setpoint() if hasattr(source, "power_setpoint") else held["power"]
        return (power, held["prf"], getattr(source, "nominal_power", 100.0),
                bool(getattr(source, "emission_requested", True)))

    def _ablate(self, shot: Shot, fraction: float) -> None:
        """The simulated paint under the raster, for scenes that carry a stack."""
        coating = self.world.coating
        if coating is None or shot.pose is None or fraction <= 0:
            return
        power, prf, nominal, emitting = self._source_at_fire
        if not emitting:
            return  # the head rastered with the source off: no light reached the part
        r = SimpleNamespace(power=power, prf=prf, scan_speed=self.recipe["scan_speed"],
                            line_pitch=self.recipe["line_pitch"])
        p = shot.pattern
        coating.apply(shot_from(geometry.pose_to_matrix(shot.pose), p.size, p.clip, p.passes, r, nominal,
                                self.focal_length, self.depth_of_field, fraction))


class FakeLaserSource:
    """The laser source in process: ``fakes.models.source.LaserSourceModel`` behind the
    LaserSource Protocol (the serial simulator serves the same model on a pty)."""

    Options = FakeLaserSourceOptions

    def __init__(self, url, options: FakeLaserSourceOptions | None, ctx) -> None:
        self.options = options or FakeLaserSourceOptions()
        self.world = SimWorld.of(ctx, self.options.world)
        self.faults = Faults(self.world.clock, "laser_source", SOURCE_FAULTS)
        self.nominal_power = self.options.nominal_power  # watts
        self.source = LaserSourceModel(self.faults, self.world.laser_enable, self.nominal_power)
        self.off_commands: list[float] = []
        self.recipe_id: str | None = None
        self._bad: dict[str, str] = {}
        self.world.register("laser_source", self)

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def connect(self) -> None:
        self._reply()

    def close(self) -> None:
        self.source.emission_off()

    def set_power(self, fraction: float) -> None:
        self._reply()
        refused = self.source.set_power(fraction)
        if refused:
            raise DeviceFault(f"power {refused}", device="laser_source")
        held = self.source.setpoint
        if abs(held - fraction) > 1e-6:
            why = f"power set-point {fraction:g} was read back as {held:g}"
            self._bad["power"] = why
            raise RecipeMismatch(why, device="laser_source", field="power", written=fraction, read_back=held)
        self._bad.pop("power", None)

    def write_recipe(self, recipe: LaserRecipe) -> RecipeReadback:
        self._reply()
        wanted = recipe.values(SOURCE_RECIPE_FIELDS)
        for name, value in wanted.items():
            refused = self.source.set_power(value) if name == "power" else self.source.set_pulse(name, value)
            if refused:
                raise DeviceFault(f"recipe {recipe.id}: {refused}", device="laser_source")
        try:
            rb = check_readback(recipe, {k: self.source.recipe[k] for k in wanted}, device="laser_source")
        except RecipeMismatch as exc:
            self._bad = {exc.field: str(exc)}
            raise
        self._bad = {}
        self.recipe_id = recipe.id
        return rb

    @property
    def recipe(self) -> dict[str, float]:
        """Ground truth for the simulated paint: the pulse settings the source holds."""
        return self.source.recipe

    def power_setpoint(self) -> float:
        return self.source.setpoint

    @property
    def emission_requested(self) -> bool:
        return self.source.emission_requested

    def emission_on(self) -> None:
        self._reply()
        _latched(self._bad, "laser_source", "switch emission on")
        refused = self.source.emission_on()
        if refused:
            raise DeviceFault(f"the source refused emission on: {refused}", device="laser_source")

    def emission_off(self) -> None:
        self.off_commands.append(time.monotonic())
        self._reply()
        self.source.emission_off()

    def aiming_beam(self, on: bool) -> None:
        self._reply()
        self.source.set_aiming(on)

    def read_state(self) -> SourceState:
        self._reply()
        m = self.source
        return SourceState(
            emission=m.emitting(),
            power_setpoint=m.setpoint,
            output_power=m.output_power(),
            aiming_beam=m.aiming,
            fault=m.fault(),
            timestamp=time.monotonic(),
        )

    def emitting(self) -> bool:
        """Ground truth: is the source emitting right now."""
        return self.source.emitting()

    def _reply(self) -> None:
        if self.faults.active("source_no_reply"):
            raise DeviceTimeout("no reply from the laser source", device="laser_source")
