"""The ChArUco board: its geometry, detection in a colour image, and its pose in the camera frame.

The board frame is OpenCV's: origin at the outer corner of the first chessboard square, x along the
columns, y along the rows, z into the board (away from a camera that faces it). The pose comes from
the sub-pixel corners by PnP; with the aligned depth, the board's plane is then taken from the
depth pixels on it (thousands of them, so 0.5 mm sensor noise averages out) and each corner is the
intersection of its pixel ray with that plane: PnP's weak directions (distance, and tilt about the
image axes) come from depth, its strong ones (across the image) from the corners.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from cellctl.calibration.errors import CalibrationError
from cellctl.calibration.rigid import fit_plane, kabsch
from cellctl.core import geometry
from cellctl.core.types import CameraIntrinsics, Capture


@dataclass(frozen=True)
class Board:
    squares: tuple[int, int]  # columns, rows
    square_size: float  # metres
    marker_size: float  # metres
    dictionary: str  # OpenCV's name, e.g. "DICT_5X5_100"

    @classmethod
    def from_config(cls, section) -> "Board":
        return cls(tuple(section.squares), float(section.square_size), float(section.marker_size), section.dictionary)

    @property
    def size(self) -> tuple[float, float]:
        """Width and height of the chessboard area, metres."""
        return self.squares[0] * self.square_size, self.squares[1] * self.square_size

    @property
    def centre(self) -> np.ndarray:
        w, h = self.size
        return np.array([w / 2, h / 2, 0.0])

    def corners(self) -> np.ndarray:
        """Inner chessboard corners (ChArUco corner ids in order), board frame, (N, 3)."""
        cols, rows = self.squares
        j, i = np.meshgrid(np.arange(1, rows), np.arange(1, cols), indexing="ij")
        return np.stack([i.ravel() * self.square_size, j.ravel() * self.square_size, np.zeros(i.size)], axis=1)

    def outline(self) -> np.ndarray:
        """The chessboard area's four outer corners, board frame, (4, 3)."""
        w, h = self.size
        return np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], dtype=float)


def cv2_module():
    try:
        import cv2
    except ImportError as exc:
        raise CalibrationError(f"camera calibration needs the Python package opencv-python-headless ({exc})") from None
    if not hasattr(cv2, "aruco") or not hasattr(cv2, "calibrateHandEye"):
        raise CalibrationError(f"OpenCV {cv2.__version__} lacks the aruco module or calibrateHandEye "
                               "(5.0.* wheels do): install opencv-python-headless>=4.8,!=5.0.*")
    return cv2


@lru_cache(maxsize=8)
def cv_board(board: Board):
    cv2 = cv2_module()
    code = getattr(cv2.aruco, board.dictionary, None)
    if code is None:
        raise CalibrationError(f"calibration.board.dictionary: OpenCV has no dictionary {board.dictionary!r}")
    dictionary = cv2.aruco.getPredefinedDictionary(code)
    return cv2.aruco.CharucoBoard(tuple(board.squares), board.square_size, board.marker_size, dictionary)


