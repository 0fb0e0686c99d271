"""``URRobot``: the cell's Robot on a UR controller, over a ``URSession``.

Every command is a register handshake with ur-rtde's control script (~2 control ticks), so moves
are always asynchronous and their progress comes from the async-progress register; a digital
output write can vanish into a dead socket while reporting success, so outputs are confirmed from
``actual_digital_output_bits``.

Threads: the interlock monitor's calls (``read_state``, ``kick_watchdog``, ``stop``) never queue
behind a command; ``stop`` falls back to the dashboard's ``stop`` when the RTDE path is busy.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import structlog

from cellctl.core import geometry
from cellctl.core.errors import CellError, ConfigError, DeviceFault, DeviceTimeout, DeviceUnavailable
from cellctl.core.types import Pose, RobotState
from drivers.registry import DriverContext, DriverURL
from drivers.ur.codes import DEVICE, MODE_IDLE, MODE_RUNNING, MoveProgress, RobotSample
from drivers.ur.options import URRobotOptions
from drivers.ur.session import URSession, as_pose

_log = structlog.get_logger(__name__)


class URRobot:
    """The cell's robot on a UR controller. Construct with the ``ur-rtde://HOST`` URL; nothing is
    opened until ``connect()``."""

    Options = URRobotOptions

    def __init__(self, url: DriverURL, options: URRobotOptions | None, ctx: DriverContext):
        if not url.host:
            raise ConfigError(f"{url.raw!r}: ur-rtde:// needs the controller's address, e.g. ur-rtde://10.0.0.2")
        self.host = url.host
        self.options = options or URRobotOptions()
        self.ctx = ctx
        self.limits = self.options.limits
        self.T_flange_tool = np.asarray(self.options.T_flange_tool, dtype=float)
        self.payload = float(self.limits.payload)
        self.session = URSession(self.host, self.options, on_restored=self._restore_locked, on_closed=self._forget_motion)
        self.target: Pose | None = None  # the last pose commanded, until the arm is recovered or closed
        self._pending_op: tuple[int, float] | None = None  # (operation id before the move, give-up time)
        self._progress = MoveProgress(False, 0, 0)
        self._reach_ok: tuple[Pose, tuple[float, ...]] | None = None  # last pose found reachable, and q then
        self._watchdog_armed = False
        self._kicks = 0

    # --- Device --------------------------------------------------------------------------------
    def connect(self) -> None:
        """Probe the controller, start ur-rtde's interfaces (which start the control script),
        then apply the TCP and payload."""
        self.session.open()

    def close(self) -> None:
        """Stop the control script (the arm stops), then release every link. Safe to call twice."""
        self.session.close()

    def _restore_locked(self) -> None:
        """A fresh or restored session: the watchdog is not armed, no move is pending, and the
        TCP and payload are the controller's defaults until applied again."""
        self._watchdog_armed = False
        self._pending_op = None
        self._apply_tool_locked()

    def _forget_motion(self) -> None:
        self.target = None
        self._pending_op = None
        self._reach_ok = None
        self._watchdog_armed = False

    # --- Robot -----------------------------------------------------------------------------------
    def set_tool(self, T_flange_tool: np.ndarray, payload: float) -> None:
        T = np.asarray(T_flange_tool, dtype=float)
        if T.shape != (4, 4) or not geometry.is_rigid(T):
            raise ValueError("T_flange_tool must be a rigid 4x4 transform")
        if payload < 0:
            raise ValueError("payload must be >= 0 kg")
        with self.session.lock:
            self.T_flange_tool, self.payload = T, float(payload)
            self.session.require()
            self.session.sample()  # a live link first: commands over a dead one block inside ur-rtde
            self._apply_tool_locked()

    def _apply_tool_locked(self) -> None:
        session = self.session
        control = session.control
        tcp = list(geometry.matrix_to_pose(self.T_flange_tool))
        cog = list(self.options.payload_cog) if self.options.payload_cog is not None else []
        if not session.command("set the TCP", control.setTcp, tcp) or \
                not session.command("set the payload", control.setPayload, self.payload, cog):
            raise session.command_failed("set the TCP and payload")
        session.sync_receive()
        self._reach_ok = None
        _log.info("robot tool set", tcp=[round(v, 5) for v in tcp], payload=self.payload)

    def move_linear(self, pose: Sequence[float], speed: float, acceleration: float) -> None:
        target = as_pose(pose)
        if not 0 < speed <= self.limits.max_speed:
            raise DeviceFault(f"move refused: speed {speed} m/s is outside (0, limits.max_speed={self.limits.max_speed}]", device=DEVICE)
        if not 0 < acceleration <= self.limits.max_acceleration:
            raise DeviceFault(f"move refused: acceleration {acceleration} m/s^2 is outside "
                              f"(0, limits.max_acceleration={self.limits.max_acceleration}]", device=DEVICE)
        with self.session.lock:
            sample = self._ready_for_motion()
            reason = None if self._reach_cached(target, sample) else self._reach_reason_locked(target, sample)
            if reason:
                # a DeviceFault, as from every Robot: the supervisor handles device faults, and
                # check_reachable is where an unreachable pose is told apart
                raise DeviceFault(f"move to {_fmt(target)} refused: {reason}", device=DEVICE)
            before = self._read_progress_locked()
            control = self.session.control
            if not self.session.command("start the linear move", control.moveL, list(target), float(speed), float(acceleration), True):
                raise self.session.command_failed("start the linear move")
            self.target = target
            self._pending_op = (before.operation_id, time.monotonic() + self.options.start_timeout)
            self._read_progress_locked()

    def stop(self) -> None:
        """stopL through the control script within ``stop_timeout``; if another call holds the
        RTDE link, or the link is gone, wedged or slow, stop the program through the dashboard
        instead. The arm stops either way; stop() never waits on a move or a stuck call."""
        self._pending_op = None
        if not self.session.is_open:
            return
        if not self._stop_via_rtde():
            reply = self.session.dashboard_stop()
            _log.warning("robot stopped", via="dashboard", reply=reply)

    def _stop_via_rtde(self) -> bool:
        session = self.session
        if not session.lock.acquire(timeout=0.02):
            return False  # another call holds the link: do not queue behind it
        try:
            control = session.control
            if control is None:
                return True
            if not session.sample().program_running:
                return True  # no program, no motion of ours: the controller already stopped it
            if not session.control_connected():
                return False
            session.command("stop the arm", control.stopL, self.options.stop_deceleration, True, budget=self.options.stop_timeout)
            _log.info("robot stopped", via="stopL")
            return True
        except CellError as exc:
            _log.warning("robot stopl failed", error=str(exc))
            return False
        finally:
            session.lock.release()

    def read_state(self) -> RobotState:
        sample = self.session.sample()
        progress = self._progress
        if self.session.lock.acquire(timeout=0.002):
            try:
                progress = self._read_progress_locked()
            finally:
                self.session.lock.release()
        moving = bool(np.linalg.norm(sample.speed[:3]) > self.options.moving_speed or np.linalg.norm(sample.speed[3:]) > 1e-3)
        if sample.program_running:
            moving = moving or progress.running
            pending = self._pending_op
            if pending is not None:
                if progress.operation_id != pending[0] or time.monotonic() > pending[1]:
                    self._pending_op = None
                else:
                    moving = True
        return RobotState(
            tcp_pose=sample.pose,
            moving=moving,
            mode=sample.mode_name,
            safety=sample.safety_name,
            protective_stop=sample.protective_stop,
            emergency_stop=sample.emergency_stop,
            timestamp=time.monotonic(),
        )

    def check_reachable(self, pose: Sequence[float]) -> str | None:
        target = as_pose(pose)
        with self.session.lock:
            sample = self.session.sample()
            if sample.protective_stop or sample.emergency_stop or not sample.program_running:
                raise self.session.command_failed("check reachability", sample)
            reason = self._reach_reason_locked(target, sample)
            self._reach_ok = (target, sample.q) if reason is None else None
            return reason

    def _reach_cached(self, target: Pose, sample: RobotSample) -> bool:
        """The supervisor checks a pose and then moves to it: the answer stands while the arm and
        the TCP have not changed, which saves three handshakes per tile."""
        ok = self._reach_ok
        self._reach_ok = None
        return ok is not None and ok[0] == target and max(abs(a - b) for a, b in zip(ok[1], sample.q, strict=True)) < 1e-6

    def _reach_reason_locked(self, target: Pose, sample: RobotSample) -> str | None:
        """isPoseWithinSafetyLimits, then whether IK has a solution (get_inverse_kin raises inside
        the control script and stops it when there is none), then how far the joints must turn."""
        session, control = self.session, self.session.control
        if not session.command("check the pose against the safety limits", control.isPoseWithinSafetyLimits, list(target)):
            session.check_script("check the pose against the safety limits")
            return "outside the robot's safety limits or out of reach"
        qnear = list(sample.q)
        if not session.command("check for an inverse kinematics solution", control.getInverseKinematicsHasSolution,
                               list(target), qnear):
            session.check_script("check for an inverse kinematics solution")
            return "no inverse kinematics solution"
        q = session.command("solve inverse kinematics", control.getInverseKinematics, list(target), qnear)
        if len(q) != 6:
            raise session.command_failed("solve inverse kinematics")
        dq = np.abs(np.asarray(q) - np.asarray(qnear))
        joint = int(np.argmax(dq))
        if dq[joint] > self.options.max_joint_change:
            return (f"joint {joint + 1} would turn {math.degrees(dq[joint]):.0f} degrees "
                    f"(> max_joint_change {math.degrees(self.options.max_joint_change):.0f}): "
                    "a linear move there passes a singularity or flips the arm")
        return None

    def recover(self) -> None:
        """After a stop: reconnect if the link dropped, power on after a released e-stop (only with
        ``power_on_after_estop``), unlock a protective stop (waiting out UR's 5 s rule), then
        restart the control script and re-apply the TCP and payload."""
        o, session = self.options, self.session
        deadline = time.monotonic() + o.recover_timeout
        with session.lock:
            if not session.is_open:
                raise DeviceUnavailable("not connected", device=DEVICE)
            if not session.link_ok():
                session.reconnect()
            sample = session.sample()
            if sample.emergency_stop:
                raise DeviceFault("emergency stop is still engaged: release it first", device=DEVICE)
            dash = session.dashboard()
            if sample.robot_mode != MODE_RUNNING:
                if not o.power_on_after_estop:
                    raise DeviceFault(f"robot is in mode {sample.mode_name}: power it on and release the "
                                      "brakes at the teach pendant (or set power_on_after_estop)", device=DEVICE)
                dash.ask("close safety popup")
                session.dashboard_until("power on", lambda s: s.robot_mode in (MODE_IDLE, MODE_RUNNING), deadline, "power on")
                session.dashboard_until("brake release", lambda s: s.robot_mode == MODE_RUNNING, deadline, "release the brakes")
            if session.sample().protective_stop:
                while True:
                    reply = dash.ask("unlock protective stop")
                    if reply.startswith("Protective stop releasing"):
                        break
                    if time.monotonic() > deadline:
                        raise DeviceFault(f"protective stop not unlocked within {o.recover_timeout:g} s: {reply}", device=DEVICE)
                    time.sleep(0.2)
                session.wait_for(lambda s: not s.protective_stop, deadline, "the protective stop to clear")
            if not session.sample().program_running:
                if not session.command("re-upload the control script", session.control.reuploadScript,
                                       budget=o.script_start_timeout):
                    raise session.command_failed("re-upload the control script")
                session.wait_script(time.monotonic() + o.script_start_timeout)
                self._watchdog_armed = False
                self._apply_tool_locked()
            self.target = None
            _log.info("robot recovered")

    def kick_watchdog(self) -> None:
        """Arms the control script's RTDE watchdog on the first kick (and re-arms it every
        ``watchdog_rearm_every`` kicks, so a restarted script is covered again); without kicks
        for 1/``watchdog_min_frequency`` s the controller stops the program and the arm."""
        if self.options.watchdog_min_frequency <= 0:
            return
        session = self.session
        # the interlock monitor kicks: it must never queue behind a command. A command in flight
        # writes input_int_register_0 itself, which feeds the watchdog just as a kick does; one
        # stuck on a dead link is exactly when the controller's watchdog should fire.
        if not session.lock.acquire(timeout=0.05):
            _log.debug("robot kick skipped", reason="RTDE link busy")
            return
        try:
            control = session.require()
            if not session.control_connected():
                raise DeviceUnavailable("RTDE link to the robot is down", device=DEVICE)
            if not session.sample().program_running:
                self._watchdog_armed = False
                return
            self._kicks += 1
            if not self._watchdog_armed or self._kicks % self.options.watchdog_rearm_every == 0:
                if not session.command("arm the RTDE watchdog", control.setWatchdog, self.options.watchdog_min_frequency):
                    raise session.command_failed("arm the RTDE watchdog")
                self._watchdog_armed = True
            session.command("kick the RTDE watchdog", control.kickWatchdog)
        finally:
            session.lock.release()

    # --- extras ----------------------------------------------------------------------------------
    def move_progress(self) -> MoveProgress:
        """Async operation status of the control script (``getAsyncOperationProgressEx``)."""
        with self.session.lock:
            self.session.require()
            return self._read_progress_locked()

    def _read_progress_locked(self) -> MoveProgress:
        control = self.session.control
        if control is not None:
            status = self.session.cached(control.getAsyncOperationProgressEx, None)
            if status is not None:
                self._progress = MoveProgress.decode(status.value())
        return self._progress

    def set_digital_output(self, n: int, on: bool) -> None:
        """Standard digital output ``n`` (0-7) through rtde_io, confirmed from the controller's
        reported output bits (a write into a dead socket reports success)."""
        if not 0 <= n <= 7:
            raise ValueError("standard digital outputs are 0-7")
        session = self.session
        with session.lock:
            io = session.io_interface()
            try:
                ok = session.command(f"set digital output {n}", io.setStandardDigitalOut, n, bool(on))
            except CellError:
                session.io_failed()
                raise
            if not ok:
                raise DeviceFault(f"digital output {n} was not set", device=DEVICE)
        deadline = time.monotonic() + self.options.output_confirm_timeout
        while self.digital_output(n) != bool(on):
            if time.monotonic() > deadline:
                session.io_failed()
                raise DeviceTimeout(f"digital output {n} did not read back {'on' if on else 'off'}", device=DEVICE)
            time.sleep(0.002)

    def digital_output(self, n: int) -> bool:
        return bool(self.session.sample().digital_out >> n & 1)

    def set_laser_output(self, on: bool) -> None:
        """The output configured as ``laser_output`` (for cells that fire the laser from the robot)."""
        if self.options.laser_output is None:
            raise DeviceFault("no laser_output is configured for this robot", device=DEVICE)
        self.set_digital_output(self.options.laser_output, on)

    def reconnect(self) -> None:
        """After a dropped link: reconnect every interface that lost it, retried until
        ``reconnect_timeout``, then the TCP and payload. The driver also does this by itself in
        the background (``auto_reconnect``)."""
        self.session.reconnect()

    def _ready_for_motion(self) -> RobotSample:
        session = self.session
        session.require()
        if not session.control_connected():
            raise DeviceUnavailable("RTDE link to the robot is down", device=DEVICE)
        sample = session.sample()
        if sample.emergency_stop:
            raise DeviceFault("move refused: emergency stop", device=DEVICE)
        if sample.protective_stop:
            raise DeviceFault("move refused: protective stop", device=DEVICE)
        if sample.robot_mode != MODE_RUNNING:
            raise DeviceFault(f"move refused: robot mode is {sample.mode_name}", device=DEVICE)
        if self.options.check_remote_each_move and session.dashboard().remote_control() is False:
            raise DeviceFault("robot is not in remote control", device=DEVICE)
        if not sample.program_running:
            raise DeviceFault("move refused: the RTDE control script is not running (stopped by the watchdog, the pendant "
                              "or a fault); recover() restarts it", device=DEVICE)
        return sample


def _fmt(p: Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:.4f}" for v in p) + "]"
