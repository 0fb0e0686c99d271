"""The simulated cell the fakes share: one clock with a time scale, the scene, fault routing.

Fakes model behaviour lazily from the clock (a move's pose is computed when it is read, a tile's
raster completes when its time has passed), so they need no threads and leave none behind.

Whoever composes a simulated cell builds its world (``SimWorld.build``) and hands it to the fakes
in ``DriverContext.shared["sim_world"]``; a fake opened without one builds it from the
``world`` settings of its own options (filled from the config's ``[sim]`` section) on first use,
and every later fake of the cell shares it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

from pydantic import BaseModel, ConfigDict, Field

from cellctl.core.errors import CellError
from cellctl.runtime.config import SimCoatingSection, SimTruthSection

if TYPE_CHECKING:
    from drivers.registry import DriverContext
    from fakes.scenes import Scene


class WorldSettings(BaseModel):
    """What the simulated world is made of: the fields of the config's ``[sim]`` section that the
    fakes use, ``truth`` included (what is physically so where it differs from the nominal config:
    the camera and laser errors, the board, the marks, the distance sensors' noise, a bumped part)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    time_scale: float = Field(1.0, ge=0)  # real seconds per simulated second; 0 = no waiting at all
    scene: str = "bent_coupon"
    depth_noise: float = Field(0.0005, ge=0)  # metres, standard deviation
    seed: int = 0
    truth: SimTruthSection = SimTruthSection()
    coating: SimCoatingSection = SimCoatingSection()  # how the paint varies on scenes that carry a stack


class FakeOptions(BaseModel):
    """Options every fake takes: the world it lives in, from the config's ``[sim]``."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    CELL_SETTINGS: ClassVar[Mapping[str, str]] = {"world": "sim"}
    world: WorldSettings = WorldSettings()


class SimClock:
    """Simulated seconds on top of time.monotonic(); ``scale`` real seconds per simulated one.
    A ``cellctl.core.clock.Clock``: ``now()`` is real monotonic seconds, ``real(s)`` is s * scale."""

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

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> float:
        """Schedule ``kind`` ``at`` simulated seconds from now; returns the real instant it starts."""
        if kind not in self.known:
            raise CellError(f"fake {self.device}: unknown fault {kind!r}; known: {', '.join(self.known)}")
        start = self.clock.now() + self.clock.real(max(at, 0.0))
        end = None if duration is None else start + self.clock.real(duration)
        with self._lock:
            self._faults[kind] = _Fault(start, end)
        return start

    def window(self, kind: str) -> tuple[float, float | None] | None:
        """(start, end) real instants of the fault last injected of this kind (end None: until cleared)."""
        with self._lock:
            f = self._faults.get(kind)
        return None if f is None else (f.start, f.end)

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


_COATING_LOCK = threading.Lock()


@dataclass
class SimWorld:
    clock: SimClock
    sim: WorldSettings = WorldSettings()
    devices: dict[str, Any] = field(default_factory=dict)
    _scene: "Scene | None" = None
    # ground truth for tests and fault runs: called with each Shot as the beam comes on, on the
    # thread that called fire(); an observer's exception is kept here, never raised into the caller
    emission_observers: list[Callable[[Any], None]] = field(default_factory=list)
    observer_errors: list[str] = field(default_factory=list)
    # what changes the part's true pose after the scan (fakes/fixture.py: a bumped or re-clamped part);
    # each takes the scene and returns it as it is now
    scene_hooks: list[Callable[["Scene"], "Scene"]] = field(default_factory=list)
    _coating: Any = None

    @classmethod
    def build(cls, sim: Any = None, clock: SimClock | None = None) -> "SimWorld":
        """A world from ``sim`` (WorldSettings, a mapping, or anything with its attributes, such as
        the config's ``[sim]`` section), on ``clock`` or a SimClock at its time scale."""
        settings = _settings(sim)
        return cls(clock=clock or SimClock(settings.time_scale), sim=settings)

    @classmethod
    def of(cls, ctx: "DriverContext", sim: Any = None) -> "SimWorld":
        """The world shared by every fake opened with this context (one per cell): the composer's,
        or one built from ``sim`` on the context's clock if that is a SimClock."""
        world = ctx.shared.get("sim_world")
        if world is None:
            clock = ctx.clock if isinstance(ctx.clock, SimClock) else None
            world = cls.build(sim, clock)
            ctx.shared["sim_world"] = world
        return world

    @property
    def scene(self) -> "Scene":
        if self._scene is None:
            from fakes.scenes import make_scene

            self._scene = make_scene(self.sim.scene)
        scene = self._scene
        for hook in list(self.scene_hooks):
            scene = hook(scene)
        return scene

    @property
    def coating(self) -> Any:
        """The paint left on the part (fakes.coating.CoatingState), for scenes that carry a stack."""
        with _COATING_LOCK:
            if self._coating is None and self.scene.coating is not None:
                from fakes.coating import CoatingState, Variation

                self._coating = CoatingState(self.scene, self.scene.coating, Variation.from_config(self.sim))
        return self._coating

    def register(self, kind: str, device: Any) -> None:
        self.devices[kind] = device

    def laser_enable(self) -> bool:
        """What the hardwired chain grants the laser: the enclosure fake decides, if there is one."""
        enclosure = self.devices.get("enclosure")
        return True if enclosure is None else bool(enclosure.laser_enable())

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> str:
        """Route a fault by kind to the fake that owns it; returns which device took it."""
        name, device = self.owner(kind)
        device.inject(kind, at=at, duration=duration)
        return name

    def owner(self, kind: str) -> tuple[str, Any]:
        """(name, device) of the fake that owns fault ``kind``."""
        for name, device in self.devices.items():
            faults = getattr(device, "faults", None)
            if faults is not None and kind in faults.known:
                return name, device
        raise CellError(f"no simulated device takes fault {kind!r}")

    def truth(self) -> dict[str, Any]:
        """What is physically so right now, bypassing every link: for checkers, never for cellctl."""
        out: dict[str, Any] = {"t": self.clock.now()}
        enclosure, robot = self.devices.get("enclosure"), self.devices.get("robot")
        if enclosure is not None:
            out.update(inputs=enclosure.inputs(), laser_enable=bool(enclosure.laser_enable()),
                       permit=bool(enclosure.permit), door_lock_requested=bool(enclosure.door_lock_requested),
                       inputs_bad_since=enclosure.inputs_bad_since())
        if robot is not None:
            pose, moving = robot.truth()
            out.update(pose=pose, robot_moving=moving)
        return out

    def notify_emission(self, shot: Any) -> None:
        for observer in list(self.emission_observers):
            try:
                observer(shot)
            except Exception as exc:  # a checker's bug must not look like a laser fault to cellctl
                self.observer_errors.append(f"{type(exc).__name__}: {exc}")

    def clear(self) -> None:
        for device in self.devices.values():
            faults = getattr(device, "faults", None)
            if faults is not None:
                faults.clear()


def _settings(sim: Any) -> WorldSettings:
    if sim is None:
        return WorldSettings()
    if isinstance(sim, WorldSettings):
        return sim
    if isinstance(sim, Mapping):
        return WorldSettings.model_validate({k: v for k, v in sim.items() if k in WorldSettings.model_fields})
    return WorldSettings.model_validate({k: getattr(sim, k) for k in WorldSettings.model_fields if hasattr(sim, k)})
