"""The serial laser-source driver against the pty simulator."""

from __future__ import annotations

import threading
import time

import pytest
from pydantic import ValidationError

from cellctl.core.errors import (
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    DeviceUnavailable,
    ProtocolError,
)
from drivers.registry import DriverContext, parse_url
from drivers.serial_laser import SerialLaserOptions, SerialLaserSource
from fakes.protocol_cell import ready_for_laser, wait_until


def test_the_whole_command_set(cell):
    src, sim = cell.laser_source, cell.serial_sim
    ready_for_laser(cell)
    src.set_power(0.8)
    src.aiming_beam(True)
    src.emission_on()
    cell.enclosure.write_heartbeat()
    s = src.read_state()
    assert s.emission and s.aiming_beam and s.fault is None
    assert s.power_setpoint == pytest.approx(0.8)
    assert s.output_power == pytest.approx(80.0)
    src.aiming_beam(False)
    src.emission_off()
    s = src.read_state()
    assert not s.emission and not s.aiming_beam and s.output_power == 0.0
    assert {"EMON", "EMOFF", "SDC 80.0", "ABN", "ABF", "STA", "RCS", "ROP"} <= set(sim.received)


def test_emission_shows_only_while_the_chain_grants_laser_enable(cell):
    src = cell.laser_source
    src.set_power(0.5)
    src.emission_on()
    s = src.read_state()  # no permit, no heartbeat: the hardwired chain is open
    assert not s.emission and s.output_power == 0.0
    assert cell.serial_sim.emission_requested


def test_power_outside_0_to_1_is_refused(cell):
    with pytest.raises(DeviceFault, match="outside 0..1"):
        cell.laser_source.set_power(1.5)


def test_a_garbled_reply_is_quoted_and_emission_goes_off(cell):
    src, sim = cell.laser_source, cell.serial_sim
    src.emission_on()
    assert sim.emission_requested
    sim.inject("source_garbled")
    with pytest.raises(ProtocolError, match=r"laser_source: unexpected reply to 'STA': b'S\\x"):
        src.read_state()
    assert not sim.emission_requested  # the driver switched it off: the source was listening
    sim.faults.clear()
    assert not src.read_state().emission


def test_a_serial_timeout_is_bounded_and_the_next_contact_switches_emission_off(cell):
    src, sim = cell.laser_source, cell.serial_sim
    src.emission_on()
    sim.inject("source_no_reply")
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="laser_source: no reply to 'STA' within 150 ms"):
        src.read_state()
    assert time.monotonic() - t0 < 0.5
    assert sim.emission_requested  # nothing reached a source that does not listen
    sim.faults.clear()
    before = len(sim.received)
    s = src.read_state()
    assert sim.received[before] == "EMOFF"  # before anything else
    assert not s.emission and not sim.emission_requested


def test_a_fault_bit_is_named_and_emission_on_is_refused_with_the_sources_words(cell):
    src, sim = cell.laser_source, cell.serial_sim
    src.emission_on()
    sim.inject("source_fault")
    s = src.read_state()
    assert s.fault == "high back reflection" and not s.emission
    with pytest.raises(DeviceFault, match=r"refused 'EMON': 'ERR: emission not possible, fault present'"):
        src.emission_on()
    assert not sim.emission_requested


def test_an_unplugged_line_is_unavailable_then_reopened_with_emission_off(cell):
    src, sim = cell.laser_source, cell.serial_sim
    src.emission_on()
    sim.inject("source_unplugged")
    assert wait_until(lambda: not sim.path.exists(), timeout=1.0)
    with pytest.raises(DeviceUnavailable, match="laser_source: serial link to .* failed"):
        src.read_state()
    t0 = time.monotonic()
    with pytest.raises(DeviceUnavailable):
        src.read_state()
    assert time.monotonic() - t0 < 0.5  # backing off or refused at once: no wait
    sim.faults.clear()
    assert wait_until(lambda: _answers(src), timeout=2.0)
    assert not sim.emission_requested
    assert not src.read_state().emission


def test_close_switches_emission_off_even_while_backing_off(make_cell):
    cell = make_cell("driver.laser_source.backoff_min=30", "driver.laser_source.backoff_max=30")
    src, sim = cell.laser_source, cell.serial_sim
    src.emission_on()
    sim.inject("source_unplugged")
    assert wait_until(lambda: not sim.path.exists(), timeout=1.0)
    with pytest.raises(DeviceUnavailable):
        src.read_state()
    sim.faults.clear()
    assert wait_until(lambda: sim.path.exists(), timeout=1.0)
    with pytest.raises(DeviceUnavailable, match="next attempt in"):
        src.read_state()
    assert sim.emission_requested
    src.close()
    assert not sim.emission_requested


def _answers(src) -> bool:
    try:
        src.read_state()
        return True
    except DeviceError:
        return False


