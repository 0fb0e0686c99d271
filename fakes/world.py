"""The simulated cell the fakes share: one clock with a time scale, the scene, fault routing.

Fakes model behaviour lazily from the clock (a move's pose is computed when it is read, a tile's
raster completes when its time has passed), so they need no threads and leave none behind.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from drivers.base import CellError

if TYPE_CHECKING:
    from cellctl.config import SimSection
    from drivers.registry import DriverContext
    from fakes.scenes import Scene


class SimClock:
    """Simulated seconds on top of time.monotonic(); ``scale`` real seconds per simulated one."""

    def __init__(self, scale: float = 1.0):
        self.scale = scale

    def now(self) -> float:
        return time.monotonic()

    def real(self, sim_seconds: float) -> float:
        return sim_seconds * self.scale

    def elapsed(self, since: float) -> float:
        """Simulated seconds since the real instant ``since``."""
        dt = time.monotonic() - since
        if self.scale <= 0:
            return float("inf") if dt >= 0 else 0.0
        return dt / self.scale

    def sleep(self, sim_seconds: float) -> None:
        if self.scale > 0 and sim_seconds > 0:
            time.sleep(sim_seconds * self.scale)


@dataclass
class _Fault:
    start: float  # real monotonic instant it becomes active
    end: float | None


class Faults:
    """The injected faults of one fake: ``inject(kind, at=sim_s, duration=sim_s)``."""

    def __init__(self, clock: SimClock, device: str, known: tuple[str, ...]):
        self.clock = clock
        self.device = device
        self.known = known
        self._faults: dict[str, _Fault] = {}
        self._lock = threading.Lock()

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        if kind not in self.known:
            raise CellError(f"fake {self.device}: unknown fault {kind!r}; known: {', '.join(self.known)}")
        start = self.clock.now() + self.clock.real(max(at, 0.0))
        end = None if duration is None else start + self.clock.real(duration)
        with self._lock:
            self._faults[kind] = _Fault(start, end)

    def clear(self, kind: str | None = None) -> None:
        with self._lock:
            if kind is None:
                self._faults.clear()
            else:
                self._faults.pop(kind, None)

    def since(self, kind: str) -> float | None:
        """Real instant the fault became active, or None while it is not active."""
        with self._lock:
            f = self._faults.get(kind)
        if f is None:
            return None
        now = self.clock.now()
        if now < f.start or (f.end is not None and now >= f.end):
            return None
        return f.start

    def active(self, kind: str) -> bool:
        return self.since(kind) is not None

    def any_active(self) -> list[str]:
        return [k for k in list(self._faults) if self.active(k)]


class FaultTarget(Protocol):
    faults: Faults

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None: ...


@dataclass
class SimWorld:
    clock: SimClock
    sim: "SimSection"
    devices: dict[str, Any] = field(default_factory=dict)
    _scene: "Scene | None" = None

    @classmethod
    def of(cls, ctx: "DriverContext") -> "SimWorld":
        """The world shared by every fake opened with this context (one per cell)."""
        world = ctx.shared.get("sim_world")
        if world is None:
            world = cls(clock=SimClock(ctx.config.sim.time_scale), sim=ctx.config.sim)
            ctx.shared["sim_world"] = world
        return world

    @property
    def scene(self) -> "Scene":
        if self._scene is None:
            from fakes.scenes import make_scene

            self._scene = make_scene(self.sim.scene)
        return self._scene

    def register(self, kind: str, device: Any) -> None:
        self.devices[kind] = device

    def laser_enable(self) -> bool:
        """What the hardwired chain grants the laser: the enclosure fake decides, if there is one."""
        enclosure = self.devices.get("enclosure")
        return True if enclosure is None else bool(enclosure.laser_enable())

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> str:
        """Route a fault by kind to the fake that owns it; returns which device took it."""
        for name, device in self.devices.items():
            faults = getattr(device, "faults", None)
            if faults is not None and kind in faults.known:
                device.inject(kind, at=at, duration=duration)
                return name
        raise CellError(f"no simulated device takes fault {kind!r}")

    def clear(self) -> None:
        for device in self.devices.values():
            faults = getattr(device, "faults", None)
            if faults is not None:
                faults.clear()
