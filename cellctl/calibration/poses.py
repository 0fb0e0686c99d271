"""Robot poses for the hand-eye calibration, listed for the operator before the robot moves.

Hand-eye accuracy comes from rotation between stations about axes in different directions, with
the whole board in view at each. The views are spread over a cone around the board's normal
(a Fibonacci spiral, so any count covers it evenly), at distances cycling through the allowed
range, each turned about its optical axis by a different amount; a view is kept only when the
whole board is inside the image with a margin, the flange and camera are inside the workspace box,
and the robot says it can reach the pose. Deterministic: the same config gives the same list.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from cellctl.calibration.board import Board
from cellctl.calibration.errors import CalibrationError
from cellctl.core import geometry
from cellctl.core.types import CameraIntrinsics, Pose

Reach = Callable[[Sequence[float]], "str | None"]


@dataclass(frozen=True, eq=False)
class CalibrationPose:
    index: int
    T_base_camera: np.ndarray  # where the camera should be (nominal T_flange_camera)
    T_base_flange: np.ndarray
    tool_pose: Pose  # the robot's TCP pose to command (with the tool the robot has set)
    distance: float  # metres, camera to board centre
    tilt: float  # degrees, view direction from the board's normal
    roll: float  # degrees about the optical axis

    def describe(self) -> str:
        x, y, z = self.tool_pose[:3]
        return (f"#{self.index:2d}  tool at ({x:+.3f}, {y:+.3f}, {z:+.3f}) m  {self.distance * 1000:5.0f} mm from "
                f"the board, {self.tilt:4.1f} deg off its normal, roll {self.roll:+5.1f} deg")


def _board_in_view(board: Board, T_camera_board: np.ndarray, intr: CameraIntrinsics, margin: float) -> bool:
    p = geometry.transform_points(T_camera_board, board.outline())
    if np.any(p[:, 2] <= 0.05):
        return False
    u = p[:, 0] / p[:, 2] * intr.fx + intr.ppx
    v = p[:, 1] / p[:, 2] * intr.fy + intr.ppy
    mu, mv = margin * intr.width, margin * intr.height
    return bool(np.all((u >= mu) & (u <= intr.width - 1 - mu) & (v >= mv) & (v <= intr.height - 1 - mv)))


def _inside(p: np.ndarray, lo: Sequence[float], hi: Sequence[float]) -> bool:
    return bool(np.all(p >= np.asarray(lo)) and np.all(p <= np.asarray(hi)))


def generate(
    board: Board,
    T_base_board: np.ndarray,
    intrinsics: CameraIntrinsics,
    T_flange_camera: np.ndarray,
    T_flange_tool: np.ndarray,
    reachable: Reach,
    *,
    count: int = 15,
    distance: tuple[float, float] = (0.30, 0.50),
    cone: float = 35.0,
    roll: float = 40.0,
    workspace: tuple[Sequence[float], Sequence[float]] = ((-2, -2, -2), (2, 2, 2)),
    margin: float = 0.06,
) -> list[CalibrationPose]:
    """``count`` calibration poses in travel order, or CalibrationError saying how many could be had."""
    centre = geometry.transform_points(T_base_board, board.centre[None])[0]
    normal = -T_base_board[:3, 2]  # toward a camera that faces the board
    y_board = T_base_board[:3, 1]
    frame = geometry.frame_from_z_x(centre, normal, T_base_board[:3, 0])
    golden = np.pi * (3.0 - np.sqrt(5.0))
    tries = count * 12
    kept: list[CalibrationPose] = []
    reasons: dict[str, int] = {}
    cos_max = np.cos(np.radians(cone))
    for k in range(tries):
        # spiral over the cap: equal area per view from the normal out to the cone
        frac = (k + 0.5) / tries
        c = 1.0 - frac * (1.0 - cos_max)
        s = np.sqrt(max(0.0, 1.0 - c * c))
        phi = k * golden
        direction = frame[:3, :3] @ np.array([s * np.cos(phi), s * np.sin(phi), c])
        dist = distance[0] + (distance[1] - distance[0]) * ((k * 0.618034) % 1.0)
        turn = roll * (((k * 0.414214) % 1.0) - 0.5)
        eye = centre + direction * dist
        T_cam = geometry.look_at(eye, centre, -y_board)  # image rows run along the board's rows
        if not np.all(np.isfinite(T_cam)):
            continue
        Rz = np.eye(4)
        Rz[:3, :3] = geometry.rotvec_to_matrix([0.0, 0.0, np.radians(turn)])
        T_cam = T_cam @ Rz
        T_flange = T_cam @ geometry.invert(T_flange_camera)
        T_tool = T_flange @ T_flange_tool
        if not _board_in_view(board, geometry.invert(T_cam) @ T_base_board, intrinsics, margin):
            reasons["board not fully in view"] = reasons.get("board not fully in view", 0) + 1
            continue
        if not (_inside(T_flange[:3, 3], *workspace) and _inside(T_cam[:3, 3], *workspace)
                and _inside(T_tool[:3, 3], *workspace)):
            reasons["outside the workspace box"] = reasons.get("outside the workspace box", 0) + 1
            continue
        pose = geometry.matrix_to_pose(T_tool)
        why = reachable(pose)
        if why:
            reasons["out of reach"] = reasons.get("out of reach", 0) + 1
            continue
        tilt = float(np.degrees(np.arccos(np.clip(direction @ normal, -1, 1))))
        kept.append(CalibrationPose(0, T_cam, T_flange, pose, float(dist), tilt, float(turn)))
    if len(kept) < count:
        why = ", ".join(f"{n} {r}" for r, n in sorted(reasons.items(), key=lambda x: -x[1])) or "none tried"
        raise CalibrationError(f"calibration poses: only {len(kept)} of {count} wanted around the board are usable "
                               f"(rejected: {why}); move the board, widen calibration.camera.distance or cone")
    # an even pick over the spiral, then the shortest-looking tour from the first
    pick = [kept[int(i)] for i in np.linspace(0, len(kept) - 1, count).round()]
    order = [0]
    left = set(range(1, len(pick)))
    while left:
        last = pick[order[-1]].T_base_flange[:3, 3]
        nxt = min(left, key=lambda j: float(np.linalg.norm(pick[j].T_base_flange[:3, 3] - last)))
        order.append(nxt)
        left.remove(nxt)
    return [CalibrationPose(n, pick[j].T_base_camera, pick[j].T_base_flange, pick[j].tool_pose, pick[j].distance,
                            pick[j].tilt, pick[j].roll) for n, j in enumerate(order)]
