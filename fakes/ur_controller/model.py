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
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from structlog import get_logger

from cellctl.core import geometry
from fakes import ur_kinematics as kin

log = get_logger(__name__)

# robot_mode (RTDE guide)
NO_CONTROLLER, DISCONNECTED, CONFIRM_SAFETY, BOOTING, POWER_OFF, POWER_ON, IDLE, BACKDRIVE, RUNNING = range(-1, 8)
ROBOT_MODE_NAMES = {
    -1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
    4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING",
}
# safety_mode (RTDE guide)
SAFETY_NORMAL, SAFETY_REDUCED, SAFETY_PROTECTIVE_STOP = 1, 2, 3
SAFETY_SYSTEM_EMERGENCY_STOP = 6
SAFETY_MODE_NAMES = {
    1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
}
# safety_status_bits (RTDE guide; ur-rtde SafetyStatus enum)
BIT_NORMAL, BIT_REDUCED, BIT_PROTECTIVE, BIT_RECOVERY, BIT_SAFEGUARD = 0, 1, 2, 3, 4
BIT_SYSTEM_ESTOP, BIT_ROBOT_ESTOP, BIT_ESTOP, BIT_VIOLATION, BIT_FAULT, BIT_STOPPED_DUE_TO_SAFETY = 5, 6, 7, 8, 9, 10
# runtime_state (RTDE guide; ur-rtde RuntimeState)
STOPPING, STOPPED, PLAYING, PAUSING, PAUSED, RESUMING = range(6)

# ur-rtde RTDE::RobotCommand::Type, read from include/ur_rtde/rtde.h
CMD = {
    "NO_CMD": 0, "MOVEJ": 1, "MOVEJ_IK": 2, "MOVEL": 3, "MOVEL_FK": 4, "SET_PAYLOAD": 17,
    "SET_TCP": 29, "GET_INVERSE_KINEMATICS_ARGS": 30, "PROTECTIVE_STOP": 31, "STOPL": 33, "STOPJ": 34,
    "SET_WATCHDOG": 35, "IS_POSE_WITHIN_SAFETY_LIMITS": 36, "IS_JOINTS_WITHIN_SAFETY_LIMITS": 37,
    "GET_TCP_OFFSET": 40, "GET_FORWARD_KINEMATICS_DEFAULT": 43, "GET_FORWARD_KINEMATICS_ARGS": 44,
    "GET_INVERSE_KINEMATICS_DEFAULT": 46, "IS_STEADY": 47, "GET_ACTUAL_TOOL_FLANGE_POSE": 58,
    "GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT": 60, "GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS": 61,
    "STOP_SCRIPT": 255,
}
# commands the script's main loop treats as "realtime": process and signal ready, no done/clear cycle
REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}
RDY_FOR_CMD, DONE_WITH_CMD = 1, 2  # UR_CONTROLLER_RDY_FOR_CMD / _DONE_WITH_CMD

REMOTE_REFUSED = "Command is not allowed due to safety reasons"  # assumption: local-mode reply text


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


# --- motion ---------------------------------------------------------------------------------------


