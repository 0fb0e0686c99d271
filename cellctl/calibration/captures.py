"""Calibration capture folders: color.png, depth.png and camera.json as for any capture, except that
camera.json carries the robot's ``T_base_flange`` at that capture (4x4 row-major, metres) in place
of ``T_base_camera``: the camera's pose is what the calibration finds out.

A folder of such folders is one recorded calibration session; ``cellctl calibrate camera --from``
solves it again at any time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellctl.core import geometry
from cellctl.core.errors import CaptureError
from cellctl.core.types import Capture
from drivers.capture_folder import intrinsics_from, read_json_object, read_png, write_capture

POSE_KEY = "T_base_flange"
NEEDS = ("width", "height", "fx", "fy", "ppx", "ppy", "depth_scale", POSE_KEY)


@dataclass(frozen=True, eq=False)
class StationCapture:
    """One calibration station: the frame and where the robot's flange was."""

    name: str
    capture: Capture  # its T_base_camera is the nominal guess (T_base_flange @ nominal), unused by the solve
    T_base_flange: np.ndarray


def _rigid(value, where: str) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: {POSE_KEY} must be a 4x4 list of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not geometry.is_rigid(T, tol=1e-3):
        raise CaptureError(f"{where}: {POSE_KEY} must be a rigid 4x4 transform, row-major")
    return T


def read_station(folder: str | Path) -> StationCapture:
    folder = Path(folder)
    cam = folder / "camera.json"
    data = read_json_object(cam, "camera intrinsics and the robot's flange pose")
    missing = [k for k in NEEDS if k not in data]
    if missing:
        hint = " (a calibration capture carries T_base_flange, not T_base_camera)" if missing[0] == POSE_KEY else ""
        raise CaptureError(f"{cam}: missing key {missing[0]!r}{hint}")
    intr, scale = intrinsics_from(data, str(cam))
    T = _rigid(data[POSE_KEY], str(cam))
    color = read_png(folder / "color.png", "colour")
    depth = read_png(folder / "depth.png", "depth")
    for name, arr in (("color.png", color), ("depth.png", depth)):
        if arr.shape[:2] != (intr.height, intr.width):
            raise CaptureError(f"{folder / name}: image is {arr.shape[1]}x{arr.shape[0]}, "
                               f"camera.json says {intr.width}x{intr.height}")
    meta = {k: v for k, v in data.items() if k not in NEEDS}
    capture = Capture(color=color, depth=depth, intrinsics=intr, depth_scale=scale, T_base_camera=np.eye(4),
                      source=str(folder), meta=meta)
    return StationCapture(folder.name, capture, T)


def read_session(root: str | Path) -> list[StationCapture]:
    """Every calibration capture folder directly under ``root``, in name order."""
    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"{root}: not a folder of calibration captures")
    folders = sorted(p for p in root.iterdir() if (p / "camera.json").is_file())
    if not folders:
        raise CaptureError(f"{root}: no calibration capture here (expected subfolders with camera.json)")
    return [read_station(f) for f in folders]


def write_station(capture: Capture, T_base_flange: np.ndarray, folder: str | Path) -> Path:
    """A capture folder whose camera.json carries ``T_base_flange`` instead of ``T_base_camera``."""
    folder = write_capture(capture, folder)
    cam = folder / "camera.json"
    data = json.loads(cam.read_text())
    data.pop("T_base_camera", None)
    data[POSE_KEY] = np.asarray(T_base_flange, dtype=float).tolist()
    cam.write_text(json.dumps(data, indent=2))
    return folder
