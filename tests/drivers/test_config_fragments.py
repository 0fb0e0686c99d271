"""The Modbus and serial drivers' tables in config/cell.example.toml and config/sim-protocol.toml:
valid, complete, and runnable."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from cellctl.runtime.config import apply_overrides, check_driver_options, read_toml, validate
from drivers.modbus_distance import ModbusDistanceOptions
from drivers.modbus_enclosure import ModbusEnclosureOptions
from drivers.modbus_scanhead import ModbusScanHeadOptions
from drivers.serial_laser import SerialLaserOptions
from drivers.ur import URRobotOptions
from fakes.protocol_cell import ProtocolCell

CONFIG = Path(__file__).resolve().parents[2] / "config"
EXAMPLE = CONFIG / "cell.example.toml"
MODELS = {"enclosure": ModbusEnclosureOptions, "laser": ModbusScanHeadOptions, "laser_source": SerialLaserOptions,
          "robot": URRobotOptions, "distance_sensors": ModbusDistanceOptions}


def _keys(data: Any, prefix: str = "") -> set[str]:
    if not isinstance(data, dict):
        return set()
    out = set()
    for k, v in data.items():
        if v is None:
            continue  # an optional key left out (a signal's bit)
        out.add(f"{prefix}{k}")
        out |= _keys(v, f"{prefix}{k}.")
    return out


@pytest.mark.parametrize("kind", MODELS)
def test_the_example_documents_every_key_at_its_default(kind):
    table = tomllib.loads(EXAMPLE.read_text())["driver"][kind]
    model = MODELS[kind]
    assert model.model_validate(table) == model()
    # the cell-wide settings a driver is given come from their own keys ([limits], [interlocks], ...)
    defaults = {k: v for k, v in model().model_dump(mode="json").items() if k not in getattr(model, "CELL_SETTINGS", {})}
    assert _keys(table) >= _keys(defaults), sorted(_keys(defaults) - _keys(table))


def test_every_key_of_the_example_has_a_comment():
    """On its line, on the line above, or in its table's header (for tables of short codes)."""
    undocumented = []
    previous, header_comment = "", False
    for line in EXAMPLE.read_text().splitlines():
        s = line.strip()
        if s.startswith("["):
            header_comment = "#" in s
        elif s and not s.startswith("#") and "=" in s and "#" not in s:
            if not (header_comment or previous.startswith("#")):
                undocumented.append(s)
        if s:
            previous = s
    assert not undocumented


def test_the_sim_protocol_config_runs_the_drivers_on_the_simulators(tmp_path):
    data = read_toml(CONFIG / "sim-protocol.toml")
    fragment = data
    assert {"plc", "laser"} <= set(data["sim"]["servers"])
    check_driver_options(validate(data, "sim-protocol"), "sim-protocol")
    # the fragment's fixed port and link, moved out of the way of anything else on this machine
    data = apply_overrides(data, [
        'devices.enclosure="modbus-tcp://127.0.0.1:0?unit=1"',
        'devices.laser="modbus-tcp://127.0.0.1:0?unit=2"',
        f'devices.laser_source="serial://{tmp_path}/laser?baud=57600"',
        'sim.servers=["plc", "laser"]',  # the robot's emulator has tests of its own
    ])
    config = validate(data, "sim-protocol")
    with ProtocolCell(config) as cell:
        assert cell.enclosure.options.timeout == fragment["driver"]["enclosure"]["timeout"]
        assert cell.enclosure.read_interlocks().failed() == ("door_locked",)
        assert not cell.laser.read_state().emitting
        assert not cell.laser_source.read_state().emission