def camera_matrix(i: CameraIntrinsics) -> np.ndarray:
    return np.array([[i.fx, 0.0, i.ppx], [0.0, i.fy, i.ppy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class Detection:
    ids: np.ndarray  # (N,) ChArUco corner ids
    pixels: np.ndarray  # (N, 2) sub-pixel corner positions (u, v)
    markers: int  # ArUco markers found


def detect(board: Board, color: np.ndarray) -> Detection:
    """ChArUco corners in an RGB image, refined to sub-pixel; empty when the board is not seen."""
    cv2 = cv2_module()
    gray = cv2.cvtColor(np.ascontiguousarray(color, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    detector = cv2.aruco.CharucoDetector(cv_board(board))
    corners, ids, _, marker_ids = detector.detectBoard(gray)
    markers = 0 if marker_ids is None else len(marker_ids)
    if corners is None or ids is None or len(ids) == 0:
        return Detection(np.zeros(0, dtype=int), np.zeros((0, 2)), markers)
    px = np.asarray(corners, dtype=np.float32).reshape(-1, 1, 2)
    # a window well inside one square: half the smallest distance between detected corners
    if len(px) > 1:
        d = np.linalg.norm(px[:, 0, None, :] - px[None, :, 0, :], axis=-1)
        d[d == 0] = np.inf
        half = int(np.clip(np.min(d) * 0.08, 2, 6))
    else:
        half = 3
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    px = cv2.cornerSubPix(gray, px, (half, half), (-1, -1), criteria)
    return Detection(np.asarray(ids, dtype=int).ravel(), px.reshape(-1, 2).astype(float), markers)


@dataclass(frozen=True, eq=False)
class BoardPose:
    T_camera_board: np.ndarray  # (4, 4)
    corners: int
    reprojection_px: float  # RMS of the corners' reprojection error, pixels
    depth_points: int  # depth pixels the plane was fitted to (0: PnP only)
    plane_rms: float  # metres, depth pixels off the fitted plane


def _deproject(i: CameraIntrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.stack([(u - i.ppx) / i.fx, (v - i.ppy) / i.fy, np.ones_like(u)], axis=-1)


def board_pose(board: Board, detection: Detection, capture: Capture, refine_with_depth: bool = True,
               min_corners: int = 10) -> BoardPose:
    """The board's pose in the camera frame from one detection (and the capture's aligned depth)."""
    cv2 = cv2_module()
    where = capture.source or "capture"
    if len(detection.ids) < min_corners:
        raise CalibrationError(f"{where}: {len(detection.ids)} board corners found, needs {min_corners}")
    obj = board.corners()[detection.ids]
    img = detection.pixels
    K = camera_matrix(capture.intrinsics)
    dist = np.zeros(5)
    ok, rvec, tvec = cv2.solvePnP(obj.astype(np.float64), img.astype(np.float64), K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError(f"{where}: PnP found no board pose from {len(obj)} corners")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    reproj = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    if not refine_with_depth:
        return BoardPose(T, len(obj), reproj, 0, 0.0)

    # depth pixels inside the detected corners' hull, shrunk a little off the corners themselves
    hull = cv2.convexHull(img.astype(np.float32)).reshape(-1, 2)
    centre = hull.mean(axis=0)
    hull = centre + 0.92 * (hull - centre)
    i = capture.intrinsics
    u0, v0 = np.floor(hull.min(axis=0)).astype(int)
    u1, v1 = np.ceil(hull.max(axis=0)).astype(int)
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, i.width - 1), min(v1, i.height - 1)
    vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
    inside = np.zeros(uu.shape, dtype=np.uint8)
    cv2.fillConvexPoly(inside, np.round(hull - [u0, v0]).astype(np.int32), 1)
    depth = capture.depth[v0:v1 + 1, u0:u1 + 1]
    sel = (inside > 0) & (depth > 0)
    if sel.sum() < 200:
        raise CalibrationError(f"{where}: {int(sel.sum())} depth pixels on the board, needs 200 "
                               "(refine_with_depth = false calibrates from the corners alone)")
    z = depth[sel].astype(np.float64) * capture.depth_scale
    pts = _deproject(i, uu[sel].astype(float), vv[sel].astype(float)) * z[:, None]
    c, n, keep = fit_plane(pts)
    plane_rms = float(np.std((pts[keep] - c) @ n))
    rays = _deproject(i, img[:, 0], img[:, 1])
    s = (c @ n) / (rays @ n)
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise CalibrationError(f"{where}: the board's plane from depth lies behind the camera")
    p_corners = rays * s[:, None]
    # the plane fixes distance and tilt, the rays the position across the image
    T_refined = kabsch(obj, p_corners)
    # keep PnP's answer if depth disagrees grossly (a depth image not aligned to colour)
    dp, da = geometry.pose_distance(geometry.matrix_to_pose(T), geometry.matrix_to_pose(T_refined))
    if dp > 0.02 or np.degrees(da) > 5.0:
        raise CalibrationError(f"{where}: the board's plane from depth is {dp * 1000:.1f} mm / {np.degrees(da):.1f} deg "
                               "from the corners' PnP pose: is depth aligned to colour?")
    return BoardPose(T_refined, len(obj), reproj, int(keep.sum()), plane_rms)
