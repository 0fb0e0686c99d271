"""Driver URLs and the one registry that turns them into devices.

A device is named in the config by a URL-like string (``fake://``, ``ur-rtde://10.0.0.2``,
``modbus-tcp://10.0.0.5:502?unit=1``, ``serial:///dev/ttyUSB0?baud=57600``, ...). The scheme picks
the driver class, imported only when chosen, so an SDK that is not installed is reported by name
when its driver is configured and never breaks start-up otherwise.

The real drivers are the table below. Anything else (the simulated devices, whose ``fake://``
entries are in this project's pyproject.toml, or a site's own driver) plugs in through the
``cellctl.drivers`` entry-point group, one entry per kind and scheme, named ``KIND.SCHEME``::

    [project.entry-points."cellctl.drivers"]
    "robot.acme" = "acme_cell.robot:AcmeRobot"

as python-can finds its interfaces: the runtime never names a plug-in, by import or by string.

A driver class takes ``(url: DriverURL, options: Options | None, ctx: DriverContext)``. Its
``Options`` (a pydantic model, or None for none) is everything it is told: the user's
``[driver.<kind>]`` table, plus the cell-wide settings the model lists in ``CELL_SETTINGS``
(option field -> dotted config key), which whoever composes the cell fills in
(``cellctl.runtime.config.driver_options``). The registry validates what it is given.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from types import ModuleType
from typing import Any
from urllib.parse import parse_qsl, unquote, urlsplit

import structlog
from pydantic import BaseModel, ValidationError

from cellctl.core.clock import REAL_CLOCK, Clock
from cellctl.core.errors import ConfigError, DeviceUnavailable

_log = structlog.get_logger(__name__)

DEVICE_KINDS: tuple[str, ...] = ("robot", "laser", "laser_source", "enclosure", "camera", "distance_sensors")

# the real drivers: kind -> scheme -> "module:Class"
DRIVERS: dict[str, dict[str, str]] = {
    "robot": {
        "ur-rtde": "drivers.ur:URRobot",
    },
    "laser": {
        "modbus-tcp": "drivers.modbus_scanhead:ModbusScanHead",
    },
    "laser_source": {
        "none": "drivers.null:NoLaserSource",
        "serial": "drivers.serial_laser:SerialLaserSource",
    },
    "enclosure": {
        "modbus-tcp": "drivers.modbus_enclosure:ModbusEnclosure",
    },
    "camera": {
        "realsense": "drivers.realsense:RealSenseCamera",
        "realsense+file": "drivers.realsense:RealSenseCamera",
        "capture": "drivers.capture_folder:CaptureFolderCamera",
    },
    "distance_sensors": {
        "none": "drivers.null:NoDistanceSensors",
        "modbus-tcp": "drivers.modbus_distance:ModbusDistanceSensors",  # an analog input module
        "rtde": "drivers.rtde_distance:RTDEDistanceSensors",  # the robot's analog inputs, over RTDE
    },
}

ENTRY_POINT_GROUP = "cellctl.drivers"

# import name -> what to install, for errors that tell a person what to do
SDK_PACKAGES: dict[str, str] = {
    "rtde_control": "ur-rtde",
    "rtde_receive": "ur-rtde",
    "rtde_io": "ur-rtde",
    "pyrealsense2": "pyrealsense2 (and Debian's libusb-1.0-0)",
    "pymodbus": "pymodbus",
    "serial": "pyserial",
    "segment_anything": "segment-anything (pip install 'cellctl[sam]')",
    "torch": "torch (pip install 'cellctl[sam]')",
}


@dataclass(frozen=True)
class DriverURL:
    raw: str
    scheme: str
    host: str
    port: int | None
    path: str
    query: Mapping[str, str]

    @property
    def target(self) -> str:
        """Host, or for file-like schemes the file or device path (``capture://dir`` -> ``dir``)."""
        return self.host + self.path if self.host else self.path

    def param(self, name: str, default: Any = None, cast: type = str) -> Any:
        if name not in self.query:
            return default
        try:
            return cast(self.query[name])
        except ValueError:
            raise ConfigError(f"{self.raw}: query parameter {name}={self.query[name]!r} is not a {cast.__name__}") from None


def parse_url(raw: str) -> DriverURL:
    parts = urlsplit(raw)
    if not parts.scheme:
        raise ConfigError(f"{raw!r}: a driver URL needs a scheme, e.g. 'fake://'")
    try:
        port = parts.port
    except ValueError:
        raise ConfigError(f"{raw!r}: the port is not a number between 0 and 65535") from None
    host = unquote(parts.hostname or "") if port is not None or "@" in parts.netloc else unquote(parts.netloc)
    return DriverURL(
        raw=raw,
        scheme=parts.scheme.lower(),
        host=host,
        port=port,
        path=unquote(parts.path),
        query=dict(parse_qsl(parts.query)),
    )


@dataclass(frozen=True)
class DriverContext:
    """What a driver may know of the cell beyond its URL and options: where relative paths
    start, the cell's clock, and state that the devices of one cell share (the simulated world
    of the fakes, under ``"sim_world"``)."""

    base_dir: Path = Path(".")
    clock: Clock = REAL_CLOCK
    shared: dict[str, Any] = field(default_factory=dict)

    def resolve(self, path: str) -> Path:
        p = Path(path).expanduser()
        return p if p.is_absolute() else (self.base_dir / p)


class OptionsError(ConfigError):
    """A driver's options do not validate. ``error`` is pydantic's first error, its location
    starting at ``("driver", kind)``, for the config side to word as it words its own."""

    def __init__(self, kind: str, error: Mapping[str, Any]):
        self.kind = kind
        self.error = dict(error)
        loc = ".".join(str(p) for p in self.error["loc"])
        super().__init__(f"{loc}: {self.error['msg']}")


def require(module: str) -> ModuleType:
    """Import an SDK for a driver that was chosen, or say what to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        package = SDK_PACKAGES.get(module.split(".")[0], module)
        raise DeviceUnavailable(f"driver needs the Python package {package}: {exc}") from None


@functools.cache
def plugin_drivers() -> dict[str, dict[str, str]]:
    """kind -> scheme -> "module:Class" from the ``cellctl.drivers`` entry points. A plug-in
    never replaces a real driver's scheme; a malformed entry is logged and skipped."""
    table: dict[str, dict[str, str]] = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        kind, _, scheme = ep.name.partition(".")
        if kind not in DEVICE_KINDS or not scheme:
            _log.warning("driver plugin skipped", entry_point=ep.name,
                         reason=f"name must be KIND.SCHEME, KIND one of {DEVICE_KINDS}")
            continue
        if scheme in DRIVERS.get(kind, {}):
            _log.warning("driver plugin skipped", entry_point=ep.name, reason="a real driver has that scheme")
            continue
        table.setdefault(kind, {})[scheme] = ep.value
    return table


def drivers_for(kind: str) -> dict[str, str]:
    """Every scheme known for ``kind``: the real drivers, then the plug-ins."""
    if kind not in DEVICE_KINDS:
        raise ConfigError(f"unknown device kind {kind!r}")
    return {**DRIVERS.get(kind, {}), **plugin_drivers().get(kind, {})}


def driver_class(kind: str, url: DriverURL) -> type:
    table = drivers_for(kind)
    target = table.get(url.scheme)
    if target is None:
        raise ConfigError(
            f"devices.{kind}: no {kind} driver for {url.scheme}:// (known: {', '.join(s + '://' for s in table)})"
        )
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        missing = (exc.name or "").split(".")[0]
        package = SDK_PACKAGES.get(missing, missing or str(exc))
        raise DeviceUnavailable(
            f"devices.{kind}: the {url.scheme}:// driver needs the Python package {package} ({exc})"
        ) from None
    return getattr(module, attr)


def cell_settings(cls: type) -> Mapping[str, str]:
    """Option field -> dotted key of the cell-wide setting it is filled from, for ``cls``'s Options."""
    model = getattr(cls, "Options", None)
    return getattr(model, "CELL_SETTINGS", {}) if model is not None else {}


def validate_options(kind: str, cls: type, options: Mapping[str, Any]) -> BaseModel | None:
    """``cls``'s Options from ``options``, or OptionsError naming the first bad key."""
    model = getattr(cls, "Options", None)
    if model is None:
        if options:
            raise ConfigError(f"driver.{kind}: the {cls.__name__} driver takes no options")
        return None
    try:
        return model.model_validate(dict(options))
    except ValidationError as exc:
        err = exc.errors()[0]
        raise OptionsError(kind, {**err, "loc": ("driver", kind, *err["loc"])}) from None


def open_device(kind: str, url: str, options: Mapping[str, Any], ctx: DriverContext) -> Any:
    """Construct (not connect) the ``kind`` device at ``url`` with ``options``."""
    parsed = parse_url(url)
    cls = driver_class(kind, parsed)
    return cls(parsed, validate_options(kind, cls, options), ctx)
