"""Calibration files: ids and dates, nothing ever overwritten, and the config that points to them."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import numpy as np
import pytest

from cellctl.calibration import store
from cellctl.core import geometry
from cellctl.core.errors import ConfigError
from cellctl.runtime.config import default_config_path, load_config


def _camera_body(dx: float) -> dict:
    return {"T_flange_camera": geometry.pose_to_matrix([0.08 + dx, 0, 0.05, 0, 0, 0]).tolist(), "method": "PARK"}


def test_every_result_is_kept_and_the_current_file_is_the_latest(tmp_path):
    t = datetime(2026, 12, 1, 10, 0, 0, tzinfo=UTC)
    first = store.write(tmp_path, "camera", _camera_body(0.001), cell="sim-1", when=t)
    id1 = json.loads(first.read_text())["id"]
    second = store.write(tmp_path, "camera", _camera_body(0.002), cell="sim-1", when=t)
    id2 = json.loads(second.read_text())["id"]
    assert first == second == tmp_path / "camera-calibration.json"
    assert id1 != id2 and id1.startswith("camera-20261201T100000Z-")
    kept = sorted(p.stem for p in (tmp_path / "history").iterdir())
    assert kept == sorted([id1, id2])
    assert json.loads((tmp_path / "history" / f"{id1}.json").read_text())["T_flange_camera"][0][3] == pytest.approx(0.081)
    # the same result twice in the same second is still two kept files
    store.write(tmp_path, "camera", _camera_body(0.002), cell="sim-1", when=t)
    assert len(list((tmp_path / "history").iterdir())) == 3


def test_a_hand_made_current_file_is_kept_before_it_is_replaced(tmp_path):
    (tmp_path / "camera-calibration.json").write_text('{"note": "typed in by hand"}')
    store.write(tmp_path, "camera", _camera_body(0.0), cell="sim-1")
    kept = [p for p in (tmp_path / "history").iterdir() if p.name.startswith("unidentified-")]
    assert len(kept) == 1 and "typed in by hand" in kept[0].read_text()


def test_the_config_takes_its_frames_and_focal_length_from_the_files(tmp_path):
    cam = store.write(tmp_path / "calib", "camera", _camera_body(0.003), cell="sim-1")
    laser = store.write(tmp_path / "calib", "laser", {
        "T_flange_laser": geometry.pose_to_matrix([0.001, -0.0005, 0.12, 0, 0, 0.01]).tolist(),
        "focal_length": 0.2551}, cell="sim-1")
    config_file = tmp_path / "cell.toml"
    config_file.write_text(default_config_path().read_text())
    loaded = load_config(config_file, ['frames.calibration=["calib/camera-calibration.json", "calib/laser-calibration.json"]'])
    c = loaded.config
    assert c.T_flange_camera[0, 3] == pytest.approx(0.083)
    assert c.T_flange_laser[0, 3] == pytest.approx(0.001)
    assert c.laser.focal_length == pytest.approx(0.2551)
    ids = store.applied(c, loaded.base_dir)
    assert [a.kind for a in ids] == ["camera", "laser"]
    assert ids[0].id == json.loads(cam.read_text())["id"] and ids[1].path == str(laser)


def test_a_wrong_or_foreign_calibration_file_is_refused_by_name(tmp_path):
    store.write(tmp_path, "camera", _camera_body(0.0), cell="cell-7")
    with pytest.raises(ConfigError, match="made for cell 'cell-7', this config is cell 'sim-1'"):
        load_config(None, [f"frames.calibration={tmp_path / 'camera-calibration.json'}"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema": store.SCHEMA, "kind": "laser", "T_flange_laser": np.eye(4).tolist()}))
    with pytest.raises(ConfigError, match="frames.calibration: .*bad.json: a laser calibration needs 'focal_length'"):
        load_config(None, [f"frames.calibration={bad}"])
    with pytest.raises(ConfigError, match="no such calibration file"):
        load_config(None, [f"frames.calibration={tmp_path / 'missing.json'}"])
