import json

import numpy as np
import pytest
from PIL import Image

from cellctl.core import geometry
from cellctl.core.errors import CaptureError
from drivers.capture_folder import read_capture, write_capture
from fakes.scenes import intrinsics_for, make_scene, render


@pytest.fixture(scope="module")
def cap():
    scene = make_scene("bent_coupon")
    eye, target = scene.views()[0]
    return render(scene, geometry.look_at(eye, target, [0, 0, 1]), intrinsics_for(160, 120))


def test_round_trip(tmp_path, cap):
    folder = write_capture(cap, tmp_path / "c")
    back = read_capture(folder)
    assert np.array_equal(back.depth, cap.depth) and np.array_equal(back.color, cap.color)
    assert back.intrinsics == cap.intrinsics and back.depth_scale == cap.depth_scale
    assert np.allclose(back.T_base_camera, cap.T_base_camera)
    data = json.loads((folder / "camera.json").read_text())
    assert set(data) >= {"width", "height", "fx", "fy", "ppx", "ppy", "depth_scale", "T_base_camera"}


@pytest.mark.parametrize("name", ["color.png", "depth.png", "camera.json"])
def test_missing_file_is_named(tmp_path, cap, name):
    folder = write_capture(cap, tmp_path / "c")
    (folder / name).unlink()
    with pytest.raises(CaptureError) as err:
        read_capture(folder)
    assert str(err.value).startswith(str(folder / name)) and "missing" in str(err.value)


def test_corrupt_png(tmp_path, cap):
    folder = write_capture(cap, tmp_path / "c")
    (folder / "color.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(CaptureError, match=r"color.png: not a readable PNG"):
        read_capture(folder)


def test_eight_bit_depth_is_refused(tmp_path, cap):
    folder = write_capture(cap, tmp_path / "c")
    Image.fromarray((cap.depth // 256).astype(np.uint8)).save(folder / "depth.png")
    with pytest.raises(CaptureError, match=r"depth.png: depth must be a 16-bit single-channel PNG, got mode L"):
        read_capture(folder)


def test_size_mismatch(tmp_path, cap):
    folder = write_capture(cap, tmp_path / "c")
    Image.fromarray(cap.color[:60]).save(folder / "color.png")
    with pytest.raises(CaptureError, match=r"color.png: image is 160x60, camera.json says 160x120"):
        read_capture(folder)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("fx"), "missing key 'fx'"),
    (lambda d: d.update(depth_scale=2.0), "depth_scale must be metres per unit"),
    (lambda d: d.update(T_base_camera=[[1, 0, 0], [0, 1, 0]]), "T_base_camera must be a finite 4x4 matrix"),
    (lambda d: d.update(T_base_camera=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "not a rigid transform"),
])
def test_bad_camera_json(tmp_path, cap, edit, message):
    folder = write_capture(cap, tmp_path / "c")
    data = json.loads((folder / "camera.json").read_text())
    edit(data)
    (folder / "camera.json").write_text(json.dumps(data))
    with pytest.raises(CaptureError, match=message):
        read_capture(folder)


def test_camera_json_not_json(tmp_path, cap):
    folder = write_capture(cap, tmp_path / "c")
    (folder / "camera.json").write_text("{width: 3")
    with pytest.raises(CaptureError, match=r"camera.json: not valid JSON"):
        read_capture(folder)
