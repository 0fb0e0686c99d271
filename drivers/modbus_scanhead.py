"""The scan head / laser controller over Modbus TCP: load a tile pattern, arm, fire, stop, status.

``modbus-tcp://HOST[:PORT]?unit=N``. The register map is the ``[driver.laser]`` table
(``ModbusScanHead.Options``). Commands go through a handshake: cellctl writes the command code
together with a sequence number, and the controller answers in its input registers with the
result code and the sequence number it processed, so a command counts as done only when the
controller says so, never because a write went out.

The controller is told to stop (emission off, disarmed) on every (re)connect, and the first
command numbers continue from what the controller last acknowledged, so a result left over
from an earlier session is never taken for the answer to a new command.

Recipes: ``write_recipe`` writes the scan-head fields of a laser recipe (scan speed, line pitch,
hatch angle, passes per tile) to the recipe registers, commands ``set_recipe``, and reads the
parameter set the controller reports active from its input registers. A value that differs is a
RecipeMismatch, and ``arm`` is refused until a recipe reads back right (so is it after a write that
failed on the way: a recipe the controller never confirmed is no recipe).
"""

from __future__ import annotations

import asyncio
import time

import structlog
from pydantic import Field, field_validator, model_validator

from cellctl.core.errors import DeviceError, DeviceFault, DeviceTimeout, RecipeMismatch
from cellctl.core.types import HEAD_RECIPE_FIELDS, LaserRecipe, LaserState, RecipeReadback, TilePattern, check_readback
from drivers.modbus_link import LinkOptions, ModbusIO, ModbusLink
from drivers.modbus_map import (
    Image,
    MapModel,
    Number,
    check_distinct,
    plan_reads,
    register_runs,
    to_registers,
)

_log = structlog.get_logger(__name__)


def holding_register(address: int, type_: str = "uint16") -> Number:
    return Number(table="holding_register", address=address, type=type_)  # type: ignore[arg-type]


def input_register(address: int, type_: str = "uint16") -> Number:
    return Number(table="input_register", address=address, type=type_)  # type: ignore[arg-type]


RECIPE_REGISTERS = ("recipe_scan_speed", "recipe_line_pitch", "recipe_hatch_angle", "recipe_passes")
ACTIVE_REGISTERS = ("active_scan_speed", "active_line_pitch", "active_hatch_angle", "active_passes")


class ScanHeadRegisters(MapModel):
    command: Number = holding_register(0)  # command code, see [driver.laser.commands]
    sequence: Number = holding_register(1)  # cellctl's command number; the controller echoes it in result_sequence
    size: Number = holding_register(2, "float32")  # tile side in length_unit (also the type of every coordinate)
    passes: Number = holding_register(4)
    vertex_count: Number = holding_register(5)  # clip polygon corners; 0 = the full square
    vertices: int = Field(6, ge=0, le=65535)  # first register of the corners: x, y per corner, type of `size`
    status: Number = input_register(0)  # status word, bits in [driver.laser.status_bits]
    fault_code: Number = input_register(1)  # 0 = no fault, else a key of fault_codes
    result: Number = input_register(2)  # result of the last command, see [driver.laser.results]
    result_sequence: Number = input_register(3)  # the sequence number of the command that result belongs to
    # the laser recipe: cellctl writes these, then set_recipe; the controller reports what it took
    recipe_scan_speed: Number = holding_register(200, "float32")  # length_unit per second on the part
    recipe_line_pitch: Number = holding_register(202, "float32")  # length_unit between raster lines (hatch)
    recipe_hatch_angle: Number = holding_register(204, "float32")  # degrees from the tile's x axis
    recipe_passes: Number = holding_register(206)  # raster passes per tile
    active_scan_speed: Number = input_register(8, "float32")  # the parameter set the controller runs, same units
    active_line_pitch: Number = input_register(10, "float32")
    active_hatch_angle: Number = input_register(12, "float32")
    active_passes: Number = input_register(14)


class StatusBits(MapModel):
    """Bit numbers (0 = least significant) in the status word."""

    enabled: int = Field(0, ge=0, le=15)  # laser enable from the hardwired chain
    armed: int = Field(1, ge=0, le=15)
    emitting: int = Field(2, ge=0, le=15)
    busy: int = Field(3, ge=0, le=15)  # rastering a tile
    tile_done: int = Field(4, ge=0, le=15)  # the last fired tile completed its pattern
    fault: int = Field(5, ge=0, le=15)

    @model_validator(mode="after")
    def _distinct(self) -> "StatusBits":
        bits = self.model_dump()
        if len(set(bits.values())) != len(bits):
            raise ValueError(f"status bits must be distinct, got {bits}")
        return self


