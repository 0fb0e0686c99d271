"""The emulated UR controller: the control-script handshake and arm model on a fake clock, the RTDE
and dashboard protocols over real sockets (parsed here independently of fakes/), and the standalone
``cellctl fake robot``."""

from __future__ import annotations

import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from cellctl.core import geometry
from cellctl.runtime.config import load_config
from drivers.registry import DriverContext
from fakes.compose import open_configured, sim_context
from fakes.ur_controller import URControllerEmulator
from fakes.ur_controller.model import (
    CMD,
    DONE_WITH_CMD,
    PLAYING,
    RDY_FOR_CMD,
    STOPPED,
    Controller,
    Settings,
)

CONTROL_SCRIPT = """def rtde_control():
    global reg_offset_float = 0
    global reg_offset_int = 0
    def rtde_cmd():
      return read_input_integer_register(0)
    end
    while True:
        cmd = rtde_cmd()
        sync()
    end
end
"""


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def ctl():
    clock = Clock()
    c = Controller(Settings(time_scale=1.0, program_start_delay=0.0, unlock_delay=5.0,
                            safety_box_min=(-1.5, -1.5, -0.2), safety_box_max=(1.5, 1.5, 1.5)), clock=clock)
    c.clock_obj = clock  # type: ignore[attr-defined]
    return c


def run(ctl: Controller, seconds: float, dt: float = 0.002) -> None:
    for _ in range(max(1, int(round(seconds / dt)))):
        ctl.clock_obj.t += dt  # type: ignore[attr-defined]
        ctl.tick()


def start_program(ctl: Controller) -> None:
    ctl.receive_script(CONTROL_SCRIPT, 30003)
    run(ctl, 0.004)
    assert ctl.runtime == PLAYING


def command(ctl: Controller, cmd: int, doubles=(), ints=(), max_ticks: int = 5000) -> None:
    """Drive one command through the handshake the way ur-rtde's sendCommand does."""
    assert ctl.out_int[0] == RDY_FOR_CMD
    for i, v in enumerate(doubles):
        ctl.in_double[i] = float(v)
    for i, v in enumerate(ints, start=1):
        ctl.in_int[i] = int(v)
    ctl.apply_inputs({"input_int_register_0": cmd})
    for _ in range(max_ticks):
        run(ctl, 0.002)
        if ctl.out_int[0] == DONE_WITH_CMD or ctl.program is None:
            break
    ctl.apply_inputs({"input_int_register_0": 0})
    run(ctl, 0.002)


def progress(ctl: Controller) -> tuple[bool, int]:
    v = ctl.out_int[2] & 0xFFFFFFFF
    return bool(v & 0x8000), (v >> 24) & 0x7F


# --- the control script and the arm, on a fake clock ------------------------------------------------


def test_handshake_ready_done_clear_ready(ctl):
    start_program(ctl)
    assert ctl.out_int[0] == RDY_FOR_CMD
    pose = geometry.matrix_to_pose(ctl.T_tcp)
    ctl.in_double[:6] = list(pose)
    ctl.apply_inputs({"input_int_register_0": CMD["IS_POSE_WITHIN_SAFETY_LIMITS"]})
    run(ctl, 0.002)
    assert ctl.out_int[0] == DONE_WITH_CMD and ctl.out_int[1] == 1
    run(ctl, 0.01)
    assert ctl.out_int[0] == DONE_WITH_CMD, "stays done until the client clears the command"
    ctl.apply_inputs({"input_int_register_0": 0})
    run(ctl, 0.002)
    assert ctl.out_int[0] == RDY_FOR_CMD