def test_emission_off_from_another_thread_while_reads_are_in_flight(cell):
    src, sim = cell.laser_source, cell.serial_sim
    errors: list[Exception] = []
    stop = threading.Event()

    def poll() -> None:
        while not stop.is_set():
            try:
                src.read_state()
            except Exception as exc:
                errors.append(exc)

    src.emission_on()
    threads = [threading.Thread(target=poll) for _ in range(3)]
    for t in threads:
        t.start()
    try:
        time.sleep(0.05)
        src.emission_off()
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert not errors  # no reply was ever taken for another command's
    assert not sim.emission_requested


def test_connect_to_a_missing_port_is_unavailable(cell, tmp_path):
    src = SerialLaserSource(parse_url(f"serial://{tmp_path}/nothing"), None, DriverContext())
    with pytest.raises(DeviceUnavailable, match="No such file"):
        src.connect()
    with pytest.raises(DeviceUnavailable, match="not connected"):
        src.read_state()


def test_connect_to_a_source_that_does_not_answer_is_unavailable(cell):
    cell.serial_sim.inject("source_no_reply")
    quick = SerialLaserOptions(connect_timeout=0.2)
    src = SerialLaserSource(parse_url(cell.config.devices.laser_source), quick, DriverContext())
    cell.laser_source.close()  # the port is opened exclusively
    with pytest.raises(DeviceUnavailable, match="no usable answer from the laser source"):
        src.connect()


def test_the_url_baud_wins_over_the_option(cell):
    url = parse_url("serial:///dev/ttyUSB0?baud=115200")
    assert SerialLaserSource(url, SerialLaserOptions(baud=9600), DriverContext()).baud == 115200
    assert SerialLaserSource(parse_url("serial:///dev/ttyUSB0"), SerialLaserOptions(baud=9600), DriverContext()).baud == 9600


# another vendor's dialect: other words, CR LF, a status word with other bits, power in watts
OTHER_SOURCE = [
    "driver.laser_source.terminator='\\r\\n'",
    "driver.laser_source.reply_terminator='\\r\\n'",
    "driver.laser_source.power_full_scale=500.0",
    "driver.laser_source.emission_bit=0",
    "driver.laser_source.aiming_bit=1",
    "driver.laser_source.fault_bits={4='water flow low', 5='fibre break'}",
    "driver.laser_source.error_reply='NAK (?P<value>.*)'",
    "driver.laser_source.error_example='NAK {value}'",
    "driver.laser_source.commands.emission_on={send='EMISSION ON', reply='OK', example='OK'}",
    "driver.laser_source.commands.emission_off={send='EMISSION OFF', reply='OK', example='OK'}",
    "driver.laser_source.commands.set_power={send='POWER {value:.0f}', reply='POWER=(?P<value>[0-9.]+)', example='POWER={value}'}",
    "driver.laser_source.commands.read_setpoint={send='POWER?', reply='POWER=(?P<value>[0-9.]+)', example='POWER={value}'}",
    "driver.laser_source.commands.status={send='STATUS?', reply='STATUS=(?P<value>[0-9]+)', example='STATUS={value}'}",
    "driver.laser_source.commands.output_power={send='OUTPUT?', reply='OUTPUT=(?P<value>[0-9.]+|Off)', example='OUTPUT={value}'}",
    "driver.laser_source.commands.aiming_on={send='GUIDE ON', reply='OK', example='OK'}",
    "driver.laser_source.commands.aiming_off={send='GUIDE OFF', reply='OK', example='OK'}",
]


def test_another_sources_command_set_maps_onto_the_driver(make_cell):
    cell = make_cell(*OTHER_SOURCE)
    src, sim = cell.laser_source, cell.serial_sim
    ready_for_laser(cell)
    src.set_power(0.5)
    src.emission_on()
    src.aiming_beam(True)
    s = src.read_state()
    assert s.emission and s.aiming_beam and s.power_setpoint == pytest.approx(0.5)
    assert "POWER 250" in sim.received and "EMISSION ON" in sim.received
    sim.inject("source_fault")
    assert src.read_state().fault == "water flow low"
    with pytest.raises(DeviceFault, match="NAK emission not possible"):
        src.emission_on()


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"commands": {"status": {"send": "STA", "reply": "STA: (?P<value>[0-9]+)", "example": "STATUS {value}"}}}, "does not match its own example"),  # noqa: E501
        ({"commands": {"status": {"send": "STA", "reply": "STA: [0-9]+", "example": "STA: {value}"}}}, "group named value"),
        ({"commands": {"emission_on": {"send": "EMON {value}", "reply": "EMON", "example": "EMON"}}}, "only set_power, set_prf, set_pulse_duration take"),  # noqa: E501
        ({"commands": {"status": {"send": "STA", "reply": "STA: (", "example": "STA: 1"}}}, "not a regular expression"),
        ({"emission_bit": 3}, "distinct bits"),
        ({"encoding": "klingon"}, "unknown text encoding"),
    ],
)
def test_a_command_set_that_cannot_work_is_refused(bad, message):
    with pytest.raises(ValidationError, match=message):
        SerialLaserOptions.model_validate(bad)
