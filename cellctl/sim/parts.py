"""What a simulated cell adds around the runtime: the world its fakes share, that world's clock
(the cell's processes at ``sim.time_scale``), and the protocol simulators the config lists.

The runtime never knows it runs on fakes: it is handed these parts as it would be handed a real
cell's (real devices, the real clock, nothing to start), by whoever composes the cell. Simulators
start before the drivers open, each where it is free (the UR emulator on a loopback address of its
own, fakes/placement.py), so several simulated cells and test runs share one machine; the config
the runtime then gets names the device URLs that reach them.
"""

from __future__ import annotations

from typing import Any

import structlog

from cellctl.runtime.config import LoadedConfig

_log = structlog.get_logger(__name__)


def is_simulated(loaded: LoadedConfig) -> bool:
    """Whether any device is simulated: only then does ``sim.time_scale`` apply."""
    c = loaded.config
    return bool(c.sim.servers) or any(str(url).startswith("fake://") for url in c.devices.model_dump().values())


def with_device_urls(loaded: LoadedConfig, urls: dict[str, str]) -> LoadedConfig:
    """``loaded`` with some ``devices`` URLs replaced (same schemes: the driver options stay valid)."""
    if not urls:
        return loaded
    config = loaded.config
    devices = config.devices.model_copy(update=urls)
    raw = {**loaded.raw, "devices": {**loaded.raw.get("devices", {}), **urls}}
    return LoadedConfig(config.model_copy(update={"devices": devices}), loaded.path, raw)


class SimulatedParts:
    def __init__(self, loaded: LoadedConfig):
        from fakes.world import SimWorld

        self.loaded = loaded
        self.world = SimWorld.build(loaded.config.sim)
        self.shared: dict[str, Any] = {"sim_world": self.world}  # DriverContext.shared: the fakes find the world there
        self.clock = self.world.clock
        self.servers: list[Any] = []

    def start(self, loaded: LoadedConfig) -> LoadedConfig:
        """Start the protocol simulators ``sim.servers`` lists, before the drivers open; returns the
        config with the device URLs that reach them."""
        if not loaded.config.sim.servers:
            return loaded
        from fakes.servers import device_urls, start_servers, stop_servers

        self.servers = start_servers(loaded.config, self.world, place=True)
        try:
            urls = device_urls(self.servers)
            _log.info("simulators listening", **urls)
            self.loaded = with_device_urls(loaded, urls)
            return self.loaded
        except BaseException:
            stop_servers(self.servers)
            self.servers = []
            raise

    def stop(self) -> None:
        if self.servers:
            from fakes.servers import stop_servers

            stop_servers(self.servers)
            self.servers = []


def parts_for(loaded: LoadedConfig) -> SimulatedParts | None:
    """The simulated parts a config needs, or None for a real cell."""
    return SimulatedParts(loaded) if is_simulated(loaded) else None
