"""The enclosure driver against the Modbus PLC simulator on 127.0.0.1."""

from __future__ import annotations

import socket
import sys
import threading
import time

import pytest

from cellctl.core.errors import DeviceUnavailable, ProtocolError
from cellctl.core.types import INTERLOCK_INPUTS
from drivers.modbus_enclosure import ModbusEnclosure, ModbusEnclosureOptions
from drivers.registry import DriverContext, parse_url
from fakes.enclosure import ENCLOSURE_FAULTS
from fakes.protocol_cell import heartbeat, ready_for_laser, wait_until


def test_constructing_does_not_connect(make_cell):
    cell = make_cell(connect=False)
    before = threading.active_count()
    ModbusEnclosure(parse_url(cell.plc_sim.url("enclosure")), None, DriverContext())
    assert threading.active_count() == before
    with pytest.raises(DeviceUnavailable, match="not connected"):
        cell.enclosure.read_interlocks()


def test_reads_every_input_as_ok_once_the_door_is_locked(cell):
    r = cell.enclosure.read_interlocks()
    assert set(r.inputs) == set(INTERLOCK_INPUTS)
    assert r.failed() == ("door_locked",) and not r.laser_enable
    cell.enclosure.lock_door(True)
    assert cell.enclosure.read_interlocks().all_ok()
    cell.enclosure.lock_door(False)
    assert cell.enclosure.read_interlocks().failed() == ("door_locked",)


@pytest.mark.parametrize("kind", [k for k, broken in ENCLOSURE_FAULTS.items() if broken])
def test_each_input_fault_shows_as_that_input_and_drops_laser_enable(cell, kind):
    ready_for_laser(cell)
    r = cell.enclosure.read_interlocks()
    assert r.all_ok() and r.laser_enable
    cell.plc_sim.inject(kind)
    r = cell.enclosure.read_interlocks()
    assert set(r.failed()) == set(ENCLOSURE_FAULTS[kind])
    assert not r.laser_enable
    cell.plc_sim.faults.clear()
    cell.enclosure.write_heartbeat()
    assert cell.enclosure.read_interlocks().laser_enable


def test_outputs_reach_the_plc(cell):
    plc = cell.plc_sim.plc
    for lights in [(True, False, False), (False, True, False), (False, False, True), (True, True, True), (False, False, False)]:
        cell.enclosure.set_stack_light(*lights)
        assert (plc.outputs["stack_red"], plc.outputs["stack_amber"], plc.outputs["stack_green"]) == lights
    cell.enclosure.lock_door(True)
    assert plc.outputs["door_lock"]
    cell.enclosure.set_laser_permit(True)
    assert plc.outputs["laser_permit"]
    cell.enclosure.set_laser_permit(False)
    assert not plc.outputs["laser_permit"]


def test_laser_enable_needs_permit_and_heartbeat(cell):
    cell.enclosure.lock_door(True)
    cell.enclosure.write_heartbeat()
    assert not cell.enclosure.read_interlocks().laser_enable  # no permit
    cell.enclosure.set_laser_permit(True)
    assert cell.enclosure.read_interlocks().laser_enable
    assert cell.plc_sim.plc.heartbeats >= 1


def test_heartbeat_loss_drops_laser_enable_and_its_return_restores_it(cell):
    ready_for_laser(cell)
    with heartbeat(cell.enclosure):
        time.sleep(0.4)  # longer than the 0.3 s watchdog: the heartbeat keeps enable up
        assert cell.enclosure.read_interlocks().laser_enable
    t0 = time.monotonic()
    assert wait_until(lambda: not cell.enclosure.read_interlocks().laser_enable, timeout=2.0)
    assert time.monotonic() - t0 >= 0.2  # the watchdog, not something else, dropped it
    assert cell.enclosure.read_interlocks().all_ok()  # every input still fine: only the heartbeat is missing
    cell.enclosure.write_heartbeat()
    assert cell.enclosure.read_interlocks().laser_enable


def test_link_cut_fails_fast_and_reconnects_with_the_permit_withdrawn(cell):
    ready_for_laser(cell)
    assert cell.enclosure.read_interlocks().laser_enable
    cell.plc_sim.inject("plc_link_down")
    assert wait_until(lambda: _unavailable(cell.enclosure), timeout=1.0)
    t0 = time.monotonic()
    with pytest.raises(DeviceUnavailable, match=r"enclosure: .*127\.0\.0\.1"):
        cell.enclosure.read_interlocks()
    assert time.monotonic() - t0 < 0.5  # refused or backing off: no long wait while the link is down
    cell.plc_sim.faults.clear()
    assert wait_until(lambda: not _unavailable(cell.enclosure), timeout=2.0)
    r = cell.enclosure.read_interlocks()
    assert not cell.plc_sim.plc.outputs["laser_permit"]
    assert not r.laser_enable
    cell.enclosure.set_laser_permit(True)
    cell.enclosure.write_heartbeat()
    assert cell.enclosure.read_interlocks().laser_enable


def _unavailable(enclosure) -> bool:
    try:
        enclosure.read_interlocks()
        return False
    except DeviceUnavailable:
        return True


def test_connect_to_nothing_is_unavailable_quickly_and_leaves_nothing_behind(cell):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dead = ModbusEnclosure(parse_url(f"modbus-tcp://127.0.0.1:{port}?unit=1"), None, DriverContext())
    t0 = time.monotonic()
    with pytest.raises(DeviceUnavailable, match=f"cannot connect to 127.0.0.1:{port}"):
        dead.connect()
    assert time.monotonic() - t0 < 1.5
    dead.close()


