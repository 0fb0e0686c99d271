"""An emulated Universal Robots e-Series controller that the real ur-rtde client talks to: RTDE,
the dashboard server, the script ports, and the register handshake of ur-rtde's control script.
See docs/ur-emulator.md for what is read from ur-rtde / UR documentation and what is assumed."""

from fakes.ur_controller.app import main, settings_from_config
from fakes.ur_controller.emulator import URControllerEmulator
from fakes.ur_controller.model import Settings

__all__ = ["URControllerEmulator", "Settings", "main", "settings_from_config"]
