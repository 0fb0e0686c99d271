"""The RealSense driver on real recordings that the fakes made: the playback path is the SDK's own
(rs.pipeline, playback device, rs.align), so what passes here is what runs on the cell."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cellctl.core.errors import (
    CaptureError,
    ConfigError,
    DeviceTimeout,
    DeviceUnavailable,
)
from cellctl.runtime.config import load_config
from drivers import registry
from drivers.capture_folder import read_capture, write_capture
from drivers.realsense import (
    EndOfRecording,
    RealSenseCamera,
    float32_value,
    read_recording,
    sidecar_path,
)
from fakes.compose import open_configured
from fakes.recording import scene_capture, write_recording
from fakes.scenes import intrinsics_for, make_scene, render

DATA = Path(__file__).resolve().parent.parent / "data"


def open_camera(url: str, tmp_path: Path, *overrides: str):
    loaded = load_config(None, [f"devices.camera={url}", *overrides])
    return open_configured("camera", loaded.config, registry.DriverContext(tmp_path))


def cloud(capture) -> np.ndarray:
    """Valid pixels deprojected with the pinhole model, in the base frame."""
    i = capture.intrinsics
    v, u = np.nonzero(capture.depth)
    z = capture.depth[v, u] * capture.depth_scale
    p = np.stack([(u - i.ppx) / i.fx * z, (v - i.ppy) / i.fy * z, z, np.ones_like(z)], axis=1)
    return (p @ capture.T_base_camera.T)[:, :3]


def assert_same_capture(got, want) -> None:
    assert np.array_equal(got.depth, want.depth)
    assert np.array_equal(got.color, want.color)
    assert got.color.dtype == np.uint8 and got.depth.dtype == np.uint16
    # a recording stores intrinsics and depth units as float32
    gi, wi = got.intrinsics, want.intrinsics
    assert (gi.width, gi.height) == (wi.width, wi.height)
    for name in ("fx", "fy", "ppx", "ppy"):
        assert getattr(gi, name) == float32_value(getattr(wi, name)), name
    assert got.depth_scale == want.depth_scale
    assert np.array_equal(got.T_base_camera, want.T_base_camera)
    np.testing.assert_allclose(cloud(got), cloud(want), rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def capture_320():
    return scene_capture("bent_coupon", width=320, height=240, seed=3)


@pytest.fixture
def recording(tmp_path, capture_320) -> Path:
    return write_recording(capture_320, tmp_path / "capture.db3")


def test_playback_gives_the_capture_folder_capture(tmp_path, capture_320, recording):
    reference = read_capture(write_capture(capture_320, tmp_path / "folder"))
    cam = open_camera(f"realsense+file://{recording.name}", tmp_path)
    assert isinstance(cam, RealSenseCamera)
    cam.connect()
    try:
        got = cam.capture(None, timeout=5.0)
        with pytest.raises(EndOfRecording, match=r"capture\.db3: end of recording after 1 frame"):
            cam.capture(None, timeout=5.0)
    finally:
        cam.close()
    assert cam.alignment == "registered"
    assert got.source == str(recording)
    assert got.meta["frame_number"] == 0
    assert_same_capture(got, reference)


def test_recording_ignores_the_robot_pose(tmp_path, capture_320, recording):
    cam = RealSenseCamera.from_recording(recording)
    cam.connect()
    try:
        got = cam.capture(np.eye(4), timeout=5.0)
    finally:
        cam.close()
    assert np.array_equal(got.T_base_camera, capture_320.T_base_camera)


def test_read_recording_returns_every_frame_in_order(tmp_path):
    frames = [scene_capture("flat_coupon", width=160, height=120, seed=s) for s in range(4)]
    path = write_recording(frames, tmp_path / "four.db3")
    got = read_recording(path)
    assert [c.meta["frame_number"] for c in got] == [0, 1, 2, 3]
    for g, want in zip(got, frames):
        assert_same_capture(g, want)
    assert len(read_recording(path, max_frames=2)) == 2


@pytest.mark.parametrize("fmt", ["bgr8", "rgba8", "bgra8"])
def test_colour_comes_back_as_rgb(tmp_path, capture_320, fmt):
    path = write_recording(capture_320, tmp_path / f"{fmt}.db3", color_format=fmt)
    (got,) = read_recording(path)
    assert np.array_equal(got.color, capture_320.color)


def test_yuyv_colour_is_decoded(tmp_path, capture_320):
    """YUYV, the colour sensor's native format, halves the chroma: close to the RGB, not equal."""
    path = write_recording(capture_320, tmp_path / "yuyv.db3", color_format="yuyv")
    (got,) = read_recording(path)
    error = np.abs(got.color.astype(int) - capture_320.color.astype(int))
    assert got.color.shape == capture_320.color.shape
    assert np.median(error) <= 1 and np.percentile(error, 99) <= 6, (np.median(error), np.percentile(error, 99))


