"""Real RealSense recordings of synthetic captures, made without hardware: an ``rs.software_device``
with a depth and a colour sensor, wrapped in an ``rs.recorder``, fed the capture's pixels.

The file is what a camera on the cell would have recorded, so tests play it back through the real
driver (``realsense+file://``). pyrealsense2 2.55 and later record only ``.db3``; 2.54 records
``.bag`` (see docs/camera.md). The camera pose goes to the ``NAME.pose.json`` sidecar.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cellctl.core.types import CameraIntrinsics, Capture
from drivers.capture_folder import write_capture
from drivers.realsense import write_pose_sidecar
from drivers.registry import require

if TYPE_CHECKING:
    from fakes.scenes import Scene

COLOR_FORMATS = ("rgb8", "bgr8", "rgba8", "bgra8", "yuyv")
_BPP = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "yuyv": 2}


def _sdk_version() -> str:
    try:
        return importlib.metadata.version("pyrealsense2")
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def records_bag() -> bool:
    """pyrealsense2 before 2.55 writes ROS1 .bag files; later ones ROS2 .db3 only."""
    try:
        major, minor = (int(p) for p in _sdk_version().split(".")[:2])
    except ValueError:
        return False
    return (major, minor) < (2, 55)


def _check_suffix(path: Path) -> None:
    want = ".bag" if records_bag() else ".db3"
    if path.suffix.lower() != want:
        raise ValueError(f"{path}: pyrealsense2 {_sdk_version()} records {want} files only")


def _intrinsics(rs: Any, i: CameraIntrinsics) -> Any:
    out = rs.intrinsics()
    out.width, out.height = i.width, i.height
    out.fx, out.fy, out.ppx, out.ppy = i.fx, i.fy, i.ppx, i.ppy
    out.model = rs.distortion.none
    out.coeffs = [0.0] * 5
    return out


def _video_stream(rs: Any, kind: Any, uid: int, fmt: Any, bpp: int, i: CameraIntrinsics, fps: int) -> Any:
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid = kind, 0, uid
    vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = i.width, i.height, fps, bpp, fmt
    vs.intrinsics = _intrinsics(rs, i)
    return vs


def _yuyv(rgb: np.ndarray) -> np.ndarray:
    """BT.601 studio-swing YUV 4:2:2, the colour sensor's native format; chroma of a pixel pair averaged."""
    r, g, b = (rgb[..., k].astype(np.float64) for k in range(3))
    y = 16 + (65.738 * r + 129.057 * g + 25.064 * b) / 256
    u = 128 + (-37.945 * r - 74.494 * g + 112.439 * b) / 256
    v = 128 + (112.439 * r - 94.154 * g - 18.285 * b) / 256
    out = np.empty(rgb.shape[:2] + (2,), dtype=np.float64)
    out[..., 0] = y
    out[:, 0::2, 1] = (u[:, 0::2] + u[:, 1::2]) / 2
    out[:, 1::2, 1] = (v[:, 0::2] + v[:, 1::2]) / 2
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _color_pixels(rgb: np.ndarray, fmt: str) -> np.ndarray:
    if fmt == "yuyv":
        return _yuyv(rgb)
    if fmt == "rgb8":
        return rgb
    if fmt == "bgr8":
        return rgb[..., ::-1]
    alpha = np.full(rgb.shape[:2] + (1,), 255, dtype=np.uint8)
    return np.concatenate([rgb if fmt == "rgba8" else rgb[..., ::-1], alpha], axis=2)


