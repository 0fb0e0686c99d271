"""The cell's devices, opened from the config's driver URLs with their options through the registry."""

from __future__ import annotations

from collections.abc import Callable

import structlog

from cellctl.runtime.config import CellConfig, driver_options
from drivers.registry import DriverContext, open_device

_log = structlog.get_logger(__name__)

DEVICE_KINDS = ("enclosure", "laser_source", "laser", "robot", "camera", "distance_sensors")


class Devices:
    """The cell's devices (``distance_sensors`` is none:// where the cell has none)."""

    def __init__(self, config: CellConfig, ctx: DriverContext):
        self.ctx = ctx
        options = driver_options(config)
        for kind in DEVICE_KINDS:
            setattr(self, kind, open_device(kind, getattr(config.devices, kind), options[kind], ctx))
        self.connected = False

    def connect(self) -> None:
        done = []
        try:
            for kind in DEVICE_KINDS:
                getattr(self, kind).connect()
                done.append(kind)
        except BaseException:
            for kind in reversed(done):
                quiet(getattr(self, kind).close)
            raise
        self.connected = True

    def close(self) -> None:
        for kind in reversed(DEVICE_KINDS):
            quiet(getattr(self, kind).close)
        self.connected = False


def quiet(fn: Callable, *args) -> Exception | None:
    """Call ``fn``; log and return what it raised. Safety actions must all be tried, whatever one
    of them raises."""
    try:
        fn(*args)
        return None
    except Exception as exc:
        _log.warning("safety action failed", action=getattr(fn, "__qualname__", str(fn)), error=str(exc))
        return exc
