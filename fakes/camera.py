"""A simulated depth camera: renders the world's scene from wherever the robot holds it.

Where ``sim.truth.camera_error`` is set, the camera really sits at ``T_base_camera @ error`` (the
pose it is given is what cellctl believes from the nominal ``T_flange_camera``): captures carry the
believed pose but show the view from the true one, as a mis-calibrated camera does. With
``sim.truth.board`` the ChArUco board stands at ``calibration.board.pose``; with
``sim.truth.record_marks`` the marks the laser left on the part show in the colour image.
"""

from __future__ import annotations

from dataclasses import replace
from typing import ClassVar

import numpy as np
from pydantic import Field

from cellctl.core import geometry
from cellctl.core.errors import CaptureError, CellError, DeviceTimeout
from cellctl.core.types import Capture
from cellctl.runtime.config import BoardSection, Transform
from fakes.scenes import L515_DEPTH_SCALE, intrinsics_for, render
from fakes.world import FakeOptions, Faults, SimWorld

CAMERA_FAULTS = ("camera_timeout",)
IDENTITY: Transform = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


class FakeCameraOptions(FakeOptions):
    """The frame size, and what the world's ``sim.truth`` needs to show the board and the marks:
    the calibration board (``calibration.board``, standing at its ``pose``) and the nominal laser
    frame and focal length the marks are traced from (``T_flange_laser``, ``laser.focal_length``)."""

    CELL_SETTINGS: ClassVar = {**FakeOptions.CELL_SETTINGS, "width": "camera.width", "height": "camera.height",
                               "board": "calibration.board", "T_flange_laser": "T_flange_laser",
                               "focal_length": "laser.focal_length"}
    width: int = Field(1024, gt=0)  # pixels of a rendered frame
    height: int = Field(768, gt=0)
    board: BoardSection = BoardSection()
    T_flange_laser: Transform = IDENTITY
    focal_length: float | None = Field(None, gt=0)  # metres; needed where sim.truth.record_marks


class FakeCamera:
    Options = FakeCameraOptions

    def __init__(self, url, options: FakeCameraOptions | None, ctx) -> None:
        self.options = options = options or FakeCameraOptions()
        self.world = SimWorld.of(ctx, options.world)
        self.intrinsics = intrinsics_for(options.width, options.height)
        self.faults = Faults(self.world.clock, "camera", CAMERA_FAULTS)
        self._count = 0
        truth = self.world.sim.truth
        self.error = geometry.pose_to_matrix(truth.camera_error)
        self.board = self.T_base_board = None
        if truth.board:
            from cellctl.calibration.board import Board

            if options.board.pose is None:
                raise CellError("sim.truth.board: the simulated board needs calibration.board.pose")
            self.board = Board.from_config(options.board)
            self.T_base_board = np.asarray(options.board.pose, dtype=float)
        from fakes.fixture import Fixture

        Fixture.of(self.world)  # the part where it truly is, bumped or re-clamped
        self.marks = None
        self.mark_contrast = truth.mark_contrast
        if truth.record_marks:
            from fakes.marks import MarkRecorder

            if options.focal_length is None:
                raise CellError("sim.truth.record_marks: the simulated marks need laser.focal_length")
            self.marks = MarkRecorder.of(self.world, options.T_flange_laser, options.focal_length)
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