def test_rs_align_on_identical_geometry_drops_and_shifts_pixels(capture_320, recording):
    """Why align="auto" skips rs.align on registered streams: it maps each depth pixel's top-left
    corner to colour and truncates, so float32 rounding error sends some rows and columns one pixel
    up or left, leaving others empty. Nothing it writes is invented, it is a neighbour's depth."""
    (got,) = read_recording(recording, RealSenseCamera.Options(align="always"))
    want = capture_320.depth
    d = got.depth
    H, W = d.shape
    pad = np.zeros((H + 1, W + 1), dtype=want.dtype)
    pad[:H, :W] = want
    candidates = [pad[:H, :W], pad[:H, 1:], pad[1:, :W], pad[1:, 1:]]  # (y, x), (y, x+1), (y+1, x), (y+1, x+1)
    written = d != 0
    assert np.all(np.any([d == c for c in candidates], axis=0)[written])
    lost = np.mean(~written & (want != 0))
    exact = np.mean(d == want)
    assert 0 < lost < 0.1 and exact > 0.85, (lost, exact)


def test_depth_camera_beside_colour_is_aligned_by_rs_align(tmp_path):
    """As on a D400: depth at half the colour resolution, from a camera 15 mm to the side. rs.align
    brings it onto the colour pixels; it matches a depth render from the colour camera."""
    scene = make_scene("bent_coupon")
    color = scene_capture(scene, width=320, height=240, depth_noise=0.0)
    T_color_depth = np.eye(4)
    T_color_depth[0, 3] = -0.015
    depth = render(scene, color.T_base_camera @ T_color_depth, intrinsics_for(160, 120), depth_noise=0.0)
    (got,) = read_recording(write_recording(color, tmp_path / "d400.db3", depth_from=depth))
    assert got.meta["alignment"] == "rs.align"
    assert got.depth.shape == (240, 320) and got.intrinsics.width == 320
    want = color.depth.astype(int)
    both = (want > 0) & (got.depth > 0)
    error = np.abs(got.depth.astype(int) - want)[both]
    assert both.sum() / (want > 0).sum() > 0.95
    # a depth pixel covers 2x2 colour pixels; the misses are at the part's silhouette
    assert np.percentile(error, 95) <= 2 and np.percentile(error, 99) <= 8


@pytest.mark.slow
def test_playback_1024x768(tmp_path):
    capture = scene_capture("bent_coupon", width=1024, height=768, seed=1)
    path = write_recording(capture, tmp_path / "full.db3")
    cam = RealSenseCamera.from_recording(path)
    t0 = time.perf_counter()
    cam.connect()
    t1 = time.perf_counter()
    try:
        got = cam.capture(None, timeout=5.0)
    finally:
        cam.close()
    t2 = time.perf_counter()
    print(f"\n1024x768 playback: connect {t1 - t0:.3f} s, first frame {t2 - t1:.3f} s")
    assert_same_capture(got, capture)


def test_bag_from_pyrealsense2_254_plays():
    """bent-64x48.bag holds two frames of bent-64x48/, recorded by fakes.recording under pyrealsense2
    2.54 (the L515's last SDK, which writes .bag): tests/data/make_bag_fixture.py remakes it."""
    got = read_recording(DATA / "bent-64x48.bag")
    reference = read_capture(DATA / "bent-64x48")
    assert [c.meta["frame_number"] for c in got] == [0, 1]
    for capture in got:
        assert_same_capture(capture, reference)


def test_one_frame_bag_says_why_it_is_empty():
    """The frames are in the file (a sensor-level playback delivers them), but the 2.59 pipeline
    passes none on from a one-frame .bag; the error says so rather than just 'empty'."""
    with pytest.raises(EndOfRecording, match="plays nothing from a one-frame .bag"):
        read_recording(DATA / "one-frame.bag")


# --- errors ----------------------------------------------------------------------------------------


def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_missing_recording(tmp_path):
    cam = RealSenseCamera.from_recording(tmp_path / "nothing.db3")
    with pytest.raises(CaptureError) as exc:
        cam.connect()
    assert one_line(exc) == f"{tmp_path / 'nothing.db3'}: missing (RealSense recording)"


