"""The enclosure PLC in process: ``fakes.models.plc.EnclosurePLC`` behind the Enclosure Protocol.

The same PLC model is served over Modbus TCP by ``fakes.modbus_sim`` for the real driver.
"""

from __future__ import annotations

from pydantic import Field

from cellctl.core.errors import DeviceUnavailable
from cellctl.core.types import InterlockReading
from fakes.models.plc import PLC_FAULTS, EnclosurePLC
from fakes.world import FakeOptions, Faults, SimWorld

ENCLOSURE_FAULTS = PLC_FAULTS  # the name the fault catalogue and older code know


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
        self.faults = Faults(self.clock, "enclosure", tuple(PLC_FAULTS))
        self.plc = EnclosurePLC(self.faults, watchdog_timeout=self.options.heartbeat_timeout,
                                bypass_chain=self.options.bypass_chain)
        self.permit_commands: list[tuple[float, bool]] = []  # ground truth: (instant, on) of each permit write
        self.world.register("enclosure", self)

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def connect(self) -> None:
        self._link()

    def close(self) -> None:
        self.plc.set_output("laser_permit", False)

    # --- ground truth, for the world and for tests -------------------------------------------------
    @property
    def permit(self) -> bool:
        return self.plc.outputs["laser_permit"]

    @property
    def door_lock_requested(self) -> bool:
        return self.plc.outputs["door_lock"]

    @property
    def stack_light(self) -> tuple[bool, bool, bool]:
        o = self.plc.outputs
        return o["stack_red"], o["stack_amber"], o["stack_green"]

    @property
    def heartbeats(self) -> int:
        return self.plc.heartbeats

    def inputs(self) -> dict[str, bool]:
        return self.plc.inputs()

    def heartbeat_ok(self) -> bool:
        return self.plc.heartbeat_ok()

    def laser_enable(self) -> bool:
        return self.plc.laser_enable()

    def inputs_bad_since(self) -> float | None:
        return self.plc.inputs_bad_since()

    # --- Enclosure ---------------------------------------------------------------------------------
    def read_interlocks(self) -> InterlockReading:
        self._link()
        return InterlockReading(inputs=self.plc.inputs(), laser_enable=self.plc.laser_enable(), timestamp=self.clock.now())

    def set_stack_light(self, red: bool, amber: bool, green: bool) -> None:
        self._link()
        for name, on in (("stack_red", red), ("stack_amber", amber), ("stack_green", green)):
            self.plc.set_output(name, on)

    def lock_door(self, locked: bool) -> None:
        self._link()
        self.plc.set_output("door_lock", locked)

    def set_laser_permit(self, on: bool) -> None:
        self.permit_commands.append((self.clock.now(), bool(on)))  # sent, whether or not the link carries it
        self._link()
        self.plc.set_output("laser_permit", on)

    def write_heartbeat(self) -> None:
        self._link()
        self.plc.heartbeat()

    def _link(self) -> None:
        if self.faults.active("plc_link_down"):
            raise DeviceUnavailable("no Modbus link to the enclosure PLC", device="enclosure")
