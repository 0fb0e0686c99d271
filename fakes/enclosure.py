"""A simulated enclosure PLC: interlock inputs, stack light, door lock, laser permit, heartbeat.

Like a real PLC it grants laser enable only while every input is OK, cellctl asks for it, and
cellctl's heartbeat keeps arriving, so a hung cellctl leaves the laser disabled.
"""

from __future__ import annotations

import threading
import time

from pydantic import Field

from cellctl.core.errors import DeviceUnavailable
from cellctl.core.types import INTERLOCK_INPUTS, InterlockReading
from fakes.world import FakeOptions, Faults, SimWorld

# fault kind -> the inputs it breaks
ENCLOSURE_FAULTS: dict[str, tuple[str, ...]] = {
    "door_open": ("door_closed", "door_locked"),
    "estop": ("estop_ok",),
    "fume_fail": ("fume_extraction_ok",),
    "air_low": ("air_pressure_ok",),
    "light_curtain": ("light_curtain_ok",),
    "key_off": ("laser_key_on",),
    "plc_link_down": (),
}


class FakeEnclosureOptions(FakeOptions):
    heartbeat_timeout: float = Field(0.5, gt=0)  # real seconds without a heartbeat: it watches cellctl, not the cell
    # tests only: the simulated PLC grants laser enable on cellctl's permit and heartbeat alone, ignoring
    # the interlock inputs, so a test sees what cellctl's own layer does without the hardwired chain
    bypass_chain: bool = False


class FakeEnclosure:
    Options = FakeEnclosureOptions

    def __init__(self, url, options: FakeEnclosureOptions | None, ctx) -> None:
        self.options = options or FakeEnclosureOptions()
        self.world = SimWorld.of(ctx, self.options.world)
        self.clock = self.world.clock
        self.faults = Faults(self.clock, "enclosure", tuple(ENCLOSURE_FAULTS))
        self._lock = threading.Lock()
        self._last_heartbeat: float | None = None
        self.heartbeats = 0
        self.permit = False
        self.door_lock_requested = False
        self.stack_light = (False, False, False)
        self.permit_commands: list[tuple[float, bool]] = []  # ground truth: (instant, on) of each permit write
        self.world.register("enclosure", self)

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def connect(self) -> None:
        self._link()

    def close(self) -> None:
        self.permit = False

    def inputs(self) -> dict[str, bool]:
        values = {name: True for name in INTERLOCK_INPUTS}
        for kind, broken in ENCLOSURE_FAULTS.items():
            if broken and self.faults.active(kind):
                for name in broken:
                    values[name] = False
        if not self.door_lock_requested:
            values["door_locked"] = False
        return values

    def heartbeat_ok(self) -> bool:
        if self._last_heartbeat is None:
            return False
        return time.monotonic() - self._last_heartbeat <= self.options.heartbeat_timeout

    def laser_enable(self) -> bool:
        """The hardwired chain as the PLC evaluates it; a cut link does not change the PLC's mind."""
        return self.permit and self.heartbeat_ok() and (self.options.bypass_chain or all(self.inputs().values()))

    def inputs_bad_since(self) -> float | None:
        """Ground truth: real instant since which some interlock input has been broken by a fault
        (the door lock cellctl has not asked for does not count), or None while all are OK."""
        starts = [self.faults.since(kind) for kind, broken in ENCLOSURE_FAULTS.items() if broken]
        starts = [t for t in starts if t is not None]
        return min(starts) if starts else None

    def read_interlocks(self) -> InterlockReading:
        self._link()
        return InterlockReading(inputs=self.inputs(), laser_enable=self.laser_enable(), timestamp=self.clock.now())

    def set_stack_light(self, red: bool, amber: bool, green: bool) -> None:
        self._link()
        self.stack_light = (red, amber, green)

    def lock_door(self, locked: bool) -> None:
        self._link()
        self.door_lock_requested = locked

    def set_laser_permit(self, on: bool) -> None:
        self.permit_commands.append((self.clock.now(), bool(on)))  # sent, whether or not the link carries it
        self._link()
        self.permit = on

    def write_heartbeat(self) -> None:
        self._link()
        with self._lock:
            self._last_heartbeat = self.clock.now()
            self.heartbeats += 1

    def _link(self) -> None:
        if self.faults.active("plc_link_down"):
            raise DeviceUnavailable("no Modbus link to the enclosure PLC", device="enclosure")
