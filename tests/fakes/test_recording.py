"""The fakes write real RealSense recordings: what they write, what they refuse."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from drivers.capture_folder import read_capture
from drivers.realsense import read_recording, sidecar_path
from fakes.recording import scene_capture, write_recording, write_scene_capture


@pytest.fixture(scope="module")
def capture():
    return scene_capture("holes_panel", width=160, height=120, seed=5)


def test_scene_to_folder_and_to_recording_agree(tmp_path):
    folder = write_scene_capture("holes_panel", tmp_path / "view0", width=160, height=120, seed=5)
    recording = write_scene_capture("holes_panel", tmp_path / "view0.db3", width=160, height=120, seed=5)
    a, (b,) = read_capture(folder), read_recording(recording)
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.color, b.color)
    assert np.array_equal(a.T_base_camera, b.T_base_camera)
    assert a.meta["scene"] == "holes_panel"


def test_sidecar_holds_the_pose(tmp_path, capture):
    path = write_recording(capture, tmp_path / "rec.db3")
    side = sidecar_path(path)
    assert side == tmp_path / "rec.pose.json"
    assert np.array_equal(np.array(json.loads(side.read_text())["T_base_camera"]), capture.T_base_camera)


def test_a_second_write_replaces_the_recording(tmp_path, capture):
    path = tmp_path / "rec.db3"
    write_recording([capture, capture], path)
    write_recording(capture, path)
    assert len(read_recording(path)) == 1


def test_several_frames_get_new_noise(tmp_path):
    path = write_scene_capture("flat_coupon", tmp_path / "three.db3", frames=3, width=64, height=48)
    frames = read_recording(path)
    assert len(frames) == 3 and not np.array_equal(frames[0].depth, frames[1].depth)


def test_refuses_bag_under_a_current_sdk(tmp_path, capture):
    with pytest.raises(ValueError, match=r"records \.db3 files only"):
        write_recording(capture, tmp_path / "rec.bag")


def test_refuses_captures_from_different_poses(tmp_path, capture):
    moved = capture.T_base_camera.copy()
    moved[0, 3] += 0.01
    with pytest.raises(ValueError, match="one recording holds one camera"):
        write_recording([capture, replace(capture, T_base_camera=moved)], tmp_path / "rec.db3")


def test_refuses_unknown_colour_format(tmp_path, capture):
    with pytest.raises(ValueError, match="color_format must be one of"):
        write_recording(capture, tmp_path / "rec.db3", color_format="hsv")
