"""The scan head / laser controller: takes one tile pattern at a time, arms, rasters it, stops.

A fired tile takes ``passes * area / raster_rate`` simulated seconds, as a galvo head rastering at a
fixed rate does (``raster_rate`` in m^2/s; unset: ``tile_size**2 / tile_time``); the beam needs
the hardwired laser enable (``enabled()``, what the simulated enclosure grants), so a door opened
mid-tile interrupts the tile even if the software did nothing. Nothing runs in a thread: the
state is brought up to date from the clock whenever it is looked at.

Commands answer with a result name (``RESULTS``); a transport words it its own way (a result code
in a Modbus register, a DeviceFault in process). The commands are a table (``COMMANDS``) of
command name -> handler.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from cellctl.core.types import TilePattern
from drivers.modbus_scanhead import RESULT_TEXT
from fakes.world import Faults, SimClock

# result name -> what it means, as an operator reads it: the scan head's one vocabulary of results,
# which the Modbus driver words for its result codes too
RESULTS: dict[str, str] = RESULT_TEXT

# fault kind -> the fault code it latches (with its text); None = a transport fault (no reply)
SCANHEAD_FAULTS: dict[str, tuple[int, str] | None] = {
    "laser_fault": (42, "galvo servo error"),
    "laser_no_reply": None,
    "head_recipe_mismatch": None,  # the controller clamps the scan speed 10 % low, and says so
}

# the raster parameters it holds before any recipe is written, SI units
HEAD_DEFAULTS: dict[str, float] = {"scan_speed": 2.0, "line_pitch": 60e-6, "hatch_angle": 0.0, "passes": 1.0}
MISMATCH_FACTOR = 0.9


class ScanHead:
    """``on_fire(pattern, t0)`` and ``on_end(t, completed)`` tell an adapter when the beam comes
    on and goes off (real monotonic instants), for its ground-truth records."""

    COMMANDS: tuple[str, ...] = ("load", "arm", "fire", "stop", "reset_fault", "set_recipe")

    def __init__(self, faults: Faults, clock: SimClock, enabled: Callable[[], bool], tile_time: float, tile_size: float,
                 lock: threading.RLock | None = None, on_fire: Callable[[TilePattern, float], None] | None = None,
                 on_end: Callable[[float, bool], None] | None = None, raster_rate: float | None = None) -> None:
        self.faults = faults
        self.clock = clock
        self.enabled = enabled
        self.tile_time = tile_time
        self.tile_size = tile_size
        self.raster_rate = raster_rate or tile_size**2 / tile_time  # m^2 per second per pass
        self._lock = lock or threading.RLock()
        self._on_fire = on_fire
        self._on_end = on_end
        self.pattern: TilePattern | None = None
        self.armed = False
        self._fire_t0: float | None = None
        self._fire_duration = 0.0
        self.tile_done = False
        self.fault_code = 0
        self.fired: list[TilePattern] = []
        self.emission_log: list[tuple[float, float | None]] = []  # (start, end) real instants
        self.commands: deque[tuple[float, str]] = deque(maxlen=1000)  # (real instant, command name) executed
        self.command_latency = 0.0  # real seconds a command waits for the controller's next cycle
        self.recipe: dict[str, float] = dict(HEAD_DEFAULTS)  # what it rasters with
        self._pending: tuple[float, str, Any, Callable[[str], None] | None] | None = None
        self._handlers: dict[str, Callable[[Any], str]] = {
            "load": self._load, "arm": self._arm, "fire": self._fire, "stop": self._stop, "reset_fault": self._reset_fault,
            "set_recipe": self._set_recipe,
        }

    # --- commands ------------------------------------------------------------------------------
    def execute(self, name: str, pattern: Any = None) -> str:
        """Carry out ``name`` now (its argument: a TilePattern to load, a dict of recipe values to
        set); its result name."""
        with self._lock:
            self.update()
            handler = self._handlers.get(name)
            result = handler(pattern) if handler is not None else "unknown_command"
            self.commands.append((time.monotonic(), name if handler is not None else "unknown"))
            return result

    def request(self, name: str, pattern: Any, done: Callable[[str], None]) -> None:
        """Carry out ``name`` after ``command_latency`` (a controller acting in its next cycle),
        then call ``done(result)``."""
        with self._lock:
            if self.command_latency > 0:
                self._pending = (time.monotonic() + self.command_latency, name, pattern, done)
            else:
                done(self.execute(name, pattern))

    def _load(self, pattern: TilePattern | None) -> str:
        if self._fire_t0 is not None:
            return "busy"
        if pattern is None or not valid_pattern(pattern):
            return "bad_pattern"
        self.pattern = pattern
        self.tile_done = False
        return "ok"

    def _set_recipe(self, values: Any) -> str:
        if self._fire_t0 is not None:
            return "busy"
        try:
            v = {k: float(values[k]) for k in HEAD_DEFAULTS}
        except (KeyError, TypeError, ValueError):
            return "bad_recipe"
        if not (math.isfinite(v["scan_speed"]) and v["scan_speed"] > 0 and math.isfinite(v["line_pitch"])
                and v["line_pitch"] > 0 and math.isfinite(v["hatch_angle"]) and v["passes"] >= 1):
            return "bad_recipe"
        if self.faults.active("head_recipe_mismatch"):
            v["scan_speed"] *= MISMATCH_FACTOR
        self.recipe = v
        return "ok"

    @property
    def fire_duration(self) -> float:
        """Simulated seconds the tile being (or last) fired takes in full."""
        return self._fire_duration

    def _arm(self, _: TilePattern | None) -> str:
        if self.fault_code:
            return "fault"
        if not self.enabled():
            return "not_enabled"
        self.armed = True
        return "ok"

    def _fire(self, _: TilePattern | None) -> str:
        if self._fire_t0 is not None:
            return "busy"
        if not self.armed:
            return "not_armed"
        if self.pattern is None:
            return "no_pattern"
        if not self.enabled():  # the hardwired enable gates the beam itself, not only arming
            self.armed = False
            return "not_enabled"
        p = self.pattern
        self._fire_duration = p.passes * p.area() / self.raster_rate
        self._fire_t0 = self.clock.now()
        self.tile_done = False
        self.fired.append(p)
        self.emission_log.append((self._fire_t0, None))
        if self._on_fire is not None:
            self._on_fire(p, self._fire_t0)
        return "ok"

    def _stop(self, _: TilePattern | None) -> str:
        if self._fire_t0 is not None:
            self._end_fire(self.clock.now(), completed=False)
        self.armed = False
        return "ok"

    def _reset_fault(self, _: TilePattern | None) -> str:
        if self.faults.active("laser_fault"):
            return "fault"
        self.fault_code = 0
        return "ok"

    # --- state ---------------------------------------------------------------------------------
    @property
    def emitting_now(self) -> bool:
        """Whether the beam is on, as of the last update (call with the lock held after update())."""
        return self._fire_t0 is not None

    def emitting(self) -> bool:
        """Ground truth for tests: is the beam on right now (no fault can hide it)."""
        with self._lock:
            self.update()
            return self._fire_t0 is not None

    def fault_text(self) -> str | None:
        if not self.fault_code:
            return None
        text = next((t for code, t in (f for f in SCANHEAD_FAULTS.values() if f) if code == self.fault_code), "unknown fault")
        return f"E{self.fault_code} {text}"

    def update(self) -> None:
        """Bring the state up to the clock: a pending command, a latched fault, the enable, the raster."""
        with self._lock:
            pending = self._pending
            if pending is not None and time.monotonic() >= pending[0]:
                self._pending = None
                _, name, pattern, done = pending
                result = self.execute(name, pattern)
                if done is not None:
                    done(result)
            now = self.clock.now()
            since = self.faults.since("laser_fault")
            if since is not None and not self.fault_code:
                self.fault_code = SCANHEAD_FAULTS["laser_fault"][0]  # type: ignore[index]
                if self._fire_t0 is not None:
                    self._end_fire(min(since, now), completed=False)
                self.armed = False
            if self._fire_t0 is None:
                return
            if not self.enabled():
                self._end_fire(now, completed=False)
                self.armed = False
            elif self.clock.elapsed(self._fire_t0) >= self._fire_duration:
                self._end_fire(self._fire_t0 + self.clock.real(self._fire_duration), completed=True)

    def _end_fire(self, t: float, completed: bool) -> None:
        self._fire_t0 = None
        self.tile_done = completed
        if self.emission_log and self.emission_log[-1][1] is None:
            self.emission_log[-1] = (self.emission_log[-1][0], t)
        if self._on_end is not None:
            self._on_end(t, completed)


def valid_pattern(pattern: TilePattern) -> bool:
    """A pattern a scan head can raster: a positive size, at least one pass, a clip of 3+ corners."""
    return (math.isfinite(pattern.size) and pattern.size > 0 and pattern.passes >= 1
            and (pattern.clip is None or len(pattern.clip) >= 3))
