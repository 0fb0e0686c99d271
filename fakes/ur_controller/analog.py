"""The emulated controller's analog inputs: distance sensors on the end effector wired to them.

Each configured input carries one sensor (position and beam in the flange frame) that reads the
simulated part's true surface from where the emulated flange is, mapped linearly to the input's
signal (no target: below the no-target threshold). The part (scene name and pose) comes with the
settings and can be moved later (``set_part``, the control channel's ``analog`` command), as can
an input be forced to a value (a stuck sensor, a broken wire). The rays are cast at most every
``period`` seconds, and only when the flange moved: the control loop stays well inside its tick.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cellctl.core import geometry

INPUTS = ("standard_analog_input0", "standard_analog_input1", "tool_analog_input0", "tool_analog_input1")


class AnalogInputs:
    def __init__(self, spec: dict[str, Any]) -> None:
        from fakes.scenes import make_scene

        self.sensors = [dict(s) for s in spec["sensors"]]
        for s in self.sensors:
            if s["input"] not in INPUTS:
                raise ValueError(f"analog input {s['input']!r}: not one of {', '.join(INPUTS)}")
        self.min_range, self.max_range = float(spec["min_range"]), float(spec["max_range"])
        self.period = float(spec.get("period", 0.01))
        self.noise = float(spec.get("noise", 0.0))
        self._scene = make_scene(spec["scene"])
        if spec.get("T_base_part") is not None:
            self._scene = self._scene.with_pose(np.asarray(spec["T_base_part"], dtype=float))
        self._rng = np.random.default_rng(int(spec.get("seed", 0)))
        self.override: dict[str, float] = {}
        self._values = {name: 0.0 for name in INPUTS}
        self._last: tuple[float, np.ndarray] | None = None
        self.casts = 0

    def set_part(self, T_base_part: Any) -> None:
        self._scene = self._scene.with_pose(np.asarray(T_base_part, dtype=float))
        self._last = None

    def set_override(self, name: str, value: float | None) -> None:
        if value is None:
            self.override.pop(name, None)
        else:
            self.override[name] = float(value)

    def _signal(self, s: dict[str, Any], d: float) -> float:
        if not np.isfinite(d) or not (self.min_range <= d <= self.max_range):
            return float(s["no_target"])
        f = (d - self.min_range) / (self.max_range - self.min_range)
        return float(s["signal_at_min"] + f * (s["signal_at_max"] - s["signal_at_min"]))

    def values(self, T_base_flange: np.ndarray, now: float) -> dict[str, Any]:
        from fakes.scenes import cast_rays

        last = self._last
        fresh = last is None or (now - last[0] >= self.period and
                                 float(np.abs(T_base_flange - last[1]).max()) > 1e-7)
        if fresh:
            R, t = T_base_flange[:3, :3], T_base_flange[:3, 3]
            for s in self.sensors:
                o = R @ np.asarray(s["position"], dtype=float) + t
                d = R @ np.asarray(s["direction"], dtype=float)
                d = d / np.linalg.norm(d)
                dist, _ = cast_rays(self._scene, o, d[None])
                value = float(dist[0]) + (self._rng.normal(0.0, self.noise) if self.noise > 0 else 0.0)
                self._values[s["input"]] = self._signal(s, value)
            self.casts += 1
            self._last = (now, T_base_flange.copy())
        out: dict[str, Any] = dict(self._values)
        out.update(self.override)
        # every input set to voltage: analog_io_types bits 0-1, tool_analog_input_types bits 0-1 (1 = volts)
        out["analog_io_types"] = 0b11
        out["tool_analog_input_types"] = 0b11
        return out


def flange(T_tcp: np.ndarray, tcp_offset: np.ndarray) -> np.ndarray:
    return T_tcp @ geometry.invert(geometry.pose_to_matrix(tcp_offset))