def test_async_movel_follows_a_trapezoid_and_reports_progress(ctl):
    start_program(ctl)
    T0 = ctl.T_tcp.copy()
    target = T0.copy()
    target[:3, 3] += [0.1, 0.0, -0.05]
    dist = float(np.linalg.norm(target[:3, 3] - T0[:3, 3]))
    v, a = 0.25, 1.2
    _, op_before = progress(ctl)
    command(ctl, CMD["MOVEL"], list(geometry.matrix_to_pose(target)) + [v, a], ints=[1])
    running, op = progress(ctl)
    assert running and op == (op_before + 1) % 128
    t_start = ctl.clock_obj.t
    while ctl.moving():
        run(ctl, 0.002)
        assert ctl.clock_obj.t - t_start < 5
    elapsed = ctl.clock_obj.t - t_start
    expected = dist / v + v / a  # trapezoid reaching cruise speed
    assert elapsed == pytest.approx(expected, abs=0.03)
    assert progress(ctl) == (False, op)
    commanded = geometry.pose_to_matrix(geometry.matrix_to_pose(target))
    assert np.allclose(ctl.T_tcp, commanded, atol=1e-9)
    assert np.allclose(ctl.forward_tcp(ctl.q), commanded, atol=1e-6), "joint positions follow the TCP"


def test_stopl_decelerates_over_v_squared_over_2a(ctl):
    start_program(ctl)
    target = ctl.T_tcp.copy()
    target[:3, 3] += [0.4, 0.0, 0.0]
    v, a = 0.25, 3.0
    command(ctl, CMD["MOVEL"], list(geometry.matrix_to_pose(target)) + [v, a], ints=[1])
    run(ctl, 0.5)  # at cruise speed by now
    x0 = ctl.T_tcp[0, 3]
    decel = 2.0
    command(ctl, CMD["STOPL"], [decel], ints=[0])  # synchronous: done only once the arm stands still
    assert not ctl.moving()
    travelled = ctl.T_tcp[0, 3] - x0
    assert travelled == pytest.approx(v * v / (2 * decel), abs=0.01)


def test_getinversekinematics_without_solution_stops_the_program(ctl):
    start_program(ctl)
    command(ctl, CMD["GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT"], [3.0, 0, 0.5, 0, math.pi, 0])
    assert ctl.program is not None and ctl.out_int[1] == 0
    command(ctl, CMD["GET_INVERSE_KINEMATICS_DEFAULT"], [3.0, 0, 0.5, 0, math.pi, 0])
    assert ctl.program is None and ctl.runtime == STOPPED
    assert "get_inverse_kin" in ctl.last_stop_reason


def test_watchdog_stops_the_program_and_the_arm_when_inputs_stop(ctl):
    start_program(ctl)
    command(ctl, CMD["SET_WATCHDOG"], [10.0])
    for _ in range(20):  # kicks at 50 Hz keep it alive
        ctl.apply_inputs({"input_int_register_0": 0})
        run(ctl, 0.02)
    assert ctl.program is not None
    target = ctl.T_tcp.copy()
    target[:3, 3] += [0.3, 0.0, 0.0]
    command(ctl, CMD["MOVEL"], list(geometry.matrix_to_pose(target)) + [0.25, 1.2], ints=[1])
    run(ctl, 0.2)
    assert ctl.program is None and "watchdog" in ctl.last_stop_reason
    run(ctl, 0.5)
    assert not ctl.moving()
    assert ctl.T_tcp[0, 3] < target[0, 3] - 0.1, "stopped well short of the target"
    assert ctl.watchdog is None, "watchdogs are removed when the program stops"


def test_protective_stop_latches_and_unlock_waits_five_seconds(ctl):
    start_program(ctl)
    ctl.set_fault("robot_protective_stop", ctl.clock(), None)
    run(ctl, 0.01)
    assert ctl.safety_status_bits() >> 2 & 1 and ctl.runtime == STOPPED
    reply, _ = ctl.dashboard("unlock protective stop")
    assert reply.startswith("Cannot unlock protective stop until 5s")
    run(ctl, 5.0)
    reply, _ = ctl.dashboard("unlock protective stop")
    assert reply == "Protective stop releasing"
    assert ctl.safety_mode == 1 and not ctl.fault_active("robot_protective_stop")
    start_program(ctl)