class Commands(MapModel):
    load: int = Field(1, ge=1, le=65535)  # take the pattern registers as the next tile
    arm: int = Field(2, ge=1, le=65535)
    fire: int = Field(3, ge=1, le=65535)  # raster the loaded tile once armed; returns at once
    stop: int = Field(4, ge=1, le=65535)  # emission off and disarm, in any state
    reset_fault: int = Field(5, ge=1, le=65535)
    set_recipe: int = Field(6, ge=1, le=65535)  # take the recipe registers as the active parameter set


class ResultCodes(MapModel):
    """What the controller answers in the result register."""

    ok: int = 0
    no_pattern: int = 1
    not_enabled: int = 2
    not_armed: int = 3
    busy: int = 4
    fault: int = 5
    bad_pattern: int = 6
    unknown_command: int = 7
    bad_recipe: int = 8


RESULT_TEXT: dict[str, str] = {
    "ok": "ok",
    "no_pattern": "no pattern loaded",
    "not_enabled": "laser enable is off",
    "not_armed": "not armed",
    "busy": "a tile is firing",
    "fault": "fault present",
    "bad_pattern": "the controller rejected the pattern",
    "unknown_command": "the controller does not know the command",
    "bad_recipe": "the controller rejected the recipe",
}

DEFAULT_FAULT_CODES: dict[int, str] = {
    42: "galvo servo error",
    43: "galvo position error",
    50: "scan head over temperature",
    61: "laser source not ready",
    70: "interlock input open",
}


class ModbusScanHeadOptions(LinkOptions):
    registers: ScanHeadRegisters = ScanHeadRegisters()
    status_bits: StatusBits = StatusBits()
    commands: Commands = Commands()
    results: ResultCodes = ResultCodes()
    fault_codes: dict[int, str] = Field(default_factory=lambda: dict(DEFAULT_FAULT_CODES))
    length_unit: float = Field(0.001, gt=0)  # metres per register unit of size and corners (0.001 = mm)
    max_vertices: int = Field(32, ge=3, le=1000)  # clip polygon corners the controller holds
    command_timeout: float = Field(0.5, gt=0)  # seconds for the controller to acknowledge a command
    recipe_tolerance: float = Field(0.001, ge=0, le=0.1)  # a read-back may differ by this fraction of the value

    @field_validator("fault_codes")
    @classmethod
    def _no_zero(cls, v: dict[int, str]) -> dict[int, str]:
        if 0 in v:
            raise ValueError("fault code 0 means no fault and cannot be named")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> "ModbusScanHeadOptions":
        r = self.registers
        if r.size.table != "holding_register" or r.passes.table != "holding_register":
            raise ValueError("registers.size and registers.passes must be holding registers: cellctl writes them")
        for name in ("command", "sequence", "vertex_count"):
            n = getattr(r, name)
            if n.table != "holding_register" or n.type not in ("uint16", "uint32"):
                raise ValueError(f"registers.{name} must be an unsigned holding register")
        corners = Number(table="holding_register", address=r.vertices, type=r.size.type)
        span = corners.width * 2 * self.max_vertices
        if r.vertices + span - 1 > 65535:
            raise ValueError("the corner registers run past register 65535")
        for name in RECIPE_REGISTERS:
            if getattr(r, name).table != "holding_register":
                raise ValueError(f"registers.{name} must be a holding register: cellctl writes it")
        written = {name: getattr(r, name) for name in ("command", "sequence", "size", "passes", "vertex_count",
                                                       *RECIPE_REGISTERS)}
        # the corner block as one entry per register, so overlaps with the others are caught
        written.update({f"vertices[{i}]": holding_register(r.vertices + i) for i in range(span)})
        check_distinct(written, "driver.laser registers")
        check_distinct({n: getattr(r, n) for n in ("status", "fault_code", "result", "result_sequence", *ACTIVE_REGISTERS)
                        if getattr(r, n).table == "input_register"}, "driver.laser registers")
        codes = self.results.model_dump()
        if len(set(codes.values())) != len(codes):
            raise ValueError(f"result codes must be distinct, got {codes}")
        commands = self.commands.model_dump()
        if len(set(commands.values())) != len(commands):
            raise ValueError(f"command codes must be distinct, got {commands}")
        return self