def test_close_withdraws_the_permit_and_connect_opens_again(cell):
    ready_for_laser(cell)
    assert cell.plc_sim.plc.outputs["laser_permit"]
    cell.enclosure.close()
    assert not cell.plc_sim.plc.outputs["laser_permit"]
    cell.enclosure.close()  # twice is fine
    cell.enclosure.connect()  # and it opens again
    assert cell.enclosure.read_interlocks().inputs["door_locked"]


def test_close_withdraws_the_permit_even_while_backing_off(make_cell):
    cell = make_cell("driver.enclosure.backoff_min=30", "driver.enclosure.backoff_max=30")
    ready_for_laser(cell)
    cell.plc_sim.inject("plc_link_down")
    assert wait_until(lambda: _unavailable(cell.enclosure), timeout=1.0)
    cell.plc_sim.faults.clear()
    assert wait_until(lambda: not _refused(cell.plc_sim.port), timeout=1.0)
    with pytest.raises(DeviceUnavailable, match="next attempt in"):
        cell.enclosure.read_interlocks()
    assert cell.plc_sim.plc.outputs["laser_permit"]  # the PLC kept it through the cut
    cell.enclosure.close()
    assert not cell.plc_sim.plc.outputs["laser_permit"]


def _refused(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


def test_an_exception_response_is_quoted(cell):
    wrong = ModbusEnclosureOptions.model_validate({"laser_enable": {"address": 300}})
    enc = ModbusEnclosure(parse_url(cell.plc_sim.url("enclosure")), wrong, DriverContext())
    enc.connect()
    try:
        with pytest.raises(ProtocolError, match=r"ExceptionResponse\(.*exception_code=2\).*illegal data address"):
            enc.read_interlocks()
        assert cell.enclosure.read_interlocks().inputs  # the device answers; the link stays up
    finally:
        enc.close()


def test_a_missing_sdk_is_named(cell, monkeypatch):
    monkeypatch.setitem(sys.modules, "pymodbus", None)
    enc = ModbusEnclosure(parse_url(cell.plc_sim.url("enclosure")), None, DriverContext())
    with pytest.raises(DeviceUnavailable, match="Python package pymodbus"):
        enc.connect()


# a map unlike the default in every way the options allow: inputs as register bits with mixed
# polarity, outputs as whole holding registers, a 32-bit heartbeat in little word order, unit 7
ODD_MAP = [
    'devices.enclosure="modbus-tcp://127.0.0.1:0?unit=7"',
    "driver.enclosure.word_order='little'",
    "driver.enclosure.inputs.door_closed={table='input_register', address=20, bit=0, active_low=true}",
    "driver.enclosure.inputs.door_locked={table='input_register', address=20, bit=1}",
    "driver.enclosure.inputs.estop_ok={table='input_register', address=20, bit=2, active_low=true}",
    "driver.enclosure.inputs.light_curtain_ok={table='discrete_input', address=100, active_low=true}",
    "driver.enclosure.inputs.fume_extraction_ok={table='discrete_input', address=101}",
    "driver.enclosure.inputs.air_pressure_ok={table='holding_register', address=50}",
    "driver.enclosure.inputs.laser_key_on={table='coil', address=30}",
    "driver.enclosure.laser_enable={table='input_register', address=21, bit=15}",
    "driver.enclosure.outputs.stack_red={table='holding_register', address=60}",
    "driver.enclosure.outputs.stack_amber={table='holding_register', address=61, active_low=true}",
    "driver.enclosure.outputs.stack_green={table='coil', address=31}",
    "driver.enclosure.outputs.door_lock={table='coil', address=32, active_low=true}",
    "driver.enclosure.outputs.laser_permit={table='holding_register', address=62}",
    "driver.enclosure.heartbeat={table='holding_register', address=70, type='uint32'}",
]


def test_a_non_default_map_works_end_to_end_and_on_the_wire(make_cell):
    from pymodbus.client import ModbusTcpClient

    cell = make_cell(*ODD_MAP)
    assert cell.plc_sim.url("enclosure").endswith("unit=7")
    ready_for_laser(cell)
    r = cell.enclosure.read_interlocks()
    assert r.all_ok() and r.laser_enable
    cell.enclosure.set_stack_light(True, True, False)
    assert cell.plc_sim.plc.outputs["stack_amber"] and not cell.plc_sim.plc.outputs["stack_green"]
    cell.plc_sim.inject("door_open")
    assert set(cell.enclosure.read_interlocks().failed()) == {"door_closed", "door_locked"}
    cell.plc_sim.faults.clear()
    cell.plc_sim.inject("light_curtain")
    assert cell.enclosure.read_interlocks().failed() == ("light_curtain_ok",)
    cell.plc_sim.faults.clear()

    raw = ModbusTcpClient("127.0.0.1", port=cell.plc_sim.port, timeout=1)
    try:
        assert raw.connect()
        cell.enclosure.write_heartbeat()
        word = raw.read_input_registers(20, count=2, device_id=7).registers
        assert word[0] & 0b111 == 0b010  # door closed and e-stop OK read as 0 (active low), locked as 1
        assert word[1] >> 15 == 1  # laser enable in bit 15 of the next register
        assert raw.read_holding_registers(61, count=1, device_id=7).registers == [0]  # amber on, active low
        hb = raw.read_holding_registers(70, count=2, device_id=7).registers
        cell.enclosure.write_heartbeat()
        hb2 = raw.read_holding_registers(70, count=2, device_id=7).registers
        assert hb2[0] == hb[0] + 1 and hb2[1] == hb[1]  # little word order: the low word comes first
    finally:
        raw.close()
