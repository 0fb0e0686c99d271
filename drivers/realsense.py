"""Intel RealSense cameras through pyrealsense2: a live camera chosen by serial number
(``realsense://SERIAL``) or a recording played back (``realsense+file://capture.db3`` or ``.bag``).

Both go through one ``rs.pipeline``, so the code that tests run on recordings is the code that runs on
the cell. Depth comes out aligned to colour at the colour stream's resolution, so every pixel has RGB
and depth; depth scale and intrinsics are read from the device or the recording, never assumed.

A recording does not know where the robot held the camera: that pose lives in a sidecar
``NAME.pose.json`` next to ``NAME.db3`` (``{"T_base_camera": [[...4x4...]]}``). See docs/camera.md.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field

from cellctl.core.errors import (
    CaptureError,
    CellError,
    ConfigError,
    DeviceTimeout,
    DeviceUnavailable,
)
from cellctl.core.types import CameraIntrinsics, Capture
from drivers.capture_folder import parse_T, read_json_object
from drivers.registry import require

_log = structlog.get_logger(__name__)

RECORDING_SUFFIXES = (".db3", ".bag")
_POLL_S = 0.05  # slice of a capture's wait, so the end of a recording is noticed without the full timeout


class EndOfRecording(CaptureError):
    """A recording has no frame left."""


# --- pose sidecars --------------------------------------------------------------------------------


def sidecar_path(recording: str | Path) -> Path:
    """``capture.db3`` -> ``capture.pose.json``."""
    return Path(recording).with_suffix(".pose.json")


def read_pose_sidecar(recording: str | Path) -> np.ndarray:
    path = sidecar_path(recording)
    data = read_json_object(path, f"camera pose of {Path(recording).name}: {{\"T_base_camera\": 4x4}}")
    if "T_base_camera" not in data:
        raise CaptureError(f"{path}: missing key 'T_base_camera'")
    return parse_T(data["T_base_camera"], str(path))


def write_pose_sidecar(recording: str | Path, T_base_camera: np.ndarray) -> Path:
    path = sidecar_path(recording)
    T = parse_T(np.asarray(T_base_camera, dtype=float).tolist(), str(path))
    path.write_text(json.dumps({"T_base_camera": T.tolist()}, indent=2) + "\n")
    return path


def float32_value(x: float) -> float:
    """The shortest decimal that a float32 from librealsense stands for: 0.00025 is stored as
    0.0002500000118743628 and comes back as 0.00025, so scales and intrinsics compare as written."""
    return float(str(np.float32(x)))


# --- colour ---------------------------------------------------------------------------------------


def _rgb(rs: Any, frame: Any, source: str) -> np.ndarray:
    fmt = frame.get_profile().format()
    if fmt == rs.format.yuyv:
        frame = rs.yuy_decoder().process(frame)
        fmt = frame.get_profile().format()
    data = np.asanyarray(frame.get_data())
    if fmt == rs.format.rgb8:
        return data.copy()
    if fmt == rs.format.bgr8:
        return np.ascontiguousarray(data[..., ::-1])
    if fmt == rs.format.rgba8:
        return np.ascontiguousarray(data[..., :3])
    if fmt == rs.format.bgra8:
        return np.ascontiguousarray(data[..., 2::-1])
    if fmt == rs.format.y8:
        return np.repeat(data[..., None], 3, axis=2)
    raise CaptureError(f"{source}: colour format {fmt} is not supported (rgb8, bgr8, rgba8, bgra8, y8, yuyv are)")


def _same_geometry(a: Any, b: Any) -> bool:
    return (a.width, a.height, a.fx, a.fy, a.ppx, a.ppy, a.model, list(a.coeffs)) == (
        b.width, b.height, b.fx, b.fy, b.ppx, b.ppy, b.model, list(b.coeffs)
    )


def _preset_key(name: str) -> str:
    return name.strip().lower().replace(" ", "_").replace("-", "_")


def _reason(exc: Exception) -> str:
    """librealsense's message, less its 'Failed to resolve request...' preamble, on one line."""
    text = " ".join(str(exc).split())
    return text.split("Reason: ", 1)[-1]