def test_emergency_stop_powers_off_until_power_on_and_brake_release(ctl):
    start_program(ctl)
    now = ctl.clock()
    ctl.set_fault("robot_estop", now, now + 0.1)
    run(ctl, 0.01)
    assert ctl.safety_mode == 6 and ctl.safety_status_bits() >> 7 & 1
    assert ctl.dashboard("power on")[0].startswith("Failed"), "no power while the e-stop is engaged"
    run(ctl, 0.2)
    assert ctl.safety_mode == 1 and ctl.dashboard("robotmode")[0] == "Robotmode: POWER_OFF"
    ctl.receive_script(CONTROL_SCRIPT, 30003)
    run(ctl, 0.01)
    assert ctl.program is None, "a program does not start with the arm powered off"
    assert ctl.dashboard("power on")[0] == "Powering on"
    assert ctl.dashboard("brake release")[0] == "Brake releasing"
    start_program(ctl)


def test_move_stall_freezes_the_arm_until_it_ends(ctl):
    start_program(ctl)
    target = ctl.T_tcp.copy()
    target[:3, 3] += [0.05, 0.0, 0.0]
    now = ctl.clock()
    ctl.set_fault("move_stall", now, now + 1.0)
    x0 = ctl.T_tcp[0, 3]
    command(ctl, CMD["MOVEL"], list(geometry.matrix_to_pose(target)) + [0.25, 1.2], ints=[1])
    run(ctl, 0.8)
    assert ctl.moving() and ctl.T_tcp[0, 3] == pytest.approx(x0, abs=1e-9)
    run(ctl, 1.0)
    commanded = geometry.pose_to_matrix(geometry.matrix_to_pose(target))
    assert not ctl.moving() and np.allclose(ctl.T_tcp, commanded, atol=1e-9)


def test_set_tcp_moves_the_reported_pose_along_the_flange_z(ctl):
    start_program(ctl)
    flange = ctl.T_tcp.copy()
    command(ctl, CMD["SET_TCP"], [0, 0, 0.12, 0, 0, 0])
    assert ctl.T_tcp[:3, 3] == pytest.approx(flange[:3, 3] + 0.12 * flange[:3, 2])
    ctl.stop_program("test")
    start_program(ctl)
    assert np.allclose(ctl.T_tcp, flange), "a new program starts with the installation TCP"


def test_not_remote_answers_false_and_refuses_programs(ctl):
    now = ctl.clock()
    ctl.set_fault("not_remote", now, None)
    run(ctl, 0.004)
    assert ctl.dashboard("is in remote control")[0] == "false"
    assert ctl.dashboard("power on")[0] != "Powering on"
    ctl.receive_script(CONTROL_SCRIPT, 30003)
    run(ctl, 0.01)
    assert ctl.program is None


# --- the wire protocols over sockets -------------------------------------------------------------------


@pytest.fixture
def emulator():
    loaded = load_config(None, ["sim.time_scale=1.0"])
    ctx = sim_context(loaded.config, loaded.base_dir)
    emu = URControllerEmulator(loaded.config, ctx.shared["sim_world"])
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


def rtde_send(s: socket.socket, cmd: bytes, body: bytes = b"") -> None:
    s.sendall(struct.pack(">HB", 3 + len(body), cmd[0]) + body)


def rtde_recv(s: socket.socket) -> tuple[bytes, bytes]:
    head = b""
    while len(head) < 3:
        head += s.recv(3 - len(head))
    size, cmd = struct.unpack(">HB", head)
    body = b""
    while len(body) < size - 3:
        body += s.recv(size - 3 - len(body))
    return bytes([cmd]), body


