"""Hand-eye from rendered board captures: the issue's goal, the offline CLI, the refusals."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cellctl.calibration.board import Board, board_pose, detect
from cellctl.calibration.camera import calibrate
from cellctl.calibration.captures import read_session, read_station
from cellctl.calibration.errors import CalibrationError
from cellctl.cli import main
from cellctl.core import geometry
from cellctl.core.errors import CaptureError
from cellctl.runtime.config import load_config

from .conftest import CAMERA_ERROR


def _error(T, truth):
    dp, da = geometry.pose_distance(geometry.matrix_to_pose(np.asarray(T)), geometry.matrix_to_pose(np.asarray(truth)))
    return dp, np.degrees(da)


def test_recovers_a_camera_5mm_2deg_off_nominal_from_15_poses(camera_session):
    loaded, out, truth = camera_session
    config = loaded.config
    nominal_off = _error(config.T_flange_camera, truth["T_flange_camera"])
    assert nominal_off[0] == pytest.approx(0.005, abs=1e-4) and nominal_off[1] > 1.9
    cal = calibrate(Board.from_config(config.calibration.board), read_session(out), config.calibration.camera,
                    config.T_flange_camera)
    dp, da = _error(cal.T_flange_camera, truth["T_flange_camera"])
    assert dp < 0.0005 and da < 0.1, f"{dp * 1000:.3f} mm, {da:.4f} deg"
    assert len(cal.result.residuals) == 15
    body = cal.body()
    assert body["change_from_nominal"]["mm"] == pytest.approx(5.0, abs=0.5)
    assert all(r["position_mm"] < 0.5 for r in body["residuals"])


def test_depth_refines_the_board_pose(camera_session):
    loaded, out, truth = camera_session
    board = Board.from_config(loaded.config.calibration.board)
    T_true_cam = np.asarray(truth["T_flange_camera"])
    errs = {False: [], True: []}
    for st in read_session(out)[:6]:
        true = geometry.invert(st.T_base_flange @ T_true_cam) @ np.asarray(loaded.config.calibration.board.pose)
        det = detect(board, st.capture.color)
        for refine in (False, True):
            bp = board_pose(board, det, st.capture, refine)
            errs[refine].append(_error(bp.T_camera_board, true)[1])
    assert np.mean(errs[True]) < 0.5 * np.mean(errs[False])
    assert max(errs[True]) < 0.05


def test_the_offline_cli_writes_the_calibration_file(camera_session, tmp_path, capsys):
    loaded, out, truth = camera_session
    assert main(["calibrate", "camera", "--from", str(out), "--out", str(tmp_path),
                 "--set", "camera.width=640", "--set", "camera.height=480"]) == 0
    data = json.loads((tmp_path / "camera-calibration.json").read_text())
    assert data["kind"] == "camera" and data["cell"] == "sim-1" and data["id"].startswith("camera-")
    assert data["method"] in ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")
    assert len(data["residuals"]) == 15 and {"position_mm", "angle_deg"} <= set(data["residuals"][0])
    assert _error(data["T_flange_camera"], truth["T_flange_camera"])[0] < 0.0005
    assert (tmp_path / "history" / f"{data['id']}.json").is_file()
    assert "wrote" in capsys.readouterr().out


def test_too_few_usable_captures_is_refused(camera_session, tmp_path):
    loaded, out, _ = camera_session
    for _k, st in enumerate(sorted(p for p in out.iterdir() if p.is_dir())[:8]):
        shutil.copytree(st, tmp_path / st.name)
    config = loaded.config
    with pytest.raises(CalibrationError, match="usable in 8 of 8 captures, calibration.camera.min_poses is 10"):
        calibrate(Board.from_config(config.calibration.board), read_session(tmp_path), config.calibration.camera)


def test_a_capture_folder_without_the_flange_pose_is_named(camera_session, tmp_path):
    _, out, _ = camera_session
    st = next(p for p in out.iterdir() if p.is_dir())
    shutil.copytree(st, tmp_path / "s")
    cam = tmp_path / "s" / "camera.json"
    data = json.loads(cam.read_text())
    data["T_base_camera"] = data.pop("T_base_flange")
    cam.write_text(json.dumps(data))
    with pytest.raises(CaptureError, match="camera.json: missing key 'T_base_flange' .*not T_base_camera"):
        read_station(tmp_path / "s")


def test_the_board_out_of_view_leaves_the_station_out_with_its_reason(camera_session, tmp_path):
    loaded, out, _ = camera_session
    for st in sorted(p for p in out.iterdir() if p.is_dir()):
        shutil.copytree(st, tmp_path / st.name)
    blank = tmp_path / "station_03" / "color.png"
    from PIL import Image

    Image.new("RGB", Image.open(blank).size, (120, 120, 120)).save(blank)
    config = loaded.config
    cal = calibrate(Board.from_config(config.calibration.board), read_session(tmp_path), config.calibration.camera)
    left = [s for s in cal.stations if not s.used]
    assert [s.name for s in left] == ["station_03"] and "0 board corners found" in left[0].why
    assert len(cal.result.residuals) == 14


@pytest.mark.slow
def test_full_resolution_goal(tmp_path):
    from fakes.calibration_tool import record_camera_session

    loaded = load_config(None, [f"sim.truth.camera_error={CAMERA_ERROR}", "sim.depth_noise=0.0005"])
    truth = record_camera_session(loaded.config, tmp_path, 15)
    c = loaded.config
    cal = calibrate(Board.from_config(c.calibration.board), read_session(tmp_path), c.calibration.camera)
    dp, da = _error(cal.T_flange_camera, truth["T_flange_camera"])
    assert dp < 0.0005 and da < 0.1
