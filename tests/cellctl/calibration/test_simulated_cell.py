"""The simulated cell's side of calibration: the camera seen from its true pose, no sensors by default."""

from __future__ import annotations

import numpy as np

from cellctl.calibration.board import Board, board_pose, detect
from cellctl.core import geometry
from cellctl.runtime.config import load_config
from drivers.registry import parse_url
from fakes.calibration_tool import session_poses, simulated_cell
from fakes.compose import open_configured

from .conftest import CAMERA_ERROR


def test_the_fake_camera_shows_the_board_from_its_true_pose_over_the_part():
    config = load_config(None, [f"sim.truth.camera_error={CAMERA_ERROR}", "camera.width=640", "camera.height=480"]).config
    config, robot, camera = simulated_cell(config)
    pose = session_poses(config, robot, camera, 6)[0]
    T_believed = pose.T_base_flange @ config.T_flange_camera
    cap = camera.capture(T_believed, 5.0)
    assert np.array_equal(cap.T_base_camera, T_believed)  # the capture carries what cellctl believes
    board = Board.from_config(config.calibration.board)
    bp = board_pose(board, detect(board, cap.color), cap)
    T_board = np.asarray(config.calibration.board.pose)
    seen_true = camera.true_pose(T_believed) @ bp.T_camera_board
    seen_believed = T_believed @ bp.T_camera_board
    assert geometry.pose_distance(geometry.matrix_to_pose(seen_true), geometry.matrix_to_pose(T_board))[0] < 0.0003
    # through the nominal frame the board appears where the camera error puts it: millimetres off
    assert geometry.pose_distance(geometry.matrix_to_pose(seen_believed), geometry.matrix_to_pose(T_board))[0] > 0.003
    assert (cap.depth > 0).mean() > 0.5  # the part and its fixture are in the frame too


def test_a_cell_without_distance_sensors_reads_none():
    config = load_config(None, ['devices.distance_sensors="none://"']).config
    assert config.devices.distance_sensors == "none://"
    dev = open_configured("distance_sensors", config)
    dev.connect()
    assert dev.read().distances == ()
    dev.close()
    assert parse_url(config.devices.distance_sensors).scheme == "none"
