"""Hand-eye on synthetic stations: known T_flange_camera, board poses with noise, every method tried."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.calibration import handeye
from cellctl.calibration.board import Board
from cellctl.calibration.errors import CalibrationError
from cellctl.core import geometry

BOARD = Board((7, 5), 0.03, 0.022, "DICT_5X5_100")


def _pose(rng, scale_t, scale_r):
    return geometry.pose_to_matrix(np.r_[rng.normal(0, scale_t, 3), rng.normal(0, scale_r, 3)])


def _stations(rng, n, X, noise_t=0.0, noise_r=0.0):
    T_base_board = geometry.pose_to_matrix([0.8, -0.2, 0.4, 0.1, 2.5, 0.2])
    A, C = [], []
    for _ in range(n):
        # the camera around the board, 0.3-0.5 m out, tilted up to ~30 degrees
        T_base_cam = T_base_board @ geometry.pose_to_matrix(
            np.r_[rng.normal(0.1, 0.05, 2), -rng.uniform(0.3, 0.5), rng.normal(0, 0.3, 3)])
        T_base_cam = T_base_cam @ geometry.pose_to_matrix([0, 0, 0, np.pi, 0, 0])
        A.append(T_base_cam @ geometry.invert(X))
        Cc = geometry.invert(T_base_cam) @ T_base_board
        C.append(Cc @ _pose(rng, noise_t, noise_r))
    return A, C, T_base_board


def test_recovers_the_camera_frame_and_reports_every_method():
    rng = np.random.default_rng(3)
    X = geometry.pose_to_matrix([0.08, 0.004, 0.05, 0.02, -0.03, 0.01])
    A, C, T_base_board = _stations(rng, 15, X, noise_t=0.00005, noise_r=0.0002)
    r = handeye.solve(A, C, BOARD)
    dp, da = geometry.pose_distance(geometry.matrix_to_pose(r.T_flange_camera), geometry.matrix_to_pose(X))
    assert dp < 0.0002 and np.degrees(da) < 0.03
    assert set(handeye.METHODS) <= set(r.scores)
    assert r.scores[r.method] == min(r.scores[m] for m in handeye.METHODS)
    # the board-in-base pose is the true one, and every residual is small
    dpb, _ = geometry.pose_distance(geometry.matrix_to_pose(r.T_base_board), geometry.matrix_to_pose(T_base_board))
    assert dpb < 0.0005
    assert len(r.residuals) == 15 and r.worst_position < 0.0005


def test_a_bad_station_stands_out_and_is_refused_by_name():
    rng = np.random.default_rng(5)
    X = geometry.pose_to_matrix([0.08, 0.0, 0.05, 0.0, 0.0, 0.0])
    A, C, _ = _stations(rng, 12, X, noise_t=0.00003, noise_r=0.0001)
    A[7] = A[7] @ geometry.pose_to_matrix([0.004, 0, 0, 0, 0, 0])  # the robot had not settled
    names = [f"station_{k:02d}" for k in range(12)]
    r = handeye.solve(A, C, BOARD, names)
    worst = max(r.residuals, key=lambda p: p.position)
    assert worst.station == "station_07"
    with pytest.raises(CalibrationError, match="station_07.*max_residual"):
        handeye.check_limits(r, 0.001, 0.2)


def test_too_few_or_mismatched_stations_are_refused():
    with pytest.raises(CalibrationError, match="at least 3"):
        handeye.solve([np.eye(4)] * 2, [np.eye(4)] * 2, BOARD)
    with pytest.raises(CalibrationError, match="robot poses but"):
        handeye.solve([np.eye(4)] * 3, [np.eye(4)] * 4, BOARD)
