"""Driver URLs and the one registry that turns them into devices.

A device is named in the config by a URL-like string (``fake://``, ``ur-rtde://10.0.0.2``,
``modbus-tcp://10.0.0.5:502?unit=1``, ``serial:///dev/ttyUSB0?baud=57600``, ...). The scheme picks
the driver class from the table below, imported only when chosen, so an SDK that is not installed
is reported by name when its driver is configured and never breaks start-up otherwise. Fakes are
reached the same way, through ``fake://``; nothing in the runtime imports ``fakes`` directly.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qsl, unquote, urlsplit

from pydantic import BaseModel, ValidationError

from cellctl.core.errors import ConfigError, DeviceUnavailable

if TYPE_CHECKING:
    from cellctl.runtime.config import CellConfig

DRIVERS: dict[str, dict[str, str]] = {
    "robot": {
        "fake": "fakes.robot:FakeRobot",
        "ur-rtde": "drivers.ur_robot:URRobot",
    },
    "laser": {
        "fake": "fakes.laser:FakeLaser",
        "modbus-tcp": "drivers.modbus_scanhead:ModbusScanHead",
    },
    "laser_source": {
        "none": "drivers.null:NoLaserSource",
        "fake": "fakes.laser:FakeLaserSource",
        "serial": "drivers.serial_laser:SerialLaserSource",
    },
    "enclosure": {
        "fake": "fakes.enclosure:FakeEnclosure",
        "modbus-tcp": "drivers.modbus_enclosure:ModbusEnclosure",
    },
    "camera": {
        "fake": "fakes.camera:FakeCamera",
        "realsense": "drivers.realsense:RealSenseCamera",
        "realsense+file": "drivers.realsense:RealSenseCamera",
        "capture": "drivers.capture_folder:CaptureFolderCamera",
    },
    "distance_sensors": {
        "none": "drivers.null:NoDistanceSensors",
        "fake": "fakes.distance:FakeDistanceSensors",
        "modbus-tcp": "drivers.modbus_distance:ModbusDistanceSensors",  # an analog input module
        "rtde": "drivers.rtde_distance:RTDEDistanceSensors",  # the robot's analog inputs, over RTDE
    },
}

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
            raise ConfigError(f"{self.raw}: query parameter {name}={self.query[name]!r} is not a {cast.__name__}")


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


@dataclass
class DriverContext:
    """What a driver may know of the cell beyond its own URL and options."""

    config: "CellConfig"
    base_dir: Path = Path(".")
    shared: dict[str, Any] = field(default_factory=dict)  # fakes of one cell share a simulated world

    def resolve(self, path: str) -> Path:
        p = Path(path).expanduser()
        return p if p.is_absolute() else (self.base_dir / p)


def require(module: str) -> ModuleType:
    """Import an SDK for a driver that was chosen, or say what to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        package = SDK_PACKAGES.get(module.split(".")[0], module)
        raise DeviceUnavailable(f"driver needs the Python package {package}: {exc}") from None


def driver_class(kind: str, url: DriverURL) -> type:
    table = DRIVERS.get(kind)
    if table is None:
        raise ConfigError(f"unknown device kind {kind!r}")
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


def driver_options(kind: str, cls: type, config: "CellConfig", source: str = "config") -> BaseModel | None:
    model = getattr(cls, "Options", None)
    raw = config.driver.get(kind, {})
    if model is None:
        if raw:
            raise ConfigError(f"{source}: driver.{kind}: the {cls.__name__} driver takes no options")
        return None
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        from cellctl.runtime.config import format_error

        err = exc.errors()[0]
        err = {**err, "loc": ("driver", kind, *err["loc"])}
        raise ConfigError(f"{source}: {format_error(err)}") from None


def validate_driver_options(config: "CellConfig", source: str) -> None:
    """Check each chosen driver's own options table, so `config check` catches them too."""
    for kind in DRIVERS:
        url = parse_url(getattr(config.devices, kind))
        try:
            cls = driver_class(kind, url)
        except DeviceUnavailable:
            continue  # reported when the device is opened; the config itself may be fine
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
        driver_options(kind, cls, config, source)


def open_device(kind: str, ctx: DriverContext) -> Any:
    """Construct (not connect) the device of ``kind`` that the config names."""
    url = parse_url(getattr(ctx.config.devices, kind))
    cls = driver_class(kind, url)
    return cls(url, driver_options(kind, cls, ctx.config), ctx)
