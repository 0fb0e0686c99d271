"""One contract for the Enclosure, Laser and LaserSource Protocols, run against the in-memory fakes
and against the real Modbus and serial drivers on their protocol simulators.

Both sides serve the same behaviour models (``fakes.models``): the cases here that pin a rule of
the model (the door lock's feedback, firing without enable, a source fault's latch) are the ones
on which the fakes and the simulators used to disagree."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from cellctl.core.errors import (
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    DeviceUnavailable,
    RecipeMismatch,
)
from cellctl.core.types import LaserRecipe, TilePattern
from cellctl.runtime.config import load_config
from drivers.base import Enclosure, Laser, LaserSource
from fakes.compose import open_configured, sim_context
from fakes.protocol_cell import (
    QUICK,
    ProtocolCell,
    heartbeat,
    protocol_config,
    wait_until,
)


@pytest.fixture(params=["fake", "protocol"])
def devices(request, tmp_path):
    if request.param == "fake":
        scale = load_config(None).config.sim.time_scale
        # the fake PLC's heartbeat watchdog: 0.5 s real at the simulated cell's time scale, as before
        config = load_config(None, [f"driver.enclosure.heartbeat_timeout={0.5 / scale}"]).config
        ctx = sim_context(config)
        ns = SimpleNamespace(
            enclosure=open_configured("enclosure", config, ctx), laser=open_configured("laser", config, ctx),
            source=open_configured("laser_source", config, ctx), world=ctx.shared["sim_world"], config=config,
        )
        ns.plc = ns.enclosure.plc
        for d in (ns.enclosure, ns.laser, ns.source):
            d.connect()
        yield ns
        for d in (ns.source, ns.laser, ns.enclosure):
            d.close()
    else:
        cell = ProtocolCell(protocol_config(tmp_path / "laser", QUICK)).start()
        try:
            yield SimpleNamespace(enclosure=cell.enclosure, laser=cell.laser, source=cell.laser_source,
                                  world=cell.world, config=cell.config, plc=cell.plc_sim.plc.model)
        finally:
            cell.close()


def _ready(d) -> None:
    d.enclosure.lock_door(True)
    d.enclosure.set_laser_permit(True)
    d.enclosure.write_heartbeat()


def _fails(call) -> bool:
    try:
        call()
        return False
    except DeviceError:
        return True


def test_they_are_the_protocols(devices):
    assert isinstance(devices.enclosure, Enclosure)
    assert isinstance(devices.laser, Laser)
    assert isinstance(devices.source, LaserSource)


def test_enclosure_contract(devices):
    enc, world = devices.enclosure, devices.world
    r = enc.read_interlocks()
    assert r.failed() == ("door_locked",) and not r.laser_enable
    _ready(devices)
    r = enc.read_interlocks()
    assert r.all_ok() and r.laser_enable
    world.inject("door_open")
    r = enc.read_interlocks()
    assert r.failed() == ("door_closed", "door_locked") and not r.laser_enable
    world.clear()
    enc.write_heartbeat()
    assert enc.read_interlocks().laser_enable
    world.inject("plc_link_down")
    assert wait_until(lambda: _fails(enc.read_interlocks), timeout=1.0)
    with pytest.raises(DeviceUnavailable):
        enc.read_interlocks()
    world.clear()
    assert wait_until(lambda: not _fails(enc.read_interlocks), timeout=2.0)


def test_laser_contract(devices):
    laser, world = devices.laser, devices.world
    laser.load_pattern(TilePattern(size=devices.config.laser.tile_size))
    with pytest.raises(DeviceFault):
        laser.arm()  # laser enable is off
    _ready(devices)
    with heartbeat(devices.enclosure):
        laser.arm()
        laser.fire()
        s = laser.read_state()
        assert s.busy and s.emitting and not s.tile_done
        assert wait_until(lambda: not laser.read_state().busy, timeout=5.0)
        assert laser.read_state().tile_done
        laser.emission_off()
        laser.emission_off()
        assert not laser.read_state().armed
        with pytest.raises(DeviceFault):
            laser.fire()
        # laser enable dropping mid-tile interrupts it
        laser.load_pattern(TilePattern(size=devices.config.laser.tile_size, passes=40))
        laser.arm()
        laser.fire()
        world.inject("estop")
        s = laser.read_state()
        assert not s.emitting and not s.tile_done
        world.clear()
    world.inject("laser_fault")
    assert laser.read_state().fault
    with pytest.raises(DeviceFault):
        laser.reset_fault()
    world.clear()
    laser.reset_fault()
    assert laser.read_state().fault is None
    world.inject("laser_no_reply")
    with pytest.raises(DeviceTimeout):
        laser.read_state()
    world.clear()


def test_source_contract(devices):
    src, world = devices.source, devices.world
    _ready(devices)
    with heartbeat(devices.enclosure):
        src.set_power(0.5)
        src.emission_on()
        src.aiming_beam(True)
        s = src.read_state()
        assert s.emission and s.aiming_beam and s.fault is None
        assert s.power_setpoint == pytest.approx(0.5) and s.output_power > 0
        src.emission_off()
        src.emission_off()
        assert not src.read_state().emission
        with pytest.raises(DeviceFault):
            src.set_power(1.5)
        world.inject("source_fault")
        with pytest.raises(DeviceFault):
            src.emission_on()
        assert src.read_state().fault
        world.clear()
        world.inject("source_no_reply")
        with pytest.raises(DeviceTimeout):
            src.read_state()
        world.clear()


RECIPE = LaserRecipe(name="topcoat_std", version=3, power=0.9, prf=100e3, pulse_duration=120e-9, scan_speed=2.0,
                     line_pitch=60e-6, hatch_angle=15.0, passes=2)


def test_recipe_contract_scan_head(devices):
    """The head takes its half of a recipe and reports it back; a head that reports back another
    value refuses the recipe and then refuses to arm until a recipe reads back right."""
    laser, world = devices.laser, devices.world
    rb = laser.write_recipe(RECIPE)
    assert rb.device == "laser" and rb.recipe == "topcoat_std@3"
    assert set(rb.values) == {"scan_speed", "line_pitch", "hatch_angle", "passes"}
    for k, v in rb.values.items():
        assert v == pytest.approx(getattr(RECIPE, k), rel=1e-5), k
    laser.load_pattern(TilePattern(size=devices.config.laser.tile_size))
    _ready(devices)
    with heartbeat(devices.enclosure):
        laser.arm()
        laser.emission_off()
        world.inject("head_recipe_mismatch")
        with pytest.raises(RecipeMismatch) as e:
            laser.write_recipe(RECIPE)
        assert e.value.field == "scan_speed" and e.value.written == pytest.approx(2.0)
        assert e.value.read_back == pytest.approx(1.8, rel=1e-3)
        assert "scan_speed" in str(e.value) and "topcoat_std@3" in str(e.value)
        world.clear()
        with pytest.raises(RecipeMismatch, match="cannot arm"):
            laser.arm()  # the fault is gone, but no recipe has read back right since
        assert not laser.read_state().armed
        laser.write_recipe(RECIPE)
        laser.arm()
        assert laser.read_state().armed
        laser.emission_off()


def test_recipe_contract_source(devices):
    src, world = devices.source, devices.world
    rb = src.write_recipe(RECIPE)
    assert rb.device == "laser_source" and rb.recipe == "topcoat_std@3"
    assert rb.values["power"] == pytest.approx(0.9, abs=1e-3)
    assert rb.values["prf"] == pytest.approx(100e3, rel=1e-4)
    assert rb.values["pulse_duration"] == pytest.approx(120e-9, rel=1e-4)
    assert src.read_state().power_setpoint == pytest.approx(0.9, abs=1e-3)
    _ready(devices)
    with heartbeat(devices.enclosure):
        world.inject("recipe_mismatch")
        with pytest.raises(RecipeMismatch) as e:
            src.write_recipe(RECIPE)
        assert e.value.field in ("power", "prf")
        with pytest.raises(RecipeMismatch):
            src.set_power(0.5)  # the set-point reads back other than written, too
        world.clear()
        with pytest.raises(RecipeMismatch, match="cannot switch emission on"):
            src.emission_on()
        assert not src.read_state().emission
        src.write_recipe(RECIPE)


def test_the_door_reads_locked_only_while_closed_and_asked_to_lock(devices):
    enc = devices.enclosure
    assert "door_locked" in enc.read_interlocks().failed(), "not asked to lock"
    enc.lock_door(True)
    assert enc.read_interlocks().all_ok()
    devices.plc.forced["door_closed"] = False  # someone forces the door open against the bolt
    assert enc.read_interlocks().failed() == ("door_closed", "door_locked")
    devices.plc.forced.clear()
    assert enc.read_interlocks().all_ok()
    enc.lock_door(False)
    assert enc.read_interlocks().failed() == ("door_locked",)


def test_the_scan_head_refuses_what_a_controller_refuses(devices):
    laser, world = devices.laser, devices.world
    size = devices.config.laser.tile_size
    laser.load_pattern(TilePattern(size=size, passes=40))
    _ready(devices)
    with heartbeat(devices.enclosure):
        laser.arm()
        laser.fire()
        with pytest.raises(DeviceFault, match="a tile is firing"):
            laser.fire()
        with pytest.raises(DeviceFault, match="a tile is firing"):
            laser.load_pattern(TilePattern(size=size))
        laser.emission_off()
        laser.arm()
        world.inject("estop")  # enable drops between arming and firing: the beam never comes on
        with pytest.raises(DeviceFault, match="laser enable is off"):
            laser.fire()
        s = laser.read_state()
        assert not s.emitting and not s.armed
        world.clear()


def test_a_source_fault_latches_emission_off(devices):
    src, world = devices.source, devices.world
    _ready(devices)
    with heartbeat(devices.enclosure):
        src.emission_on()
        assert src.read_state().emission
        world.inject("source_fault", duration=0.5)
        s = src.read_state()
        assert s.fault == "high back reflection" and not s.emission
        assert wait_until(lambda: src.read_state().fault is None, timeout=5.0)
        assert not src.read_state().emission, "latched off until commanded on again"
        src.emission_on()
        assert src.read_state().emission
        src.emission_off()
