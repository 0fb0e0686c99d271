"""The emulated controller's safety system: injected faults as the controller experiences them,
protective and emergency stops, remote control, and the safety status bits it reports.
"""

from __future__ import annotations

from dataclasses import dataclass

from structlog import get_logger

from fakes.ur_controller.codes import (
    BACKDRIVE,
    BIT_ESTOP,
    BIT_NORMAL,
    BIT_PROTECTIVE,
    BIT_REDUCED,
    BIT_STOPPED_DUE_TO_SAFETY,
    BIT_SYSTEM_ESTOP,
    IDLE,
    PLAYING,
    POWER_OFF,
    POWER_ON,
    RUNNING,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE_STOP,
    SAFETY_REDUCED,
    SAFETY_SYSTEM_EMERGENCY_STOP,
)

log = get_logger(__name__)


@dataclass
class FaultState:
    start: float  # real monotonic instant (shared by every process on the machine)
    end: float | None
    serial: int  # tells a fault injected again from the one already handled


class SafetySystem:
    """The controller's safety part (a mixin of ``Controller``: it shares the controller's state,
    ``safety_mode``, ``estop``, ``protective_since``, ``faults``, ``motion``)."""

    # --- faults -----------------------------------------------------------------------------------
    def set_fault(self, kind: str, start: float, end: float | None) -> None:
        self._fault_serial += 1
        self.faults[kind] = FaultState(start, end, self._fault_serial)

    def clear_faults(self, kind: str | None = None) -> None:
        if kind is None:
            self.faults.clear()
        else:
            self.faults.pop(kind, None)

    def fault_active(self, kind: str, now: float | None = None) -> FaultState | None:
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
            log.info("emulator estop released")

    @property
    def remote(self) -> bool:
        """Remote control, as the pendant's mode switch sets it (here: unless not_remote is active)."""
        return self.fault_active("not_remote") is None

    # --- safety events ------------------------------------------------------------------------
    def protective_stop(self, reason: str) -> None:
        if self.estop:
            return
        log.info("emulator protective stop", reason=reason)
        self.safety_mode = SAFETY_PROTECTIVE_STOP
        self.protective_since = self.clock()
        self._halt(self.settings.safety_deceleration)
        self.stop_program(f"protective stop ({reason})")

    def emergency_stop(self) -> None:
        log.info("emulator emergency stop")
        self.estop = True
        self.safety_mode = SAFETY_SYSTEM_EMERGENCY_STOP
        self.protective_since = None
        self._halt(self.settings.safety_deceleration)
        self.stop_program("emergency stop")
        self.robot_mode = POWER_OFF  # assumption: arm power is removed, as after a category 1 stop

    def _halt(self, decel: float) -> None:
        if self.motion is not None and not self.motion.done:
            self.motion.request_stop(decel)

    # --- status -----------------------------------------------------------------------------------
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
