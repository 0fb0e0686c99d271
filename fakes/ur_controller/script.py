"""The emulated controller's interpreter of ur-rtde's control script (``rtde_control.script``):
the register handshake (ready, done, cleared), the async-progress register, and one handler per
command cellctl uses, dispatched from a table of command ids (ur-rtde 1.6.5's ``process_cmd``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from structlog import get_logger

from cellctl.core import geometry
from fakes import ur_kinematics as kin
from fakes.ur_controller.codes import CMD, DONE_WITH_CMD, RDY_FOR_CMD, REALTIME_CMDS
from fakes.ur_controller.motion import Motion

if TYPE_CHECKING:
    from fakes.ur_controller.model import Controller

log = get_logger(__name__)


@dataclass
class _Op:
    """A command the control script is blocked in (synchronous move or stop)."""

    name: str
    motion: Motion | None = None
    until: float = 0.0


class ScriptError(Exception):
    """A runtime error inside the emulated control script: the program stops, as on a robot."""


def register_offset(text: str) -> int:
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
    (one ``sync()``, i.e. one control tick), ``process_cmd`` handles the commands cellctl uses,
    through the table ``HANDLERS`` (command id -> method)."""

    def __init__(self, ctl: "Controller", offset: int):
        self.ctl = ctl
        self.off = offset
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
            log.debug("emulator cmd seen", cmd=cmd, tick=self.ctl._ticks, t=round(now, 4))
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
        """One command; False stops the program (stopScript)."""
        if self.ctl.settings.log_commands:
            log.debug("emulator command", cmd=cmd)
        handler = self.HANDLERS.get(cmd)
        if handler is not None:
            return handler(self, cmd)
        log.warning("emulator command not emulated", cmd=cmd,
                    note="the control script has no effect for it here; it still signals done")
        if cmd in REALTIME_CMDS:
            return True
        return self._done()

    # --- the commands ------------------------------------------------------------------------------
    def _movel(self, cmd: int) -> bool:
        ctl = self.ctl
        v, a, asynchronous = self.in_double(6), self.in_double(7), self.in_int(1) == 1
        if cmd == CMD["MOVEL"]:
            T = geometry.pose_to_matrix(self.in_pose(0))
        else:
            T = ctl.forward_tcp([self.in_double(k) for k in range(6)])
        if ctl.solve_ik(T) is None:
            raise ScriptError("movel: target pose has no inverse kinematics solution")
        if not ctl.in_safety_box(T[:3, 3]):
            ctl.protective_stop("movel target beyond the safety planes")
            return True
        return self._move(lambda: ctl.start_linear(T, v, a), asynchronous)

    def _movej(self, cmd: int) -> bool:
        ctl = self.ctl
        v, a, asynchronous = self.in_double(6), self.in_double(7), self.in_int(1) == 1
        if cmd == CMD["MOVEJ"]:
            q = np.array([self.in_double(k) for k in range(6)])
        else:
            q = ctl.solve_ik(geometry.pose_to_matrix(self.in_pose(0)))
            if q is None:
                raise ScriptError("get_inverse_kin: no solution")
        if np.any(q < ctl.arm.joint_min) or np.any(q > ctl.arm.joint_max):
            raise ScriptError("movej: joint target beyond the joint limits")
        if not ctl.in_safety_box(ctl.forward_tcp(q)[:3, 3]):
            ctl.protective_stop("movej target beyond the safety planes")
            return True
        return self._move(lambda: ctl.start_joint(q, v, a), asynchronous)

    def _stop_motion(self, cmd: int) -> bool:
        ctl = self.ctl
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

    def _set_tcp(self, cmd: int) -> bool:
        ctl = self.ctl
        ctl.tcp_offset = np.array(self.in_pose(0))
        ctl.T_tcp = ctl.forward_tcp(ctl.q)
        return self._done()

    def _set_payload(self, cmd: int) -> bool:
        ctl = self.ctl
        mass, cog = self.in_double(0), [self.in_double(k) for k in (1, 2, 3)]
        ctl.payload = mass
        if any(cog):
            ctl.payload_cog = np.array(cog)
        return self._done()

    def _inverse_kinematics(self, cmd: int) -> bool:
        T = geometry.pose_to_matrix(self.in_pose(0))
        qnear = [self.in_double(6 + k) for k in range(6)] if cmd == CMD["GET_INVERSE_KINEMATICS_ARGS"] else None
        q = self.ctl.solve_ik(T, qnear)
        if q is None:
            # get_inverse_kin raises a runtime error on a real controller; the program stops
            raise ScriptError("get_inverse_kin: no solution")
        self.out_doubles(0, q)
        return self._done()

    def _has_inverse_kinematics(self, cmd: int) -> bool:
        T = geometry.pose_to_matrix(self.in_pose(0))
        self.out_int(1, 1 if self.ctl.solve_ik(T) is not None else 0)
        return self._done()

    def _pose_within_safety_limits(self, cmd: int) -> bool:
        self.out_int(1, 1 if self.ctl.within_safety_limits(self.in_pose(0)) else 0)
        return self._done()

    def _joints_within_safety_limits(self, cmd: int) -> bool:
        ctl = self.ctl
        q = np.array([self.in_double(k) for k in range(6)])
        ok = bool(np.all(q >= ctl.arm.joint_min) and np.all(q <= ctl.arm.joint_max)) and ctl.in_safety_box(ctl.forward_tcp(q)[:3, 3])
        self.out_int(1, 1 if ok else 0)
        return self._done()

    def _set_watchdog(self, cmd: int) -> bool:
        ctl = self.ctl
        var = f"input_int_register_{self.off}"
        ctl.watchdog = (var, self.in_double(0))
        ctl.input_updated[var] = ctl.clock()
        log.info("emulator watchdog set", variable=var, min_frequency=self.in_double(0))
        return self._done()

    def _tcp_offset(self, cmd: int) -> bool:
        self.out_doubles(0, self.ctl.tcp_offset)
        return self._done()

    def _forward_kinematics(self, cmd: int) -> bool:
        ctl = self.ctl
        if cmd == CMD["GET_FORWARD_KINEMATICS_DEFAULT"]:
            self.out_doubles(0, geometry.matrix_to_pose(ctl.T_tcp))
        else:
            q = [self.in_double(k) for k in range(6)]
            tcp = self.in_pose(6)
            self.out_doubles(0, geometry.matrix_to_pose(ctl.forward_tcp(q, tcp)))
        return self._done()

    def _is_steady(self, cmd: int) -> bool:
        self.out_int(1, 0 if self.ctl.moving() else 1)
        return self._done()

    def _flange_pose(self, cmd: int) -> bool:  # a realtime command: no done
        self.out_doubles(0, geometry.matrix_to_pose(kin.forward(self.ctl.arm, self.ctl.q)))
        return True

    def _protective_stop(self, cmd: int) -> bool:
        self.ctl.protective_stop("triggerProtectiveStop")
        return True

    def _stop_script(self, cmd: int) -> bool:
        return False

    HANDLERS: dict[int, Callable[["ControlScript", int], bool]] = {
        CMD["MOVEL"]: _movel,
        CMD["MOVEL_FK"]: _movel,
        CMD["MOVEJ"]: _movej,
        CMD["MOVEJ_IK"]: _movej,
        CMD["STOPL"]: _stop_motion,
        CMD["STOPJ"]: _stop_motion,
        CMD["SET_TCP"]: _set_tcp,
        CMD["SET_PAYLOAD"]: _set_payload,
        CMD["GET_INVERSE_KINEMATICS_ARGS"]: _inverse_kinematics,
        CMD["GET_INVERSE_KINEMATICS_DEFAULT"]: _inverse_kinematics,
        CMD["GET_INVERSE_KINEMATICS_HAS_SOLUTION_DEFAULT"]: _has_inverse_kinematics,
        CMD["GET_INVERSE_KINEMATICS_HAS_SOLUTION_ARGS"]: _has_inverse_kinematics,
        CMD["IS_POSE_WITHIN_SAFETY_LIMITS"]: _pose_within_safety_limits,
        CMD["IS_JOINTS_WITHIN_SAFETY_LIMITS"]: _joints_within_safety_limits,
        CMD["SET_WATCHDOG"]: _set_watchdog,
        CMD["GET_TCP_OFFSET"]: _tcp_offset,
        CMD["GET_FORWARD_KINEMATICS_DEFAULT"]: _forward_kinematics,
        CMD["GET_FORWARD_KINEMATICS_ARGS"]: _forward_kinematics,
        CMD["IS_STEADY"]: _is_steady,
        CMD["GET_ACTUAL_TOOL_FLANGE_POSE"]: _flange_pose,
        CMD["PROTECTIVE_STOP"]: _protective_stop,
        CMD["STOP_SCRIPT"]: _stop_script,
    }
