"""Calibration poses: spread over the viewing cone, the whole board in view, all reachable."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.calibration.board import Board
from cellctl.calibration.errors import CalibrationError
from cellctl.calibration.poses import _board_in_view, generate
from cellctl.core import geometry
from cellctl.runtime.config import load_config
from fakes.scenes import intrinsics_for

CONFIG = load_config(None).config
BOARD = Board.from_config(CONFIG.calibration.board)
T_BOARD = np.asarray(CONFIG.calibration.board.pose)
INTR = intrinsics_for(1024, 768)


def _generate(reach=lambda pose: None, **kw):
    lim = CONFIG.limits
    kw.setdefault("workspace", (lim.workspace_min, lim.workspace_max))
    return generate(BOARD, T_BOARD, INTR, CONFIG.T_flange_camera, CONFIG.T_flange_laser, reach, **kw)


def test_poses_see_the_whole_board_from_within_the_cone_and_distances():
    poses = _generate(count=20, distance=(0.3, 0.5), cone=35.0, roll=40.0)
    assert len(poses) == 20 and [p.index for p in poses] == list(range(20))
    normal = -T_BOARD[:3, 2]
    centre = geometry.transform_points(T_BOARD, BOARD.centre[None])[0]
    axes = []
    for p in poses:
        T_cam = p.T_base_flange @ CONFIG.T_flange_camera
        assert np.allclose(T_cam, p.T_base_camera, atol=1e-9)
        assert np.allclose(geometry.pose_to_matrix(p.tool_pose), p.T_base_flange @ CONFIG.T_flange_laser, atol=1e-9)
        assert _board_in_view(BOARD, geometry.invert(T_cam) @ T_BOARD, INTR, 0.05)
        view = T_cam[:3, 3] - centre
        assert 0.3 - 1e-9 <= np.linalg.norm(view) <= 0.5 + 1e-9
        assert np.degrees(np.arccos(view @ normal / np.linalg.norm(view))) <= 35.0 + 1e-6
        axes.append(T_cam[:3, 2])
    # rotation between stations about different axes: the views' directions are spread, not in a line
    spread = np.linalg.svd(np.asarray(axes) - np.mean(axes, axis=0), compute_uv=False)
    assert spread[1] > 0.3 * spread[0]
    assert len({round(p.roll) for p in poses}) > 10
    assert "mm from the board" in poses[0].describe()


def test_the_same_config_gives_the_same_poses():
    a, b = _generate(count=15), _generate(count=15)
    assert all(np.array_equal(x.T_base_flange, y.T_base_flange) for x, y in zip(a, b))


def test_unreachable_poses_are_dropped_and_too_few_is_refused_with_the_reasons():
    centre = geometry.transform_points(T_BOARD, BOARD.centre[None])[0]

    def reach(pose):  # a robot that cannot get above the board's centre
        return "out of reach" if pose[2] > centre[2] + 0.05 else None

    poses = _generate(reach=reach, count=10)
    assert all(p.tool_pose[2] <= centre[2] + 0.05 for p in poses)
    with pytest.raises(CalibrationError, match=r"only \d+ of 40 wanted .*out of reach"):
        _generate(reach=lambda pose: "too far", count=40)
