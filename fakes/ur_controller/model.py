"""The emulated UR controller's state: arm, safety system, program runtime, RTDE registers, and an
interpreter of ur-rtde's control script (``rtde_control.script``) that serves the register
handshake. No sockets here: ``servers.py`` feeds it input packages, dashboard lines and scripts,
and calls ``tick()`` at the robot's rate.

What is read from where (see docs/ur-emulator.md for the full list and the assumptions):
- the command ids and register layout of each command: ur-rtde 1.6.5 ``include/ur_rtde/rtde.h``
  (``RobotCommand::Type``), ``src/rtde_control_interface.cpp`` (``setupRecipes``, one method per
  command) and the control script embedded in ``librtde.so`` (``process_cmd``, main loop,
  ``write_async_progress_register``, ``exec_stopl_stopj``, ``rtde_set_watchdog(..., "stop")``);
- robot/safety/runtime codes and status bits: UR's RTDE guide (the same values ur-rtde's
  ``RobotState``/``SafetyStatus`` enums and the field notes use);
- dashboard replies: UR's dashboard server documentation and the strings ur-rtde's
  ``dashboard_client.cpp`` compares against.

The controller is in parts: ``safety`` (faults, stops, status bits), ``motion`` (the arm),
``script`` (the control script's interpreter, a command table), ``dashboard`` (the dashboard
server's command table); this module holds what ties them together: the settings, the program
runtime, the RTDE registers and one control tick.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from structlog import get_logger

from cellctl.core import geometry
from fakes import ur_kinematics as kin
from fakes.ur_controller.codes import (  # noqa: F401 (names tests and tools import from here)
    CMD,
    DONE_WITH_CMD,
    PLAYING,
    RDY_FOR_CMD,
    ROBOT_MODE_NAMES,
    RUNNING,
    RUNTIME_NAMES,
    SAFETY_MODE_NAMES,
    SAFETY_NORMAL,
    STOPPED,
)
from fakes.ur_controller.dashboard import Dashboard
from fakes.ur_controller.motion import ArmMotion, Motion
from fakes.ur_controller.safety import FaultState, SafetySystem
from fakes.ur_controller.script import ControlScript, ScriptError, register_offset

log = get_logger(__name__)

@dataclass
class Settings:
    """Everything that makes one emulated controller; JSON-serialisable for the child process."""

    # "auto": a free loopback address 127.0.0.x of its own (x from 10), so several emulated
    # controllers (two simulated cells, the tests, `cellctl fake robot`) run side by side although
    # ur-rtde always connects to the same ports; an address: that one only
    host: str = "auto"
    rtde_port: int = 30004
    dashboard_port: int = 29999
    script_ports: tuple[int, ...] = (30001, 30002, 30003)
    rate: float = 500.0  # Hz: control loop and maximum RTDE output frequency (e-Series)
    ik_rate: float = 125.0  # Hz: joint positions are solved this often while moving (CPU budget)
    arm: str = "UR10e"
    controller_version: tuple[int, int, int, int] = (5, 15, 0, 123456)
    serial_number: str = "20235500001"
    # shoulder towards +x (where the cell's part is), elbow up, tool pointing straight down
    home_q: tuple[float, ...] = (math.pi, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
    time_scale: float = 1.0  # real seconds per simulated second for motion and unlock delay
    unlock_delay: float = 5.0  # simulated s after a protective stop before unlock is accepted (UR docs)
    program_start_delay: float = 0.02  # real s from receiving a script to runtime PLAYING (assumption)
    safety_box_min: tuple[float, float, float] | None = None  # TCP position limits (safety planes)
    safety_box_max: tuple[float, float, float] | None = None
    safety_deceleration: float = 5.0  # m/s^2 (or rad/s^2) for protective stop, e-stop, program stop
    installation_payload: float = 0.0  # kg, what a program starts with
    log_commands: bool = False
    # distance sensors on the analog inputs (fakes/ur_controller/analog.py): sensors, range, scene
    analog: dict[str, Any] | None = None

    @property
    def polyscope_version(self) -> str:
        return ".".join(str(v) for v in self.controller_version)

    def to_json(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "Settings":
        kw = {}
        for k, v in data.items():
            kw[k] = tuple(v) if isinstance(v, list) else v
        return cls(**kw)


@dataclass
class Controller(SafetySystem, ArmMotion):
    settings: Settings
    clock: Callable[[], float] = time.monotonic

    def __post_init__(self) -> None:
        s = self.settings
        self.arm = kin.ARMS[s.arm]
        self.t_boot = self.clock()
        self.q = np.asarray(s.home_q, dtype=float)
        self.qd = np.zeros(6)
        self.tcp_offset = np.zeros(6)
        self.payload = s.installation_payload
        self.payload_cog = np.zeros(3)
        self.T_tcp = self.forward_tcp(self.q)
        self.tcp_speed = np.zeros(6)
        self.motion: Motion | None = None
        self.robot_mode = RUNNING
        self.safety_mode = SAFETY_NORMAL
        self.protective_since: float | None = None
        self.estop = False
        self.runtime = STOPPED
        self.program: ControlScript | None = None
        self.program_name = "<unnamed>"
        self._pending_program: tuple[float, str] | None = None
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.in_bits = 0
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.digital_out = 0  # standard (bits 0-7) | configurable (8-15) | tool (16-17)
        self.speed_slider = 1.0
        self.input_updated: dict[str, float] = {}
        self.watchdog: tuple[str, float] | None = None  # (variable, min_frequency)
        self.watchdog_trips = 0
        self.faults: dict[str, FaultState] = {}
        self._fault_serial = 0
        self._handled: set[tuple[str, int]] = set()
        self._last_tick = self.clock()
        self._ticks = 0
        self._dashboard = Dashboard(self)
        self._ik_every = max(1, int(round(s.rate / max(s.ik_rate, 1.0))))
        self.counters: dict[str, int] = {"scripts": 0, "commands": 0, "moves": 0, "program_stops": 0}
        self.analog = None
        if s.analog:
            from fakes.ur_controller.analog import AnalogInputs

            self.analog = AnalogInputs(s.analog)
        self.last_stop_reason = ""
        self.program_log: list[str] = []

    # --- time ---------------------------------------------------------------------------------
    def sim_dt(self, dt_real: float) -> float:
        scale = self.settings.time_scale
        return dt_real / scale if scale > 0 else math.inf

    def sim_to_real(self, sim_s: float) -> float:
        return sim_s * self.settings.time_scale

    @property
    def uptime(self) -> float:
        return self.clock() - self.t_boot

    # --- program runtime --------------------------------------------------------------------------
    def receive_script(self, text: str, port: int) -> None:
        """A complete program arrived on a script port: run it if the controller would."""
        self.counters["scripts"] += 1
        if not self.remote:
            log.warning("emulator script ignored", reason="local control", port=port)
            return
        if self.robot_mode != RUNNING or self.safety_mode != SAFETY_NORMAL:
            log.warning("emulator script refused", reason="robot not ready", robot_mode=ROBOT_MODE_NAMES[self.robot_mode],
                        safety=SAFETY_MODE_NAMES.get(self.safety_mode))
            return
        self._pending_program = (self.clock() + self.settings.program_start_delay, text)

    def _start_program(self, text: str) -> None:
        if self.program is not None:
            self.stop_program("replaced by a new program")
        first = text.lstrip().splitlines()[0] if text.strip() else ""
        name = first[4:].split("(")[0] if first.startswith("def ") else "<unnamed>"
        if "def rtde_control():" not in text or "rtde_cmd()" not in text:
            log.warning("emulator program not emulated", name=name,
                        note="only ur-rtde's control script is interpreted")
            self.program_log.append(f"refused {name}")
            return
        self.program = ControlScript(self, register_offset(text))
        self.program_name = name
        self.runtime = PLAYING
        # a program starts with the installation's TCP and payload (set_tcp/set_payload are per program)
        self.tcp_offset = np.zeros(6)
        self.payload = self.settings.installation_payload
        self.T_tcp = self.forward_tcp(self.q)
        self.program.start()
        self.program_log.append(f"started {name}")
        log.info("emulator program started", name=name, register_offset=self.program.off)

    def stop_program(self, reason: str) -> None:
        self._pending_program = None
        if self.program is None:
            return
        log.info("emulator program stopped", reason=reason)
        self.program_log.append(f"stopped: {reason}")
        self.program.stopped()
        self.program = None
        self.runtime = STOPPED
        self.watchdog = None  # "All watchdogs are removed on program stop" (rtde_set_watchdog docs)
        self.counters["program_stops"] += 1
        self.last_stop_reason = reason
        self._halt(self.settings.safety_deceleration)

    # --- RTDE inputs --------------------------------------------------------------------------------
    def apply_inputs(self, values: dict[str, Any]) -> None:
        now = self.clock()
        if self.settings.log_commands and "input_int_register_0" in values:
            log.debug("emulator input", reg0=values["input_int_register_0"], tick=self._ticks, t=round(now, 4))
        for name, value in values.items():
            self.input_updated[name] = now
            if name.startswith("input_int_register_"):
                self.in_int[int(name[19:])] = int(value)
            elif name.startswith("input_double_register_"):
                self.in_double[int(name[22:])] = float(value)
        for prefix, shift, width in (("standard", 0, 8), ("configurable", 8, 8), ("tool", 16, 2)):
            mask_name, value_name = f"{prefix}_digital_output_mask", f"{prefix}_digital_output"
            if mask_name in values and value_name in values:
                mask = (int(values[mask_name]) & ((1 << width) - 1)) << shift
                bits = (int(values[value_name]) << shift) & mask
                self.digital_out = (self.digital_out & ~mask) | bits
        if values.get("speed_slider_mask") and "speed_slider_fraction" in values:
            self.speed_slider = min(max(float(values["speed_slider_fraction"]), 0.0), 1.0)

    # --- the control loop ---------------------------------------------------------------------------
    def tick(self) -> None:
        now = self.clock()
        dt = max(now - self._last_tick, 0.0)
        self._last_tick = now
        self._ticks += 1
        self._update_faults(now)
        if self._pending_program is not None and now >= self._pending_program[0]:
            text = self._pending_program[1]
            self._pending_program = None
            self._start_program(text)
        if self.watchdog is not None:
            var, freq = self.watchdog
            last = self.input_updated.get(var, 0.0)
            if freq > 0 and now - last > 1.0 / freq:
                self.watchdog_trips += 1
                log.info("emulator watchdog expired", variable=var, min_frequency=freq)
                self.stop_program("RTDE watchdog: no input update")
        if self.program is not None:
            try:
                self.program.step(now)
            except ScriptError as exc:
                self.stop_program(f"script error: {exc}")
        self._advance_motion(dt)
        if self.program is not None:
            self.program._reap_threads()  # a move thread whose movel just ended signals it this tick

    def snapshot(self) -> dict[str, Any]:
        """Every modelled output value by RTDE name; anything else is sent as zero."""
        pose = list(geometry.matrix_to_pose(self.T_tcp))
        q = [float(v) for v in self.q]
        qd = [float(v) for v in self.qd]
        speed = [float(v) for v in self.tcp_speed]
        values: dict[str, Any] = {
            "timestamp": self.uptime,
            "target_q": q, "actual_q": q, "target_qd": qd, "actual_qd": qd,
            "actual_TCP_pose": pose, "target_TCP_pose": pose,
            "actual_TCP_speed": speed, "target_TCP_speed": speed,
            "robot_mode": self.robot_mode,
            "joint_mode": [253 if self.robot_mode == RUNNING else 236] * 6,  # JOINT_RUNNING / JOINT_POWER_OFF
            "safety_mode": self.safety_mode,
            "safety_status": self.safety_mode,
            "runtime_state": self.runtime,
            "robot_status_bits": self.robot_status_bits(),
            "safety_status_bits": self.safety_status_bits(),
            "speed_scaling": self.speed_fraction() if self.moving() else 1.0,
            "target_speed_fraction": self.speed_slider,
            "actual_digital_output_bits": self.digital_out,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0,
            "joint_temperatures": [30.0] * 6,
            "payload": self.payload, "payload_cog": [float(v) for v in self.payload_cog],
            "tcp_offset": [float(v) for v in self.tcp_offset],
            "elbow_position": [float(v) for v in kin.forward(self.arm, list(self.q[:3]) + [0, 0, 0])[:3, 3]],
        }
        if self.analog is not None:
            from fakes.ur_controller.analog import flange

            values.update(self.analog.values(flange(self.T_tcp, self.tcp_offset), self.clock()))
        for i in range(48):
            values[f"output_int_register_{i}"] = self.out_int[i]
            values[f"output_double_register_{i}"] = self.out_double[i]
            values[f"input_int_register_{i}"] = self.in_int[i]
            values[f"input_double_register_{i}"] = self.in_double[i]
        return values

    def state(self) -> dict[str, Any]:
        """What a test may inspect, as plain JSON."""
        return {
            "q": [float(v) for v in self.q],
            "tcp_pose": list(geometry.matrix_to_pose(self.T_tcp)),
            "tcp_offset": [float(v) for v in self.tcp_offset],
            "payload": self.payload,
            "moving": self.moving(),
            "robot_mode": ROBOT_MODE_NAMES[self.robot_mode],
            "safety_mode": SAFETY_MODE_NAMES.get(self.safety_mode, str(self.safety_mode)),
            "runtime_state": RUNTIME_NAMES[self.runtime],
            "program": self.program_name if self.program is not None else None,
            "watchdog": list(self.watchdog) if self.watchdog else None,
            "watchdog_trips": self.watchdog_trips,
            "digital_out": self.digital_out,
            "remote": self.remote,
            "counters": dict(self.counters),
            "last_stop_reason": self.last_stop_reason,
            "program_log": list(self.program_log[-20:]),
        }

    # --- dashboard ------------------------------------------------------------------------------------
    def dashboard(self, line: str) -> tuple[str, bool]:
        """Reply to one dashboard command; the flag says to close the connection afterwards."""
        return self._dashboard.reply(line)
