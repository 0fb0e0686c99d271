"""What a simulated cell adds around the runtime: the world its fakes share, that world's clock
(the cell's processes at ``sim.time_scale``), and the protocol simulators the config lists.

The runtime never knows it runs on fakes: it is handed these parts as it would be handed a real
cell's (real devices, the real clock, nothing to start), by whoever composes the cell.
"""

from __future__ import annotations

from typing import Any

from cellctl.runtime.config import LoadedConfig
from drivers.registry import DriverContext


def is_simulated(loaded: LoadedConfig) -> bool:
    """Whether any device is simulated: only then does ``sim.time_scale`` apply."""
    c = loaded.config
    return bool(c.sim.servers) or any(str(url).startswith("fake://") for url in c.devices.model_dump().values())


class SimulatedParts:
    def __init__(self, loaded: LoadedConfig):
        from fakes.world import SimWorld

        self.loaded = loaded
        self.shared: dict[str, Any] = {}
        self.world = SimWorld.of(DriverContext(loaded.config, loaded.base_dir, self.shared))
        self.clock = self.world.clock
        self.servers: list[Any] = []

    def start(self, supervisor) -> None:
        """The protocol simulators ``sim.servers`` lists, before the supervisor's drivers connect."""
        if self.loaded.config.sim.servers:
            from fakes.servers import start_servers

            self.servers = start_servers(self.loaded.config, self.world)

    def stop(self) -> None:
        if self.servers:
            from fakes.servers import stop_servers

            stop_servers(self.servers)
            self.servers = []


def parts_for(loaded: LoadedConfig) -> SimulatedParts | None:
    """The simulated parts a config needs, or None for a real cell."""
    return SimulatedParts(loaded) if is_simulated(loaded) else None
