"""A simulated scan head and laser source.

A fired tile takes the pattern's raster time (``laser.tile_time`` scaled by the pattern's area);
emission needs the hardwired laser enable that the simulated enclosure grants, so a door opened
mid-tile interrupts the tile even if the software did nothing.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

from pydantic import Field

from cellctl.core.errors import DeviceFault, DeviceTimeout
from cellctl.core.types import LaserState, SourceState, TilePattern
from fakes.world import FakeOptions, Faults, SimWorld

LASER_FAULTS = ("laser_fault", "laser_no_reply")
SOURCE_FAULTS = ("source_fault", "source_no_reply")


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
    CELL_SETTINGS: ClassVar = {**FakeOptions.CELL_SETTINGS, "tile_time": "laser.tile_time", "tile_size": "laser.tile_size"}
    tile_time: float = Field(2.0, gt=0)  # simulated seconds one full tile takes
    tile_size: float = Field(0.05, gt=0)  # metres, the side of a full tile


class FakeLaser:
    Options = FakeLaserOptions

    def __init__(self, url, options: FakeLaserOptions | None, ctx) -> None:
        self.options = options or FakeLaserOptions()
        self.world = SimWorld.of(ctx, self.options.world)
        self.clock = self.world.clock
        self.tile_time = self.options.tile_time
        self.tile_size = self.options.tile_size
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

    def arm(self) -> None:
        self._reply()
        with self._lock:
            self._update_locked()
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
        self._fire_t0 = None
        self._done = completed
        self._interrupted = not completed
        if self.emission_log and self.emission_log[-1][1] is None:
            self.emission_log[-1] = (self.emission_log[-1][0], t)
        if self.shots and self.shots[-1].end is None:
            self.shots[-1].end = t
            self.shots[-1].completed = completed


class FakeLaserSource:
    Options = FakeOptions

    def __init__(self, url, options: FakeOptions | None, ctx) -> None:
        self.options = options or FakeOptions()
        self.world = SimWorld.of(ctx, self.options.world)
        self.faults = Faults(self.world.clock, "laser_source", SOURCE_FAULTS)
        self._lock = threading.Lock()
        self._emission = False
        self._power = 0.0
        self._aiming = False
        self.nominal_power = 100.0  # watts
        self.off_commands: list[float] = []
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
        self._power = fraction

    def emission_on(self) -> None:
        self._reply()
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
