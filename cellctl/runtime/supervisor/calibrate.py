"""Calibration runs under the same supervision as a job (docs/calibration.md): the poses or marks
are listed for the operator's approval before anything moves; every move waits for Execute and
every reading fresh; Hold, Stop and Abort apply as to any job; the laser marks go through the tile
loop and the emission gate, journaled like tiles. The result is written to a calibration file with
an id (the config's ``frames.calibration`` points to it); the previous files are kept.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import structlog

from cellctl.calibration import store
from cellctl.calibration.errors import CalibrationError
from cellctl.core import geometry
from cellctl.core.errors import CellError, DeviceTimeout
from cellctl.core.vocab import Cause, Event, Phase
from cellctl.planning.plan import Plan, Tile
from cellctl.runtime.supervisor.context import CellContext
from cellctl.runtime.supervisor.reporting import Fault

_log = structlog.get_logger(__name__)


class CalibrationRuns:
    def __init__(self, ctx: CellContext, jobs, tiles, base_dir: Path):
        self.ctx = ctx
        self.jobs = jobs  # JobRunner: phases, approval, refusal, the job's folder
        self.tiles = tiles  # TileExecutor: motion, and the tile loop the laser marks go through
        self.base_dir = base_dir

    # --- shared steps ---------------------------------------------------------------------------------
    def _out_dir(self) -> Path:
        return self.base_dir / self.ctx.config.calibration.out_dir

    def _capture(self, what: str):
        """One frame where the robot stands now (settled), with the camera pose from the robot's."""
        config = self.ctx.config
        rs = self.ctx.devices.robot.read_state()
        T_base_flange = geometry.pose_to_matrix(rs.tcp_pose) @ geometry.invert(config.T_flange_laser)
        last: Exception | None = None
        for _ in range(3):
            try:
                return self.ctx.devices.camera.capture(T_base_flange @ config.T_flange_camera,
                                                       config.camera.capture_timeout), T_base_flange
            except DeviceTimeout as exc:
                last = exc
        raise Fault(Cause.CAMERA_TIMEOUT, f"camera: no frame for {what} after 3 tries ({last})")

    def _settle_at(self, pose) -> None:
        self.tiles.move_and_settle(pose)
        self.ctx.dwell(self.ctx.config.camera.settle_time)

    def _refused(self, exc: Exception) -> None:
        self.jobs.refuse(f"calibration refused: {exc}")

    # --- the camera on the flange (hand-eye) ------------------------------------------------------------
    def camera(self, job, checkpoint: Callable[[], None]) -> None:
        from cellctl.calibration.board import Board
        from cellctl.calibration.camera import calibrate
        from cellctl.calibration.captures import read_session, write_station
        from cellctl.calibration.poses import generate

        config = self.ctx.config
        cal, lim = config.calibration, config.limits
        board = Board.from_config(cal.board)
        folder = self.jobs.job_dir() / "camera-session"

        def plan_poses():
            if cal.board.pose is None:
                self._refused("calibration.board.pose: where the board stands is needed to plan the poses around it")
            checkpoint()
            frame, _ = self._capture("the camera's intrinsics")
            try:
                return generate(board, np.asarray(cal.board.pose), frame.intrinsics, config.T_flange_camera,
                                config.T_flange_laser, self.ctx.devices.robot.check_reachable, count=cal.camera.poses,
                                distance=tuple(cal.camera.distance), cone=cal.camera.cone, roll=cal.camera.roll,
                                workspace=(lim.workspace_min, lim.workspace_max))
            except CalibrationError as exc:
                self._refused(exc)

        poses = self.jobs.timed(Phase.PLAN, plan_poses)
        listing = [p.describe() for p in poses]
        self.jobs.offer_run(job, {"kind": "camera", "poses": listing,
                                  "tool_poses": [list(p.tool_pose) for p in poses]},
                            f"{len(poses)} calibration poses around the board")
        self.jobs.await_approval_of_run(job)

        def stations():
            for p in poses:
                checkpoint()
                self._settle_at(p.tool_pose)
                frame, T_base_flange = self._capture(f"pose {p.index}")
                write_station(frame, T_base_flange, folder / f"station_{p.index:02d}")
                self.ctx.journal.event(job.id, Event.CALIBRATION, f"calibration pose {p.index} captured",
                                       {"pose": p.index, "tool_pose": list(p.tool_pose)})

        self.jobs.timed(Phase.SCAN, stations)

        def solve():
            try:
                result = calibrate(board, read_session(folder), cal.camera, config.T_flange_camera)
            except CalibrationError as exc:
                self._refused(exc)
            path = store.write(self._out_dir(), "camera", result.body(), cell=config.cell.id)
            self._written(job, "camera", path, result.body())

        self.jobs.timed(Phase.CALIBRATE, solve)

    # --- the laser's focal length and TCP ----------------------------------------------------------------
    def laser(self, job, checkpoint: Callable[[], None]) -> None:
        from cellctl.calibration.laser import (
            LaserSession,
            coupon_half_size,
            coupon_view,
            measure_coupon,
            plan_marks,
            solve_laser,
            write_laser_session,
        )

        config = self.ctx.config
        params = config.calibration.laser
        if params.coupon is None:
            self._refused("calibration.laser.coupon: where the test coupon lies is needed to plan the run")
        coupon = np.asarray(params.coupon, dtype=float)
        view_pose, _ = coupon_view(coupon, params.view_distance, config.T_flange_camera, config.T_flange_laser)

        def plan_run():
            checkpoint()
            self._settle_at(view_pose)
            before, _ = self._capture("the coupon before the marks")
            try:
                face = measure_coupon(before, coupon, coupon_half_size(params))
            except CalibrationError as exc:
                self._refused(exc)
            return before, face, plan_marks(face, config.laser.focal_length, params)

        before, face, marks = self.jobs.timed(Phase.PLAN, plan_run)
        normal = tuple(float(v) for v in face[:3, 2])
        tiles = tuple(Tile(id=f"m{m.index:02d}", row=0, col=m.index, pass_=1, size=m.pattern.size,
                           waypoint=tuple(float(v) for v in m.centre), normal=normal, pose=tuple(m.pose),
                           clip=m.pattern.clip, focus_offset=m.standoff - config.laser.focal_length, power=m.power)
                      for m in marks)
        plan = Plan(focal_length=config.laser.focal_length, depth_of_field=config.laser.depth_of_field,
                    tile_size=params.mark_size, overlap=0.0, surface={"model": "coupon", "measured": True},
                    tiles=tiles, metrics={"tiles": len(tiles), "marks": len(tiles)},
                    meta={"kind": "calibrate_laser", "coupon": face.tolist()})
        self.jobs.store_run_plan(plan, f"{len(tiles)} laser marks on the coupon, standoffs "
                                 f"{min(m.standoff for m in marks) * 1000:.1f}..{max(m.standoff for m in marks) * 1000:.1f} mm")
        self.jobs.await_approval_of_run(job)
        # the marks are tiles: the tile loop fires them through the emission gate, journaled as tiles
        self.jobs.timed(Phase.TILES, lambda: self.tiles.run(job, job.ledger, lambda s: None, standoff=False))

        def solve():
            checkpoint()
            self._settle_at(view_pose)
            after, _ = self._capture("the coupon after the marks")
            fired = {int(t.tile_id[1:]): pose for t in job.ledger.tiles() for pose in [job.fired_poses.get(t.seq)] if pose}
            session = LaserSession(before, after, tuple(marks), face, config.laser.focal_length,
                                   np.asarray(config.T_flange_laser), fired)
            write_laser_session(session, self.jobs.job_dir() / "laser-session")
            try:
                result = solve_laser(session, config)
            except CalibrationError as exc:
                self._refused(exc)
            path = store.write(self._out_dir(), "laser", result.body(), cell=config.cell.id)
            self._written(job, "laser", path, result.body())

        self.jobs.timed(Phase.CALIBRATE, solve)

    def _written(self, job, kind: str, path: Path, body: dict) -> None:
        try:
            record = store.read(path)
        except CellError:
            record = {}
        job.result = {"kind": kind, "file": str(path), "id": record.get("id"), **{
            k: body[k] for k in ("method", "focal_length", "focal_length_change_m", "residual_mm", "residual_deg")
            if k in body}}
        self.ctx.journal.event(job.id, Event.CALIBRATION, f"{kind} calibration {record.get('id')} written to {path}",
                               job.result, durable=True)
        _log.info("calibration written", kind=kind, file=str(path), id=record.get("id"))
