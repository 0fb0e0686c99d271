"""The scan-head driver against the Modbus scan-head simulator on 127.0.0.1."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from cellctl.core.errors import (
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    DeviceUnavailable,
)
from cellctl.core.types import TilePattern
from fakes.protocol_cell import heartbeat, ready_for_laser, wait_until

SQUARE = TilePattern(size=0.05)
TRIANGLE = TilePattern(size=0.05, clip=((-0.02, -0.02), (0.025, -0.02), (0.0, 0.025)), passes=2)


def fire_time(cell, pattern: TilePattern) -> float:
    """Real seconds the simulator takes for ``pattern`` (laser.tile_time, scaled by area and passes)."""
    c = cell.config
    return c.sim.time_scale * c.laser.tile_time * pattern.passes * pattern.area() / c.laser.tile_size**2


def test_fires_a_tile_with_busy_set_for_the_pattern_time(cell):
    ready_for_laser(cell)
    with heartbeat(cell.enclosure):
        cell.laser.load_pattern(TRIANGLE)
        loaded = cell.plc_sim.scanhead.pattern
        assert loaded.passes == 2 and loaded.size == pytest.approx(0.05)
        assert np.allclose(loaded.clip, TRIANGLE.clip, atol=1e-6)
        cell.laser.arm()
        t0 = time.monotonic()
        cell.laser.fire()
        s = cell.laser.read_state()
        assert s.busy and s.emitting and s.armed and s.enabled and not s.tile_done
        assert wait_until(lambda: not cell.laser.read_state().busy, timeout=5.0)
        elapsed = time.monotonic() - t0
    s = cell.laser.read_state()
    assert s.tile_done and not s.emitting and s.fault is None
    expected = fire_time(cell, TRIANGLE)
    assert expected * 0.9 <= elapsed <= expected + 1.0
    assert cell.plc_sim.scanhead.fired == [loaded]


def test_arm_needs_laser_enable(cell):
    cell.laser.load_pattern(SQUARE)
    with pytest.raises(DeviceFault, match="cannot arm: laser enable is off"):
        cell.laser.arm()
    assert not cell.laser.read_state().armed


def test_fire_needs_arm(cell):
    ready_for_laser(cell)
    cell.laser.load_pattern(SQUARE)
    with pytest.raises(DeviceFault, match="cannot fire: not armed"):
        cell.laser.fire()
    assert not cell.plc_sim.scanhead.emitting()


def test_a_command_counts_only_once_the_controller_acknowledged_it(cell):
    cell.plc_sim.scanhead.command_latency = 0.03  # a controller that acts in its next cycle
    ready_for_laser(cell)
    cell.laser.load_pattern(SQUARE)
    cell.laser.arm()
    assert cell.laser.read_state().armed
    cell.enclosure.set_laser_permit(False)
    cell.laser.emission_off()
    assert not cell.laser.read_state().armed
    with pytest.raises(DeviceFault, match="cannot arm: laser enable is off"):
        cell.laser.arm()  # the answer to this command, not the "ok" left from the last one


def test_emission_off_is_idempotent_and_disarms(cell):
    ready_for_laser(cell)
    cell.laser.load_pattern(SQUARE)
    cell.laser.arm()
    cell.laser.emission_off()
    cell.laser.emission_off()
    s = cell.laser.read_state()
    assert not s.armed and not s.emitting


def test_laser_enable_dropping_mid_tile_interrupts_it(cell):
    ready_for_laser(cell)
    long_tile = TilePattern(size=0.05, passes=20)
    with heartbeat(cell.enclosure):
        cell.laser.load_pattern(long_tile)
        cell.laser.arm()
        cell.laser.fire()
        assert cell.laser.read_state().emitting
        cell.plc_sim.inject("estop")
        s = cell.laser.read_state()
    assert not s.emitting and not s.busy and not s.tile_done and not s.enabled
    start, end = cell.plc_sim.scanhead.emission_log[-1]
    assert end is not None and end - start < fire_time(cell, long_tile)


def test_heartbeat_loss_mid_tile_interrupts_it(cell):
    ready_for_laser(cell)
    cell.laser.load_pattern(TilePattern(size=0.05, passes=40))  # 1.6 s, far beyond the 0.3 s watchdog
    cell.laser.arm()
    cell.laser.fire()
    assert cell.laser.read_state().emitting
    assert wait_until(lambda: not cell.laser.read_state().emitting, timeout=1.0)
    s = cell.laser.read_state()
    assert not s.tile_done and not s.enabled
    assert not cell.plc_sim.scanhead.emitting()


def test_a_scan_head_fault_is_reported_and_must_be_cleared_before_reset(cell):
    ready_for_laser(cell)
    cell.plc_sim.inject("laser_fault")
    s = cell.laser.read_state()
    assert s.fault == "E42 galvo servo error"
    with pytest.raises(DeviceFault, match="cannot arm: fault present"):
        cell.laser.arm()
    with pytest.raises(DeviceFault, match="fault present"):
        cell.laser.reset_fault()
    cell.plc_sim.faults.clear()
    cell.laser.reset_fault()
    assert cell.laser.read_state().fault is None


def test_no_reply_is_a_timeout_then_the_head_is_stopped_on_reconnect(cell):
    ready_for_laser(cell)
    with heartbeat(cell.enclosure):
        cell.laser.load_pattern(TilePattern(size=0.05, passes=40))
        cell.laser.arm()
        cell.laser.fire()
        cell.plc_sim.inject("laser_no_reply")
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match=r"laser: no reply to read input_register 0\.\.3 .* within 150 ms"):
            cell.laser.read_state()
        assert time.monotonic() - t0 < 1.0
        with pytest.raises((DeviceTimeout, DeviceUnavailable)):
            cell.laser.emission_off()
        assert cell.plc_sim.scanhead.emitting()  # a hung controller keeps doing what it did
        cell.plc_sim.faults.clear()
        assert wait_until(lambda: _answers(cell.laser), timeout=2.0)
    assert cell.plc_sim.scanhead.commands[-1][1] == "stop"
    s = cell.laser.read_state()
    assert not s.emitting and not s.armed and not s.tile_done
    with pytest.raises(DeviceFault, match="not armed"):
        cell.laser.fire()


def _answers(laser) -> bool:
    try:
        laser.read_state()
        return True
    except DeviceError:
        return False


def test_link_cut_mid_fire_and_restored(cell):
    ready_for_laser(cell)
    long_tile = TilePattern(size=0.05, passes=40)
    with heartbeat(cell.enclosure):
        cell.laser.load_pattern(long_tile)
        cell.laser.arm()
        cell.laser.fire()
        assert cell.laser.read_state().emitting
        cell.plc_sim.inject("plc_link_down")
        assert wait_until(lambda: not _answers(cell.laser), timeout=1.0)
        with pytest.raises(DeviceUnavailable, match=r"laser: .*127\.0\.0\.1"):
            cell.laser.read_state()
        # the heartbeat cannot reach the PLC: its watchdog drops enable and the tile stops
        assert wait_until(lambda: not cell.plc_sim.scanhead.emitting(), timeout=1.0)
        stops_before = sum(1 for _, name in cell.plc_sim.scanhead.commands if name == "stop")
        cell.plc_sim.faults.clear()
        assert wait_until(lambda: _answers(cell.laser), timeout=2.0)
    s = cell.laser.read_state()
    assert not s.emitting and not s.busy and not s.tile_done and not s.armed
    assert sum(1 for _, name in cell.plc_sim.scanhead.commands if name == "stop") == stops_before + 1
    start, end = cell.plc_sim.scanhead.emission_log[-1]
    assert end is not None and end - start < fire_time(cell, long_tile)


def test_emission_off_from_another_thread_while_calls_are_in_flight(cell):
    ready_for_laser(cell)
    errors: list[Exception] = []
    stop = threading.Event()

    def poll() -> None:
        while not stop.is_set():
            try:
                cell.laser.read_state()
            except Exception as exc:
                errors.append(exc)

    with heartbeat(cell.enclosure):
        cell.laser.load_pattern(TilePattern(size=0.05, passes=40))
        cell.laser.arm()
        pollers = [threading.Thread(target=poll) for _ in range(3)]
        for t in pollers:
            t.start()
        try:
            cell.laser.fire()
            time.sleep(0.05)
            t0 = time.monotonic()
            cell.laser.emission_off()
            took = time.monotonic() - t0
        finally:
            stop.set()
            for t in pollers:
                t.join()
    assert not errors
    assert not cell.plc_sim.scanhead.emitting()
    assert took < 1.0


def test_close_stops_the_head_and_it_connects_again(cell):
    ready_for_laser(cell)
    cell.laser.load_pattern(SQUARE)
    cell.laser.arm()
    cell.laser.close()
    assert not cell.plc_sim.scanhead.armed
    cell.laser.close()
    cell.laser.connect()
    cell.laser.arm()
    assert cell.laser.read_state().armed


def test_close_stops_the_head_even_while_backing_off(make_cell):
    cell = make_cell("driver.laser.backoff_min=30", "driver.laser.backoff_max=30")
    ready_for_laser(cell)
    cell.laser.load_pattern(SQUARE)
    cell.laser.arm()
    cell.plc_sim.inject("laser_no_reply")
    with pytest.raises(DeviceTimeout):
        cell.laser.read_state()
    cell.plc_sim.faults.clear()
    with pytest.raises(DeviceUnavailable, match="next attempt in"):
        cell.laser.read_state()
    assert cell.plc_sim.scanhead.armed
    cell.laser.close()
    assert not cell.plc_sim.scanhead.armed


def test_a_pattern_the_controller_cannot_hold_is_refused_before_anything_is_sent(cell):
    corners = tuple((0.01 * i, 0.001 * i * i) for i in range(40))
    with pytest.raises(DeviceFault, match="40 corners; the controller holds at most 32"):
        cell.laser.load_pattern(TilePattern(size=0.05, clip=corners))
    assert cell.plc_sim.scanhead.pattern is None


ODD_MAP = [
    'devices.laser="modbus-tcp://127.0.0.1:0?unit=9"',
    "driver.laser.word_order='little'",
    "driver.laser.length_unit=1e-6",
    "driver.laser.max_vertices=8",
    "driver.laser.registers.command={address=200}",
    "driver.laser.registers.sequence={address=210}",
    "driver.laser.registers.size={address=300, type='int32'}",
    "driver.laser.registers.passes={address=302}",
    "driver.laser.registers.vertex_count={address=303}",
    "driver.laser.registers.vertices=400",
    "driver.laser.registers.status={table='input_register', address=50}",
    "driver.laser.registers.fault_code={table='input_register', address=51}",
    "driver.laser.registers.result={table='input_register', address=60}",
    "driver.laser.registers.result_sequence={table='input_register', address=61}",
    "driver.laser.status_bits={enabled=15, armed=14, emitting=13, busy=12, tile_done=11, fault=10}",
    "driver.laser.commands={load=11, arm=12, fire=13, stop=14, reset_fault=15, set_recipe=16}",
    "driver.laser.results={ok=1, no_pattern=2, not_enabled=3, not_armed=4, busy=5, fault=6, bad_pattern=7, unknown_command=8, "
    "bad_recipe=9}",
    "driver.laser.registers.recipe_scan_speed={address=500, type='float32'}",
    "driver.laser.registers.recipe_line_pitch={address=510, type='float32'}",
    "driver.laser.registers.recipe_hatch_angle={address=520, type='int32'}",
    "driver.laser.registers.recipe_passes={address=530}",
    "driver.laser.registers.active_scan_speed={table='input_register', address=70, type='float32'}",
    "driver.laser.registers.active_line_pitch={table='input_register', address=80, type='float32'}",
    "driver.laser.registers.active_hatch_angle={table='input_register', address=90, type='int32'}",
    "driver.laser.registers.active_passes={table='holding_register', address=540}",
]


def test_a_non_default_map_works_end_to_end(make_cell):
    cell = make_cell(*ODD_MAP)
    ready_for_laser(cell)
    with pytest.raises(DeviceFault, match="cannot fire: not armed"):
        cell.laser.fire()
    with heartbeat(cell.enclosure):
        cell.laser.load_pattern(TRIANGLE)
        assert np.allclose(cell.plc_sim.scanhead.pattern.clip, TRIANGLE.clip, atol=1e-6)
        cell.laser.arm()
        cell.laser.fire()
        assert cell.laser.read_state().busy
        assert wait_until(lambda: cell.laser.read_state().tile_done, timeout=5.0)
    assert cell.plc_sim.scanhead.holding[303] == 3  # vertex count where the map says
