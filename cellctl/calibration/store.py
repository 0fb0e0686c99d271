"""Calibration files: what a calibration found, with an id and a date, and how the config uses them.

``OUT/camera-calibration.json`` (or ``laser-calibration.json``) is the latest result of its kind;
every result is also written once, never to be overwritten, as ``OUT/history/<id>.json``, so the
previous calibrations are all kept and a config can pin one by its id. A config names them in
``frames.calibration`` (one path or a list, relative to the config file); their values replace
``frames.T_flange_camera``, ``frames.T_flange_laser`` and ``laser.focal_length`` before the config is
validated, later files winning. A file made for another cell is refused.

Schema ``cellctl.calibration/1``: ``kind`` ("camera" or "laser"), ``id``, ``date`` (UTC, ISO 8601),
``cell``, and per kind ``T_flange_camera`` (4x4 row-major) or ``T_flange_laser`` and
``focal_length`` (metres), with the residuals that justify them.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.core import geometry
from cellctl.core.errors import ConfigError

SCHEMA = "cellctl.calibration/1"
KINDS = ("camera", "laser")
# what each kind sets in the config: key in the file -> (table, key) in the config
APPLIES: dict[str, dict[str, tuple[str, str]]] = {
    "camera": {"T_flange_camera": ("frames", "T_flange_camera")},
    "laser": {"T_flange_laser": ("frames", "T_flange_laser"), "focal_length": ("laser", "focal_length")},
}


@dataclass(frozen=True)
class Applied:
    """One calibration file a config uses: for the journal of every job run with it."""

    path: str
    kind: str
    id: str
    date: str


def new_id(kind: str, body: dict[str, Any], when: datetime | None = None) -> tuple[str, str]:
    """(id, date): the kind, the UTC time to the second and a hash of the result."""
    when = when or datetime.now(UTC)
    digest = hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).hexdigest()[:6]
    return f"{kind}-{when.strftime('%Y%m%dT%H%M%SZ')}-{digest}", when.strftime("%Y-%m-%dT%H:%M:%SZ")


def write(out_dir: str | Path, kind: str, body: dict[str, Any], cell: str = "", when: datetime | None = None) -> Path:
    """Write ``OUT/<kind>-calibration.json`` and its permanent copy ``OUT/history/<id>.json``."""
    if kind not in KINDS:
        raise ValueError(f"unknown calibration kind {kind!r}")
    out = Path(out_dir)
    (out / "history").mkdir(parents=True, exist_ok=True)
    cal_id, date = new_id(kind, body, when)
    base_id = cal_id
    for n in range(2, 1000):
        data = {"schema": SCHEMA, "kind": kind, "id": cal_id, "date": date, "cell": cell, **body}
        text = json.dumps(data, indent=2, default=_json_default)
        try:
            with open(out / "history" / f"{cal_id}.json", "x") as f:  # never overwrite a kept calibration
                f.write(text)
            break
        except FileExistsError:  # the same result twice within a second
            cal_id = f"{base_id}-{n}"
    current = out / f"{kind}-calibration.json"
    if current.exists():
        try:
            old_id = str(json.loads(current.read_text()).get("id") or "")
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            old_id = ""
        keep = out / "history" / f"{old_id or 'unidentified-' + str(int(current.stat().st_mtime))}.json"
        if not keep.exists():
            shutil.copy2(current, keep)
    tmp = current.with_suffix(".json.tmp")
    tmp.write_text(text)
    os.replace(tmp, current)
    return current


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(f"not JSON: {type(x).__name__}")


def read(path: str | Path, where: str = "") -> dict[str, Any]:
    """A calibration file, checked: schema, kind and the values it sets."""
    path = Path(path)
    at = f"{where}: " if where else ""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{at}{path}: no such calibration file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{at}{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise ConfigError(f"{at}{path}: not a calibration file (schema must be {SCHEMA!r})")
    kind = data.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"{at}{path}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    for key in APPLIES[kind]:
        if key not in data:
            raise ConfigError(f"{at}{path}: a {kind} calibration needs {key!r}")
        value = data[key]
        if key.startswith("T_"):
            T = np.asarray(value, dtype=float) if isinstance(value, list) else None
            if T is None or T.shape != (4, 4) or not geometry.is_rigid(T):
                raise ConfigError(f"{at}{path}: {key} must be a rigid 4x4 matrix, row-major")
        elif isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise ConfigError(f"{at}{path}: {key} must be a number > 0, got {value!r}")
    return data


def apply_calibration_files(raw: dict[str, Any], base_dir: Path, source: str) -> dict[str, Any]:
    """``raw`` config with the values of the files in ``frames.calibration`` put in."""
    frames = raw.get("frames")
    names = frames.get("calibration") if isinstance(frames, dict) else None
    if not names:
        return raw
    if isinstance(names, str):
        names = [names]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"{source}: frames.calibration: must be a file name or a list of them")
    raw = copy.deepcopy(raw)
    cell = (raw.get("cell") or {}).get("id") if isinstance(raw.get("cell"), dict) else None
    for name in names:
        path = resolve(name, base_dir)
        data = read(path, f"{source}: frames.calibration")
        if cell and data.get("cell") and data["cell"] != cell:
            raise ConfigError(f"{source}: frames.calibration: {path} was made for cell {data['cell']!r}, "
                              f"this config is cell {cell!r}")
        for key, (table, field) in APPLIES[data["kind"]].items():
            raw.setdefault(table, {})[field] = data[key]
    return raw


def resolve(name: str, base_dir: Path) -> Path:
    p = Path(name).expanduser()
    return p if p.is_absolute() else base_dir / p


def applied(config, base_dir: Path) -> list[Applied]:
    """The calibration files ``config`` was loaded with (ids for the journal)."""
    out = []
    for name in config.frames.calibration:
        path = resolve(name, base_dir)
        data = read(path)
        out.append(Applied(str(path), data["kind"], str(data["id"]), str(data["date"])))
    return out