class Motion:
    """One move along a path parameter u in [0, 1] with an online trapezoidal profile: the speed
    is the least of the commanded limit, what acceleration allows, and what still lets it stop at
    the end (sqrt(2 a d)). A stop turns it into a deceleration ramp; a speed fraction of 0 freezes it."""

    def __init__(self, kind: str, q0: np.ndarray, T0: np.ndarray, q1: np.ndarray | None, T1: np.ndarray | None,
                 v: float, a: float, length_lin: float, length_ang: float):
        self.kind = kind  # "linear" (TCP straight line) or "joint"
        self.q0, self.T0, self.q1, self.T1 = q0, T0, q1, T1
        self.v, self.a = v, a
        self.length_lin, self.length_ang = length_lin, length_ang
        self.u = 0.0
        self.ud = 0.0
        self.stop_decel: float | None = None  # in u/s^2 once a stop was requested
        limits = [(length_lin, v, a), (length_ang, v, a)]
        vmax, amax = math.inf, math.inf
        for length, vel, acc in limits:
            if length > 1e-12:
                vmax = min(vmax, vel / length)
                amax = min(amax, acc / length)
        self.vmax, self.amax = vmax, amax
        self.done = not math.isfinite(vmax)  # nothing to do
        if self.kind == "linear" and T0 is not None and T1 is not None:
            self._R0 = T0[:3, :3]
            self._rv = geometry.matrix_to_rotvec(T0[:3, :3].T @ T1[:3, :3])

    def request_stop(self, decel: float) -> None:
        """Decelerate at ``decel`` (m/s^2 along the path, rad/s^2 for rotation-only moves)."""
        length = self.length_lin if self.length_lin > 1e-9 else max(self.length_ang, 1e-9)
        d = decel / length
        self.stop_decel = d if self.stop_decel is None else max(self.stop_decel, d)

    def advance(self, dt: float, speed_fraction: float = 1.0) -> None:
        if self.done:
            return
        if not math.isfinite(dt):
            self.u, self.ud, self.done = (1.0 if self.stop_decel is None else self.u), 0.0, True
            return
        if self.stop_decel is not None:
            ud = max(0.0, self.ud - self.stop_decel * dt)
            self.u = min(1.0, self.u + 0.5 * (self.ud + ud) * dt)
            self.ud = ud
            if ud <= 0.0 or self.u >= 1.0:
                self.done, self.ud = True, 0.0
            return
        remaining = 1.0 - self.u
        ud = min(self.vmax * speed_fraction, self.ud + self.amax * dt, math.sqrt(2.0 * self.amax * remaining))
        if speed_fraction > 0 and ud <= 0.0:
            ud = min(self.amax * dt, remaining / dt)
        self.ud = max(ud, 0.0)
        self.u = min(1.0, self.u + self.ud * dt)
        if 1.0 - self.u < 1e-12:
            self.u, self.ud, self.done = 1.0, 0.0, True

    def tcp_at(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.T0[:3, 3] + self.u * (self.T1[:3, 3] - self.T0[:3, 3])
        T[:3, :3] = self._R0 @ geometry.rotvec_to_matrix(self.u * self._rv)
        return T

    def q_at(self) -> np.ndarray:
        return self.q0 + self.u * (self.q1 - self.q0)


# --- the controller -------------------------------------------------------------------------------


@dataclass
class _FaultState:
    start: float
    end: float | None
    serial: int


@dataclass
class _Op:
    """A command the control script is blocked in (synchronous move or stop)."""

    name: str
    motion: Motion | None = None
    until: float = 0.0


class ScriptError(Exception):
    """A runtime error inside the emulated control script: the program stops, as on a robot."""


@dataclass
class Controller:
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
        self.T_tcp = self._fk(self.q)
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
        self.faults: dict[str, _FaultState] = {}
        self._fault_serial = 0
        self._handled: set[tuple[str, int]] = set()
        self._last_tick = self.clock()
        self._ticks = 0
        self._ik_every = max(1, int(round(s.rate / max(s.ik_rate, 1.0))))
        self.counters: dict[str, int] = {"scripts": 0, "commands": 0, "moves": 0, "program_stops": 0}
        self.analog = None
        if s.analog:
            from fakes.ur_controller.analog import AnalogInputs

            self.analog = AnalogInputs(s.analog)
        self.last_stop_reason = ""
        self.program_log: list[str] = []

    # --- kinematics helpers ------------------------------------------------------------------
    def _fk(self, q: Sequence[float], tcp: Sequence[float] | None = None) -> np.ndarray:
        return kin.forward_tcp(self.arm, q, self.tcp_offset if tcp is None else tcp)

    def _ik(self, T_base_tcp: np.ndarray, qnear: Sequence[float] | None = None, verify: bool = True) -> np.ndarray | None:
        T_flange = T_base_tcp @ geometry.invert(geometry.pose_to_matrix(self.tcp_offset))
        sols = kin.inverse(self.arm, T_flange, verify=verify)
        return kin.nearest(self.arm, sols, self.q if qnear is None else qnear)

    def in_safety_box(self, p: Sequence[float]) -> bool:
        lo, hi = self.settings.safety_box_min, self.settings.safety_box_max
        if lo is None or hi is None:
            return True
        return all(lo[i] - 1e-9 <= p[i] <= hi[i] + 1e-9 for i in range(3))

    def within_safety_limits(self, pose: Sequence[float]) -> bool:
        """UR's is_within_safety_limits(pose): reachable by inverse kinematics within joint limits
        and inside the safety planes (here: the configured box)."""
        T = geometry.pose_to_matrix(pose)
        return self.in_safety_box(T[:3, 3]) and self._ik(T) is not None

    # --- time ---------------------------------------------------------------------------------
    def sim_dt(self, dt_real: float) -> float:
        scale = self.settings.time_scale
        return dt_real / scale if scale > 0 else math.inf

    def sim_to_real(self, sim_s: float) -> float:
        return sim_s * self.settings.time_scale

    @property
    def uptime(self) -> float:
        return self.clock() - self.t_boot

    # --- faults -------------------------------------------------------------------------------
    def set_fault(self, kind: str, start: float, end: float | None) -> None:
        self._fault_serial += 1
        self.faults[kind] = _FaultState(start, end, self._fault_serial)

    def clear_faults(self, kind: str | None = None) -> None:
        if kind is None:
            self.faults.clear()
        else:
            self.faults.pop(kind, None)

    def fault_active(self, kind: str, now: float | None = None) -> _FaultState | None:
        f = self.faults.get(kind)
        if f is None:
            return None
        now = self.clock() if now is None else now
        if now < f.start or (f.end is not None and now >= f.end):
            return None
        return f

    def link_down(self) -> bool:
        return self.fault_active("robot_link_down") is not None

    def _update_faults(self, now: float) -> None:
        f = self.fault_active("robot_protective_stop", now)
        if f is not None and ("robot_protective_stop", f.serial) not in self._handled:
            self._handled.add(("robot_protective_stop", f.serial))
            self.protective_stop("injected fault")
        f = self.fault_active("robot_estop", now)
        if f is not None and not self.estop:
            self._handled.add(("robot_estop", f.serial))
            self.emergency_stop()
        elif f is None and self.estop:
            # the e-stop button is released: the safety system returns to normal, the arm stays
            # powered off until someone powers it on and releases the brakes (assumption)
            self.estop = False
            self.safety_mode = SAFETY_NORMAL
            log.info("ur_emulator.estop_released")

    @property
    def remote(self) -> bool:
        """Remote control, as the pendant's mode switch sets it (here: unless not_remote is active)."""
        return self.fault_active("not_remote") is None

    # --- safety events --------------------------------------------------------------------------
    def protective_stop(self, reason: str) -> None:
        if self.estop:
            return
        log.info("ur_emulator.protective_stop", reason=reason)
        self.safety_mode = SAFETY_PROTECTIVE_STOP
        self.protective_since = self.clock()
        self._halt(self.settings.safety_deceleration)
        self.stop_program(f"protective stop ({reason})")

    def emergency_stop(self) -> None:
        log.info("ur_emulator.emergency_stop")
        self.estop = True
        self.safety_mode = SAFETY_SYSTEM_EMERGENCY_STOP
        self.protective_since = None
        self._halt(self.settings.safety_deceleration)
        self.stop_program("emergency stop")
        self.robot_mode = POWER_OFF  # assumption: arm power is removed, as after a category 1 stop

    def _halt(self, decel: float) -> None:
        if self.motion is not None and not self.motion.done:
            self.motion.request_stop(decel)

    # --- program runtime --------------------------------------------------------------------------
    def receive_script(self, text: str, port: int) -> None:
        """A complete program arrived on a script port: run it if the controller would."""
        self.counters["scripts"] += 1
        if not self.remote:
            log.warning("ur_emulator.script_ignored", reason="local control", port=port)
            return
        if self.robot_mode != RUNNING or self.safety_mode != SAFETY_NORMAL:
            log.warning("ur_emulator.script_refused", reason="robot not ready", robot_mode=ROBOT_MODE_NAMES[self.robot_mode],
                        safety=SAFETY_MODE_NAMES.get(self.safety_mode))
            return
        self._pending_program = (self.clock() + self.settings.program_start_delay, text)

    def _start_program(self, text: str) -> None:
        if self.program is not None:
            self.stop_program("replaced by a new program")
        first = text.lstrip().splitlines()[0] if text.strip() else ""
        name = first[4:].split("(")[0] if first.startswith("def ") else "<unnamed>"
        if "def rtde_control():" not in text or "rtde_cmd()" not in text:
            log.warning("ur_emulator.program_not_emulated", name=name,
                        note="only ur-rtde's control script is interpreted")
            self.program_log.append(f"refused {name}")
            return
        self.program = ControlScript(self, _register_offset(text))
        self.program_name = name
        self.runtime = PLAYING
        # a program starts with the installation's TCP and payload (set_tcp/set_payload are per program)
        self.tcp_offset = np.zeros(6)
        self.payload = self.settings.installation_payload
        self.T_tcp = self._fk(self.q)
        self.program.start()
        self.program_log.append(f"started {name}")
        log.info("ur_emulator.program_started", name=name, register_offset=self.program.off)

    def stop_program(self, reason: str) -> None:
        self._pending_program = None
        if self.program is None:
            return
        log.info("ur_emulator.program_stopped", reason=reason)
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
            log.debug("ur_emulator.input", reg0=values["input_int_register_0"], tick=self._ticks, t=round(now, 4))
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
                log.info("ur_emulator.watchdog_expired", variable=var, min_frequency=freq)
                self.stop_program("RTDE watchdog: no input update")
        if self.program is not None:
            try:
                self.program.step(now)
            except ScriptError as exc:
                self.stop_program(f"script error: {exc}")
        self._advance_motion(dt)
        if self.program is not None:
            self.program._reap_threads()  # a move thread whose movel just ended signals it this tick

    def speed_fraction(self) -> float:
        if self.fault_active("move_stall") is not None:
            return 0.0
        return self.speed_slider

    def _follow(self, T_from: np.ndarray, T_to: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """Joint positions at ``T_to`` reached continuously along the line from ``T_from``: the
        line is walked in steps small enough for no joint to jump (a long step happens when the
        simulation runs much faster than real time), or None where the arm cannot follow it."""
        steps = max(1, int(np.ceil(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]) / 0.01)))
        r_rel = geometry.matrix_to_rotvec(T_from[:3, :3].T @ T_to[:3, :3])
        for k in range(1, steps + 1):
            s = k / steps
            T = np.eye(4)
            T[:3, 3] = T_from[:3, 3] + s * (T_to[:3, 3] - T_from[:3, 3])
            T[:3, :3] = T_from[:3, :3] @ geometry.rotvec_to_matrix(s * r_rel)
            q_next = self._ik(T, q, verify=False)
            if q_next is None or np.max(np.abs(q_next - q)) > 0.5:
                log.info("ur_emulator.follow_failed", step=k, steps=steps, no_ik=q_next is None,
                         jump=None if q_next is None else float(np.max(np.abs(q_next - q))), q=q.round(3).tolist())
                return None
            q = q_next
        return q

    def _advance_motion(self, dt_real: float) -> None:
        m = self.motion
        T_prev = self.T_tcp
        q_prev = self.q
        if m is not None and not m.done:
            m.advance(self.sim_dt(dt_real), self.speed_fraction())
            if m.kind == "joint":
                self.q = m.q_at()
                self.T_tcp = self._fk(self.q)
            else:
                T = m.tcp_at()
                if not self.in_safety_box(T[:3, 3]):
                    self.T_tcp = T
                    self.protective_stop("TCP position limit")
                    m.done = True
                elif m.done or self._ticks % self._ik_every == 0:
                    q = self._follow(self._fk(self.q), T, self.q)  # from where q is, not the last T
                    if q is None:
                        # no continuous joint solution on the way: the arm cannot follow the line
                        self.protective_stop("linear move through a singularity or out of reach")
                        m.done = True
                    else:
                        self.q = q
                    self.T_tcp = T
                else:
                    self.T_tcp = T
            if m.done:
                self.motion = None
        if dt_real > 0:
            dp = (self.T_tcp[:3, 3] - T_prev[:3, 3]) / dt_real
            dr = geometry.matrix_to_rotvec(self.T_tcp[:3, :3] @ T_prev[:3, :3].T) / dt_real
            self.tcp_speed = np.concatenate([dp, dr])
            self.qd = (self.q - q_prev) / dt_real
        if self.motion is None:
            self.tcp_speed = np.zeros(6)
            self.qd = np.zeros(6)

    def moving(self) -> bool:
        return self.motion is not None and not self.motion.done

    def start_linear(self, T_target: np.ndarray, v: float, a: float) -> Motion:
        dist = float(np.linalg.norm(T_target[:3, 3] - self.T_tcp[:3, 3]))
        _, angle = geometry.pose_distance(geometry.matrix_to_pose(self.T_tcp), geometry.matrix_to_pose(T_target))
        m = Motion("linear", self.q.copy(), self.T_tcp.copy(), None, T_target, v, a, dist, angle)
        self.motion = None if m.done else m
        self.counters["moves"] += 1
        return m

    def start_joint(self, q_target: np.ndarray, v: float, a: float) -> Motion:
        span = float(np.max(np.abs(q_target - self.q)))
        m = Motion("joint", self.q.copy(), None, q_target.copy(), None, v, a, 0.0, span)
        self.motion = None if m.done else m
        self.counters["moves"] += 1
        return m

    # --- outputs ----------------------------------------------------------------------------------
    def robot_status_bits(self) -> int:
        bits = 0
        if self.robot_mode in (POWER_ON, IDLE, RUNNING, BACKDRIVE):
            bits |= 1 << 0
        if self.runtime == PLAYING:
            bits |= 1 << 1
        return bits

    def safety_status_bits(self) -> int:
        m = self.safety_mode
        bits = 0
        if m == SAFETY_NORMAL:
            bits |= 1 << BIT_NORMAL
        if m == SAFETY_REDUCED:
            bits |= 1 << BIT_REDUCED
        if m == SAFETY_PROTECTIVE_STOP:
            bits |= 1 << BIT_PROTECTIVE | 1 << BIT_STOPPED_DUE_TO_SAFETY
        if m == SAFETY_SYSTEM_EMERGENCY_STOP:
            bits |= 1 << BIT_SYSTEM_ESTOP | 1 << BIT_ESTOP | 1 << BIT_STOPPED_DUE_TO_SAFETY
        return bits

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
            "runtime_state": ["STOPPING", "STOPPED", "PLAYING", "PAUSING", "PAUSED", "RESUMING"][self.runtime],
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
        cmd = line.strip()
        low = cmd.lower()
        s = self.settings
        needs_remote = ("power on", "power off", "brake release", "unlock protective stop", "play", "stop",
                        "pause", "load ", "restart safety", "close safety popup", "shutdown")
        if not self.remote and any(low == n or low.startswith(n) for n in needs_remote):
            return REMOTE_REFUSED, False
        if low == "polyscopeversion":
            return f"URSoftware {s.polyscope_version} (Jan 01 2025)", False
        if low == "get serial number":
            return s.serial_number, False
        if low == "get robot model":
            return s.arm.rstrip("e").upper() if s.arm.endswith("e") else s.arm.upper(), False
        if low == "is in remote control":
            return "true" if self.remote else "false", False
        if low == "robotmode":
            return f"Robotmode: {ROBOT_MODE_NAMES[self.robot_mode]}", False
        if low == "safetymode":
            return f"Safetymode: {SAFETY_MODE_NAMES.get(self.safety_mode)}", False
        if low == "safetystatus":
            return f"Safetystatus: {SAFETY_MODE_NAMES.get(self.safety_mode)}", False
        if low == "programstate":
            name = f"{self.program_name}" if self.program is not None else "<unnamed>"
            return f"{['STOPPING', 'STOPPED', 'PLAYING', 'PAUSING', 'PAUSED', 'RESUMING'][self.runtime]} {name}", False
        if low == "running":
            return f"Program running: {'true' if self.runtime == PLAYING else 'false'}", False
        if low == "stop":
            # "Stopped" also when nothing runs: ur-rtde's (re)connect sends stopScript() and then
            # dashboard stop, and throws on any other reply (rtde_control_interface.cpp, reconnect)
            self.stop_program("dashboard stop")
            return "Stopped", False
        if low == "unlock protective stop":
            if self.safety_mode == SAFETY_PROTECTIVE_STOP:
                since = self.protective_since or 0.0
                if self.clock() - since < self.sim_to_real(s.unlock_delay):
                    return ("Cannot unlock protective stop until 5s after occurrence. "
                            "Always inspect cause of protective stop before unlocking"), False
                self.safety_mode = SAFETY_NORMAL
                self.protective_since = None
                self.clear_faults("robot_protective_stop")  # one-shot, like the in-memory fake
                log.info("ur_emulator.protective_stop_unlocked")
            return "Protective stop releasing", False
        if low == "close safety popup":
            return "closing safety popup", False
        if low == "close popup":
            return "closing popup", False
        if low == "power on":
            if self.estop:
                return "Failed to execute: power on", False  # assumption: refused while the e-stop is engaged
            if self.robot_mode in (POWER_OFF, POWER_ON):
                self.robot_mode = IDLE
            return "Powering on", False
        if low == "brake release":
            if self.robot_mode == IDLE:
                self.robot_mode = RUNNING
            return "Brake releasing", False
        if low == "power off":
            self.stop_program("power off")
            self.robot_mode = POWER_OFF
            return "Powering off", False
        if low.startswith("addtolog"):
            return "Added log message", False
        if low == "quit":
            return "Disconnected", True
        return f"could not understand: '{cmd}'", False