def write_recording(
    captures: Capture | Sequence[Capture],
    path: str | Path,
    *,
    color_format: str = "rgb8",
    depth_from: Capture | Sequence[Capture] | None = None,
    streams: Sequence[str] = ("depth", "color"),
    fps: int = 30,
) -> Path:
    """Record ``captures`` as consecutive frames of one recording and write its pose sidecar.

    All captures must share intrinsics, depth scale and pose (one recording, one camera pose).
    ``depth_from`` gives the depth stream its own captures, intrinsics and pose, as on a D400 whose
    depth camera sits beside the colour one; by default depth comes from ``captures``, registered.
    ``streams`` may leave one out, to make the broken recordings that error tests need.
    """
    path = Path(path)
    frames = _frames(captures)
    depth_frames = frames if depth_from is None else _frames(depth_from)
    if len(depth_frames) != len(frames):
        raise ValueError(f"depth_from has {len(depth_frames)} captures for {len(frames)} colour frames")
    if color_format not in COLOR_FORMATS:
        raise ValueError(f"color_format must be one of {', '.join(COLOR_FORMATS)}, got {color_format!r}")
    _check_suffix(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    _record(require("pyrealsense2"), frames, depth_frames, path, color_format, tuple(streams), fps)
    write_pose_sidecar(path, frames[0].T_base_camera)
    return path


def _frames(captures: Capture | Sequence[Capture]) -> list[Capture]:
    frames = [captures] if isinstance(captures, Capture) else list(captures)
    if not frames:
        raise ValueError("write_recording needs at least one capture")
    first = frames[0]
    for c in frames[1:]:
        if c.intrinsics != first.intrinsics or c.depth_scale != first.depth_scale or not np.array_equal(
            c.T_base_camera, first.T_base_camera
        ):
            raise ValueError("one recording holds one camera: captures differ in intrinsics, depth scale or pose")
    return frames


def _extrinsics(rs: Any, T_base_depth: np.ndarray, T_base_color: np.ndarray) -> Any:
    """Depth to colour, p_color = R p_depth + t; librealsense keeps R column-major. The rotation is
    never all zeros: all-zero extrinsics make rs.align write zeros."""
    T_color_depth = np.linalg.inv(T_base_color) @ T_base_depth
    out = rs.extrinsics()
    out.rotation = [float(v) for v in T_color_depth[:3, :3].flatten(order="F")]
    out.translation = [float(v) for v in T_color_depth[:3, 3]]
    return out


def _record(
    rs: Any, frames: list[Capture], depth_frames: list[Capture], path: Path, color_format: str,
    streams: tuple[str, ...], fps: int,
) -> None:
    """Every SDK object lives in this frame only: the file is complete once they are all gone."""
    intr = frames[0].intrinsics
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "cellctl synthetic camera")
    dev.register_info(rs.camera_info.serial_number, "synthetic")
    sensors: list[tuple[Any, Any, str]] = []
    if "depth" in streams:
        depth_sensor = dev.add_sensor("Depth")
        depth_sensor.add_read_only_option(rs.option.depth_units, depth_frames[0].depth_scale)
        vs = _video_stream(rs, rs.stream.depth, 0, rs.format.z16, 2, depth_frames[0].intrinsics, fps)
        sensors.append((depth_sensor, depth_sensor.add_video_stream(vs, True), "depth"))
    if "color" in streams:
        color_sensor = dev.add_sensor("Color")
        bpp = _BPP[color_format]
        vs = _video_stream(rs, rs.stream.color, 1, getattr(rs.format, color_format), bpp, intr, fps)
        sensors.append((color_sensor, color_sensor.add_video_stream(vs, True), "color"))
    if len(sensors) == 2:
        extrinsics = _extrinsics(rs, depth_frames[0].T_base_camera, frames[0].T_base_camera)
        sensors[0][1].register_extrinsics_to(sensors[1][1], extrinsics)

    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(1)  # the recorder writes each frame before passing it on; nobody reads these
    recording_sensors = recorder.query_sensors()
    for rec_sensor in recording_sensors:
        rec_sensor.open(rec_sensor.get_stream_profiles()[0])
        rec_sensor.start(queue)
    for n, (capture, depth_capture) in enumerate(zip(frames, depth_frames)):
        for sensor, profile, kind in sensors:
            if kind == "depth":
                pixels, bpp = np.ascontiguousarray(depth_capture.depth, dtype=np.uint16), 2
            else:
                pixels = np.ascontiguousarray(_color_pixels(np.asarray(capture.color, dtype=np.uint8), color_format))
                bpp = pixels.shape[2]
            frame = rs.software_video_frame()
            frame.pixels = pixels
            frame.bpp = bpp
            frame.stride = pixels.shape[1] * bpp
            frame.timestamp = n * 1000.0 / fps
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = n
            frame.profile = profile.as_video_stream_profile()
            if kind == "depth" and hasattr(frame, "depth_units"):  # 2.54 has only the sensor's option
                frame.depth_units = depth_capture.depth_scale
            sensor.on_video_frame(frame)
    for rec_sensor in recording_sensors:
        rec_sensor.stop()
        rec_sensor.close()


# --- from a scene -----------------------------------------------------------------------------------


from fakes.scenes import scene_capture  # noqa: E402  (kept importable from here)


def write_scene_capture(scene: "Scene | str", dest: str | Path, *, frames: int = 1, **kwargs: Any) -> Path:
    """Render ``scene`` and write it as a RealSense recording when ``dest`` ends in .db3 or .bag,
    else as a capture folder. ``kwargs`` go to ``scene_capture``; several frames get new noise each."""
    dest = Path(dest)
    seed = kwargs.pop("seed", 0)
    captures = [scene_capture(scene, seed=seed + k, **kwargs) for k in range(frames)]
    if dest.suffix.lower() in (".db3", ".bag"):
        return write_recording(captures, dest)
    if frames != 1:
        raise ValueError(f"{dest}: a capture folder holds one frame; got frames={frames}")
    return write_capture(captures[0], dest)
