"""The camera calibration from a recorded session: detect the board at every station, estimate its
pose, solve hand-eye, judge the residuals, and the body of the calibration file.

The same function serves the offline CLI (``cellctl calibrate camera --from DIR``) and the supervised
run on a cell, which records exactly such a session first (docs/calibration.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellctl.calibration import handeye
from cellctl.calibration.board import Board, BoardPose, board_pose, detect
from cellctl.calibration.captures import StationCapture
from cellctl.calibration.errors import CalibrationError
from cellctl.core import geometry


@dataclass(frozen=True)
class Station:
    name: str
    corners: int
    used: bool
    why: str = ""  # why a station was left out
    reprojection_px: float = 0.0
    depth_points: int = 0
    plane_rms: float = 0.0


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    result: handeye.HandEyeResult
    stations: tuple[Station, ...]
    board: Board
    nominal: np.ndarray | None  # the config's T_flange_camera before, for the change it makes

    @property
    def T_flange_camera(self) -> np.ndarray:
        return self.result.T_flange_camera

    def change(self) -> tuple[float, float] | None:
        """(metres, degrees) from the nominal T_flange_camera to the calibrated one."""
        if self.nominal is None:
            return None
        dp, da = geometry.pose_distance(geometry.matrix_to_pose(self.nominal), geometry.matrix_to_pose(self.T_flange_camera))
        return dp, float(np.degrees(da))

    def body(self) -> dict[str, Any]:
        """What the calibration file holds besides id, date and cell."""
        r = self.result
        change = self.change()
        return {
            "T_flange_camera": _rows(r.T_flange_camera),
            "method": r.method,
            "refined": r.refined,
            "method_scores_mm": {k: round(v * 1000, 4) for k, v in r.scores.items()},
            "board": {"squares": list(self.board.squares), "square_size": self.board.square_size,
                      "marker_size": self.board.marker_size, "dictionary": self.board.dictionary},
            "T_base_board": _rows(r.T_base_board),
            "residuals": [{"station": p.station, "position_mm": round(p.position * 1000, 4),
                           "angle_deg": round(p.angle, 5), "corners_rms_mm": round(p.corners_rms * 1000, 4)}
                          for p in r.residuals],
            "board_in_base_spread": {"rms_mm": round(r.rms * 1000, 4), "worst_position_mm": round(r.worst_position * 1000, 4),
                                     "worst_angle_deg": round(r.worst_angle, 5)},
            "stations": [{"name": s.name, "corners": s.corners, "used": s.used, "why": s.why,
                          "reprojection_px": round(s.reprojection_px, 4), "depth_points": s.depth_points,
                          "plane_rms_mm": round(s.plane_rms * 1000, 4)} for s in self.stations],
            "change_from_nominal": None if change is None else {"mm": round(change[0] * 1000, 4),
                                                                "deg": round(change[1], 5)},
        }


def _rows(T: np.ndarray) -> list[list[float]]:
    return [[round(float(x), 9) for x in row] for row in np.asarray(T)]


def board_poses(board: Board, stations: Sequence[StationCapture], refine_with_depth: bool = True,
                min_corners: int = 10) -> tuple[list[StationCapture], list[BoardPose], list[Station]]:
    """Detect and estimate the board at each station; stations without a usable view are kept
    in the record with the reason and left out of the solve."""
    used, poses, record = [], [], []
    for st in stations:
        det = detect(board, st.capture.color)
        try:
            bp = board_pose(board, det, st.capture, refine_with_depth, min_corners)
        except CalibrationError as exc:
            record.append(Station(st.name, len(det.ids), False, str(exc)))
            continue
        used.append(st)
        poses.append(bp)
        record.append(Station(st.name, bp.corners, True, "", bp.reprojection_px, bp.depth_points, bp.plane_rms))
    return used, poses, record


def calibrate(board: Board, stations: Sequence[StationCapture], params, nominal: np.ndarray | None = None) -> CameraCalibration:
    """Solve a session; ``params`` is the config's ``calibration.camera`` table. Refused (by name)
    with too few usable stations or a residual above its limit."""
    used, poses, record = board_poses(board, stations, params.refine_with_depth, params.min_corners)
    if len(used) < params.min_poses:
        skipped = "; ".join(f"{s.name}: {s.why}" for s in record if not s.used)[:400]
        raise CalibrationError(f"the board was usable in {len(used)} of {len(stations)} captures, "
                               f"calibration.camera.min_poses is {params.min_poses} ({skipped})")
    result = handeye.solve([s.T_base_flange for s in used], [p.T_camera_board for p in poses], board,
                           [s.name for s in used])
    handeye.check_limits(result, params.max_residual, params.max_residual_angle)
    return CameraCalibration(result, tuple(record), board, nominal)
