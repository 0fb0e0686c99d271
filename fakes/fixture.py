"""The fixture that holds the part in the simulated cell: faults that move the part after the scan.

``part_shifted`` (a bumped fixture): while active, the part sits ``sim.truth.part_shift`` (a UR pose
in the part's own frame) off where it was scanned; ``reclamp(T)`` moves it for good, as an operator
who takes the part off and clamps it again overnight. The camera, the distance sensors and the
laser's marks all see the part where it truly is, through ``SimWorld.scene``.
"""

from __future__ import annotations

import numpy as np

from cellctl.core import geometry
from fakes.world import Faults, SimWorld

FIXTURE_FAULTS = ("part_shifted",)


class Fixture:
    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self.faults = Faults(world.clock, "fixture", FIXTURE_FAULTS)
        self.shift = geometry.pose_to_matrix(world.sim.truth.part_shift)
        self.T_moved = np.eye(4)  # re-clamping: applied to the part frame for good
        world.scene_hooks.append(self._hook)
        world.register("fixture", self)

    @classmethod
    def of(cls, world: SimWorld) -> "Fixture":
        """The fixture of ``world``, made on first use."""
        fixture = world.devices.get("fixture")
        return fixture if isinstance(fixture, cls) else cls(world)

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def reclamp(self, T_part_moved: np.ndarray) -> None:
        """The part clamped again: ``T_part_moved`` (part frame) on top of where it is now."""
        self.T_moved = self.T_moved @ np.asarray(T_part_moved, dtype=float)

    def motion(self) -> np.ndarray:
        """The part's true pose now relative to its pose when the world began (part frame)."""
        T = self.T_moved
        if self.faults.active("part_shifted"):
            T = T @ self.shift
        return T

    def _hook(self, scene):
        T = self.motion()
        if np.allclose(T, np.eye(4)):
            return scene
        return scene.with_pose(scene.T_base_part @ T)
