"""Where captures come from offline: capture folders (one, or a folder of them) and RealSense
recordings (``.bag``, ``.db3``) with their ``NAME.pose.json`` sidecars."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from cellctl.core.errors import CaptureError
from cellctl.core.types import Capture
from drivers.capture_folder import read_capture

RECORDING_SUFFIXES = (".bag", ".db3")


def load_captures(paths: Sequence[str | Path]) -> list[Capture]:
    out: list[Capture] = []
    for raw in paths:
        p = Path(raw)
        if p.suffix.lower() in RECORDING_SUFFIXES:
            from drivers.realsense import read_recording

            out.extend(read_recording(p))
        elif p.is_dir() and not (p / "camera.json").exists() and any((c / "camera.json").exists() for c in p.iterdir()):
            out.extend(read_capture(c) for c in sorted(p.iterdir()) if (c / "camera.json").exists())
        elif p.exists():
            out.append(read_capture(p))
        else:
            raise CaptureError(f"{p}: no such capture folder or recording")
    if not out:
        raise CaptureError("no capture given")
    return out