def test_not_a_recording_suffix(tmp_path):
    (tmp_path / "capture.png").write_bytes(b"")
    with pytest.raises(CaptureError, match=r"capture\.png: not a RealSense recording"):
        RealSenseCamera.from_recording(tmp_path / "capture.png").connect()


def test_corrupt_recording(tmp_path, recording):
    bad = tmp_path / "bad.db3"
    bad.write_bytes(b"not sqlite at all" * 10)
    sidecar_path(recording).rename(sidecar_path(bad))
    with pytest.raises(CaptureError) as exc:
        RealSenseCamera.from_recording(bad).connect()
    assert one_line(exc).startswith(f"{bad}: not a readable RealSense recording (")
    assert "not a database" in str(exc.value)


@pytest.mark.parametrize(
    "content, problem",
    [
        (None, "missing (camera pose of capture.db3"),
        ("{not json", "not valid JSON"),
        ('[1, 2]', "must hold a JSON object"),
        ('{"T": []}', "missing key 'T_base_camera'"),
        ('{"T_base_camera": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}', "must be a finite 4x4 matrix"),
        ('{"T_base_camera": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}', "not a rigid transform"),
    ],
)
def test_bad_pose_sidecar(recording, content, problem):
    side = sidecar_path(recording)
    assert side.name == "capture.pose.json"
    if content is None:
        side.unlink()
    else:
        side.write_text(content)
    with pytest.raises(CaptureError) as exc:
        RealSenseCamera.from_recording(recording).connect()
    text = one_line(exc)
    assert text.startswith(f"{side}: ") and problem in text


def test_recording_without_colour_stream(tmp_path, capture_320):
    path = write_recording(capture_320, tmp_path / "depth-only.db3", streams=("depth",))
    with pytest.raises(CaptureError) as exc:
        RealSenseCamera.from_recording(path).connect()
    assert one_line(exc) == f"{path}: the recording has no colour stream (it holds: depth)"


class SilentPipeline:
    """The real pipeline, except that no frameset ever comes, as from a camera that hangs.
    (Pausing the playback instead blocks up to 10 s inside librealsense while frames are queued.)"""

    def __init__(self, pipeline):
        self._pipeline = pipeline

    def try_wait_for_frames(self, timeout_ms):
        time.sleep(timeout_ms / 1000)
        return False, None

    def __getattr__(self, name):
        return getattr(self._pipeline, name)


def test_silent_camera_times_out(tmp_path):
    # frames enough that the playback, never read from, waits on a full queue rather than ending
    frames = [scene_capture("flat_coupon", width=64, height=48, seed=s) for s in range(8)]
    recording = write_recording(frames, tmp_path / "eight.db3")
    cam = RealSenseCamera.from_recording(recording)
    cam.connect()
    try:
        cam._pipeline = SilentPipeline(cam._pipeline)
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout) as exc:
            cam.capture(None, timeout=0.3)
        assert 0.3 <= time.monotonic() - t0 < 1.0
    finally:
        cam.close()
    assert one_line(exc) == f"camera: {recording}: no frame with depth and colour within 0.3 s"


def test_capture_before_connect(recording):
    with pytest.raises(DeviceUnavailable, match="not connected"):
        RealSenseCamera.from_recording(recording).capture(None, 1.0)


def test_missing_sdk_names_the_package(monkeypatch, recording):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # what a missing wheel or libusb looks like
    with pytest.raises(DeviceUnavailable) as exc:
        RealSenseCamera.from_recording(recording).connect()
    text = one_line(exc)
    assert "pyrealsense2" in text and "libusb-1.0-0" in text


# --- live cameras (none attached here: what can be checked without one) ----------------------------


def test_live_camera_not_connected(tmp_path):
    cam = open_camera("realsense://000000000000", tmp_path)
    with pytest.raises(DeviceUnavailable) as exc:
        cam.connect()
    assert "no RealSense camera with serial 000000000000 is connected" in one_line(exc)
    cam.close()


def test_live_camera_needs_a_serial(tmp_path):
    with pytest.raises(ConfigError, match="serial number"):
        open_camera("realsense://", tmp_path)


def test_options_are_validated_with_the_config(tmp_path):
    with pytest.raises(ConfigError, match=r"driver\.camera\.align: must be one of 'auto' or 'always', got 'sometimes'"):
        load_config(None, ["devices.camera=realsense+file://x.db3", "driver.camera.align='sometimes'"])
    loaded = load_config(None, ["devices.camera=realsense://123", "driver.camera.depth_size=[1024, 768]"])
    assert loaded.config.driver["camera"]["depth_size"] == [1024, 768]
