"""The errors cellctl reports: one hierarchy for every layer, each message naming what is wrong.

A person commissioning or running a cell reads these; the message says what to look at (a key, a
file, a tile, a device), and the class says what kind of thing went wrong.
"""

from __future__ import annotations


class CellError(Exception):
    """Anything cellctl reports to an operator: the message names what is wrong."""


class ConfigError(CellError):
    """A config file or override that does not validate."""


class DeviceError(CellError):
    """A device did not do what was asked. ``device`` names which one (robot, laser, ...)."""

    def __init__(self, message: str, *, device: str = ""):
        super().__init__(f"{device}: {message}" if device else message)
        self.device = device


class DeviceUnavailable(DeviceError):
    """No link to the device: cannot connect, the link dropped, or its SDK is not installed."""


class DeviceTimeout(DeviceError):
    """The device did not answer within its deadline."""


class DeviceFault(DeviceError):
    """The device answered and reports a fault (laser fault bit, protective stop, ...)."""


class ProtocolError(DeviceError):
    """The device answered something the driver did not expect; the message quotes it."""


class RecipeMismatch(DeviceFault):
    """A device reported back a laser parameter other than the one written: it must not arm.
    ``field`` names the recipe field, ``written`` and ``read_back`` its two values (SI units)."""

    def __init__(self, message: str, *, device: str = "", recipe: str = "", field: str = "",
                 written: float | None = None, read_back: float | None = None):
        super().__init__(message, device=device)
        self.recipe = recipe
        self.field = field
        self.written = written
        self.read_back = read_back


class Unreachable(CellError):
    """A pose the robot cannot or must not reach."""


class CaptureError(CellError):
    """A capture that cannot be used: missing or corrupt file, no valid depth where needed."""


class PlanError(CellError):
    """No acceptable plan: surface fit over tolerance, nothing plannable, ..."""


class CommandRefused(CellError):
    """An operator command that is not allowed now; the message says why in words, ``code`` (a
    :class:`cellctl.core.vocab.Refusal`) says it to a client that must act on it."""

    def __init__(self, message: str, code: str = "state"):
        super().__init__(message)
        self.code = code
