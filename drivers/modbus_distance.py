"""The end effector's distance sensors through a Modbus TCP analog input module.

``modbus-tcp://HOST[:PORT]?unit=N`` for ``devices.distance_sensors`` (port 502, unit 1). Each
sensor's analog output (0-10 V or 4-20 mA) lands on one input of the module, read as a register;
``[driver.distance_sensors]`` says where and how the counts map to the sensors' measuring range
(``[distance_sensors] min_range .. max_range``): ``raw_at_min`` counts at ``min_range``,
``raw_at_max`` at ``max_range``, linear between. Sensors drive their output past the range when
they see no target (0 V or 10 V, under 4 mA): a value below ``no_target_below`` or above
``no_target_above`` reads as nothing, and so does a low ``valid`` input where the sensor's
target-OK output is wired to the module. The defaults are a module that reads 0-10 V as 0..65535
and sensors that span 0.5 to 9.5 V over their range (about 6 um a count over 350 mm).

All three channels are read in as few requests as the map allows, so one reading is one instant.
"""

from __future__ import annotations

import time

from pydantic import Field, model_validator

from cellctl.core.types import DistanceReading
from drivers.distance import DistanceOptions
from drivers.modbus_link import LinkOptions, ModbusIO, ModbusLink
from drivers.modbus_map import Image, MapModel, Number, Signal, check_distinct, plan_reads


class AnalogChannel(MapModel):
    value: Number
    raw_at_min: float = 3277.0  # counts at the sensors' min_range (0.5 V of a 0-10 V input read as 0..65535)
    raw_at_max: float = 62258.0  # counts at max_range (9.5 V)
    no_target_below: float = 1638.0  # counts (0.25 V): the sensor says it sees nothing
    no_target_above: float = 63897.0  # (9.75 V)
    valid: Signal | None = None  # the sensor's target-OK output, where it is wired

    @model_validator(mode="after")
    def _ordered(self) -> "AnalogChannel":
        lo, hi = sorted((self.raw_at_min, self.raw_at_max))
        if self.raw_at_min == self.raw_at_max:
            raise ValueError("raw_at_min and raw_at_max must differ")
        if not (self.no_target_below <= lo and hi <= self.no_target_above):
            raise ValueError("no_target_below .. no_target_above must contain raw_at_min .. raw_at_max")
        return self

    def distance(self, raw: float, min_range: float, max_range: float) -> float | None:
        if raw < self.no_target_below or raw > self.no_target_above:
            return None
        f = (raw - self.raw_at_min) / (self.raw_at_max - self.raw_at_min)
        return min_range + f * (max_range - min_range)

    def raw(self, distance: float | None, min_range: float, max_range: float) -> float:
        """Counts for ``distance`` (None: the no-target value): what a simulator serves."""
        if distance is None:
            return self.no_target_below - 1 if self.no_target_below >= 1 else self.no_target_above + 1
        f = (distance - min_range) / (max_range - min_range)
        return self.raw_at_min + f * (self.raw_at_max - self.raw_at_min)


def _channel(address: int) -> AnalogChannel:
    return AnalogChannel(value=Number(table="input_register", address=address, type="uint16"))


class ModbusDistanceOptions(LinkOptions, DistanceOptions):
    channels: tuple[AnalogChannel, ...] = Field(default_factory=lambda: (_channel(0), _channel(1), _channel(2)))

    @model_validator(mode="after")
    def _distinct(self) -> "ModbusDistanceOptions":
        named = {f"channels[{k}]": c.value for k, c in enumerate(self.channels)}
        named.update({f"channels[{k}].valid": c.valid for k, c in enumerate(self.channels) if c.valid is not None})
        check_distinct(named, "driver.distance_sensors")
        return self


class ModbusDistanceSensors:
    """DistanceSensors over a Modbus analog input module; callable from any thread."""

    Options = ModbusDistanceOptions

    def __init__(self, url, options: ModbusDistanceOptions | None, ctx) -> None:
        self.options = options or ModbusDistanceOptions()
        self.options.check_channels(len(self.options.channels))
        self.min_range, self.max_range = self.options.setup.min_range, self.options.setup.max_range
        items = []
        for c in self.options.channels:
            items.append((c.value.table, c.value.address, c.value.width))
            if c.valid is not None:
                items.append((c.valid.table, c.valid.address, 1))
        self._spans = plan_reads(items, self.options.max_read_gap)
        self._link = ModbusLink(host=url.host or "127.0.0.1", port=url.port or 502, unit=url.param("unit", 1, int),
                                options=self.options, device="distance_sensors")

    def connect(self) -> None:
        self._link.connect()

    def close(self) -> None:
        self._link.close()

    def read(self) -> DistanceReading:
        spans = self._spans

        async def fetch(io: ModbusIO) -> Image:
            return await io.read_image(spans)

        image = self._link.call("read distance sensors", fetch, requests=len(spans))
        t = time.monotonic()
        out: list[float | None] = []
        for c in self.options.channels:
            raw = float(image.number(c.value, self.options.word_order))
            d = c.distance(raw, self.min_range, self.max_range)
            if c.valid is not None and not image.signal(c.valid):
                d = None
            out.append(d)
        return DistanceReading(tuple(out), t)
