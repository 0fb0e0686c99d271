"""A simulated scan head and laser source.

A fired tile takes the pattern's raster time (``laser.tile_time`` scaled by the pattern's area);
emission needs the hardwired laser enable that the simulated enclosure grants, so a door opened
mid-tile interrupts the tile even if the software did nothing. On a scene with a paint stack, the
raster (all of it, or the part done before it was cut short) ablates the simulated paint with the
recipe the scan head and the source hold (fakes/coating.py).

Recipes: ``write_recipe`` stores the fields each device holds and reads them back; the faults
``head_recipe_mismatch`` (scan head: its scan speed reads back 10 % low, as a controller clamping
it) and ``recipe_mismatch`` (source: power and repetition rate read back low) make the read-back
differ, and a device whose last write read back wrong refuses to arm (emission on, for the source).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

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
from fakes.world import Faults, SimWorld

LASER_FAULTS = ("laser_fault", "laser_no_reply", "head_recipe_mismatch")
SOURCE_FAULTS = ("source_fault", "source_no_reply", "recipe_mismatch")

# what the devices hold before any recipe is written (their power-on parameter sets)
HEAD_DEFAULTS = {"scan_speed": 2.0, "line_pitch": 60e-6, "hatch_angle": 0.0, "passes": 1.0}
SOURCE_DEFAULTS = {"power": 0.0, "prf": 100e3, "pulse_duration": 100e-9}
MISMATCH_FACTOR = 0.9  # what a mismatch fault makes a device report (and hold) instead of what was written


def _latched(bad: dict[str, str], device: str, what: str) -> None:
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


class FakeLaser:
    Options = None

    def __init__(self, url, options, ctx) -> None:
        self.world = SimWorld.of(ctx)
        self.clock = self.world.clock
        self.tile_time = ctx.config.laser.tile_time
        self.tile_size = ctx.config.laser.tile_size
        self.faults = Faults(self.clock, "laser", LASER_FAULTS)
        self._lock = threading.Lock()
        self._pattern: TilePattern | None = None
        self._armed = False
        self._fire_t0: float | None = None
        self._fire_duration = 0.0
        self._done = False
        self._interrupted = False
        self._fault: str | None = None
        self.fired: list[TilePattern] = []
        self.emission_log: list[tuple[float, float | None]] = []  # (start, end) real instants
        self.shots: list[Shot] = []  # the same emissions with the world's state at each start
        self.off_commands: list[float] = []  # instants emission_off() was called (answered or not)
        self.focal_length = ctx.config.laser.focal_length
        self.depth_of_field = ctx.config.laser.depth_of_field
        self.recipe: dict[str, float] = dict(HEAD_DEFAULTS)  # what the head holds and rasters with
        self.recipe_id: str | None = None
        self.recipes_written: list[RecipeReadback] = []
        self._bad: dict[str, str] = {}  # field -> why the last write read back wrong
        self._source_at_fire: tuple[float, float, float, bool] = (0.0, 0.0, 0.0, False)
        self.world.register("laser", self)

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def connect(self) -> None:
        self._reply()

    def close(self) -> None:
        self.emission_off()

    def load_pattern(self, pattern: TilePattern) -> None:
        self._reply()
        with self._lock:
            self._update_locked()
            if self._fire_t0 is not None:
                raise DeviceFault("cannot load a pattern while a tile is firing", device="laser")
            self._pattern = pattern
            self._done = False

    def write_recipe(self, recipe: LaserRecipe) -> RecipeReadback:
        self._reply()
        with self._lock:
            self._update_locked()
            if self._fire_t0 is not None:
                raise DeviceFault("cannot take a recipe while a tile is firing", device="laser")
            held = recipe.values(HEAD_RECIPE_FIELDS)
            if self.faults.active("head_recipe_mismatch"):
                held["scan_speed"] *= MISMATCH_FACTOR
            self.recipe, self.recipe_id = held, recipe.id
            try:
                rb = check_readback(recipe, held, device="laser")
            except RecipeMismatch as exc:
                self._bad = {exc.field: str(exc)}
                raise
            self._bad = {}
            self.recipes_written.append(rb)
            return rb

    def arm(self) -> None:
        self._reply()
        with self._lock:
            self._update_locked()
            _latched(self._bad, "laser", "arm")
            if self._fault:
                raise DeviceFault(f"cannot arm: fault {self._fault}", device="laser")
            if not self.world.laser_enable():
                raise DeviceFault("cannot arm: laser enable is off", device="laser")
            self._armed = True

    def fire(self) -> None:
        self._reply()
        with self._lock:
            self._update_locked()
            if not self._armed:
                raise DeviceFault("cannot fire: not armed", device="laser")
            if self._pattern is None:
                raise DeviceFault("cannot fire: no pattern loaded", device="laser")
            if not self.world.laser_enable():  # the hardwired enable gates the beam itself, not only arming
                self._armed = False
                raise DeviceFault("cannot fire: laser enable is off", device="laser")
            p = self._pattern
            self._fire_duration = self.tile_time * p.passes * p.area() / (self.tile_size**2)
            self._fire_t0 = self.clock.now()
            self._done = False
            self._interrupted = False
            self.fired.append(p)
            self.emission_log.append((self._fire_t0, None))
            shot = Shot(self._fire_t0, p, self.world.truth())
            self.shots.append(shot)
            self._source_at_fire = self._source_now()
        self.world.notify_emission(shot)

    def emission_off(self) -> None:
        self.off_commands.append(self.clock.now())
        self._reply()
        with self._lock:
            self._update_locked()
            if self._fire_t0 is not None:
                self._end_fire_locked(self.clock.now(), completed=False)
            self._armed = False

    def reset_fault(self) -> None:
        self._reply()
        with self._lock:
            self._update_locked()
            if self.faults.active("laser_fault"):
                raise DeviceFault("fault still present", device="laser")
            self._fault = None

    def read_state(self) -> LaserState:
        self._reply()
        with self._lock:
            self._update_locked()
            return LaserState(
                enabled=self.world.laser_enable(),
                armed=self._armed,
                emitting=self._fire_t0 is not None,
                busy=self._fire_t0 is not None,
                tile_done=self._done,
                fault=self._fault,
                timestamp=self.clock.now(),
            )

    def emitting(self) -> bool:
        """Ground truth for tests: is the beam on right now (no fault can hide it)."""
        with self._lock:
            self._update_locked()
            return self._fire_t0 is not None

    # --- model -----------------------------------------------------------------------------------
    def _reply(self) -> None:
        if self.faults.active("laser_no_reply"):
            # no answer at all: the scan head keeps doing what it did, which may be emitting
            raise DeviceTimeout("no reply from the scan head controller", device="laser")

    def _update_locked(self) -> None:
        now = self.clock.now()
        since = self.faults.since("laser_fault")
        if since is not None and self._fault is None:
            self._fault = "E42 galvo servo error"
            if self._fire_t0 is not None:
                self._end_fire_locked(min(since, now), completed=False)
            self._armed = False
        if self._fire_t0 is None:
            return
        if not self.world.laser_enable():
            self._end_fire_locked(now, completed=False)
            self._armed = False
        elif self.clock.elapsed(self._fire_t0) >= self._fire_duration:
            self._end_fire_locked(self._fire_t0 + self.clock.real(self._fire_duration), completed=True)

    def _end_fire_locked(self, t: float, completed: bool) -> None:
        if self._fire_t0 is not None:
            run = self.clock.real(self._fire_duration)
            fraction = 1.0 if completed else (min(1.0, max(0.0, (t - self._fire_t0) / run)) if run > 0 else 0.0)
            if self.shots:
                self._ablate(self.shots[-1], fraction)
        self._fire_t0 = None
        self._done = completed
        self._interrupted = not completed
        if self.emission_log and self.emission_log[-1][1] is None:
            self.emission_log[-1] = (self.emission_log[-1][0], t)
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
    Options = None

    def __init__(self, url, options, ctx) -> None:
        self.world = SimWorld.of(ctx)
        self.faults = Faults(self.world.clock, "laser_source", SOURCE_FAULTS)
        self._lock = threading.Lock()
        self._emission = False
        self._power = 0.0
        self._aiming = False
        self.nominal_power = ctx.config.laser_limits.nominal_power  # watts
        self.off_commands: list[float] = []
        self.recipe: dict[str, float] = dict(SOURCE_DEFAULTS)
        self.recipe_id: str | None = None
        self._bad: dict[str, str] = {}
        self.world.register("laser_source", self)

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def connect(self) -> None:
        self._reply()

    def close(self) -> None:
        with self._lock:
            self._emission = False

    def set_power(self, fraction: float) -> None:
        self._reply()
        if not 0.0 <= fraction <= 1.0:
            raise DeviceFault(f"power set-point {fraction} outside 0..1", device="laser_source")
        with self._lock:
            held = fraction * (MISMATCH_FACTOR if self.faults.active("recipe_mismatch") else 1.0)
            self._power = self.recipe["power"] = held
            if abs(held - fraction) > 1e-6:
                why = f"power set-point {fraction:g} was read back as {held:g}"
                self._bad["power"] = why
                raise RecipeMismatch(why, device="laser_source", field="power", written=fraction, read_back=held)
            self._bad.pop("power", None)

    def write_recipe(self, recipe: LaserRecipe) -> RecipeReadback:
        self._reply()
        with self._lock:
            held = recipe.values(SOURCE_RECIPE_FIELDS)
            if self.faults.active("recipe_mismatch"):
                held["power"] *= MISMATCH_FACTOR
                held["prf"] *= MISMATCH_FACTOR
            self.recipe, self.recipe_id = held, recipe.id
            self._power = held["power"]
            try:
                rb = check_readback(recipe, held, device="laser_source")
            except RecipeMismatch as exc:
                self._bad = {exc.field: str(exc)}
                raise
            self._bad = {}
            return rb

    def power_setpoint(self) -> float:
        """Ground truth for the simulated paint: the fraction of nominal power the source is set to."""
        return self._power

    @property
    def emission_requested(self) -> bool:
        return self._emission

    def emission_on(self) -> None:
        self._reply()
        with self._lock:
            _latched(self._bad, "laser_source", "switch emission on")
        if self.faults.active("source_fault"):
            raise DeviceFault("source reports fault: back reflection", device="laser_source")
        with self._lock:
            self._emission = True

    def emission_off(self) -> None:
        self.off_commands.append(time.monotonic())
        self._reply()
        with self._lock:
            self._emission = False

    def aiming_beam(self, on: bool) -> None:
        self._reply()
        self._aiming = on

    def read_state(self) -> SourceState:
        self._reply()
        fault = "back reflection" if self.faults.active("source_fault") else None
        on = self._emission and fault is None and self.world.laser_enable()
        return SourceState(
            emission=on,
            power_setpoint=self._power,
            output_power=self._power * self.nominal_power if on else 0.0,
            aiming_beam=self._aiming,
            fault=fault,
            timestamp=time.monotonic(),
        )

    def _reply(self) -> None:
        if self.faults.active("source_no_reply"):
            raise DeviceTimeout("no reply from the laser source", device="laser_source")
