"""The emulated dashboard server (port 29999): one reply line per command line, from a table of
command -> handler. Replies are UR's dashboard server documentation and the strings ur-rtde's
``dashboard_client.cpp`` compares against; where UR documents none, the reply is marked an assumption.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from structlog import get_logger

from fakes.ur_controller.codes import (
    IDLE,
    PLAYING,
    POWER_OFF,
    POWER_ON,
    REMOTE_REFUSED,
    ROBOT_MODE_NAMES,
    RUNNING,
    RUNTIME_NAMES,
    SAFETY_MODE_NAMES,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE_STOP,
)

if TYPE_CHECKING:
    from fakes.ur_controller.model import Controller

log = get_logger(__name__)

Reply = tuple[str, bool]  # the reply line, and whether to close the connection after it

# commands a controller in local control refuses (matched as the whole command or its start)
NEEDS_REMOTE = ("power on", "power off", "brake release", "unlock protective stop", "play", "stop",
                "pause", "load ", "restart safety", "close safety popup", "shutdown")


class Dashboard:
    def __init__(self, controller: "Controller"):
        self.ctl = controller
        # the whole command, lower case -> handler
        self.commands: dict[str, Callable[[], str | Reply]] = {
            "polyscopeversion": lambda: f"URSoftware {self.ctl.settings.polyscope_version} (Jan 01 2025)",
            "get serial number": lambda: self.ctl.settings.serial_number,
            "get robot model": self._robot_model,
            "is in remote control": lambda: "true" if self.ctl.remote else "false",
            "robotmode": lambda: f"Robotmode: {ROBOT_MODE_NAMES[self.ctl.robot_mode]}",
            "safetymode": lambda: f"Safetymode: {SAFETY_MODE_NAMES.get(self.ctl.safety_mode)}",
            "safetystatus": lambda: f"Safetystatus: {SAFETY_MODE_NAMES.get(self.ctl.safety_mode)}",
            "programstate": self._program_state,
            "running": lambda: f"Program running: {'true' if self.ctl.runtime == PLAYING else 'false'}",
            "stop": self._stop,
            "unlock protective stop": self._unlock_protective_stop,
            "close safety popup": lambda: "closing safety popup",
            "close popup": lambda: "closing popup",
            "power on": self._power_on,
            "brake release": self._brake_release,
            "power off": self._power_off,
            "quit": lambda: ("Disconnected", True),
        }
        # commands that carry an argument: their first word(s), lower case -> handler
        self.prefixed: dict[str, Callable[[], str | Reply]] = {
            "addtolog": lambda: "Added log message",
        }

    def reply(self, line: str) -> Reply:
        cmd = line.strip()
        low = cmd.lower()
        if not self.ctl.remote and any(low == n or low.startswith(n) for n in NEEDS_REMOTE):
            return REMOTE_REFUSED, False
        handler = self.commands.get(low) or next((h for p, h in self.prefixed.items() if low.startswith(p)), None)
        if handler is None:
            return f"could not understand: '{cmd}'", False
        out = handler()
        return out if isinstance(out, tuple) else (out, False)

    # --- handlers --------------------------------------------------------------------------------
    def _robot_model(self) -> str:
        arm = self.ctl.settings.arm
        return arm.rstrip("e").upper() if arm.endswith("e") else arm.upper()

    def _program_state(self) -> str:
        ctl = self.ctl
        name = f"{ctl.program_name}" if ctl.program is not None else "<unnamed>"
        return f"{RUNTIME_NAMES[ctl.runtime]} {name}"

    def _stop(self) -> str:
        # "Stopped" also when nothing runs: ur-rtde's (re)connect sends stopScript() and then
        # dashboard stop, and throws on any other reply (rtde_control_interface.cpp, reconnect)
        self.ctl.stop_program("dashboard stop")
        return "Stopped"

    def _unlock_protective_stop(self) -> str:
        ctl = self.ctl
        if ctl.safety_mode == SAFETY_PROTECTIVE_STOP:
            since = ctl.protective_since or 0.0
            if ctl.clock() - since < ctl.sim_to_real(ctl.settings.unlock_delay):
                return ("Cannot unlock protective stop until 5s after occurrence. "
                        "Always inspect cause of protective stop before unlocking")
            ctl.safety_mode = SAFETY_NORMAL
            ctl.protective_since = None
            ctl.clear_faults("robot_protective_stop")  # one-shot, like the in-memory fake
            log.info("emulator protective stop unlocked")
        return "Protective stop releasing"

    def _power_on(self) -> str:
        ctl = self.ctl
        if ctl.estop:
            return "Failed to execute: power on"  # assumption: refused while the e-stop is engaged
        if ctl.robot_mode in (POWER_OFF, POWER_ON):
            ctl.robot_mode = IDLE
        return "Powering on"

    def _brake_release(self) -> str:
        if self.ctl.robot_mode == IDLE:
            self.ctl.robot_mode = RUNNING
        return "Brake releasing"

    def _power_off(self) -> str:
        self.ctl.stop_program("power off")
        self.ctl.robot_mode = POWER_OFF
        return "Powering off"
