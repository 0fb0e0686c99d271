"""Focus and TCP calibration of the laser: a series of low-power crosses fired on a flat coupon at
standoffs around the nominal focal length, the coupon rescanned in colour, each cross located and
its line width measured.

Procedure (what the supervised run does, as data: :func:`coupon_view`, :func:`plan_marks`):

1. capture the blank coupon from ``coupon_view`` (straight above it); :func:`measure_coupon` fits
   its plane from the depth, so every standoff is measured from the coupon's real face;
2. fire each mark of :func:`plan_marks` (tool pose, cross pattern, power) through the emission gate;
3. capture the coupon again from the same pose; :func:`solve_laser` does the rest.

Width: across each arm of a cross the brightness lost (after against before) is integrated; that
integral is the line's width times its contrast, whatever the camera's blur or pixel size, so
lines narrower than a pixel are measured too, and contrast, being the same for every mark, drops
out of where the minimum lies. The widths against standoff follow a Gaussian beam's spot
``A + B sqrt(1 + ((s - f) / z_R)^2)`` (A: the programmed line width; B: the focused spot): the fitted
``f`` is the real focal length.

Position: each arm's centre line is fitted across its length, the cross's centre is where the two
lines meet, its turn the mean of theirs. The centres against standoff give the beam's lateral
offset at the focal plane (applied to ``T_flange_laser``) and its tilt (reported, not applied: a
flat coupon over a few millimetres of standoff measures it only roughly). The turn about the beam
(the scan head's x axis) is applied.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.calibration.errors import CalibrationError
from cellctl.calibration.rigid import fit_plane
from cellctl.core import geometry
from cellctl.core.errors import CaptureError
from cellctl.core.types import Capture, Pose, TilePattern

SCHEMA = "cellctl.laser-session/1"
RESOLUTION = 0.00005  # metres per sample of the rectified patches


def cross_pattern(size: float, width: float) -> TilePattern:
    """A cross of two arms ``size`` long and ``width`` wide, centred on the beam axis, as the
    clip polygon of a tile pattern (tile coordinates: metres along the tool's x and y)."""
    a, h = size / 2, width / 2
    clip = ((h, h), (a, h), (a, -h), (h, -h), (h, -a), (-h, -a), (-h, -h), (-a, -h), (-a, h), (-h, h), (-h, a), (h, a))
    return TilePattern(size=size, clip=clip)


@dataclass(frozen=True, eq=False)
class MarkPlan:
    index: int
    standoff: float  # metres from the tool origin to the coupon's face along the beam, as commanded
    centre: np.ndarray  # where the nominal beam axis meets the coupon, base frame
    pose: Pose  # the laser tool pose to settle at before firing
    pattern: TilePattern
    power: float  # fraction of nominal power

    def to_json(self) -> dict[str, Any]:
        return {"index": self.index, "standoff": self.standoff, "centre": [float(x) for x in self.centre],
                "pose": [float(x) for x in self.pose], "size": self.pattern.size,
                "clip": [list(p) for p in self.pattern.clip or ()], "power": self.power}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "MarkPlan":
        clip = tuple(tuple(float(v) for v in p) for p in d["clip"]) or None
        return cls(int(d["index"]), float(d["standoff"]), np.asarray(d["centre"], dtype=float),
                   tuple(float(x) for x in d["pose"]), TilePattern(size=float(d["size"]), clip=clip),  # type: ignore[arg-type]
                   float(d["power"]))


def coupon_view(T_base_coupon: np.ndarray, view_distance: float, T_flange_camera: np.ndarray,
                T_flange_tool: np.ndarray) -> tuple[Pose, np.ndarray]:
    """(tool pose to command, camera pose) for the captures: straight above the coupon's centre,
    the image's rows along the coupon's x axis."""
    c, n = T_base_coupon[:3, 3], T_base_coupon[:3, 2]
    T_cam = geometry.look_at(c + n * view_distance, c, T_base_coupon[:3, 1])
    T_tool = T_cam @ geometry.invert(T_flange_camera) @ T_flange_tool
    return geometry.matrix_to_pose(T_tool), T_cam


def mark_layout(count: int, spacing: float) -> np.ndarray:
    """Mark centres on the coupon (its x, y), a near-square grid centred on its origin."""
    cols = int(np.ceil(np.sqrt(count * 4 / 3)))
    rows = int(np.ceil(count / cols))
    xy = [((c - (cols - 1) / 2) * spacing, ((rows - 1) / 2 - r) * spacing) for r in range(rows) for c in range(cols)]
    return np.asarray(xy[:count])


def standoff_order(count: int) -> list[int]:
    """Which standoff (0 = shortest) each position in the grid gets: spread so that neighbours, and
    marks fired one after another, are far apart in standoff (a drift while firing does not pass
    for a focus curve)."""
    order = sorted(range(count), key=lambda k: (k * 0.618034) % 1.0)
    out = [0] * count
    for position, k in enumerate(order):
        out[position] = k
    return out


def plan_marks(T_base_coupon: np.ndarray, focal_length: float, params) -> list[MarkPlan]:
    """The marks to fire, in firing order; ``params`` is ``calibration.laser``. Each stands
    ``standoff`` off the coupon's (measured) face along its normal, beam into the coupon."""
    n = params.marks
    standoffs = focal_length + (np.arange(n) - (n - 1) / 2) * params.standoff_step
    xy = mark_layout(n, params.spacing)
    which = standoff_order(n)
    pattern = cross_pattern(params.mark_size, params.line_width)
    R = T_base_coupon[:3, :3]
    normal = R[:, 2]
    out = []
    for k in range(n):
        centre = T_base_coupon[:3, 3] + R[:, 0] * xy[k, 0] + R[:, 1] * xy[k, 1]
        s = float(standoffs[which[k]])
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = R[:, 0], -R[:, 1], -normal  # beam into the coupon, right-handed
        T[:3, 3] = centre + s * normal
        out.append(MarkPlan(k, s, centre, geometry.matrix_to_pose(T), pattern, params.power))
    return out


def measure_coupon(capture: Capture, T_base_coupon: np.ndarray, half_size: tuple[float, float]) -> np.ndarray:
    """The coupon's face from the capture's depth over ``half_size`` (metres each side of its
    nominal centre): the nominal frame moved onto the fitted plane."""
    i = capture.intrinsics
    T_cam = capture.T_base_camera
    hx, hy = half_size
    corners = T_base_coupon[:3, 3] + np.array([[sx * hx, sy * hy] for sx in (-1, 1) for sy in (-1, 1)]) @ T_base_coupon[:3, :2].T
    pc = geometry.transform_points(geometry.invert(T_cam), corners)
    if np.any(pc[:, 2] <= 0):
        raise CalibrationError(f"{capture.source}: the coupon is not in front of the camera")
    u, v = pc[:, 0] / pc[:, 2] * i.fx + i.ppx, pc[:, 1] / pc[:, 2] * i.fy + i.ppy
    u0, u1 = int(max(np.floor(u.min()), 0)), int(min(np.ceil(u.max()), i.width - 1))
    v0, v1 = int(max(np.floor(v.min()), 0)), int(min(np.ceil(v.max()), i.height - 1))
    if u1 <= u0 or v1 <= v0:
        raise CalibrationError(f"{capture.source}: the coupon's mark area is outside the image")
    vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
    z = capture.depth[v0:v1 + 1, u0:u1 + 1].astype(np.float64) * capture.depth_scale
    ok = z > 0
    if ok.sum() < 500:
        raise CalibrationError(f"{capture.source}: {int(ok.sum())} depth pixels on the coupon, needs 500")
    p_cam = np.stack([(uu[ok] - i.ppx) / i.fx * z[ok], (vv[ok] - i.ppy) / i.fy * z[ok], z[ok]], axis=1)
    p = geometry.transform_points(T_cam, p_cam)
    local = geometry.transform_points(geometry.invert(T_base_coupon), p)
    inside = (np.abs(local[:, 0]) <= hx) & (np.abs(local[:, 1]) <= hy)
    c, n, _ = fit_plane(p[inside])
    if n @ T_base_coupon[:3, 2] < 0:
        n = -n
    if np.degrees(np.arccos(np.clip(n @ T_base_coupon[:3, 2], -1, 1))) > 10:
        raise CalibrationError(f"{capture.source}: the coupon's face is more than 10 deg off calibration.laser.coupon")
    o = T_base_coupon[:3, 3]
    o = o - ((o - c) @ n) * n  # the nominal centre dropped onto the plane
    return geometry.frame_from_z_x(o, n, T_base_coupon[:3, 0])


# --- the session on disk ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LaserSession:
    before: Capture
    after: Capture
    marks: tuple[MarkPlan, ...]
    T_base_coupon: np.ndarray  # measured face
    focal_length: float  # nominal, as fired
    T_flange_laser: np.ndarray  # nominal, as fired
    fired: dict[int, Pose] = field(default_factory=dict)  # the robot's settled pose at each mark, if recorded


def write_laser_session(session: LaserSession, folder: str | Path) -> Path:
    from drivers.capture_folder import write_capture

    folder = Path(folder)
    write_capture(session.before, folder / "before")
    write_capture(session.after, folder / "after")
    data = {"schema": SCHEMA, "focal_length": session.focal_length,
            "T_flange_laser": np.asarray(session.T_flange_laser).tolist(),
            "T_base_coupon": np.asarray(session.T_base_coupon).tolist(),
            "marks": [m.to_json() | ({"fired_pose": list(session.fired[m.index])} if m.index in session.fired else {})
                      for m in session.marks]}
    (folder / "marks.json").write_text(json.dumps(data, indent=1))
    return folder


def read_laser_session(folder: str | Path) -> LaserSession:
    from drivers.capture_folder import read_capture, read_json_object

    folder = Path(folder)
    data = read_json_object(folder / "marks.json", "the fired marks of a laser calibration")
    where = str(folder / "marks.json")
    if data.get("schema") != SCHEMA:
        raise CaptureError(f"{where}: schema must be {SCHEMA!r}")
    try:
        marks = tuple(MarkPlan.from_json(m) for m in data["marks"])
        fired = {int(m["index"]): tuple(float(x) for x in m["fired_pose"]) for m in data["marks"] if "fired_pose" in m}
        session = LaserSession(read_capture(folder / "before"), read_capture(folder / "after"), marks,
                               np.asarray(data["T_base_coupon"], dtype=float), float(data["focal_length"]),
                               np.asarray(data["T_flange_laser"], dtype=float), fired)  # type: ignore[arg-type]
    except (KeyError, TypeError, ValueError) as exc:
        raise CaptureError(f"{where}: {type(exc).__name__}: {exc}") from None
    return session


# --- measuring the marks ----------------------------------------------------------------------------


@dataclass(frozen=True)
class MarkMeasure:
    index: int
    standoff: float  # metres, from the tool origin as fired to the coupon's face
    found: bool
    why: str = ""
    integral: float = 0.0  # metres x contrast: line width times the brightness it took
    offset: tuple[float, float] = (0.0, 0.0)  # the cross's centre in the tool's x, y at firing, metres
    turn: float = 0.0  # radians, the cross about the beam
    peak: float = 0.0  # largest brightness lost, 0..1


def _gray(capture: Capture) -> np.ndarray:
    c = capture.color.astype(np.float32)
    return 0.299 * c[..., 0] + 0.587 * c[..., 1] + 0.114 * c[..., 2]


def _patch(gray: np.ndarray, capture: Capture, points_base: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    i = capture.intrinsics
    p = geometry.transform_points(geometry.invert(capture.T_base_camera), points_base)
    u = (p[:, 0] / p[:, 2] * i.fx + i.ppx).astype(np.float32).reshape(shape)
    v = (p[:, 1] / p[:, 2] * i.fy + i.ppy).astype(np.float32).reshape(shape)
    return cv2.remap(gray, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))


def _line_fit(pos: np.ndarray, centre: np.ndarray, weight: np.ndarray) -> tuple[float, float]:
    """centre = c0 + m * pos, least squares weighted, one pass with the worst 10 % left out."""
    keep = np.ones(len(pos), dtype=bool)
    c0, m = float(np.median(centre)), 0.0
    for _ in range(2):
        A = np.stack([np.ones(keep.sum()), pos[keep]], axis=1) * weight[keep, None]
        sol = np.linalg.lstsq(A, centre[keep] * weight[keep], rcond=None)[0]
        c0, m = float(sol[0]), float(sol[1])
        r = np.abs(centre - (c0 + m * pos))
        keep = r <= np.quantile(r, 0.9) + 1e-12
    return c0, m


def measure_mark(mark: MarkPlan, session: LaserSession, params) -> MarkMeasure:
    """Locate one cross in the after capture (against the before one) and measure its lines."""
    T_tool = geometry.pose_to_matrix(session.fired.get(mark.index, mark.pose))
    ex, ey = T_tool[:3, 0], T_tool[:3, 1]
    # the beam axis as fired, onto the measured face: the patch's origin
    n = session.T_base_coupon[:3, 2]
    o, z = T_tool[:3, 3], T_tool[:3, 2]
    s = float(((session.T_base_coupon[:3, 3] - o) @ n) / (z @ n))
    origin = o + s * z
    half = params.mark_size / 2 + 0.002
    ax = np.arange(-half, half + 1e-12, RESOLUTION)
    A, B = np.meshgrid(ax, ax)  # A along the tool's x, B along its y
    pts = origin + A.reshape(-1, 1) * ex + B.reshape(-1, 1) * ey
    pts = pts - ((pts - session.T_base_coupon[:3, 3]) @ n)[:, None] * n  # on the face
    after = _patch(_gray(session.after), session.after, pts, A.shape)
    before = _patch(_gray(session.before), session.before, pts, A.shape)
    if np.isnan(after).mean() > 0.05 or np.isnan(before).mean() > 0.05:
        return MarkMeasure(mark.index, s, False, "outside the capture")
    D = 1.0 - after / np.maximum(before, 1.0)
    D -= np.median(D)
    noise = 1.4826 * float(np.median(np.abs(D - np.median(D))))
    arm = params.mark_size / 2
    inner, outer = 3.0 * params.line_width + 0.0008, arm - 0.0005
    along = np.abs(ax)
    use = (along >= inner) & (along <= outer)
    if use.sum() < 10:
        return MarkMeasure(mark.index, s, False, "arms too short to measure (calibration.laser.mark_size)")
    window = 0.0012

    def arm_profile(Dm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows of Dm run across the arm (index 0: across, 1: along). Integral and centroid per column."""
        prof = Dm[:, use].mean(axis=1)
        b0 = ax[int(np.argmax(prof))]
        sel = np.abs(ax - b0) <= window
        cols = Dm[sel][:, use]
        cols = np.clip(cols, 0, None)
        integ = cols.sum(axis=0) * RESOLUTION
        cent = (cols * ax[sel, None]).sum(axis=0) / np.maximum(cols.sum(axis=0), 1e-12)
        return integ, cent, prof

    ix, cx, px = arm_profile(D)  # x arm: along A (columns), across B (rows)
    iy, cy, py = arm_profile(D.T)  # y arm: along B, across A
    peak = float(max(px.max(), py.max()))
    if peak < 6 * noise / np.sqrt(use.sum()) or peak < 0.02:
        return MarkMeasure(mark.index, s, False, f"no mark found (strongest line {peak:.3f} against noise {noise:.3f})",
                           peak=peak)
    pos = ax[use]
    c0x, mx = _line_fit(pos, cx, np.sqrt(np.maximum(ix, 1e-12)))
    c0y, my = _line_fit(pos, cy, np.sqrt(np.maximum(iy, 1e-12)))
    # the x arm: b = c0x + mx a; the y arm: a = c0y + my b
    a_c = (c0y + my * c0x) / (1.0 - mx * my)
    b_c = c0x + mx * a_c
    turn = 0.5 * (np.arctan(mx) - np.arctan(my))
    integral = float(np.median(np.concatenate([ix, iy])))
    return MarkMeasure(mark.index, s, True, "", integral, (float(a_c), float(b_c)), float(turn), peak)


# --- the solve --------------------------------------------------------------------------------------


def _spot_model(s, A, B, f, zr):
    return A + B * np.sqrt(1.0 + ((s - f) / zr) ** 2)


def fit_focus(standoff: np.ndarray, width: np.ndarray, zr0: float) -> tuple[float, float, np.ndarray]:
    """(focal length, its 1-sigma, model parameters) from widths against standoffs."""
    from scipy.optimize import least_squares

    k = int(np.argmin(width))
    f0 = float(standoff[k])
    wmin = float(width.min())
    x0 = np.array([0.5 * wmin, 0.5 * wmin, f0, zr0])
    span = float(standoff.max() - standoff.min())
    lo = [-np.inf, 1e-9, standoff.min() - span, 1e-5]
    hi = [np.inf, np.inf, standoff.max() + span, 10 * span + 0.1]
    scale = max(wmin, 1e-9)

    def r(x):
        return (_spot_model(standoff, *x) - width) / scale

    sol = least_squares(r, x0, bounds=(lo, hi), x_scale=[scale, scale, zr0, zr0])
    J = sol.jac
    dof = max(len(width) - 4, 1)
    sigma2 = float(np.sum(sol.fun**2)) / dof
    try:
        cov = np.linalg.inv(J.T @ J) * sigma2
        sf = float(np.sqrt(max(cov[2, 2], 0.0)))
    except np.linalg.LinAlgError:
        sf = float("inf")
    return float(sol.x[2]), sf, sol.x


@dataclass(frozen=True, eq=False)
class LaserCalibration:
    focal_length: float
    focal_sigma: float
    T_flange_laser: np.ndarray
    offset: tuple[float, float]  # metres, the focal point's lateral offset in the nominal tool's x, y
    turn: float  # degrees about the beam
    tilt: tuple[float, float]  # degrees, the beam's tilt as measured (not applied)
    marks: tuple[MarkMeasure, ...]
    nominal_focal_length: float
    nominal_T_flange_laser: np.ndarray
    model: tuple[float, ...]  # A, B, f, z_R of the width fit (A and B in metres x contrast)

    def tcp(self) -> np.ndarray:
        """The focal point in the flange frame."""
        return (self.T_flange_laser @ np.r_[0.0, 0.0, self.focal_length, 1.0])[:3]

    def nominal_tcp(self) -> np.ndarray:
        return (self.nominal_T_flange_laser @ np.r_[0.0, 0.0, self.nominal_focal_length, 1.0])[:3]

    def body(self) -> dict[str, Any]:
        return {
            "T_flange_laser": [[round(float(x), 9) for x in r] for r in self.T_flange_laser],
            "focal_length": round(self.focal_length, 7),
            "focal_length_sigma_mm": round(self.focal_sigma * 1000, 4),
            "tcp_flange_m": [round(float(x), 7) for x in self.tcp()],
            "change_from_nominal": {"focal_length_mm": round((self.focal_length - self.nominal_focal_length) * 1000, 4),
                                    "tcp_mm": round(float(np.linalg.norm(self.tcp() - self.nominal_tcp())) * 1000, 4),
                                    "offset_mm": [round(x * 1000, 4) for x in self.offset],
                                    "turn_deg": round(self.turn, 4)},
            "beam_tilt_deg": [round(x, 3) for x in self.tilt],
            "width_model": {"A": self.model[0], "B": self.model[1], "f": self.model[2], "z_R": self.model[3]},
            "marks": [{"index": m.index, "standoff_mm": round(m.standoff * 1000, 4), "found": m.found, "why": m.why,
                       "width_index_um": round(m.integral * 1e6, 3), "offset_mm": [round(x * 1000, 4) for x in m.offset],
                       "turn_deg": round(float(np.degrees(m.turn)), 4)} for m in self.marks],
        }

    def summary(self) -> list[str]:
        found = [m for m in self.marks if m.found]
        lines = [f"marks measured: {len(found)} of {len(self.marks)}"]
        for m in sorted(self.marks, key=lambda m: m.standoff):
            lines.append(f"  #{m.index:2d} standoff {m.standoff * 1000:8.3f} mm  "
                         + (f"width index {m.integral * 1e6:7.2f} um  centre ({m.offset[0] * 1000:+.3f}, "
                            f"{m.offset[1] * 1000:+.3f}) mm" if m.found else f"not used: {m.why}"))
        lines.append(f"focal length {self.focal_length * 1000:.3f} mm (+/- {self.focal_sigma * 1000:.3f}), nominal "
                     f"{self.nominal_focal_length * 1000:.3f} mm")
        lines.append(f"focal point moves ({self.offset[0] * 1000:+.3f}, {self.offset[1] * 1000:+.3f}) mm across the beam, "
                     f"the pattern turns {self.turn:+.3f} deg; beam tilt measured ({self.tilt[0]:+.2f}, {self.tilt[1]:+.2f}) deg "
                     "(not applied)")
        return lines


def solve_laser(session: LaserSession, config) -> LaserCalibration:
    """The focal length and the corrected T_flange_laser from a recorded session; refused (by name)
    when too few marks are found, the narrowest is at the end of the series, or the change is
    beyond ``calibration.laser.max_focus_change`` / ``max_tcp_change``."""
    params = config.calibration.laser
    measures = tuple(measure_mark(m, session, params) for m in session.marks)
    found = [m for m in measures if m.found]
    if len(found) < 5:
        why = "; ".join(f"#{m.index}: {m.why}" for m in measures if not m.found)[:300]
        raise CalibrationError(f"laser calibration: {len(found)} of {len(measures)} marks measured, needs 5 ({why})")
    s = np.array([m.standoff for m in found])
    w = np.array([m.integral for m in found])
    zr0 = max(config.laser.depth_of_field / 2, 1e-4)
    f, sf, model = fit_focus(s, w, zr0)
    step = params.standoff_step
    if not (s.min() + 0.5 * step <= f <= s.max() - 0.5 * step):
        raise CalibrationError(f"laser calibration: the narrowest line is at the end of the standoffs fired "
                               f"({s.min() * 1000:.2f}..{s.max() * 1000:.2f} mm, fitted {f * 1000:.2f} mm): fire more "
                               "marks or a larger calibration.laser.standoff_step")
    if abs(f - session.focal_length) > params.max_focus_change:
        raise CalibrationError(f"laser calibration: focal length {f * 1000:.2f} mm is {abs(f - session.focal_length) * 1000:.2f} mm "
                               f"from the nominal {session.focal_length * 1000:.2f} mm (limit calibration.laser."
                               f"max_focus_change = {params.max_focus_change * 1000:.2f} mm)")
    # centres against standoff: a straight line; its value at the focal length is the focal point
    off = np.array([m.offset for m in found])
    A = np.stack([np.ones(len(s)), s - f], axis=1)
    ca = np.linalg.lstsq(A, off[:, 0], rcond=None)[0]
    cb = np.linalg.lstsq(A, off[:, 1], rcond=None)[0]
    offset = (float(ca[0]), float(cb[0]))
    # the centre drifts with standoff along the beam's tilt: its direction in the tool frame is (ca1, cb1, 1)
    tilt = (float(np.degrees(np.arctan(ca[1]))), float(np.degrees(np.arctan(cb[1]))))
    turn = float(np.median([m.turn for m in found]))
    if float(np.hypot(*offset)) > params.max_tcp_change:
        raise CalibrationError(f"laser calibration: the focal point is {np.hypot(*offset) * 1000:.2f} mm off the "
                               f"nominal beam axis (limit calibration.laser.max_tcp_change = {params.max_tcp_change * 1000:.2f} mm)")
    D = np.eye(4)
    D[:3, :3] = geometry.rotvec_to_matrix([0.0, 0.0, turn])
    D[:3, 3] = [offset[0], offset[1], 0.0]
    T_new = np.asarray(session.T_flange_laser) @ D
    return LaserCalibration(f, sf, T_new, offset, float(np.degrees(turn)), tilt, measures, session.focal_length,
                            np.asarray(session.T_flange_laser), tuple(float(x) for x in model))


def sequence(config, T_base_coupon: np.ndarray | None = None) -> dict[str, Any]:
    """The supervised run as data, for the operator's approval and the journal: the capture pose,
    and (once the coupon's face is measured) each mark's pose, pattern and power."""
    params = config.calibration.laser
    coupon = np.asarray(params.coupon if T_base_coupon is None else T_base_coupon, dtype=float)
    if params.coupon is None and T_base_coupon is None:
        raise CalibrationError("calibration.laser.coupon: where the test coupon lies is needed to plan the run")
    view_pose, _ = coupon_view(coupon, params.view_distance, config.T_flange_camera, config.T_flange_laser)
    marks = plan_marks(coupon, config.laser.focal_length, params)
    return {"capture_pose": list(view_pose), "marks": [m.to_json() for m in marks],
            "focal_length": config.laser.focal_length, "coupon": coupon.tolist(), "coupon_measured": T_base_coupon is not None}


def coupon_half_size(params) -> tuple[float, float]:
    """The coupon area the marks cover, plus a margin: where the face is measured."""
    xy = mark_layout(params.marks, params.spacing)
    m = params.mark_size / 2 + 0.006
    return float(np.abs(xy[:, 0]).max() + m), float(np.abs(xy[:, 1]).max() + m)

