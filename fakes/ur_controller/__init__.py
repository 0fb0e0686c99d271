"""An emulated Universal Robots e-Series controller that the real ur-rtde client talks to: RTDE,
the dashboard server, the script ports, and the register handshake of ur-rtde's control script.
See docs/ur-emulator.md for what is read from ur-rtde / UR documentation and what is assumed.

The names below load lazily so the emulator's child process (``python -m fakes.ur_controller``)
imports only the model and the servers, not the parent-side handle and its dependencies.
"""

from __future__ import annotations

from typing import Any

__all__ = ["URControllerEmulator", "Settings", "main", "settings_from_config"]

_WHERE = {
    "URControllerEmulator": "fakes.ur_controller.emulator",
    "Settings": "fakes.ur_controller.model",
    "main": "fakes.ur_controller.app",
    "settings_from_config": "fakes.ur_controller.app",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(name)
