"""Composing a simulated cell from a config, for tests, benchmarks and the protocol cells: the
simulated world, the driver context that hands it to the fakes, and devices opened as the
supervisor opens them (``cellctl.runtime.config.driver_options`` into ``drivers.registry.open_device``)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from cellctl.runtime.config import driver_options, options_for
from drivers import registry
from drivers.registry import DriverContext, open_device
from fakes.world import SimWorld

if TYPE_CHECKING:
    from cellctl.runtime.config import CellConfig


def sim_context(config: "CellConfig", base_dir: Path | str = ".", world: SimWorld | None = None) -> DriverContext:
    """A driver context whose shared state holds ``world`` (default: one built from ``[sim]``)."""
    world = world or SimWorld.build(config.sim)
    return DriverContext(Path(base_dir), world.clock, {"sim_world": world})


def open_configured(kind: str, config: "CellConfig", ctx: DriverContext | None = None, url: str | None = None) -> Any:
    """The ``kind`` device the config names (or at ``url``), with its options, constructed not connected."""
    ctx = ctx or sim_context(config)
    return open_device(kind, url or getattr(config.devices, kind), driver_options(config)[kind], ctx)


def open_fake(kind: str, config: "CellConfig", ctx: DriverContext | None = None) -> Any:
    """The ``kind`` fake in ``config``'s cell whatever driver the config names for it (the tools
    that record sessions on the simulated cell): the cell-wide settings come from the config, the
    ``[driver.<kind>]`` table only where the config's device is ``fake://`` too."""
    cls = registry.driver_class(kind, registry.parse_url("fake://"))
    table = config.driver.get(kind, {}) if str(getattr(config.devices, kind)).startswith("fake://") else {}
    return open_device(kind, "fake://", options_for(config, kind, cls, table), ctx or sim_context(config))