def _register_offset(text: str) -> int:
    """ur-rtde injects the register offset after '# int register offset' (0, or 24 with
    FLAG_UPPER_RANGE_REGISTERS)."""
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("global reg_offset_int ="):
            value = s.split("=", 1)[1].split("#")[0].strip()
            try:
                return int(value)
            except ValueError:
                break
    return 0


class ControlScript:
    """ur-rtde's control script, re-told in Python: one ``step`` is one iteration of its main loop
    (one ``sync()``, i.e. one control tick), ``process_cmd`` handles the commands cellctl uses."""

    def __init__(self, ctl: Controller, register_offset: int):
        self.ctl = ctl
        self.off = register_offset
        self.executing_cmd = False
        self.busy: _Op | None = None
        self.async_motion: Motion | None = None  # the move_thread's motion, while it runs
        self.stop_thread: Motion | None = None
        self.async_wr_count = 0
        self.async_op_id = 0

    # registers with the script's offset (read_input_integer_reg etc.)
    def in_int(self, i: int) -> int:
        return self.ctl.in_int[i + self.off]

    def in_double(self, i: int) -> float:
        return self.ctl.in_double[i + self.off]

    def in_pose(self, i: int) -> list[float]:
        return [self.in_double(i + k) for k in range(6)]

    def out_int(self, i: int, value: int) -> None:
        self.ctl.out_int[i + self.off] = int(value)

    def out_doubles(self, i: int, values: Sequence[float]) -> None:
        for k, v in enumerate(values):
            self.ctl.out_double[i + self.off + k] = float(v)

    # async progress register (write_async_progress_register)
    def write_async_progress(self, value: int) -> None:
        self.async_wr_count = (self.async_wr_count + 1) % 128
        if value == 0:
            self.async_op_id = (self.async_op_id + 1) % 128
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.out_int(2, reg)

    def start(self) -> None:
        self.write_async_progress(-1)  # reset_async_progress()
        self.out_int(0, RDY_FOR_CMD)  # signal_ready()

    def stopped(self) -> None:
        self.async_motion = None
        self.stop_thread = None
        self.busy = None

    def step(self, now: float) -> None:
        self._reap_threads()
        if self.busy is not None:
            op = self.busy
            if (op.motion is None or op.motion.done or self.ctl.motion is not op.motion) and now >= op.until:
                self.busy = None
                self.out_int(0, DONE_WITH_CMD)  # signal_done_with_cmd() after the blocking call
            return
        cmd = self.in_int(0)
        if self.ctl.settings.log_commands and cmd != getattr(self, "_last_seen", None):
            log.debug("ur_emulator.cmd_seen", cmd=cmd, tick=self.ctl._ticks, t=round(now, 4))
            self._last_seen = cmd
        if cmd in REALTIME_CMDS:
            self.process_cmd(cmd)
            self.out_int(0, RDY_FOR_CMD)
        elif cmd == 0:
            self.executing_cmd = False
            self.out_int(0, RDY_FOR_CMD)
        elif not self.executing_cmd:
            self.executing_cmd = True
            self.ctl.counters["commands"] += 1
            keep_running = self.process_cmd(cmd)
            if not keep_running:
                self.ctl.stop_program("stop script command")

    def _reap_threads(self) -> None:
        m = self.async_motion
        if m is not None and (m.done or self.ctl.motion is not m):
            self.async_motion = None
            self.write_async_progress(-1)  # move_thread finished
        st = self.stop_thread
        if st is not None and (st.done or self.ctl.motion is not st):
            self.stop_thread = None
            self.write_async_progress(-1)  # stop_thread finished

    def _stop_async_move(self) -> None:
        if self.async_motion is not None:
            self.async_motion = None
            self.write_async_progress(-1)  # killed: signal finished on its behalf

    def _done(self) -> bool:
        self.out_int(0, DONE_WITH_CMD)
        return True

    def _move(self, motion_factory: Callable[[], Motion], asynchronous: bool) -> bool:
        self._stop_async_move()
        m = motion_factory()
        if asynchronous:
            self.write_async_progress(0)  # move_thread: signal_async_operation_started()
            if self.ctl.motion is m:
                self.async_motion = m
            else:
                self.write_async_progress(-1)  # nothing to move: finished at once
            return self._done()
        self.busy = _Op("move", m if self.ctl.motion is m else None)
        return True

    def process_cmd(self, cmd: int) -> bool:
        ctl = self.ctl
        if ctl.settings.log_commands:
            log.debug("ur_emulator.command", cmd=cmd)
        if cmd in (CMD["MOVEL"], CMD["MOVEL_FK"]):
            v, a, asynchronous = self.in_double(6), self.in_double(7), self.in_int(1) == 1
            if cmd == CMD["MOVEL"]:
                T = geometry.pose_to_matrix(self.in_pose(0))
            else:
                T = ctl._fk([self.in_double(k) for k in range(6)])
            if ctl._ik(T) is None:
                raise ScriptError("movel: target pose has no inverse kinematics solution")
            if not ctl.in_safety_box(T[:3, 3]):
                ctl.protective_stop("movel target beyond the safety planes")
                return True
            return self._move(lambda: ctl.start_linear(T, v, a), asynchronous)
        if cmd in (CMD["MOVEJ"], CMD["MOVEJ_IK"]):
            v, a, asynchronous = self.in_double(6), self.in_double(7), self.in_int(1) == 1
            if cmd == CMD["MOVEJ"]:
                q = np.array([self.in_double(k) for k in range(6)])
            else:
                q = ctl._ik(geometry.pose_to_matrix(self.in_pose(0)))
                if q is None:
                    raise ScriptError("get_inverse_kin: no solution")
            if np.any(q < ctl.arm.joint_min) or np.any(q > ctl.arm.joint_max):
                raise ScriptError("movej: joint target beyond the joint limits")
            if not ctl.in_safety_box(ctl._fk(q)[:3, 3]):
                ctl.protective_stop("movej target beyond the safety planes")
                return True
            return self._move(lambda: ctl.start_joint(q, v, a), asynchronous)
        if cmd in (CMD["STOPL"], CMD["STOPJ"]):
            decel, asynchronous = self.in_double(0), self.in_int(1) == 1
            if self.stop_thread is not None:
                self.stop_thread = None
                self.write_async_progress(-1)
            self._stop_async_move()
            m = ctl.motion
            if m is not None and not m.done:
                m.request_stop(decel if decel > 0 else ctl.settings.safety_deceleration)
                if asynchronous:
                    self.write_async_progress(0)
                    self.stop_thread = m
                else:
                    self.busy = _Op("stop", m)
                    return True
            return self._done()
        if cmd == CMD["SET_TCP"]:
            ctl.tcp_offset = np.array(self.in_pose(0))
            ctl.T_tcp = ctl._fk(ctl.q)
            return self._done()
        if cmd == CMD["SET_PAYLOAD"]:
            mass, cog = self.in_double(0), [self.in_double(k) for k in (1, 2, 3)]
            ctl.payload = mass
            if any(cog):
                ctl.payload_cog = np.array(cog)
            return self._done()
        if cmd in (CMD["GET_INVERSE_KINEMATICS_ARGS"], CMD["GET_INVERSE_KINEMATICS_DEFAULT"]):
            T = geometry.pose_to_matrix(self.in_pose(0))
            qnear = [self.in_double(6 + k) for k in range(6)] if cmd == CMD["GET_INVERSE_KINEMATICS_ARGS"] else None
            q = ctl._ik(T, qnear)
            if q is None:
                # get_inverse_kin raises a runtime error on a real controller; the program stops
                raise ScriptError("get_inverse_kin: no solution")
            self.out_doubles(0, q)
            return self._done()
        if cmd in (CMD["GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT"], CMD["GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS"]):
            T = geometry.pose_to_matrix(self.in_pose(0))
            self.out_int(1, 1 if ctl._ik(T) is not None else 0)
            return self._done()
        if cmd == CMD["IS_POSE_WITHIN_SAFETY_LIMITS"]:
            self.out_int(1, 1 if ctl.within_safety_limits(self.in_pose(0)) else 0)
            return self._done()
        if cmd == CMD["IS_JOINTS_WITHIN_SAFETY_LIMITS"]:
            q = np.array([self.in_double(k) for k in range(6)])
            ok = bool(np.all(q >= ctl.arm.joint_min) and np.all(q <= ctl.arm.joint_max)) and ctl.in_safety_box(ctl._fk(q)[:3, 3])
            self.out_int(1, 1 if ok else 0)
            return self._done()
        if cmd == CMD["SET_WATCHDOG"]:
            var = f"input_int_register_{self.off}"
            ctl.watchdog = (var, self.in_double(0))
            ctl.input_updated[var] = ctl.clock()
            log.info("ur_emulator.watchdog_set", variable=var, min_frequency=self.in_double(0))
            return self._done()
        if cmd == CMD["GET_TCP_OFFSET"]:
            self.out_doubles(0, ctl.tcp_offset)
            return self._done()
        if cmd == CMD["GET_FORWARD_KINEMATICS_DEFAULT"]:
            self.out_doubles(0, geometry.matrix_to_pose(ctl.T_tcp))
            return self._done()
        if cmd == CMD["GET_FORWARD_KINEMATICS_ARGS"]:
            q = [self.in_double(k) for k in range(6)]
            tcp = self.in_pose(6)
            self.out_doubles(0, geometry.matrix_to_pose(ctl._fk(q, tcp)))
            return self._done()
        if cmd == CMD["IS_STEADY"]:
            self.out_int(1, 0 if ctl.moving() else 1)
            return self._done()
        if cmd == CMD["GET_ACTUAL_TOOL_FLANGE_POSE"]:
            self.out_doubles(0, geometry.matrix_to_pose(kin.forward(ctl.arm, ctl.q)))
            return True
        if cmd == CMD["PROTECTIVE_STOP"]:
            ctl.protective_stop("triggerProtectiveStop")
            return True
        if cmd == CMD["STOP_SCRIPT"]:
            return False
        log.warning("ur_emulator.command_not_emulated", cmd=cmd,
                    note="the control script has no effect for it here; it still signals done")
        if cmd in REALTIME_CMDS:
            return True
        return self._done()
