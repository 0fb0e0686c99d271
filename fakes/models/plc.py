"""The enclosure PLC program: the interlock inputs, the outputs cellctl writes, cellctl's heartbeat
watchdog and the laser enable it grants.

Like a real PLC it grants laser enable only while every input is OK, cellctl asks for it (the
laser permit output), and cellctl's heartbeat keeps arriving, so a hung cellctl leaves the laser
disabled. The heartbeat watchdog runs in real seconds: it watches cellctl's software, which runs
in real time whatever the simulated time scale.
"""

from __future__ import annotations

import threading
import time

from cellctl.core.types import INTERLOCK_INPUTS
from fakes.world import Faults

# fault kind -> the interlock inputs it breaks; () = a transport fault (the link to the PLC is cut)
PLC_FAULTS: dict[str, tuple[str, ...]] = {
    "door_open": ("door_closed", "door_locked"),
    "estop": ("estop_ok",),
    "fume_fail": ("fume_extraction_ok",),
    "air_low": ("air_pressure_ok",),
    "light_curtain": ("light_curtain_ok",),
    "key_off": ("laser_key_on",),
    "plc_link_down": (),
}
OUTPUTS: tuple[str, ...] = ("stack_red", "stack_amber", "stack_green", "door_lock", "laser_permit")


class EnclosurePLC:
    """``watchdog_timeout``: real seconds a heartbeat stays fresh. ``bypass_chain`` (tests only):
    grant laser enable on cellctl's permit and heartbeat alone, ignoring the inputs, so a test sees
    what cellctl's own layer does without the hardwired chain."""

    def __init__(self, faults: Faults, watchdog_timeout: float = 0.5, bypass_chain: bool = False,
                 lock: threading.RLock | None = None) -> None:
        self.faults = faults
        self.watchdog_timeout = watchdog_timeout
        self.bypass_chain = bypass_chain
        self._lock = lock or threading.RLock()
        self.outputs: dict[str, bool] = {name: False for name in OUTPUTS}
        self.forced: dict[str, bool] = {}  # inputs a test or an operator forced, name -> OK
        self._heartbeat: object = None
        self._heartbeat_at: float | None = None
        self.heartbeats = 0

    def inputs(self) -> dict[str, bool]:
        """Each interlock input, True = OK. The door reads locked only while cellctl asks for the
        lock and the door is closed: a lock bolt cannot engage an open door."""
        with self._lock:
            values = {name: True for name in INTERLOCK_INPUTS}
            for kind, broken in PLC_FAULTS.items():
                if broken and self.faults.active(kind):
                    for name in broken:
                        values[name] = False
            values.update(self.forced)
            if not (self.outputs["door_lock"] and values["door_closed"]):
                values["door_locked"] = False
            return values

    def set_output(self, name: str, on: bool) -> None:
        with self._lock:
            self.outputs[name] = bool(on)

    def heartbeat(self, value: object = None) -> None:
        """cellctl's heartbeat arrived; a counter ``value`` counts only when it changed (None: always)."""
        with self._lock:
            if value is None or value != self._heartbeat:
                self._heartbeat, self._heartbeat_at = value, time.monotonic()
                self.heartbeats += 1

    def heartbeat_ok(self) -> bool:
        with self._lock:
            at = self._heartbeat_at
            return at is not None and time.monotonic() - at <= self.watchdog_timeout

    def laser_enable(self) -> bool:
        """The hardwired chain as the PLC evaluates it; a cut link does not change the PLC's mind."""
        with self._lock:
            return self.outputs["laser_permit"] and self.heartbeat_ok() and (self.bypass_chain or all(self.inputs().values()))

    def inputs_bad_since(self) -> float | None:
        """Ground truth: real instant since which some interlock input has been broken by a fault
        (the door lock cellctl has not asked for does not count), or None while all are OK."""
        starts = [self.faults.since(kind) for kind, broken in PLC_FAULTS.items() if broken]
        starts = [t for t in starts if t is not None]
        return min(starts) if starts else None
