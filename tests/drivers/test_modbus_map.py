"""Register-map models and codecs shared by the Modbus drivers and the simulator."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from drivers.modbus_enclosure import ModbusEnclosureOptions
from drivers.modbus_map import (
    Image,
    Number,
    Output,
    Signal,
    Span,
    from_registers,
    plan_reads,
    register_runs,
    to_registers,
)
from drivers.modbus_scanhead import ModbusScanHeadOptions


@pytest.mark.parametrize(
    "value, type_, big",
    [
        (1.0, "float32", [0x3F80, 0x0000]),
        (-2.5, "float32", [0xC020, 0x0000]),
        (0x12345678, "uint32", [0x1234, 0x5678]),
        (-2, "int32", [0xFFFF, 0xFFFE]),
        (-1, "int16", [0xFFFF]),
        (65535, "uint16", [0xFFFF]),
    ],
)
def test_number_encoding_on_the_wire(value, type_, big):
    assert to_registers(value, type_, "big") == big
    assert to_registers(value, type_, "little") == big[::-1]
    assert from_registers(big, type_, "big") == value
    assert from_registers(big[::-1], type_, "little") == value


def test_a_value_that_does_not_fit_is_refused():
    with pytest.raises(ValueError, match="uint16"):
        to_registers(70000, "uint16", "big")


def test_signal_polarity_and_bits():
    assert Signal(table="discrete_input", address=0).decode(True) is True
    assert Signal(table="discrete_input", address=0, active_low=True).decode(True) is False
    s = Signal(table="input_register", address=3, bit=4)
    assert s.decode(0b10000) is True and s.decode(0b01111) is False
    assert Signal(table="holding_register", address=3).decode(7) is True
    assert Signal(table="holding_register", address=3, active_low=True).decode(0) is True
    assert Output(table="coil", address=1, active_low=True).raw(True) is False
    assert Output(table="holding_register", address=1).raw(True) == 1


def test_map_entries_that_cannot_work_are_refused():
    with pytest.raises(ValidationError, match="register tables only"):
        Signal(table="coil", address=0, bit=2)
    with pytest.raises(ValidationError, match="output must be a coil or a whole holding register"):
        Output(table="holding_register", address=0, bit=1)
    with pytest.raises(ValidationError):
        Output(table="discrete_input", address=0)
    with pytest.raises(ValidationError, match="past register 65535"):
        Number(address=65535, type="float32")


def test_reads_are_merged_across_small_gaps_and_split_at_limits():
    items = [("discrete_input", a, 1) for a in (0, 1, 2, 7)] + [("input_register", 0, 2), ("input_register", 40, 1)]
    spans = plan_reads(items, max_gap=8)
    assert Span("discrete_input", 0, 8) in spans
    assert Span("input_register", 0, 2) in spans and Span("input_register", 40, 1) in spans
    big = [("holding_register", a, 1) for a in range(0, 300)]
    assert all(s.count <= 125 for s in plan_reads(big))
    assert sum(s.count for s in plan_reads(big)) == 300


def test_image_decodes_signals_and_numbers():
    image = Image()
    image.put(Span("input_register", 10, 3), [0x0008, 0x0000, 0x3F80])
    assert image.signal(Signal(table="input_register", address=10, bit=3)) is True
    assert image.number(Number(table="input_register", address=11, type="float32"), "little") == 1.0


def test_register_runs_group_consecutive_addresses():
    assert register_runs({5: 1, 6: 2, 9: 3}) == [(5, [1, 2]), (9, [3])]
    assert [len(v) for _, v in register_runs({a: 0 for a in range(200)})] == [123, 77]


def test_two_signals_on_one_place_are_refused():
    with pytest.raises(ValidationError, match="door_closed and door_locked|door_locked and door_closed"):
        ModbusEnclosureOptions.model_validate({"inputs": {"door_locked": {"address": 0}}})
    with pytest.raises(ValidationError, match="both use holding_register"):
        ModbusEnclosureOptions.model_validate({"heartbeat": {"address": 0}, "outputs": {"stack_red": {"table": "holding_register", "address": 0}}})  # noqa: E501
    # two bits of one register are two places
    ModbusEnclosureOptions.model_validate(
        {"inputs": {"door_closed": {"table": "input_register", "address": 0, "bit": 0},
                    "door_locked": {"table": "input_register", "address": 0, "bit": 1}}}
    )


def test_scanhead_map_checks():
    with pytest.raises(ValidationError, match="both use holding_register"):
        ModbusScanHeadOptions.model_validate({"registers": {"passes": {"address": 7}}})
    with pytest.raises(ValidationError, match="command codes must be distinct"):
        ModbusScanHeadOptions.model_validate({"commands": {"arm": 1}})
    with pytest.raises(ValidationError, match="fault code 0"):
        ModbusScanHeadOptions.model_validate({"fault_codes": {"0": "none"}})
    o = ModbusScanHeadOptions.model_validate({"fault_codes": {"12": "mirror"}})
    assert o.fault_codes == {12: "mirror"}
