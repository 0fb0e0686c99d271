"""The scan head and the laser source in process: the behaviour models of ``fakes.models``
(``ScanHead``, ``LaserSourceModel``) behind the Laser and LaserSource Protocols.

A fired tile takes the pattern's raster time (``laser.tile_time`` scaled by the pattern's area);
emission needs the hardwired laser enable that the simulated enclosure grants, so a door opened
mid-tile interrupts the tile even if the software did nothing. The Modbus and serial simulators
serve the same models to the real drivers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

from pydantic import Field

from cellctl.core.errors import DeviceFault, DeviceTimeout
from cellctl.core.types import LaserState, SourceState, TilePattern
from fakes.models.scanhead import RESULTS, SCANHEAD_FAULTS, ScanHead
from fakes.models.source import LaserSourceModel
from fakes.world import FakeOptions, Faults, SimWorld

LASER_FAULTS: tuple[str, ...] = tuple(SCANHEAD_FAULTS)
SOURCE_FAULTS: tuple[str, ...] = ("source_fault", "source_no_reply")  # the in-process line cannot garble or unplug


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
                             on_fire=self._beam_on, on_end=self._beam_off)
        self.shots: list[Shot] = []  # every emission with the world's state at its start
        self._new_shot: Shot | None = None  # the shot fire() just started, for the world's observers
        self.off_commands: list[float] = []  # instants emission_off() was called (answered or not)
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

    def arm(self) -> None:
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

    def _beam_off(self, t: float, completed: bool) -> None:
        if self.shots and self.shots[-1].end is None:
            self.shots[-1].end = t
            self.shots[-1].completed = completed


class FakeLaserSource:
    """The laser source in process: ``fakes.models.source.LaserSourceModel`` behind the
    LaserSource Protocol (the serial simulator serves the same model on a pty)."""

    Options = FakeOptions

    def __init__(self, url, options: FakeOptions | None, ctx) -> None:
        self.options = options or FakeOptions()
        self.world = SimWorld.of(ctx, self.options.world)
        self.faults = Faults(self.world.clock, "laser_source", SOURCE_FAULTS)
        self.source = LaserSourceModel(self.faults, self.world.laser_enable)
        self.nominal_power = self.source.nominal_power
        self.off_commands: list[float] = []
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

    def emission_on(self) -> None:
        self._reply()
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
