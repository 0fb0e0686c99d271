"""Capture folders, the plain exchange format of cellctl: ``color.png`` (8-bit RGB), ``depth.png``
(16-bit, 0 = no data) and ``camera.json`` (intrinsics, ``depth_scale`` in metres per unit and
``T_base_camera``, 4x4 row-major, metres). And ``capture://DIR``, a camera that replays them.

Every problem with a folder is reported as one line naming the file and what is wrong with it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.core.errors import CaptureError
from cellctl.core.types import CameraIntrinsics, Capture

CAMERA_KEYS = ("width", "height", "fx", "fy", "ppx", "ppy", "depth_scale", "T_base_camera")


def _read_png(path: Path, what: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise CaptureError(f"{path}: missing ({what})")
    try:
        with Image.open(path) as img:
            img.load()
            if what == "depth":
                if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
                    raise CaptureError(f"{path}: depth must be a 16-bit single-channel PNG, got mode {img.mode}")
                arr = np.asarray(img, dtype=np.int64)
                if arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
                    raise CaptureError(f"{path}: depth values outside 0..65535")
                return arr.astype(np.uint16)
            if img.mode not in ("RGB", "RGBA"):
                raise CaptureError(f"{path}: colour must be an 8-bit RGB PNG, got mode {img.mode}")
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except CaptureError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise CaptureError(f"{path}: not a readable PNG ({exc})") from None


read_png = _read_png  # public: calibration capture folders share the image format


def read_json_object(path: Path, what: str) -> dict[str, Any]:
    """A JSON object from ``path``; ``what`` says what the file is for in the missing-file error."""
    if not path.is_file():
        raise CaptureError(f"{path}: missing ({what})")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CaptureError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: must hold a JSON object")
    return data


def read_camera_json(path: Path) -> dict[str, Any]:
    data = read_json_object(path, "camera intrinsics and pose")
    missing = [k for k in CAMERA_KEYS if k not in data]
    if missing:
        raise CaptureError(f"{path}: missing key {missing[0]!r} (needs {', '.join(CAMERA_KEYS)})")
    return data


def parse_T(value: Any, where: str) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: T_base_camera must be a 4x4 list of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CaptureError(f"{where}: T_base_camera must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise CaptureError(f"{where}: T_base_camera is not a rigid transform")
    return T


def intrinsics_from(data: dict[str, Any], where: str) -> tuple[CameraIntrinsics, float]:
    try:
        intr = CameraIntrinsics(
            width=int(data["width"]), height=int(data["height"]),
            fx=float(data["fx"]), fy=float(data["fy"]), ppx=float(data["ppx"]), ppy=float(data["ppy"]),
        )
        scale = float(data["depth_scale"])
    except (TypeError, ValueError) as exc:
        raise CaptureError(f"{where}: intrinsics must be numbers ({exc})") from None
    if intr.width <= 0 or intr.height <= 0 or intr.fx <= 0 or intr.fy <= 0:
        raise CaptureError(f"{where}: width, height, fx and fy must be > 0")
    if not (0 < scale < 1):
        raise CaptureError(f"{where}: depth_scale must be metres per unit (0 < scale < 1), got {scale}")
    return intr, scale


def read_capture(folder: str | Path) -> Capture:
    folder = Path(folder)
    if not folder.is_dir():
        raise CaptureError(f"{folder}: not a capture folder (expected color.png, depth.png, camera.json)")
    cam_path = folder / "camera.json"
    data = read_camera_json(cam_path)
    intr, scale = intrinsics_from(data, str(cam_path))
    T = parse_T(data["T_base_camera"], str(cam_path))
    color = _read_png(folder / "color.png", "colour")
    depth = _read_png(folder / "depth.png", "depth")
    for name, arr in (("color.png", color), ("depth.png", depth)):
        if arr.shape[:2] != (intr.height, intr.width):
            raise CaptureError(
                f"{folder / name}: image is {arr.shape[1]}x{arr.shape[0]}, camera.json says {intr.width}x{intr.height}"
            )
    meta = {k: v for k, v in data.items() if k not in CAMERA_KEYS}
    return Capture(color=color, depth=depth, intrinsics=intr, depth_scale=scale, T_base_camera=T,
                   source=str(folder), meta=meta)


def write_capture(capture: Capture, folder: str | Path) -> Path:
    from PIL import Image

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(capture.color, dtype=np.uint8), mode="RGB").save(folder / "color.png")
    Image.fromarray(np.ascontiguousarray(capture.depth, dtype=np.uint16)).save(folder / "depth.png")
    i = capture.intrinsics
    data = {
        "width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "ppx": i.ppx, "ppy": i.ppy,
        "depth_scale": capture.depth_scale,
        "T_base_camera": np.asarray(capture.T_base_camera, dtype=float).tolist(),
        **{k: v for k, v in capture.meta.items() if isinstance(v, (str, int, float, bool, list, dict))},
    }
    (folder / "camera.json").write_text(json.dumps(data, indent=2))
    return folder


class CaptureFolderCamera:
    """``capture://DIR``: replays a capture folder, or each subfolder of DIR in turn, as frames."""

    Options = None

    def __init__(self, url, options, ctx) -> None:
        self.root = ctx.resolve(url.target)
        self._next = 0

    def _folders(self) -> list[Path]:
        if (self.root / "camera.json").is_file():
            return [self.root]
        subs = sorted(p for p in self.root.iterdir() if (p / "camera.json").is_file()) if self.root.is_dir() else []
        if not subs:
            raise CaptureError(f"{self.root}: no capture folder here (expected camera.json in it or its subfolders)")
        return subs

    def connect(self) -> None:
        self._folders()

    def close(self) -> None:
        pass

    def capture(self, T_base_camera: np.ndarray | None, timeout: float) -> Capture:
        folders = self._folders()
        folder = folders[self._next % len(folders)]
        self._next += 1
        return read_capture(folder)
