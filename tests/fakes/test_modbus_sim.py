"""The Modbus cell simulator seen from outside, with pymodbus's own client rather than cellctl's."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusIOException

from cellctl.core.errors import CellError, ConfigError
from cellctl.runtime.config import load_config
from fakes.modbus_sim import ModbusCellSimulator, main
from fakes.protocol_cell import wait_until
from fakes.standalone import parse_fault
from fakes.world import SimWorld


@pytest.fixture
def config():
    return load_config(None, ['devices.enclosure="modbus-tcp://127.0.0.1:0?unit=1"',
                              'devices.laser="modbus-tcp://127.0.0.1:0?unit=2"',
                              "driver.enclosure.watchdog_timeout=0.2"]).config


@pytest.fixture
def world(config):
    return SimWorld.build(config.sim)


@pytest.fixture
def sim(config, world):
    s = ModbusCellSimulator(config, world)
    s.start()
    yield s
    s.stop()


@pytest.fixture
def client(sim):
    c = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=0.5, retries=0)
    assert c.connect()
    yield c
    c.close()


def test_serves_the_default_maps_of_both_units(sim, client):
    assert sim.url("enclosure") == f"modbus-tcp://127.0.0.1:{sim.port}?unit=1"
    assert sim.url("laser") == f"modbus-tcp://127.0.0.1:{sim.port}?unit=2"
    bits = client.read_discrete_inputs(0, count=8, device_id=1).bits[:8]
    assert bits == [True, False, True, True, True, True, True, False]  # door not locked yet, no enable
    status = client.read_input_registers(0, count=4, device_id=2).registers
    assert status == [0, 0, 0, 0]


def test_outside_the_map_is_an_illegal_address(sim, client):
    r = client.read_discrete_inputs(100, count=1, device_id=1)
    assert r.isError() and r.exception_code == 2


def test_laser_enable_is_permit_and_heartbeat_and_inputs(sim, client):
    client.write_coils(3, [True, True], device_id=1)  # door lock, permit
    assert not client.read_discrete_inputs(7, count=1, device_id=1).bits[0]  # no heartbeat yet
    client.write_register(0, 1, device_id=1)
    assert client.read_discrete_inputs(7, count=1, device_id=1).bits[0]
    client.write_register(0, 1, device_id=1)  # the same value again is no heartbeat
    time.sleep(0.25)
    assert not client.read_discrete_inputs(7, count=1, device_id=1).bits[0]
    client.write_register(0, 2, device_id=1)
    assert client.read_discrete_inputs(7, count=1, device_id=1).bits[0]
    sim.inject("air_low")
    assert not client.read_discrete_inputs(7, count=1, device_id=1).bits[0]
    assert sim.world.laser_enable() is False  # the simulated cell's chain is this PLC


def test_a_command_is_acknowledged_with_its_sequence_number(sim, client):
    client.write_registers(0, [4, 77], device_id=2)  # stop, sequence 77
    assert client.read_input_registers(2, count=2, device_id=2).registers == [0, 77]
    client.write_registers(0, [3, 78], device_id=2)  # fire while not armed
    assert client.read_input_registers(2, count=2, device_id=2).registers == [3, 78]
    client.write_registers(0, [99, 79], device_id=2)
    assert client.read_input_registers(2, count=2, device_id=2).registers == [7, 79]


def test_the_link_is_cut_and_restored(sim, client):
    sim.inject("plc_link_down")
    assert wait_until(lambda: _refused(sim.port), timeout=2.0)
    with pytest.raises((ConnectionException, ModbusIOException)):  # closed, or (accepted during the cut) mute
        client.read_discrete_inputs(0, count=1, device_id=1)
    sim.faults.clear()
    assert wait_until(lambda: not _refused(sim.port), timeout=2.0)
    fresh = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=0.5, retries=0)
    try:
        assert fresh.connect()
        assert not fresh.read_discrete_inputs(0, count=1, device_id=1).isError()
    finally:
        fresh.close()


def _refused(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) != 0


def test_no_reply_silences_the_scan_head_only(sim, client):
    sim.inject("laser_no_reply")
    with pytest.raises(ModbusIOException):
        client.read_input_registers(0, count=1, device_id=2)
    client.close()
    assert client.connect()
    assert not client.read_discrete_inputs(0, count=1, device_id=1).isError()


def test_stop_is_idempotent_and_frees_the_port(config, world):
    s = ModbusCellSimulator(config, world)
    s.start()
    port = s.port
    assert world.devices["enclosure"] is s
    s.stop()
    s.stop()
    assert "enclosure" not in world.devices
    again = ModbusCellSimulator(config, world, port=port)
    again.start()
    try:
        assert again.port == port
    finally:
        again.stop()


def test_a_port_in_use_is_a_clear_error(config, world):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        s = ModbusCellSimulator(config, world, port=busy.getsockname()[1])
        with pytest.raises(CellError, match="cannot listen on 127.0.0.1"):
            s.start()


def test_both_devices_on_one_unit_is_refused(world):
    config = load_config(None, ['devices.enclosure="modbus-tcp://127.0.0.1:0?unit=3"',
                                'devices.laser="modbus-tcp://127.0.0.1:0?unit=3"']).config
    with pytest.raises(ConfigError, match="both at unit 3"):
        ModbusCellSimulator(config, world)


def test_fault_specs():
    assert parse_fault("door_open@2+1.5") == ("door_open", 2.0, 1.5)
    assert parse_fault("estop") == ("estop", 0.0, None)
    with pytest.raises(ConfigError):
        parse_fault("estop@soon")


def test_help_exits_cleanly(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "--port" in capsys.readouterr().out


def test_cellctl_fake_plc_runs_until_sigterm(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "cellctl", "fake", "plc", "--port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    try:
        line = proc.stdout.readline()
        assert f"127.0.0.1:{port}?unit=1" in line, proc.stderr.read() if proc.poll() is not None else line
        c = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
        try:
            assert c.connect()
            assert not c.read_discrete_inputs(0, count=8, device_id=1).isError()
        finally:
            c.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