class ModbusScanHead:
    """The scan-head controller as cellctl's Laser; every method may be called from any thread."""

    Options = ModbusScanHeadOptions

    def __init__(self, url, options: ModbusScanHeadOptions | None, ctx) -> None:
        self.options = o = options or ModbusScanHeadOptions()
        self.url = url
        r = o.registers
        self._status_items = (r.status, r.fault_code, r.result, r.result_sequence)
        self._status_spans = plan_reads([(n.table, n.address, n.width) for n in self._status_items], o.max_read_gap)
        self._result_names = {code: name for name, code in o.results.model_dump().items()}
        active = [getattr(r, n) for n in ACTIVE_REGISTERS]
        self._active_spans = plan_reads([(n.table, n.address, n.width) for n in active], o.max_read_gap)
        self._bad_recipe: str | None = None  # why the last recipe read back wrong; arm is refused meanwhile
        self._seq = 0
        self._link = ModbusLink(
            host=url.host or "127.0.0.1",
            port=url.port or 502,
            unit=url.param("unit", 1, int),
            options=o,
            device="laser",
            on_connect=self._on_connect,
            on_connect_budget=2 * o.command_timeout + o.timeout * 6,
        )

    # --- Device ------------------------------------------------------------------------------------
    def connect(self) -> None:
        self._link.connect()

    def close(self) -> None:
        if self._link.is_open:
            try:
                self._stop_now(now=True)
            except DeviceError as exc:
                _log.warning("scan head stop on close failed", error=str(exc))
        self._link.close()

    # --- Laser -------------------------------------------------------------------------------------
    def load_pattern(self, pattern: TilePattern) -> None:
        writes = self._pattern_registers(pattern)
        runs = register_runs(writes)

        async def load(io: ModbusIO) -> None:
            async with self._lock():
                for address, values in runs:
                    await io.write_registers(address, values)
                await self._command(io, "load the pattern", self.options.commands.load)

        self._link.call("load pattern", load, requests=len(runs) + 4, extra=self.options.command_timeout)

    def arm(self) -> None:
        if self._bad_recipe is not None:
            raise RecipeMismatch(f"cannot arm: {self._bad_recipe}", device="laser")
        self._run_command("arm", self.options.commands.arm)

    def write_recipe(self, recipe: LaserRecipe) -> RecipeReadback:
        o, r = self.options, self.options.registers
        writes: dict[int, int] = {}
        scale = {"recipe_scan_speed": 1 / o.length_unit, "recipe_line_pitch": 1 / o.length_unit,
                 "recipe_hatch_angle": 1.0, "recipe_passes": 1.0}
        for reg, fld in zip(RECIPE_REGISTERS, HEAD_RECIPE_FIELDS):
            n = getattr(r, reg)
            try:
                regs = to_registers(float(getattr(recipe, fld)) * scale[reg], n.type, o.word_order)
            except ValueError as exc:
                raise DeviceFault(f"recipe {recipe.id}: {fld} does not fit registers.{reg}: {exc}", device="laser") from None
            writes.update({n.address + i: v for i, v in enumerate(regs)})
        runs = register_runs(writes)

        async def write(io: ModbusIO) -> dict[str, float]:
            async with self._lock():
                for address, values in runs:
                    await io.write_registers(address, values)
                await self._command(io, "take the recipe", o.commands.set_recipe)
                image = await io.read_image(self._active_spans)
            return {fld: float(image.number(getattr(r, reg), o.word_order)) / scale[reg.replace("active", "recipe")]
                    for reg, fld in zip(ACTIVE_REGISTERS, HEAD_RECIPE_FIELDS)}

        self._bad_recipe = f"recipe {recipe.id} was not confirmed by the controller"
        held = self._link.call("write recipe", write, requests=len(runs) + 6, extra=o.command_timeout)
        # float32 keeps 7 digits; an integer register holds whole passes
        try:
            rb = check_readback(recipe, held, device="laser", rel_tol=o.recipe_tolerance,
                                abs_tol={"hatch_angle": 1e-4, "passes": 0.0})
        except RecipeMismatch as exc:
            self._bad_recipe = str(exc)
            raise
        self._bad_recipe = None
        return rb

    def fire(self) -> None:
        self._run_command("fire", self.options.commands.fire)

    def emission_off(self) -> None:
        self._stop_now()

    def reset_fault(self) -> None:
        self._run_command("reset the fault", self.options.commands.reset_fault)

    def read_state(self) -> LaserState:
        async def read(io: ModbusIO) -> LaserState:
            return self._state(await io.read_image(self._status_spans))

        return self._link.call("read scan-head status", read, requests=len(self._status_spans))

    def _stop_now(self, now: bool = False) -> None:
        async def stop(io: ModbusIO) -> None:
            async with self._lock():
                await self._stop(io)

        self._link.call("stop emission", stop, requests=6, extra=2 * self.options.command_timeout, now=now)

    # --- the command handshake, on the link's loop -------------------------------------------------
    def _lock(self) -> asyncio.Lock:
        return self._link.lock("command")

    def _run_command(self, name: str, code: int) -> Image:
        async def run(io: ModbusIO) -> Image:
            async with self._lock():
                return await self._command(io, name, code)

        return self._link.call(name, run, requests=4, extra=self.options.command_timeout)

    async def _command(self, io: ModbusIO, name: str, code: int) -> Image:
        o, r = self.options, self.options.registers
        self._seq = self._seq % 0xFFFF + 1
        seq = self._seq
        seq_regs = to_registers(seq, r.sequence.type, o.word_order)
        cmd_regs = to_registers(code, r.command.type, o.word_order)
        if r.sequence.address + r.sequence.width == r.command.address:
            await io.write_registers(r.sequence.address, seq_regs + cmd_regs)
        elif r.command.address + r.command.width == r.sequence.address:
            await io.write_registers(r.command.address, cmd_regs + seq_regs)
        else:  # the number first: the controller acts when the command register is written
            await io.write_registers(r.sequence.address, seq_regs)
            await io.write_registers(r.command.address, cmd_regs)
        deadline = time.monotonic() + o.command_timeout
        while True:
            image = await io.read_image(self._status_spans)
            if image.number(r.result_sequence, o.word_order) == seq:
                break
            if time.monotonic() > deadline:
                raise DeviceTimeout(
                    f"the controller did not acknowledge '{name}' (command {code}, sequence {seq}) "
                    f"within {o.command_timeout:g} s",
                    device="laser",
                )
            await asyncio.sleep(0.002)
        result = int(image.number(r.result, o.word_order))
        if result != o.results.ok:
            meaning = RESULT_TEXT.get(self._result_names.get(result, ""), f"result code {result}")
            state = self._state(image)
            detail = f" ({state.fault})" if state.fault and result == o.results.fault else ""
            raise DeviceFault(f"cannot {name}: {meaning}{detail}", device="laser")
        return image

    async def _on_connect(self, io: ModbusIO) -> None:
        async with self._lock():
            image = await io.read_image(self._status_spans)
            self._seq = int(image.number(self.options.registers.result_sequence, self.options.word_order)) % 0xFFFF
            await self._stop(io)

    async def _stop(self, io: ModbusIO) -> None:
        """Stop, then wait until the controller reports neither emitting nor armed."""
        image = await self._command(io, "stop emission", self.options.commands.stop)
        deadline = time.monotonic() + self.options.command_timeout
        while (state := self._state(image)).emitting or state.armed:
            if time.monotonic() > deadline:
                word = int(image.number(self.options.registers.status, self.options.word_order))
                raise DeviceFault(
                    f"the controller still reports emitting or armed {self.options.command_timeout:g} s after stop "
                    f"(status 0x{word:04x})",
                    device="laser",
                )
            await asyncio.sleep(0.002)
            image = await io.read_image(self._status_spans)

    # --- encoding ----------------------------------------------------------------------------------
    def _pattern_registers(self, pattern: TilePattern) -> dict[int, int]:
        o, r = self.options, self.options.registers
        corners = () if pattern.clip is None else tuple(pattern.clip)
        if corners and len(corners) < 3:
            raise DeviceFault(f"a clip polygon needs at least 3 corners, got {len(corners)}", device="laser")
        if len(corners) > o.max_vertices:
            raise DeviceFault(
                f"the clip polygon has {len(corners)} corners; the controller holds at most {o.max_vertices}",
                device="laser",
            )
        if pattern.passes < 1 or pattern.size <= 0:
            raise DeviceFault(f"pattern needs size > 0 and passes >= 1, got {pattern}", device="laser")
        writes: dict[int, int] = {}

        def put(address: int, value: float, type_: str) -> None:
            try:
                regs = to_registers(value, type_, o.word_order)  # type: ignore[arg-type]
            except ValueError as exc:
                raise DeviceFault(f"pattern value does not fit the register map: {exc}", device="laser") from None
            for i, v in enumerate(regs):
                writes[address + i] = v

        put(r.size.address, pattern.size / o.length_unit, r.size.type)
        put(r.passes.address, pattern.passes, r.passes.type)
        put(r.vertex_count.address, len(corners), r.vertex_count.type)
        width = r.size.width
        for i, (x, y) in enumerate(corners):
            base = r.vertices + 2 * width * i
            put(base, x / o.length_unit, r.size.type)
            put(base + width, y / o.length_unit, r.size.type)
        return writes

    def _state(self, image: Image) -> LaserState:
        o, r, b = self.options, self.options.registers, self.options.status_bits
        word = int(image.number(r.status, o.word_order))
        code = int(image.number(r.fault_code, o.word_order))
        bit = lambda n: bool((word >> n) & 1)
        fault = None
        if code or bit(b.fault):
            fault = f"E{code} {o.fault_codes.get(code, 'unknown fault code')}"
        return LaserState(
            enabled=bit(b.enabled),
            armed=bit(b.armed),
            emitting=bit(b.emitting),
            busy=bit(b.busy),
            tile_done=bit(b.tile_done),
            fault=fault,
            timestamp=time.monotonic(),
        )
