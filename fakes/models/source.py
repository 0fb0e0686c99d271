"""The laser source behind the scan head: emission, power set-point, aiming beam, a fault latch.

Emission shows only while the hardwired laser enable of the simulated cell is on (``enabled()``).
A source fault sets its fault and latches emission off until emission is commanded on again
(and refuses that while it lasts), as fibre sources do after a back reflection.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from fakes.world import Faults

NOMINAL_POWER = 100.0  # watts at full set-point

# fault kind -> the fault the source reports; None = a fault it does not report (the line's, or a
# recipe it takes other than sent)
SOURCE_FAULTS: dict[str, str | None] = {
    "source_fault": "high back reflection",
    "source_no_reply": None,
    "source_garbled": None,
    "source_unplugged": None,
    "recipe_mismatch": None,  # the source takes power and repetition rate 10 % below what was sent
}

# the pulse settings it holds before any recipe is written (its power-on parameter set), SI units
SOURCE_DEFAULTS: dict[str, float] = {"power": 0.0, "prf": 100e3, "pulse_duration": 100e-9}
MISMATCH_FACTOR = 0.9  # what a recipe_mismatch fault makes the source take (and report) of a value


class LaserSourceModel:
    def __init__(self, faults: Faults, enabled: Callable[[], bool], nominal_power: float = NOMINAL_POWER,
                 lock: threading.RLock | None = None) -> None:
        self.faults = faults
        self.enabled = enabled
        self.nominal_power = nominal_power
        self._lock = lock or threading.RLock()
        self._emission = False  # commanded on, and not latched off since
        self.setpoint = 0.0  # fraction of nominal power
        self.aiming = False
        self.recipe: dict[str, float] = dict(SOURCE_DEFAULTS)  # the pulse settings it holds, SI units

    def fault(self) -> str | None:
        for kind, what in SOURCE_FAULTS.items():
            if what is not None and self.faults.active(kind):
                return what
        return None

    def _update(self) -> None:
        if self.fault() is not None:
            self._emission = False  # a source fault latches emission off until commanded on again

    def emission_on(self) -> str | None:
        """None, or why the source refuses."""
        with self._lock:
            self._update()
            fault = self.fault()
            if fault is not None:
                return f"emission not possible, fault present ({fault})"
            self._emission = True
            return None

    def emission_off(self) -> None:
        with self._lock:
            self._emission = False

    def set_power(self, fraction: float) -> str | None:
        """None, or why the set-point is refused."""
        if not 0.0 <= fraction <= 1.0:
            return f"set-point {fraction:g} outside 0..1"
        with self._lock:
            self.setpoint = self.recipe["power"] = self._taken(fraction)
        return None

    def set_pulse(self, name: str, value: float) -> str | None:
        """``prf`` (Hz) or ``pulse_duration`` (s): None, or why it is refused."""
        if name not in ("prf", "pulse_duration") or not value > 0:
            return f"{name} {value:g} out of range"
        with self._lock:
            self.recipe[name] = self._taken(value) if name == "prf" else value
        return None

    def _taken(self, value: float) -> float:
        return value * MISMATCH_FACTOR if self.faults.active("recipe_mismatch") else value

    def set_aiming(self, on: bool) -> None:
        with self._lock:
            self.aiming = bool(on)

    @property
    def emission_requested(self) -> bool:
        with self._lock:
            self._update()
            return self._emission

    def emitting(self) -> bool:
        """Ground truth: is the source emitting right now."""
        with self._lock:
            self._update()
            return self._emission and self.enabled()

    def output_power(self) -> float:
        """Watts out of the fibre now."""
        return self.setpoint * self.nominal_power if self.emitting() else 0.0
