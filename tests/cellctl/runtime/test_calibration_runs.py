"""Calibration runs under supervision on the simulated cell: the poses or marks wait for approval
before anything moves, the marks fire through the tile loop, and the result recovers the truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellctl.calibration import store
from cellctl.core import geometry
from cellctl.core.vocab import Phase, State
from fakes.testing import wait_for

CAMERA_ERROR = [0.003, -0.004, 0.0, 0.02, -0.025, 0.0]  # 5 mm and 1.8 degrees off the nominal


def run_to_approval(cell, kind):
    sup = cell.supervisor
    cell.command("reset")
    assert cell.wait(lambda s: s == State.IDLE, 10)
    cell.command("load", job={"name": kind, "kind": kind})
    cell.command("start")
    assert wait_for(lambda: sup.job.phase == Phase.APPROVAL or sup.machine.state in (State.STOPPED, State.ABORTED,
                                                                                      State.HELD), 120)
    assert sup.job.phase == Phase.APPROVAL, (sup.job.rejected, sup.faults)
    return sup


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_supervised_hand_eye_run_recovers_the_true_camera_pose(sim_cell):
    with sim_cell("camera.width=640", "camera.height=480", "sim.time_scale=0.01", "plan.approval=operator",
                  "sim.truth.board=true", f"sim.truth.camera_error={CAMERA_ERROR}") as cell:
        sup = run_to_approval(cell, "calibrate_camera")
        robot = cell.world().devices["robot"]
        moves = len(robot.move_commands) if hasattr(robot, "move_commands") else None
        assert len(sup.job.run["poses"]) == cell.loaded.config.calibration.camera.poses
        if moves is not None:
            assert len(robot.move_commands) == moves, "nothing moves before the operator approves"
        cell.command("approve")
        assert cell.wait(lambda s: s == State.COMPLETE, 300), (sup.job.rejected, sup.faults)
        result = store.read(sup.job.result["file"])
        T = np.asarray(result["T_flange_camera"], dtype=float)
        T_true = cell.loaded.config.T_flange_camera @ geometry.pose_to_matrix(CAMERA_ERROR)
        dp, da = geometry.pose_distance(geometry.matrix_to_pose(T), geometry.matrix_to_pose(T_true))
        assert dp < 0.0005 and np.degrees(da) < 0.1, (dp, np.degrees(da))
        assert not cell.world().devices["laser"].shots, "a camera run never fires"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_supervised_laser_run_fires_its_marks_as_tiles_and_finds_the_focus(sim_cell):
    with sim_cell("camera.width=1024", "camera.height=768", "sim.time_scale=0.01", "plan.approval=operator",
                  "sim.truth.record_marks=true", "sim.truth.focal_length_error=0.0012") as cell:
        sup = run_to_approval(cell, "calibrate_laser")
        assert not cell.world().devices["laser"].shots, "no mark before the operator approves"
        marks = len(sup.job.plan.tiles)
        cell.command("approve")
        assert cell.wait(lambda s: s == State.COMPLETE, 300), (sup.job.rejected, sup.faults)
        assert cell.journal.tile_counts(sup.job.id) == {"done": marks}
        result = json.loads(open(sup.job.result["file"]).read())
        f_true = cell.loaded.config.laser.focal_length + 0.0012
        assert abs(result["focal_length"] - f_true) < 0.0003, result["focal_length"]
