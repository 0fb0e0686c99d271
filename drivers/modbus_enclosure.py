"""The enclosure PLC over Modbus TCP: interlock inputs, stack light, door lock, laser permit, heartbeat.

``modbus-tcp://HOST[:PORT]?unit=N`` (port 502, unit 1 by default). Where each signal lives is the
``[driver.enclosure]`` table (``ModbusEnclosure.Options``); the defaults are a plain map, one
discrete input per interlock, one coil per output, the heartbeat in holding register 0.

cellctl's permit is withdrawn on every (re)connect and on close: after any link loss the laser
stays disabled until the supervisor asks again, rather than inheriting a permit from before.
"""

from __future__ import annotations

import threading
import time
from typing import ClassVar

import structlog
from pydantic import Field, model_validator

from cellctl.core.errors import DeviceError
from cellctl.core.types import INTERLOCK_INPUTS, InterlockReading
from drivers.modbus_link import LinkOptions, ModbusIO, ModbusLink
from drivers.modbus_map import (
    MapModel,
    Number,
    Output,
    Signal,
    check_distinct,
    plan_reads,
    to_registers,
)

_log = structlog.get_logger(__name__)


def discrete_input(address: int) -> Signal:
    return Signal(table="discrete_input", address=address)


def coil(address: int) -> Output:
    return Output(table="coil", address=address)


class EnclosureInputs(MapModel):
    """Where each interlock input is; the driver reports each as True = OK after polarity."""

    door_closed: Signal = discrete_input(0)
    door_locked: Signal = discrete_input(1)
    estop_ok: Signal = discrete_input(2)
    light_curtain_ok: Signal = discrete_input(3)
    fume_extraction_ok: Signal = discrete_input(4)
    air_pressure_ok: Signal = discrete_input(5)
    laser_key_on: Signal = discrete_input(6)


class EnclosureOutputs(MapModel):
    stack_red: Output = coil(0)
    stack_amber: Output = coil(1)
    stack_green: Output = coil(2)
    door_lock: Output = coil(3)  # request to lock the door; the lock's feedback is the door_locked input
    laser_permit: Output = coil(4)  # cellctl's request for laser enable, ANDed into the chain by the PLC


class ModbusEnclosureOptions(LinkOptions):
    CELL_SETTINGS: ClassVar = {"heartbeat_rate": "interlocks.heartbeat_rate"}
    heartbeat_rate: float = Field(10.0, gt=0)  # Hz cellctl writes the heartbeat at (interlocks.heartbeat_rate)
    inputs: EnclosureInputs = EnclosureInputs()
    laser_enable: Signal = discrete_input(7)  # what the PLC grants the laser right now (the chain's output)
    outputs: EnclosureOutputs = EnclosureOutputs()
    heartbeat: Number = Number(table="holding_register", address=0, type="uint16")  # a counter cellctl bumps
    watchdog_timeout: float = Field(0.5, gt=0)  # seconds the PLC program waits for a new heartbeat value

    @model_validator(mode="after")
    def _distinct(self) -> "ModbusEnclosureOptions":
        if self.heartbeat.table != "holding_register" or self.heartbeat.type not in ("uint16", "uint32"):
            raise ValueError("heartbeat must be a uint16 or uint32 holding_register: cellctl writes a counter")
        reads = {name: getattr(self.inputs, name) for name in INTERLOCK_INPUTS}
        check_distinct({**reads, "laser_enable": self.laser_enable}, "driver.enclosure inputs")
        writes = {name: getattr(self.outputs, name) for name in EnclosureOutputs.model_fields}
        check_distinct({**writes, "heartbeat": self.heartbeat}, "driver.enclosure outputs")
        return self


