"""The interlock monitor on stub devices: order of reads, grouping, staleness, its own stall,
heartbeats, and that nothing kills its thread."""

import threading
import time
from types import SimpleNamespace

import pytest

from cellctl.core.errors import DeviceUnavailable
from cellctl.core.types import (
    INTERLOCK_INPUTS,
    InterlockReading,
    LaserState,
    RobotState,
)
from cellctl.core.vocab import State
from cellctl.runtime.config import InterlocksSection
from cellctl.runtime.interlocks import InterlockMonitor
from fakes.testing import wait_for


class Enclosure:
    def __init__(self, log):
        self.log = log
        self.inputs = {n: True for n in INTERLOCK_INPUTS}
        self.age = 0.0  # how old the reading claims to be
        self.heartbeats = 0
        self.fail = None

    def read_interlocks(self):
        self.log.append("enclosure")
        if self.fail:
            raise self.fail
        return InterlockReading(dict(self.inputs), all(self.inputs.values()), time.monotonic() - self.age)

    def write_heartbeat(self):
        self.heartbeats += 1


class Laser:
    def __init__(self, log):
        self.log = log
        self.delay = 0.0
        self.fault = None

    def read_state(self):
        self.log.append("laser")
        time.sleep(self.delay)
        return LaserState(True, False, False, False, False, self.fault, time.monotonic())


class Robot:
    def __init__(self, log):
        self.log = log
        self.kicks = 0
        self.protective = False

    def read_state(self):
        self.log.append("robot")
        return RobotState((0.4, 0, 0.6, 0, 3.14, 0), False, "running", "normal", self.protective, False,
                          time.monotonic())

    def kick_watchdog(self):
        self.kicks += 1


class Devices:
    def __init__(self):
        self.log = []
        self.enclosure = Enclosure(self.log)
        self.laser = Laser(self.log)
        self.robot = Robot(self.log)


@pytest.fixture
def rig():
    made = []

    def make(state=State.EXECUTE, hazard=True, lock_expected=True, on_trip=None, **settings):
        d = Devices()
        trips = []
        errors = []
        box = {"state": state}

        def record(trip):
            d.log.append(f"trip:{trip.cause}")
            trips.append(trip)
            if on_trip:
                on_trip(trip)

        s = InterlocksSection(**{"rate": 500.0, "stale_after": 0.05, "heartbeat_rate": 50.0, **settings})
        machine = type("Machine", (), {"state": property(lambda self: box["state"])})()
        safety = SimpleNamespace(permit_since=0.0, door_lock_expected=lock_expected, hazard=hazard)  # permit long on
        m = InterlockMonitor(d, s, machine, safety, record, on_error=lambda w, e: errors.append((w, e)))
        made.append(m)
        m.start()
        assert wait_for(lambda: m.loops > 2)
        return m, d, trips, errors, box

    yield make
    for m in made:
        m.stop()


def test_enclosure_is_judged_before_the_laser_is_read(rig):
    m, d, trips, _, _ = rig()
    d.laser.delay = 0.02  # a slow scan-head link
    time.sleep(0.03)
    d.log.clear()
    d.enclosure.inputs["door_closed"] = False
    assert wait_for(lambda: trips)
    i = d.log.index("trip:door_closed")
    assert d.log[i - 1] == "enclosure", d.log[max(0, i - 4):i + 1]


def test_one_trip_per_reading_with_the_strongest_reaction(rig):
    m, d, trips, _, _ = rig()
    d.enclosure.inputs.update(door_closed=False, estop_ok=False, fume_extraction_ok=False)
    assert wait_for(lambda: trips)
    time.sleep(0.02)
    assert len(trips) == 1
    assert trips[0].reaction == "abort" and trips[0].cause == "estop_ok"
    assert set(trips[0].causes) == {"estop_ok", "door_closed", "fume_extraction_ok"}


def test_trips_are_edge_triggered_and_rearm_reports_again(rig):
    m, d, trips, _, _ = rig()
    d.enclosure.inputs["air_pressure_ok"] = False
    assert wait_for(lambda: trips)
    time.sleep(0.02)
    assert len(trips) == 1
    m.rearm()
    assert wait_for(lambda: len(trips) == 2)
    d.enclosure.inputs["air_pressure_ok"] = True
    time.sleep(0.02)
    d.enclosure.inputs["air_pressure_ok"] = False
    assert wait_for(lambda: len(trips) == 3)


