"""A simulated depth camera: renders the world's scene from wherever the robot holds it.

Where ``sim.truth.camera_error`` is set, the camera really sits at ``T_base_camera @ error`` (the
pose it is given is what cellctl believes from the nominal ``T_flange_camera``): captures carry the
believed pose but show the view from the true one, as a mis-calibrated camera does. With
``sim.truth.board`` the ChArUco board stands at ``calibration.board.pose``; with
``sim.truth.record_marks`` the marks the laser left on the part show in the colour image.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cellctl.core import geometry
from cellctl.core.errors import CaptureError, CellError, DeviceTimeout
from cellctl.core.types import Capture
from fakes.scenes import L515_DEPTH_SCALE, intrinsics_for, render
from fakes.world import Faults, SimWorld

CAMERA_FAULTS = ("camera_timeout",)


class FakeCamera:
    Options = None

    def __init__(self, url, options, ctx) -> None:
        self.world = SimWorld.of(ctx)
        config = ctx.config
        cam = config.camera
        self.intrinsics = intrinsics_for(cam.width, cam.height)
        self.faults = Faults(self.world.clock, "camera", CAMERA_FAULTS)
        self._count = 0
        truth = config.sim.truth
        self.error = geometry.pose_to_matrix(truth.camera_error)
        self.board = self.T_base_board = None
        if truth.board:
            from cellctl.calibration.board import Board

            if config.calibration.board.pose is None:
                raise CellError("sim.truth.board: the simulated board needs calibration.board.pose")
            self.board = Board.from_config(config.calibration.board)
            self.T_base_board = np.asarray(config.calibration.board.pose, dtype=float)
        from fakes.fixture import Fixture

        Fixture.of(self.world, config)  # the part where it truly is, bumped or re-clamped
        self.marks = None
        self.mark_contrast = truth.mark_contrast
        if truth.record_marks:
            from fakes.marks import MarkRecorder

            self.marks = MarkRecorder.of(self.world, config)
        self.world.register("camera", self)

    def inject(self, kind: str, at: float = 0.0, duration: float | None = None) -> None:
        self.faults.inject(kind, at=at, duration=duration)

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def true_pose(self, T_base_camera: np.ndarray) -> np.ndarray:
        """Where the camera really is when cellctl believes it is at ``T_base_camera``."""
        return np.asarray(T_base_camera, dtype=float) @ self.error

    def capture(self, T_base_camera: np.ndarray | None, timeout: float) -> Capture:
        if T_base_camera is None:
            raise CaptureError("the fake camera renders from the robot's pose; none was given")
        if self.faults.active("camera_timeout"):
            self.world.clock.sleep(min(timeout, 1.0))
            raise DeviceTimeout(f"no frame within {timeout:g} s", device="camera")
        self._count += 1
        T_true = self.true_pose(T_base_camera)
        seed = self.world.sim.seed + self._count
        paint = self.marks.paint(self.mark_contrast) if self.marks is not None else None
        cap = render(
            self.world.scene,
            T_true,
            self.intrinsics,
            depth_scale=L515_DEPTH_SCALE,
            depth_noise=self.world.sim.depth_noise,
            seed=seed,
            paint=paint,
            coating=self.world.coating,
        )
        if self.board is not None:
            from fakes.board import render_board

            cap = render_board(self.board, self.T_base_board, T_true, self.intrinsics, L515_DEPTH_SCALE,
                               self.world.sim.depth_noise, seed=seed + 7919, under=cap)
        return replace(cap, T_base_camera=np.asarray(T_base_camera, dtype=float).copy())