# --- the camera -----------------------------------------------------------------------------------


class RealSenseCamera:
    """A RealSense camera or recording as a DepthCamera. Nothing touches the SDK before connect()."""

    class Options(BaseModel):
        """``[driver.camera]`` for realsense:// and realsense+file://; sizes are (width, height)."""

        model_config = ConfigDict(extra="forbid", frozen=True)
        CELL_SETTINGS: ClassVar = {"width": "camera.width", "height": "camera.height"}

        width: int = Field(1024, gt=0)  # live: the colour size when color_size is not given ([camera] width)
        height: int = Field(768, gt=0)  # ([camera] height)
        depth_size: tuple[int, int] | None = None  # live: depth stream; None = the camera's default
        color_size: tuple[int, int] | None = None  # live: colour stream = capture size; None = [camera] width, height
        fps: int = Field(30, gt=0)  # live
        preset: str | None = None  # live: depth visual preset by name, e.g. "high_accuracy"; None = as the camera is
        warmup_frames: int = Field(10, ge=0)  # live: framesets dropped after start while auto-exposure settles
        connect_timeout: float = Field(5.0, gt=0)  # live: seconds to the first frameset after start
        align: Literal["auto", "always"] = "auto"  # auto: skip rs.align when depth is already registered to colour

    def __init__(self, url, options: "RealSenseCamera.Options | None", ctx) -> None:
        self.options = options or RealSenseCamera.Options()
        self.file: Path | None = None
        self.serial = ""
        self._default_size: tuple[int, int] | None = None
        if url.scheme == "realsense+file":
            self.file = ctx.resolve(url.target)
        else:
            self.serial = url.target
            if not self.serial:
                raise ConfigError(
                    f"{url.raw}: give the camera's serial number, e.g. realsense://f1230450 (rs-enumerate-devices lists them)"
                )
            self._default_size = (self.options.width, self.options.height)
        self._init_state()

    @classmethod
    def from_recording(cls, path: str | Path, options: "RealSenseCamera.Options | None" = None) -> "RealSenseCamera":
        """A playback camera without a cell config, for offline tools (``cellctl plan --capture``)."""
        cam = cls.__new__(cls)
        cam.options = options or RealSenseCamera.Options()
        cam.file = Path(path)
        cam.serial = ""
        cam._default_size = None
        cam._init_state()
        return cam

    def _init_state(self) -> None:
        self.source = str(self.file) if self.file is not None else f"realsense://{self.serial}"
        self._lock = threading.Lock()
        self._pyrealsense: Any = None
        self._pipeline: Any = None
        self._started = False
        self._resumer: threading.Thread | None = None
        self._playback: Any = None
        self._align: Any = None
        self._T_file: np.ndarray | None = None
        self._frames_read = 0
        self.intrinsics: CameraIntrinsics | None = None
        self.depth_scale: float | None = None
        self.alignment = ""
        self._meta: dict[str, object] = {}

    # -- connect ----------------------------------------------------------------------------------

    def connect(self) -> None:
        with self._lock:
            if self._pipeline is not None:
                return
            try:
                self._open()
            except BaseException as exc:
                self._release()
                if not isinstance(exc, CellError):
                    raise
                # the traceback's frames hold pipeline and context objects, and with them a socket
                exc.__context__ = exc.__cause__ = None
                raise exc.with_traceback(None)  # noqa: B904 (re-raised as it was, its chain cut on purpose)
            _log.info(
                "camera connected", source=self.source, intrinsics=self.intrinsics, depth_scale=self.depth_scale,
                alignment=self.alignment,
            )

    def _open(self) -> None:
        """Start streaming; every SDK object is kept on self, so _release() can drop them all."""
        if self.file is not None:
            self._check_file()
        rs = self._pyrealsense = require("pyrealsense2")
        self._pipeline = rs.pipeline()
        profile = self._start(rs, self._pipeline)
        self._started = True
        self._read_geometry(rs, profile)
        if self.file is None:
            self._warm_up()

    def _check_file(self) -> None:
        assert self.file is not None
        if self.file.suffix.lower() not in RECORDING_SUFFIXES:
            raise CaptureError(f"{self.file}: not a RealSense recording (expected a .db3 or .bag file)")
        if not self.file.is_file():
            raise CaptureError(f"{self.file}: missing (RealSense recording)")
        self._T_file = read_pose_sidecar(self.file)

    def _start(self, rs: Any, pipeline: Any) -> Any:
        cfg = rs.config()
        if self.file is not None:
            cfg.enable_device_from_file(str(self.file), repeat_playback=False)
            try:
                profile = cfg.resolve(pipeline)
            except RuntimeError as exc:
                raise CaptureError(f"{self.file}: not a readable RealSense recording ({_reason(exc)})") from None
            kinds = {s.stream_type() for s in profile.get_streams()}
            for kind, name in ((rs.stream.depth, "depth"), (rs.stream.color, "colour")):
                if kind not in kinds:
                    held = ", ".join(sorted(str(k).split(".")[-1] for k in kinds)) or "nothing"
                    raise CaptureError(f"{self.file}: the recording has no {name} stream (it holds: {held})")
            # Not real time, so no frame is dropped; paused until start() has started every sensor,
            # else the reader can meet a frame of a sensor not yet started and end the playback
            # (2.59 then always loses the first frame of a .bag, now and then frames of a .db3).
            self._playback = profile.get_device().as_playback()
            self._playback.set_real_time(False)
            self._playback.pause()
        else:
            self._find_device(rs)
            o = self.options
            dw, dh = o.depth_size or (0, 0)
            cw, ch = o.color_size or self._default_size or (0, 0)
            cfg.enable_device(self.serial)
            cfg.enable_stream(rs.stream.depth, 0, dw, dh, rs.format.z16, o.fps)
            cfg.enable_stream(rs.stream.color, 0, cw, ch, rs.format.rgb8, o.fps)
            try:
                profile = cfg.resolve(pipeline)
            except RuntimeError as exc:
                depth = f"{dw}x{dh}" if o.depth_size else "default-size"
                raise DeviceUnavailable(
                    f"{self.source}: cannot stream {depth} z16 depth and {cw}x{ch} rgb8 colour at {o.fps} fps "
                    f"({_reason(exc)})", device="camera",
                ) from None
            if o.preset is not None:
                self._apply_preset(rs, profile.get_device().first_depth_sensor(), o.preset)
        try:
            profile = pipeline.start(cfg)
        except RuntimeError as exc:
            if self.file is not None:
                raise CaptureError(f"{self.file}: cannot play the recording ({_reason(exc)})") from None
            raise DeviceUnavailable(f"{self.source}: cannot start streaming ({_reason(exc)})", device="camera") from None
        if self._playback is not None:
            # resume() waits until the reader's queue drains, and now and then that needs frames to be
            # taken (10 s stalls, seen about once in 50 starts): resume on a thread that capture() joins.
            self._resumer = threading.Thread(target=self._playback.resume, name="realsense-resume", daemon=True)
            self._resumer.start()
        return profile

    def _find_device(self, rs: Any) -> None:
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if self.serial not in serials:
            found = ", ".join(serials) if serials else "none (check USB and udev rules: docs/camera.md)"
            raise DeviceUnavailable(
                f"no RealSense camera with serial {self.serial} is connected; connected: {found}", device="camera"
            )

    def _apply_preset(self, rs: Any, sensor: Any, name: str) -> None:
        opt = rs.option.visual_preset
        if not sensor.supports(opt):
            raise ConfigError(f"driver.camera.preset: {self.source} has no visual presets")
        rng = sensor.get_option_range(opt)
        presets = {
            _preset_key(sensor.get_option_value_description(opt, v)): v
            for v in range(int(rng.min), int(rng.max) + 1)
        }
        if _preset_key(name) not in presets:
            raise ConfigError(f"driver.camera.preset: {name!r} is not a preset of {self.source}; it has: {', '.join(presets)}")
        sensor.set_option(opt, presets[_preset_key(name)])

    def _read_geometry(self, rs: Any, profile: Any) -> None:
        depth_profile = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        color_profile = profile.get_stream(rs.stream.color).as_video_stream_profile()
        d_intr, c_intr = depth_profile.get_intrinsics(), color_profile.get_intrinsics()
        extr = depth_profile.get_extrinsics_to(color_profile)
        registered = (
            _same_geometry(d_intr, c_intr)
            and np.allclose(np.reshape(extr.rotation, (3, 3)), np.eye(3), atol=1e-6)
            and np.allclose(extr.translation, 0.0, atol=1e-6)
        )
        # On identical geometry rs.align is not the identity: it maps each depth pixel's top-left
        # corner and truncates, so float32 rounding moves a few percent of the pixels one row or column
        # up or left, leaving holes behind them (tests/drivers/test_realsense.py shows it).
        if registered and self.options.align == "auto":
            self._align, self.alignment = None, "registered"
        else:
            self._align, self.alignment = rs.align(rs.stream.color), "rs.align"
        self.intrinsics = CameraIntrinsics(
            width=c_intr.width, height=c_intr.height,
            fx=float32_value(c_intr.fx), fy=float32_value(c_intr.fy),
            ppx=float32_value(c_intr.ppx), ppy=float32_value(c_intr.ppy),
        )
        device = profile.get_device()
        self.depth_scale = float32_value(device.first_depth_sensor().get_depth_scale())
        info = {
            key: device.get_info(getattr(rs.camera_info, key))
            for key in ("name", "serial_number", "firmware_version")
            if device.supports(getattr(rs.camera_info, key))
        }
        self._meta = {"device": info.get("name", ""), "serial": info.get("serial_number", ""), "alignment": self.alignment}
        if "firmware_version" in info:
            self._meta["firmware"] = info["firmware_version"]
        if any(c != 0 for c in c_intr.coeffs):
            self._meta["distortion"] = {"model": str(c_intr.model).split(".")[-1], "coeffs": [float(c) for c in c_intr.coeffs]}
            _log.warning("colour stream has lens distortion; captures carry pinhole intrinsics only",
                         source=self.source, model=str(c_intr.model), coeffs=list(c_intr.coeffs))

    def _warm_up(self) -> None:
        for _ in range(self.options.warmup_frames):
            ok, _frames = self._pipeline.try_wait_for_frames(int(self.options.connect_timeout * 1000))
            if not ok:
                raise DeviceTimeout(
                    f"{self.source}: no frames within {self.options.connect_timeout:g} s of starting "
                    "(is it on a USB 3 port? see docs/camera.md)", device="camera",
                )

    # -- capture ----------------------------------------------------------------------------------

    def capture(self, T_base_camera: np.ndarray | None, timeout: float) -> Capture:
        with self._lock:
            if self._pipeline is None:
                raise DeviceUnavailable(f"{self.source}: not connected", device="camera")
            if self._T_file is not None:
                T = self._T_file
            elif T_base_camera is None:
                raise CaptureError(f"{self.source}: a live capture needs T_base_camera (the robot's pose); none was given")
            else:
                T = parse_T(np.asarray(T_base_camera, dtype=float).tolist(), self.source)
            frames = self._next_frameset(timeout)
            return self._to_capture(frames, T)

    def _next_frameset(self, timeout: float) -> Any:
        rs = self._pyrealsense
        deadline = time.monotonic() + timeout
        while True:
            # read before waiting: once playback has stopped, its last frameset is already queued
            ended = self._playback is not None and self._playback.current_status() == rs.playback_status.stopped
            wait = max(0.0, min(_POLL_S, deadline - time.monotonic()))
            ok, frames = self._pipeline.try_wait_for_frames(max(1, int(wait * 1000)))
            if ok and frames.get_depth_frame() and frames.get_color_frame():
                self._frames_read += 1
                self._join_resumer(0.5)
                return frames
            if ended and not ok:
                self._join_resumer(0.5)
                if self._frames_read:
                    raise EndOfRecording(f"{self.file}: end of recording after {self._frames_read} frame(s)")
                hint = " (pyrealsense2 2.59 plays nothing from a one-frame .bag: record two or more)"
                raise EndOfRecording(
                    f"{self.file}: the recording holds no frame with both depth and colour"
                    + (hint if self.file is not None and self.file.suffix.lower() == ".bag" else "")
                )
            if time.monotonic() >= deadline:
                hint = "" if self.file is not None else " (is it on a USB 3 port? see docs/camera.md)"
                raise DeviceTimeout(
                    f"{self.source}: no frame with depth and colour within {timeout:g} s{hint}", device="camera"
                )

    def _join_resumer(self, timeout: float) -> None:
        if self._resumer is not None:
            self._resumer.join(timeout)
            if not self._resumer.is_alive():
                self._resumer = None

    def _to_capture(self, frames: Any, T_base_camera: np.ndarray) -> Capture:
        rs = self._pyrealsense
        if self._align is not None:
            frames = self._align.process(frames)
        depth_frame, color_frame = frames.get_depth_frame(), frames.get_color_frame()
        depth = np.asanyarray(depth_frame.get_data()).copy()  # copies: the frames go back to librealsense's pool
        color = _rgb(rs, color_frame, self.source)
        intr = self.intrinsics
        assert intr is not None and self.depth_scale is not None
        if depth.shape != (intr.height, intr.width) or color.shape != (intr.height, intr.width, 3):
            raise CaptureError(
                f"{self.source}: depth {depth.shape[1]}x{depth.shape[0]} and colour {color.shape[1]}x{color.shape[0]} "
                f"do not match the colour stream's {intr.width}x{intr.height}"
            )
        meta = {
            **self._meta,
            "frame_number": int(color_frame.get_frame_number()),
            "timestamp_ms": float(color_frame.get_timestamp()),
        }
        return Capture(color=color, depth=depth, intrinsics=intr, depth_scale=self.depth_scale,
                       T_base_camera=np.array(T_base_camera, dtype=float), source=self.source, meta=meta)

    # -- close ------------------------------------------------------------------------------------

    def close(self) -> None:
        with self._lock:
            self._release()

    def _release(self) -> None:
        """Stop streaming and drop every SDK object, so librealsense lets go of its threads, the file
        and its device-watcher socket."""
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None and self._started:
            pipeline.stop()
        self._join_resumer(11.0)  # librealsense gives up waiting after 10 s
        self._started = False
        self._playback = None
        self._align = None
        self._frames_read = 0


def read_recording(
    path: str | Path,
    options: RealSenseCamera.Options | None = None,
    *,
    max_frames: int | None = None,
    timeout: float = 5.0,
) -> list[Capture]:
    """Every frame of a recording (up to ``max_frames``) as Captures, posed by its sidecar."""
    cam = RealSenseCamera.from_recording(path, options)
    cam.connect()
    captures: list[Capture] = []
    try:
        while max_frames is None or len(captures) < max_frames:
            try:
                captures.append(cam.capture(None, timeout))
            except EndOfRecording:
                if not captures:
                    raise
                break
    finally:
        cam.close()
    return captures