def test_rtde_setup_replies_and_data_packages(emulator):
    with socket.create_connection((emulator.host, 30004), timeout=2) as s:
        rtde_send(s, b"V", struct.pack(">H", 2))
        assert rtde_recv(s) == (b"V", b"\x01")
        rtde_send(s, b"v")
        cmd, body = rtde_recv(s)
        assert cmd == b"v" and struct.unpack(">IIII", body)[:2] == (5, 15)
        # ur-rtde ends the name list with a comma: the empty last name is not a variable
        rtde_send(s, b"O", struct.pack(">d", 50.0) + b"timestamp,robot_mode,actual_TCP_pose,runtime_state,")
        cmd, body = rtde_recv(s)
        assert cmd == b"O" and body[0] == 1 and body[1:] == b"DOUBLE,INT32,VECTOR6D,UINT32"
        rtde_send(s, b"O", struct.pack(">d", 50.0) + b"timestamp,no_such_variable,")
        assert rtde_recv(s) == (b"O", b"\x00DOUBLE,NOT_FOUND")
        rtde_send(s, b"S")
        assert rtde_recv(s) == (b"S", b"\x01")
        t0 = time.monotonic()
        stamps = []
        while time.monotonic() - t0 < 0.5:
            cmd, body = rtde_recv(s)
            assert cmd == b"U" and body[0] == 1
            ts, mode, *pose, runtime = struct.unpack(">di6dI", body[1:])
            stamps.append(ts)
            assert mode == 7 and runtime == 1 and len(pose) == 6
        assert 15 <= len(stamps) <= 30, "about 50 packages per second (fewer if the host is too busy)"
        assert np.all(np.diff(stamps) > 0)
        rtde_send(s, b"P")
        while True:  # packages sent before the pause may still be queued
            cmd, body = rtde_recv(s)
            if cmd == b"P":
                assert body == b"\x01"
                break


def test_rtde_inputs_owned_by_one_client_are_in_use_for_another(emulator):
    with socket.create_connection((emulator.host, 30004), timeout=2) as a, \
            socket.create_connection((emulator.host, 30004), timeout=2) as b:
        for s in (a, b):
            rtde_send(s, b"V", struct.pack(">H", 2))
            rtde_recv(s)
        rtde_send(a, b"I", b"input_int_register_0,input_double_register_0,")
        assert rtde_recv(a) == (b"I", b"\x01INT32,DOUBLE")
        rtde_send(b, b"I", b"input_int_register_0,standard_digital_output_mask,standard_digital_output,")
        assert rtde_recv(b) == (b"I", b"\x00IN_USE,UINT8,UINT8")
        rtde_send(b, b"I", b"standard_digital_output_mask,standard_digital_output,")
        assert rtde_recv(b) == (b"I", b"\x01UINT8,UINT8")
        rtde_send(b, b"U", bytes([1]) + struct.pack(">BB", 0b1000, 0b1000))
        deadline = time.monotonic() + 2
        while emulator.state()["digital_out"] != 0b1000:
            assert time.monotonic() < deadline
            time.sleep(0.01)


def test_dashboard_replies_and_remote_control_fault(emulator):
    with socket.create_connection((emulator.host, 29999), timeout=2) as s:
        f = s.makefile("rw", newline="\n")
        assert f.readline().startswith("Connected: Universal Robots Dashboard Server")

        def ask(cmd: str) -> str:
            f.write(cmd + "\n")
            f.flush()
            return f.readline().strip()

        assert ask("PolyscopeVersion").startswith("URSoftware 5.15.0.")
        assert ask("get serial number").isdigit()
        assert ask("is in remote control") == "true"
        emulator.inject("not_remote", duration=0.3)
        assert ask("is in remote control") == "false"
        time.sleep(0.35)
        assert ask("is in remote control") == "true"
        assert ask("robotmode") == "Robotmode: RUNNING"
        assert ask("frobnicate").startswith("could not understand")
        f.close()


def test_link_down_closes_every_connection_and_refuses_new_ones(emulator):
    s = socket.create_connection((emulator.host, 29999), timeout=2)
    try:
        s.recv(100)
        emulator.inject("robot_link_down", duration=0.5)
        time.sleep(0.05)
        assert s.recv(100) == b"", "the controller closed the session"
        with socket.create_connection((emulator.host, 29999), timeout=2) as t:
            assert t.recv(100) == b"", "new sessions are dropped while the link is down"
        time.sleep(0.5)
        with socket.create_connection((emulator.host, 29999), timeout=2) as t:
            assert t.recv(100).startswith(b"Connected")
    finally:
        s.close()


def test_a_silent_link_keeps_sessions_open_and_delivers_late(emulator):
    with socket.create_connection((emulator.host, 29999), timeout=2) as s:
        assert s.recv(100).startswith(b"Connected")
        emulator.inject("robot_link_silent", duration=0.4)
        time.sleep(0.05)
        s.sendall(b"robotmode\n")
        s.settimeout(0.2)
        with pytest.raises(socket.timeout):
            s.recv(100)
        s.settimeout(2)
        assert s.recv(100) == b"Robotmode: RUNNING\n", "answered once the link returns"


