"""The ChArUco board in the simulated cell: a flat printed plate at a fixed place, rendered in colour
(area-sampled, so corners land where they truly are to a small fraction of a pixel) and depth, on
its own or composited over a rendered scene.

The board's pattern comes from OpenCV (``CharucoBoard.generateImage``) at a fine resolution, the
same pattern a shop prints; the plate around it is white for ``margin`` metres.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from cellctl.calibration.board import Board, cv_board
from cellctl.core import geometry
from cellctl.core.types import CameraIntrinsics, Capture

TEXTURE_PX_PER_M = 8000.0  # 0.125 mm per texel
SUBSAMPLES = 3  # per pixel and axis: 9 colour samples per pixel
BLACK, WHITE = 0.06, 0.88  # albedo of the print


@lru_cache(maxsize=4)
def _texture(board: Board) -> np.ndarray:
    w, h = board.size
    W, H = int(round(w * TEXTURE_PX_PER_M)), int(round(h * TEXTURE_PX_PER_M))
    img = cv_board(board).generateImage((W, H), marginSize=0, borderBits=1)
    return np.where(np.asarray(img, dtype=np.float32) > 127, WHITE, BLACK).astype(np.float32)


def _sample(board: Board, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Albedo at board-frame points (bilinear over the texture, white off the pattern)."""
    import cv2

    tex = _texture(board)
    fu = (x * TEXTURE_PX_PER_M - 0.5).astype(np.float32).reshape(1, -1)
    fv = (y * TEXTURE_PX_PER_M - 0.5).astype(np.float32).reshape(1, -1)
    out = np.empty(fu.shape, dtype=np.float32)
    for k in range(0, fu.shape[1], 32000):  # remap takes maps of at most 32767 columns
        sl = slice(k, k + 32000)
        out[:, sl] = cv2.remap(tex, fu[:, sl], fv[:, sl], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=WHITE)
    return out.reshape(x.shape).astype(np.float64)


def render_board(
    board: Board,
    T_base_board: np.ndarray,
    T_base_camera: np.ndarray,
    intrinsics: CameraIntrinsics,
    depth_scale: float,
    depth_noise: float = 0.0005,
    seed: int = 0,
    margin: float = 0.02,
    under: Capture | None = None,
) -> Capture:
    """The board seen from ``T_base_camera`` (the camera's true pose), over ``under`` if given
    (nearest surface wins); the result carries ``T_base_camera`` as its pose."""
    rng = np.random.default_rng(seed)
    i = intrinsics
    W, H = i.width, i.height
    T_board_camera = geometry.invert(T_base_board) @ T_base_camera
    o, R = T_board_camera[:3, 3], T_board_camera[:3, :3]
    w, h = board.size
    lo, hi = np.array([-margin, -margin]), np.array([w + margin, h + margin])

    # only the pixels within the plate's projection (all of them if it reaches behind the camera)
    plate = np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0]])
    pc = geometry.transform_points(geometry.invert(T_board_camera), plate)
    u0, v0, u1, v1 = 0, 0, W - 1, H - 1
    if np.all(pc[:, 2] > 0.05):
        pu, pv = pc[:, 0] / pc[:, 2] * i.fx + i.ppx, pc[:, 1] / pc[:, 2] * i.fy + i.ppy
        u0, u1 = int(np.clip(np.floor(pu.min()) - 1, 0, W - 1)), int(np.clip(np.ceil(pu.max()) + 1, 0, W - 1))
        v0, v1 = int(np.clip(np.floor(pv.min()) - 1, 0, H - 1)), int(np.clip(np.ceil(pv.max()) + 1, 0, H - 1))
    # pixel centres: ray parameter t along the optical axis to the plane z = 0
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    win = np.zeros((H, W), dtype=bool)
    win[v0:v1 + 1, u0:u1 + 1] = True
    win = win.ravel()
    uw, vw = u.ravel()[win], v.ravel()[win]
    d = np.zeros((W * H, 3))
    d[win] = np.stack([(uw - i.ppx) / i.fx, (vw - i.ppy) / i.fy, np.ones_like(uw)], -1) @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[:, 2]
    with np.errstate(invalid="ignore"):
        px, py = o[0] + d[:, 0] * t, o[1] + d[:, 1] * t
        hit = win & (t > 0.05) & (px >= lo[0]) & (px <= hi[0]) & (py >= lo[1]) & (py <= hi[1])

    idx = np.nonzero(hit)[0]
    depth = np.full(W * H, np.nan)
    depth[idx] = t[idx] + (rng.normal(0.0, depth_noise, idx.size) if depth_noise > 0 else 0.0)
    # the plate's normal toward the camera is -z; Lambertian with the light at the camera
    dh = d[idx]
    shade = 0.35 + 0.65 * np.clip(dh[:, 2] / np.linalg.norm(dh, axis=1), 0.0, 1.0)

    # colour: the mean albedo over SUBSAMPLES^2 points spread over each hit pixel
    albedo = np.zeros(idx.size)
    uu, vv = u.ravel()[idx], v.ravel()[idx]
    offsets = (np.arange(SUBSAMPLES) + 0.5) / SUBSAMPLES - 0.5
    for du in offsets:
        for dv in offsets:
            dc = np.stack([(uu + du - i.ppx) / i.fx, (vv + dv - i.ppy) / i.fy, np.ones_like(uu)], -1) @ R.T
            ts = -o[2] / dc[:, 2]
            ps = o + dc * ts[:, None]
            albedo += _sample(board, ps[:, 0], ps[:, 1])
    albedo /= SUBSAMPLES * SUBSAMPLES
    color = np.zeros((W * H, 3))
    color[idx] = (albedo * shade * 255.0)[:, None] + rng.normal(0.0, 2.0, (idx.size, 3))

    if under is not None:
        base_t = under.depth.reshape(-1).astype(np.float64) * under.depth_scale
        base_t[under.depth.reshape(-1) == 0] = np.inf
        front = hit & (t < base_t)
        color = np.where(front[:, None], color, under.color.reshape(-1, 3).astype(np.float64))
        units = np.where(front, np.round(np.nan_to_num(depth) / depth_scale), under.depth.reshape(-1))
    else:
        units = np.where(hit, np.round(np.nan_to_num(depth) / depth_scale), 0)
    return Capture(
        color=np.clip(color, 0, 255).astype(np.uint8).reshape(H, W, 3),
        depth=np.clip(units, 0, 65535).astype(np.uint16).reshape(H, W),
        intrinsics=intrinsics,
        depth_scale=depth_scale,
        T_base_camera=np.asarray(T_base_camera, dtype=float).copy(),
        source=under.source if under is not None else "fake camera, ChArUco board",
        meta=dict(under.meta) if under is not None else {},
    )