def test_suspend_reactions_only_where_something_may_move(rig):
    m, d, trips, _, box = rig(state=State.HELD)
    d.enclosure.inputs["door_closed"] = False
    time.sleep(0.03)
    assert trips == []
    assert m.check()[0] == "door_closed"  # still not OK for the gate
    box["state"] = State.HOLDING  # a tile may still be finishing
    assert wait_for(lambda: trips)
    assert trips[0].reaction == "suspend"


def test_door_lock_counts_only_when_cellctl_asked_for_it(rig):
    m, d, trips, _, _ = rig(lock_expected=False)
    d.enclosure.inputs["door_locked"] = False
    time.sleep(0.03)
    assert trips == []
    assert "door_locked" not in m.conditions


def test_an_old_reading_is_not_ok(rig):
    m, d, trips, _, _ = rig()
    assert m.check() is None
    d.enclosure.age = 0.2  # a driver handing out a cached reading
    assert wait_for(lambda: m.check() is not None)
    cause, why = m.check()
    assert cause == "stale_reading" and "interlock reading" in why
    assert wait_for(lambda: trips)
    assert trips[0].cause == "stale_reading" and trips[0].reaction == "abort"


def test_stale_trips_only_with_something_to_stop(rig):
    m, d, trips, _, _ = rig(hazard=False)
    d.enclosure.age = 0.2
    time.sleep(0.03)
    assert trips == []
    assert m.check()[0] == "stale_reading"


def test_a_stalled_monitor_is_itself_a_stale_reading(rig):
    m, d, trips, _, _ = rig()
    assert m.check() is None
    gate = threading.Event()
    original = d.robot.read_state

    def hang():
        gate.wait(5)
        return original()

    d.robot.read_state = hang
    try:
        assert wait_for(lambda: m.check() is not None, 1.0)
        cause, why = m.check()
        assert cause == "stale_reading" and "monitor" in why
        assert m.stalled_for() > m.settings.stale_after
    finally:
        gate.set()
    assert wait_for(lambda: m.check() is None)


def test_heartbeat_and_watchdog_at_their_rate(rig):
    m, d, _, _, _ = rig(heartbeat_rate=50.0)
    h0, k0 = d.enclosure.heartbeats, d.robot.kicks
    time.sleep(0.4)
    beats, kicks = d.enclosure.heartbeats - h0, d.robot.kicks - k0
    assert 12 <= beats <= 24 and 12 <= kicks <= 24, (beats, kicks)


def test_a_lost_link_trips_and_a_bug_does_not_kill_the_thread(rig):
    m, d, trips, errors, _ = rig()
    d.enclosure.fail = DeviceUnavailable("no Modbus link", device="enclosure")
    assert wait_for(lambda: trips)
    assert trips[0].cause == "device_link"
    # the trip comes from inside a loop: wait for that loop to end (its conditions published) before
    # the link comes back, or the next fault of the same cause is still the one already reported
    assert wait_for(lambda: "device_link" in m.conditions)
    d.enclosure.fail = None
    assert wait_for(lambda: "device_link" not in m.conditions)
    d.enclosure.fail = ZeroDivisionError("a bug in a driver")
    assert wait_for(lambda: len(trips) >= 2)
    assert trips[-1].cause == "device_link" and "ZeroDivisionError" in trips[-1].detail
    assert errors and m.thread.is_alive()
    loops = m.loops
    assert wait_for(lambda: m.loops > loops + 5)


def test_a_failing_trip_handler_leaves_the_monitor_running(rig):
    def boom(trip):
        raise RuntimeError("handler bug")

    m, d, trips, errors, _ = rig(on_trip=boom)
    d.enclosure.inputs["estop_ok"] = False
    assert wait_for(lambda: errors)
    assert errors[0][0] == "trip handler"
    loops = m.loops
    assert wait_for(lambda: m.loops > loops + 5)
    assert m.thread.is_alive()


def test_laser_fault_and_robot_stop_block_the_gate(rig):
    m, d, trips, _, _ = rig()
    d.laser.fault = "E42"
    assert wait_for(lambda: m.check() is not None)
    assert m.check()[0] == "laser_fault"
    d.laser.fault = None
    d.robot.protective = True
    assert wait_for(lambda: m.check() is not None and m.check()[0] == "robot_protective_stop")
    assert {t.cause for t in trips} >= {"laser_fault", "robot_protective_stop"}