def test_only_urrtdes_control_script_runs(emulator):
    with socket.create_connection((emulator.host, 30002), timeout=2) as s:
        s.sendall(b"def other():\n  textmsg(\"hi\")\nend\n")
        time.sleep(0.1)
    state = emulator.state()
    assert state["program"] is None and state["runtime_state"] == "STOPPED"
    assert state["program_log"][-1] == "refused other"


def test_real_rtde_receive_with_its_default_variables(emulator):
    rtde_receive = pytest.importorskip("rtde_receive")
    r = rtde_receive.RTDEReceiveInterface(emulator.host)
    try:
        time.sleep(0.05)
        assert r.getRobotMode() == 7 and r.getSafetyMode() == 1
        assert r.getActualTCPPose() == pytest.approx(emulator.state()["tcp_pose"], abs=1e-9)
        assert r.getActualQ() == pytest.approx(emulator.state()["q"], abs=1e-9)
        assert r.getTimestamp() > 0
    finally:
        r.disconnect()
        del r


def test_each_emulator_takes_a_free_loopback_address_of_its_own():
    """ur-rtde always connects to the same ports: two emulators (two simulated cells, two test
    runs, `cellctl fake robot`) run side by side on different loopback addresses."""
    loaded = load_config(None, [])
    world = sim_context(loaded.config, loaded.base_dir).shared["sim_world"]
    a = URControllerEmulator(loaded.config, world)
    b = URControllerEmulator(loaded.config, world)
    a.start()
    try:
        b.start()
        try:
            assert a.host != b.host and {a.host, b.host} <= {f"127.0.0.{x}" for x in range(10, 255)}
            assert a.url() == f"ur-rtde://{a.host}"
            for emu in (a, b):
                with socket.create_connection((emu.host, 29999), timeout=2) as s:
                    assert s.recv(100).startswith(b"Connected")
            # an address asked for explicitly is that one or none: the port is busy, it says so
            c = URControllerEmulator(loaded.config, world, host=a.host)
            with pytest.raises(Exception, match=f"cannot listen on {a.host}"):
                c.start()
            c.stop()
            c.stop()
        finally:
            b.stop()
    finally:
        a.stop()
        a.stop()


def test_cellctl_fake_robot_runs_in_the_foreground_until_sigint():
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, "-m", "cellctl", "fake", "robot", "--host", "auto", "--log-level", "warning"],
                            stderr=subprocess.PIPE, env=env, text=True)
    try:
        line = proc.stderr.readline()
        host = line.split(" controller on ", 1)[1].split(" ", 1)[0] if " controller on " in line else None
        assert host and host.startswith("127.0.0."), line
        with socket.create_connection((host, 29999), timeout=5) as s:
            assert s.recv(100).startswith(b"Connected")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()


def test_sim_servers_start_the_emulator_and_the_world_routes_its_faults():
    pytest.importorskip("rtde_control")
    from cellctl.sim.parts import SimulatedParts

    loaded = load_config(None, ['sim.servers=["robot"]', 'devices.robot="ur-rtde://127.0.0.1"', "sim.time_scale=0.25"])
    parts = SimulatedParts(loaded)
    placed = parts.start(loaded)  # the emulator where it is free, the URL pointing there
    servers, world = parts.servers, parts.world
    ctx = DriverContext(placed.base_dir, parts.clock, parts.shared)
    assert placed.config.devices.robot == f"ur-rtde://{servers[0].host}" != loaded.config.devices.robot
    robot = open_configured("robot", placed.config, ctx)
    try:
        robot.connect()
        assert world.inject("robot_protective_stop") == "server:robot"
        deadline = time.monotonic() + 2
        while not robot.read_state().protective_stop:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        world.clear()
        assert servers[0].state()["safety_mode"] == "PROTECTIVE_STOP", "latched until unlocked, like a robot"
        robot.recover()
        assert robot.read_state().safety == "normal"
    finally:
        robot.close()
        parts.stop()
        parts.stop()
