"""A simulated depth camera: renders the world's scene from wherever the robot holds it."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import Field

from cellctl.core.errors import CaptureError, DeviceTimeout
from cellctl.core.types import Capture
from fakes.scenes import L515_DEPTH_SCALE, intrinsics_for, render
from fakes.world import FakeOptions, Faults, SimWorld

CAMERA_FAULTS = ("camera_timeout",)


class FakeCameraOptions(FakeOptions):
    CELL_SETTINGS: ClassVar = {**FakeOptions.CELL_SETTINGS, "width": "camera.width", "height": "camera.height"}
    width: int = Field(1024, gt=0)  # pixels of a rendered frame
    height: int = Field(768, gt=0)


class FakeCamera:
    Options = FakeCameraOptions

    def __init__(self, url, options: FakeCameraOptions | None, ctx) -> None:
        self.options = options or FakeCameraOptions()
        self.world = SimWorld.of(ctx, self.options.world)
        self.intrinsics = intrinsics_for(self.options.width, self.options.height)
        self.faults = Faults(self.world.clock, "camera", CAMERA_FAULTS)
        self._count = 0
        self.world.register("camera", self)

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def capture(self, T_base_camera: np.ndarray | None, timeout: float) -> Capture:
        if T_base_camera is None:
            raise CaptureError("the fake camera renders from the robot's pose; none was given")
        if self.faults.active("camera_timeout"):
            self.world.clock.sleep(min(timeout, 1.0))
            raise DeviceTimeout(f"no frame within {timeout:g} s", device="camera")
        self._count += 1
        return render(
            self.world.scene,
            T_base_camera,
            self.intrinsics,
            depth_scale=L515_DEPTH_SCALE,
            depth_noise=self.world.sim.depth_noise,
            seed=self.world.sim.seed + self._count,
        )
