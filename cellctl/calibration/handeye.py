"""Eye-in-hand calibration: ``T_flange_camera`` from robot poses and board poses.

Each station i gives ``A_i = T_base_flange`` (from the robot) and ``C_i = T_camera_board`` (from the
image); the unknown ``X = T_flange_camera`` makes ``A_i X C_i`` the same board-in-base pose for every
station. OpenCV's ``calibrateHandEye`` solves ``A X = X B`` five ways (Tsai, Park, Horaud, Andreff,
Daniilidis); each answer is judged by what it means physically: how far the board-in-base poses it
implies scatter around their mean, over the board's own corners. The best is then refined by least
squares over X and the board-in-base pose together (the same residual, minimised), and kept only if
it is better. The residuals are reported per station in millimetres and degrees and the solve is
refused above the configured limits: a bad station (a robot that had not settled, a misdetection)
shows up as one pose far off the others.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cellctl.calibration.board import Board, cv2_module
from cellctl.calibration.errors import CalibrationError
from cellctl.calibration.rigid import mean_pose
from cellctl.core import geometry

METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")


@dataclass(frozen=True)
class PoseResidual:
    station: str  # the capture's name
    position: float  # metres: this station's board centre from the mean board-in-base pose
    angle: float  # degrees: this station's board rotation from the mean
    corners_rms: float  # metres: RMS over the board's corners of the same deviation


@dataclass(frozen=True, eq=False)
class HandEyeResult:
    T_flange_camera: np.ndarray
    method: str  # the calibrateHandEye method whose answer was kept (refined or not)
    refined: bool
    T_base_board: np.ndarray  # mean board-in-base pose
    residuals: tuple[PoseResidual, ...]
    scores: dict[str, float]  # RMS corner residual (metres) of each method tried, "refined" included
    candidates: dict[str, np.ndarray] = field(default_factory=dict)  # each method's own answer, "refined" included

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean([r.corners_rms**2 for r in self.residuals])))

    @property
    def worst_position(self) -> float:
        return max(r.position for r in self.residuals)

    @property
    def worst_angle(self) -> float:
        return max(r.angle for r in self.residuals)


def board_in_base(T_base_flange: Sequence[np.ndarray], T_camera_board: Sequence[np.ndarray],
                  T_flange_camera: np.ndarray) -> list[np.ndarray]:
    return [A @ T_flange_camera @ C for A, C in zip(T_base_flange, T_camera_board)]


def residuals(T_base_flange, T_camera_board, T_flange_camera, board: Board,
              names: Sequence[str] | None = None) -> tuple[np.ndarray, list[PoseResidual]]:
    """(mean board-in-base pose, per-station residuals) for one candidate ``T_flange_camera``."""
    boards = board_in_base(T_base_flange, T_camera_board, T_flange_camera)
    mean = mean_pose(boards)
    pts = np.vstack([board.corners(), board.centre])
    ref = geometry.transform_points(mean, pts)
    out = []
    for k, B in enumerate(boards):
        p = geometry.transform_points(B, pts)
        dev = np.linalg.norm(p - ref, axis=1)
        R = mean[:3, :3].T @ B[:3, :3]
        angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        out.append(PoseResidual(names[k] if names else f"pose {k}", float(dev[-1]), angle,
                                float(np.sqrt(np.mean(dev[:-1] ** 2)))))
    return mean, out


def _score(res: list[PoseResidual]) -> float:
    return float(np.sqrt(np.mean([r.corners_rms**2 for r in res])))


def _params_to_T(x: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = geometry.rotvec_to_matrix(x[:3])
    T[:3, 3] = x[3:6]
    return T


def refine(T_base_flange, T_camera_board, X0: np.ndarray, board: Board) -> np.ndarray:
    """Least squares over X and the board-in-base pose: the corners' positions in base as each
    station sees them, against the one board."""
    from scipy.optimize import least_squares

    pts = board.corners()
    cam_pts = [geometry.transform_points(C, pts) for C in T_camera_board]
    B0 = mean_pose(board_in_base(T_base_flange, T_camera_board, X0))

    def f(x: np.ndarray) -> np.ndarray:
        X = X0 @ _params_to_T(x[:6])
        B = B0 @ _params_to_T(x[6:])
        ref = geometry.transform_points(B, pts)
        return np.concatenate([(geometry.transform_points(A @ X, p) - ref).ravel()
                               for A, p in zip(T_base_flange, cam_pts)])

    sol = least_squares(f, np.zeros(12), method="lm", xtol=1e-12, ftol=1e-12)
    return X0 @ _params_to_T(sol.x[:6])


def solve(T_base_flange: Sequence[np.ndarray], T_camera_board: Sequence[np.ndarray], board: Board,
          names: Sequence[str] | None = None, methods: Sequence[str] = METHODS) -> HandEyeResult:
    """Every method, each judged by its board-in-base scatter; the best, refined if that helps."""
    cv2 = cv2_module()
    if len(T_base_flange) != len(T_camera_board):
        raise CalibrationError(f"{len(T_base_flange)} robot poses but {len(T_camera_board)} board poses")
    if len(T_base_flange) < 3:
        raise CalibrationError(f"hand-eye calibration needs at least 3 stations, got {len(T_base_flange)}")
    Rg = [np.asarray(A[:3, :3], dtype=np.float64) for A in T_base_flange]
    tg = [np.asarray(A[:3, 3], dtype=np.float64).reshape(3, 1) for A in T_base_flange]
    Rt = [np.asarray(C[:3, :3], dtype=np.float64) for C in T_camera_board]
    tt = [np.asarray(C[:3, 3], dtype=np.float64).reshape(3, 1) for C in T_camera_board]
    candidates: dict[str, np.ndarray] = {}
    for name in methods:
        try:
            R, t = cv2.calibrateHandEye(Rg, tg, Rt, tt, method=getattr(cv2, f"CALIB_HAND_EYE_{name}"))
        except cv2.error:
            continue
        X = np.eye(4)
        X[:3, :3] = R
        X[:3, 3] = np.asarray(t).ravel()
        if np.all(np.isfinite(X)) and geometry.is_rigid(X, tol=1e-3):
            candidates[name] = X
    if not candidates:
        raise CalibrationError("no hand-eye method found a solution: are the stations' rotations all about one axis?")
    scores = {name: _score(residuals(T_base_flange, T_camera_board, X, board)[1]) for name, X in candidates.items()}
    best = min(scores, key=scores.get)
    X = candidates[best]
    refined = False
    try:
        Xr = refine(T_base_flange, T_camera_board, X, board)
        candidates["refined"] = Xr
        scores["refined"] = _score(residuals(T_base_flange, T_camera_board, Xr, board)[1])
        if scores["refined"] < scores[best]:
            X, refined = Xr, True
    except (ValueError, np.linalg.LinAlgError):
        pass
    mean, res = residuals(T_base_flange, T_camera_board, X, board, names)
    return HandEyeResult(X, best, refined, mean, tuple(res), scores, candidates)


def check_limits(result: HandEyeResult, max_residual: float, max_angle: float) -> None:
    """Refuse a calibration whose worst station is off by more than the limits, naming it."""
    for r in result.residuals:
        if r.position > max_residual:
            raise CalibrationError(
                f"{r.station}: board-in-base {r.position * 1000:.2f} mm from the mean of all poses "
                f"(limit calibration.camera.max_residual = {max_residual * 1000:.2f} mm); recapture or drop it")
        if r.angle > max_angle:
            raise CalibrationError(
                f"{r.station}: board-in-base {r.angle:.3f} deg from the mean of all poses "
                f"(limit calibration.camera.max_residual_angle = {max_angle:.3f} deg); recapture or drop it")
