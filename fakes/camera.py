"""A simulated depth camera: renders the world's scene from wherever the robot holds it."""

from __future__ import annotations

import numpy as np

from drivers.base import Capture, CaptureError, DeviceTimeout
from fakes.scenes import L515_DEPTH_SCALE, intrinsics_for, render
from fakes.world import Faults, SimWorld

CAMERA_FAULTS = ("camera_timeout",)


class FakeCamera:
    Options = None

    def __init__(self, url, options, ctx) -> None:
        self.world = SimWorld.of(ctx)
        cam = ctx.config.camera
        self.intrinsics = intrinsics_for(cam.width, cam.height)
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
            coating=self.world.coating,
        )