class ModbusEnclosure:
    """The enclosure PLC as cellctl's Enclosure; every method may be called from any thread."""

    Options = ModbusEnclosureOptions

    def __init__(self, url, options: ModbusEnclosureOptions | None, ctx) -> None:
        self.options = options or ModbusEnclosureOptions()
        self.url = url
        self.heartbeat_period = 1.0 / self.options.heartbeat_rate
        self._signals = {name: getattr(self.options.inputs, name) for name in INTERLOCK_INPUTS}
        self._spans = plan_reads(
            [(s.table, s.address, 1) for s in (*self._signals.values(), self.options.laser_enable)],
            self.options.max_read_gap,
        )
        self._counter = 0
        self._counter_lock = threading.Lock()
        self._link = ModbusLink(
            host=url.host or "127.0.0.1",
            port=url.port or 502,
            unit=url.param("unit", 1, int),
            options=self.options,
            device="enclosure",
            on_connect=self._withdraw_permit,
        )

    # --- Device ------------------------------------------------------------------------------------
    def connect(self) -> None:
        if self.heartbeat_period > self.options.watchdog_timeout / 2:
            _log.warning(
                "enclosure heartbeat too slow", note="slower than half the PLC watchdog",
                period=self.heartbeat_period,
                watchdog_timeout=self.options.watchdog_timeout,
            )
        self._link.connect()

    def close(self) -> None:
        if self._link.is_open:
            try:
                self._write("withdraw laser permit", [(self.options.outputs.laser_permit, False)], now=True)
            except DeviceError as exc:
                _log.warning("enclosure permit withdrawal on close failed", error=str(exc))
        self._link.close()

    # --- Enclosure ---------------------------------------------------------------------------------
    def read_interlocks(self) -> InterlockReading:
        async def read(io: ModbusIO) -> InterlockReading:
            image = await io.read_image(self._spans)
            return InterlockReading(
                inputs={name: image.signal(s) for name, s in self._signals.items()},
                laser_enable=image.signal(self.options.laser_enable),
                timestamp=time.monotonic(),
            )

        return self._link.call("read interlocks", read, requests=len(self._spans))

    def set_stack_light(self, red: bool, amber: bool, green: bool) -> None:
        o = self.options.outputs
        self._write("set stack light", [(o.stack_red, red), (o.stack_amber, amber), (o.stack_green, green)])

    def lock_door(self, locked: bool) -> None:
        self._write("lock door" if locked else "unlock door", [(self.options.outputs.door_lock, locked)])

    def set_laser_permit(self, on: bool) -> None:
        self._write("set laser permit", [(self.options.outputs.laser_permit, on)])

    def write_heartbeat(self) -> None:
        hb = self.options.heartbeat
        with self._counter_lock:
            self._counter = (self._counter + 1) % (1 << (16 * hb.width))
            value = self._counter
        regs = to_registers(value, hb.type, self.options.word_order)

        async def write(io: ModbusIO) -> None:
            await io.write_registers(hb.address, regs)

        self._link.call("write heartbeat", write)

    # --- helpers -----------------------------------------------------------------------------------
    def _write(self, what: str, outputs: list[tuple[Output, bool]], now: bool = False) -> None:
        coils = {o.address: o.raw(on) for o, on in outputs if o.table == "coil"}
        registers = {o.address: int(o.raw(on)) for o, on in outputs if o.table == "holding_register"}
        runs = _runs(coils)

        async def write(io: ModbusIO) -> None:
            for address, values in runs:
                await io.write_coils(address, values)
            for address, value in sorted(registers.items()):
                await io.write_registers(address, [value])

        self._link.call(what, write, requests=len(runs) + len(registers), now=now)

    async def _withdraw_permit(self, io: ModbusIO) -> None:
        permit = self.options.outputs.laser_permit
        if permit.table == "coil":
            await io.write_coils(permit.address, [bool(permit.raw(False))])
        else:
            await io.write_registers(permit.address, [int(permit.raw(False))])


def _runs(bits: dict[int, bool | int]) -> list[tuple[int, list[bool]]]:
    runs: list[tuple[int, list[bool]]] = []
    for address in sorted(bits):
        if runs and runs[-1][0] + len(runs[-1][1]) == address:
            runs[-1][1].append(bool(bits[address]))
        else:
            runs.append((address, [bool(bits[address])]))
    return runs
