"""Synthetic parts with known geometry, and a ray-casting RGBD renderer for the fake camera.

A part is a height field ``z = f(x, y)`` in its own frame (x, y span the part, z its nominal
normal, toward the robot), an outline polygon with holes in that frame's x-y plane, and its pose
in the robot base frame. Behind it, ``standoff`` below its lowest point, stands the fixture plate.
A ``SheetScene`` is a part no frame sees as a height field (a leading edge, a fairing, a wrapped
cylinder): a parametric sheet (``fakes/sheets.py``) with its outline in the sheet's (s, t).
The same objects give the ground truth that tests and benchmarks score plans against.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import shapely
from shapely.geometry import Point, Polygon, box

from cellctl.core import geometry
from cellctl.core.types import CameraIntrinsics, Capture
from fakes.coating import CoatingLayer, CoatingSpec, CoatingState
from fakes.sheets import Fairing, LeadingEdge, Sheet, SheetCaster, WrappedCylinder

# --- surfaces -------------------------------------------------------------------------------------


class Surface:
    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def normal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        gx, gy = self.gradient(x, y)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Flat(Surface):
    def height(self, x, y):
        return np.zeros(np.broadcast(x, y).shape)

    def gradient(self, x, y):
        z = np.zeros(np.broadcast(x, y).shape)
        return z, z.copy()


@dataclass(frozen=True)
class Cylinder(Surface):
    """Bent in one direction about the part's y axis; radius > 0 bulges toward the robot."""

    radius: float

    def _x(self, x):
        return np.clip(x, -0.98 * abs(self.radius), 0.98 * abs(self.radius))

    def height(self, x, y):
        r = abs(self.radius)
        xc = self._x(np.asarray(x, dtype=float))
        z = np.sqrt(r * r - xc * xc) - r
        z = z + (np.asarray(x) - xc) * (-xc / np.sqrt(r * r - xc * xc))  # tangent beyond the clip
        z = np.broadcast_to(z, np.broadcast(x, y).shape)
        return np.sign(self.radius) * z

    def gradient(self, x, y):
        r = abs(self.radius)
        xc = self._x(np.asarray(x, dtype=float))
        gx = np.sign(self.radius) * (-xc / np.sqrt(r * r - xc * xc))
        shape = np.broadcast(x, y).shape
        return np.broadcast_to(gx, shape).copy(), np.zeros(shape)


@dataclass(frozen=True)
class Saddle(Surface):
    """Doubly curved like a fairing: circular arcs of radius rx along x (bulging toward the robot)
    and ry along y (curving away), not a polynomial anywhere."""

    rx: float
    ry: float

    def _arc(self, t, r):
        tc = np.clip(t, -0.98 * r, 0.98 * r)
        root = np.sqrt(r * r - tc * tc)
        return root - r + (t - tc) * (-tc / root), -tc / root

    def height(self, x, y):
        zx, _ = self._arc(np.asarray(x, dtype=float), self.rx)
        zy, _ = self._arc(np.asarray(y, dtype=float), self.ry)
        return zx - zy

    def gradient(self, x, y):
        _, gx = self._arc(np.asarray(x, dtype=float), self.rx)
        _, gy = self._arc(np.asarray(y, dtype=float), self.ry)
        shape = np.broadcast(x, y).shape
        return np.broadcast_to(gx, shape).copy(), np.broadcast_to(-gy, shape).copy()


@dataclass(frozen=True)
class Knee(Surface):
    """Flat for x < x0, then a bend of ``radius`` over ``angle`` down, then straight (a steep flange)."""

    x0: float
    radius: float
    angle: float  # radians

    def _parts(self, x):
        x = np.asarray(x, dtype=float)
        r, a = self.radius, self.angle
        x1 = self.x0 + r * np.sin(a)
        z1 = -(r - r * np.cos(a))
        dx = np.clip(x - self.x0, 0.0, r * np.sin(a))
        z_arc = -(r - np.sqrt(r * r - dx * dx))
        g_arc = -dx / np.sqrt(r * r - dx * dx)
        z = np.where(x <= x1, z_arc, z1 - (x - x1) * np.tan(a))
        g = np.where(x <= x1, g_arc, -np.tan(a))
        return z, g

    def height(self, x, y):
        z, _ = self._parts(x)
        return np.broadcast_to(z, np.broadcast(x, y).shape).copy()

    def gradient(self, x, y):
        _, g = self._parts(x)
        shape = np.broadcast(x, y).shape
        return np.broadcast_to(g, shape).copy(), np.zeros(shape)


@dataclass(frozen=True)
class Bump(Surface):
    """A smooth dome on a flat sheet, for curvature in every direction."""

    height_m: float
    sigma: float

    def height(self, x, y):
        return self.height_m * np.exp(-(x * x + y * y) / (2 * self.sigma**2))

    def gradient(self, x, y):
        z = self.height(x, y)
        return -x / self.sigma**2 * z, -y / self.sigma**2 * z


# --- scenes ----------------------------------------------------------------------------------------

# The default cell: the fixture leans back 30 degrees from vertical, facing the robot (-x base).
PART_CENTRE = np.array([0.75, 0.0, 0.35])
FIXTURE_TILT = np.radians(30.0)


def fixture_pose(centre: np.ndarray = PART_CENTRE, tilt: float = FIXTURE_TILT, spin: float = 0.0) -> np.ndarray:
    """Part frame in the base frame: z toward the robot, x to the robot's right, y up the fixture;
    ``spin`` turns the part about its own normal (a part clamped at an angle)."""
    n = np.array([-np.cos(tilt), 0.0, np.sin(tilt)])
    x = np.array([0.0, -1.0, 0.0])
    T = geometry.frame_from_z_x(centre, n, x)
    Rz = np.eye(4)
    Rz[:3, :3] = geometry.rotvec_to_matrix([0.0, 0.0, spin])
    return T @ Rz


@dataclass(frozen=True, eq=False)
class Scene:
    name: str
    surface: Surface
    outline: Polygon  # part frame x-y, metres, with holes
    T_base_part: np.ndarray = field(default_factory=fixture_pose)
    standoff: float = 0.03  # fixture plate below the part's lowest point
    plate_half_size: float = 1.0
    paint_rgb: tuple[int, int, int] = (168, 176, 160)
    plate_rgb: tuple[int, int, int] = (58, 60, 66)
    ripple_amplitude: float = 0.0  # semi-gloss paint: periodic depth ripple on the part (metres)
    ripple_period: float = 0.012
    outlier_fraction: float = 0.0  # speckle returns far off the surface
    view_distance: float = 0.5
    coating: "CoatingSpec | None" = None  # a paint stack (fakes/coating.py): colour then comes from it

    # -- geometry in the part frame
    def z_range(self) -> tuple[float, float]:
        minx, miny, maxx, maxy = self.outline.bounds
        gx, gy = np.meshgrid(np.linspace(minx, maxx, 64), np.linspace(miny, maxy, 64))
        z = self.surface.height(gx, gy)
        return float(z.min()), float(z.max())

    def plate_z(self) -> float:
        return self.z_range()[0] - self.standoff

    def centre_base(self) -> np.ndarray:
        c = self.outline.centroid
        z = float(self.surface.height(np.array(c.x), np.array(c.y)))
        return geometry.transform_points(self.T_base_part, np.array([[c.x, c.y, z]]))[0]

    def normal_base(self) -> np.ndarray:
        return self.T_base_part[:3, 2].copy()

    def views(self, count: int = 1, spread: float = 0.12) -> list[tuple[np.ndarray, np.ndarray]]:
        """Camera (eye, target) pairs in the base frame, a view distance out along the normal."""
        c = self.centre_base()
        n = self.normal_base()
        x = self.T_base_part[:3, 0]
        offsets = [0.0] if count == 1 else np.linspace(-spread, spread, count)
        return [(c + n * self.view_distance + x * float(o), c) for o in offsets]

    def points_on_part(self, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample the true part: (xy in the part frame, points in base, area weight per sample)."""
        minx, miny, maxx, maxy = self.outline.bounds
        gx, gy = np.meshgrid(np.arange(minx, maxx, spacing) + spacing / 2, np.arange(miny, maxy, spacing) + spacing / 2)
        x, y = gx.ravel(), gy.ravel()
        inside = shapely.contains_xy(self.outline, x, y)
        x, y = x[inside], y[inside]
        z = self.surface.height(x, y)
        gxx, gyy = self.surface.gradient(x, y)
        weight = spacing * spacing * np.sqrt(1 + gxx**2 + gyy**2)
        p_base = geometry.transform_points(self.T_base_part, np.stack([x, y, z], axis=1))
        return np.stack([x, y], axis=1), p_base, weight

    def area(self, spacing: float = 0.001) -> float:
        return float(self.points_on_part(spacing)[2].sum())

    def normal_at_base(self, p_base: np.ndarray) -> np.ndarray:
        """True normal (base frame) at the part points nearest to ``p_base`` (N, 3)."""
        local = geometry.transform_points(geometry.invert(self.T_base_part), p_base)
        n = self.surface.normal(local[:, 0], local[:, 1])
        return n @ self.T_base_part[:3, :3].T

    def to_part(self, p_base: np.ndarray) -> np.ndarray:
        return geometry.transform_points(geometry.invert(self.T_base_part), p_base)

    def with_pose(self, T_base_part: np.ndarray) -> "Scene":
        return replace(self, T_base_part=T_base_part)

    def on_part(self, p_base: np.ndarray, tol: float = 0.003) -> np.ndarray:
        """Which of the points (N, 3) lie on the true part: inside its outline, within ``tol``."""
        loc = self.to_part(p_base)
        return shapely.contains_xy(self.outline, loc[:, 0], loc[:, 1]) & (
            np.abs(loc[:, 2] - self.surface.height(loc[:, 0], loc[:, 1])) < tol)

    def distance_to_part(self, p_base: np.ndarray) -> np.ndarray:
        """Distance of each point from the true surface along its normal (height-field scenes:
        vertical distance times the slope's cosine, exact to first order)."""
        loc = self.to_part(p_base)
        gx, gy = self.surface.gradient(loc[:, 0], loc[:, 1])
        return (loc[:, 2] - self.surface.height(loc[:, 0], loc[:, 1])) / np.sqrt(1 + gx * gx + gy * gy)

    def surface_model(self):
        """The exact surface as a cellctl surface model: plans without perception in between."""
        from cellctl.perception.surface import FitDiagnostics, Surface

        return Surface(T_base_local=self.T_base_part, field=_ExactField(self.surface),
                       fit=FitDiagnostics(0.0, 0.0, 0.0, 0), domain=self.outline)


class _ExactField:
    name = "exact"

    def __init__(self, surface: Surface):
        self.surface = surface

    def height(self, u, v):
        return self.surface.height(np.asarray(u, dtype=float), np.asarray(v, dtype=float))

    def gradient(self, u, v):
        return self.surface.gradient(np.asarray(u, dtype=float), np.asarray(v, dtype=float))


@dataclass(frozen=True, eq=False)
class SheetScene(Scene):
    """A part that is no height field: ``surface`` is a parametric ``Sheet`` and ``outline`` lies
    in its (s, t). Views turn about the part's y axis (``view_spread`` degrees either side), each
    looking along the direction it turned to at the surface point there."""

    view_spread: float = 60.0  # degrees
    cast_step: float = 0.001  # the tessellation that finds first hits (exact hits come from Newton)

    @cached_property
    def caster(self) -> SheetCaster:
        return SheetCaster(self.surface, self.outline, self.cast_step)

    def _grid(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """(s, t) samples about ``spacing`` apart on the part, and the surface area each stands for."""
        minx, miny, maxx, maxy = self.outline.bounds
        gs, gt = np.meshgrid(np.linspace(minx, maxx, 9), np.linspace(miny, maxy, 9), indexing="ij")
        ds, dt = self.surface.derivatives(gs, gt)
        hs = spacing / float(np.linalg.norm(ds, axis=-1).max())
        ht = spacing / float(np.linalg.norm(dt, axis=-1).max())
        S, T = np.meshgrid(np.arange(minx, maxx, hs) + hs / 2, np.arange(miny, maxy, ht) + ht / 2, indexing="ij")
        s, t = S.ravel(), T.ravel()
        keep = shapely.contains_xy(self.outline, s, t)
        s, t = s[keep], t[keep]
        ds, dt = self.surface.derivatives(s, t)
        return np.stack([s, t], axis=1), np.linalg.norm(np.cross(ds, dt), axis=-1) * hs * ht

    def z_range(self) -> tuple[float, float]:
        st, _ = self._grid(0.004)
        z = self.surface.point(st[:, 0], st[:, 1])[:, 2]
        return float(z.min()), float(z.max())

    def centre_base(self) -> np.ndarray:
        c = self.outline.centroid
        p = self.surface.point(np.array(c.x), np.array(c.y))
        return geometry.transform_points(self.T_base_part, p[None, :])[0]

    def views(self, count: int = 1, spread: float | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """Camera (eye, target) pairs in the base frame: turned about the part's y axis, each a
        view distance out from the surface point it looks at."""
        spread = self.view_spread if spread is None else spread
        angles = [0.0] if count == 1 else np.linspace(-spread, spread, count)
        c_part = self.to_part(self.centre_base()[None, :])[0]
        out = []
        for a in np.radians(angles):
            direction = np.array([np.sin(a), 0.0, np.cos(a)])
            far = c_part + direction * 2.0
            t, _ = self.caster.cast(far[None, :], -direction[None, :])
            q = far - direction * (t[0] if np.isfinite(t[0]) else 2.0)
            eye = q + direction * self.view_distance
            out.append((geometry.transform_points(self.T_base_part, eye[None, :])[0],
                        geometry.transform_points(self.T_base_part, q[None, :])[0]))
        return out

    def points_on_part(self, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        st, w = self._grid(spacing)
        p = self.surface.point(st[:, 0], st[:, 1])
        return st, geometry.transform_points(self.T_base_part, p), w

    def closest(self, p_base: np.ndarray) -> np.ndarray:
        """Sheet parameters (s, t) of the part points nearest to ``p_base`` (N, 3)."""
        return self.caster.closest(self.to_part(p_base))

    def normal_at_base(self, p_base: np.ndarray) -> np.ndarray:
        st = self.closest(p_base)
        return self.surface.normal(st[:, 0], st[:, 1]) @ self.T_base_part[:3, :3].T

    def distance_to_part(self, p_base: np.ndarray) -> np.ndarray:
        st = self.closest(p_base)
        loc = self.to_part(p_base)
        q = self.surface.point(st[:, 0], st[:, 1])
        return np.sum((loc - q) * self.surface.normal(st[:, 0], st[:, 1]), axis=1)

    def on_part(self, p_base: np.ndarray, tol: float = 0.003) -> np.ndarray:
        st = self.closest(p_base)
        q = self.surface.point(st[:, 0], st[:, 1])
        return shapely.contains_xy(self.outline, st[:, 0], st[:, 1]) & (
            np.linalg.norm(self.to_part(p_base) - q, axis=1) < tol)

    def cast_part(self, o_part: np.ndarray, d_part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays in the part frame: (t in units of |d|, part-frame normal there)."""
        t, st = self.caster.cast(o_part, d_part)
        n = np.tile([0.0, 0.0, 1.0], (len(t), 1))
        hit = np.isfinite(t)
        n[hit] = self.surface.normal(st[hit, 0], st[hit, 1])
        return t, n

    def surface_model(self):
        """The exact sheet as a cellctl surface model: plans without perception in between."""
        from cellctl.perception.sheet import SheetSurface
        from cellctl.perception.surface import FitDiagnostics

        return SheetSurface.from_map(_ExactSheetMap(self.surface, self.T_base_part), domain=self.outline,
                                     fit=FitDiagnostics(0.0, 0.0, 0.0, 0), name="exact")


class _ExactSheetMap:
    """A true sheet in the base frame, as cellctl's parametric surfaces take it."""

    def __init__(self, sheet: Sheet, T_base_part: np.ndarray):
        self.sheet, self.R, self.o = sheet, T_base_part[:3, :3], T_base_part[:3, 3]
        self.bounds = sheet.bounds

    def point(self, u, v):
        return self.sheet.point(u, v) @ self.R.T + self.o

    def derivatives(self, u, v):
        ds, dt = self.sheet.derivatives(u, v)
        return ds @ self.R.T, dt @ self.R.T


def _sheet_outline(sheet: Sheet, holes: tuple[tuple[float, float, float], ...] = ()) -> Polygon:
    s0, s1, t0, t1 = sheet.bounds
    outline = box(s0, t0, s1, t1)
    for s, t, r in holes:
        outline = outline.difference(Point(s, t).buffer(r, quad_segs=24))
    return outline


def _rect(w: float, h: float) -> Polygon:
    return box(-w / 2, -h / 2, w / 2, h / 2)


def _holes_panel_outline() -> Polygon:
    outer = _rect(0.30, 0.24)
    cut = [Point(-0.05, 0.03).buffer(0.02, quad_segs=32), box(0.06, -0.08, 0.12, -0.04)]
    for x in (-0.11, 0.11):
        for y in (-0.09, 0.09):
            cut.append(Point(x, y).buffer(0.003, quad_segs=16))
    return outer.difference(shapely.union_all(cut))


def _l_outline() -> Polygon:
    return _rect(0.40, 0.30).difference(box(0.0, 0.0, 0.2, 0.15))


# An aircraft panel's stack: polyurethane topcoat over epoxy primer over a chromate conversion coat
# on aluminium. Colours as the cell's camera sees them head-on. Thresholds and penetration depths
# put each layer's own recipe (config/sim.toml [recipes]) at 1.15-1.5 times its nominal thickness
# per pass; the topcoat recipe digs only slowly into the primer (a tile overlap does not reach the
# conversion coat), and the primer recipe stays below the conversion coat's threshold.
AERO_STACK = CoatingSpec(
    layers=(
        CoatingLayer("topcoat", 80e-6, (222, 224, 226), threshold=2.0e4, penetration=8.1e-6),
        CoatingLayer("primer", 25e-6, (186, 196, 92), threshold=6.0e4, penetration=4.0e-6),
        CoatingLayer("conversion", 2e-6, (198, 166, 92), threshold=1.5e5, penetration=0.5e-6, opaque=0.8e-6),
    ),
    substrate_srgb=(172, 175, 180),
)


def _hexagon_outline(radius: float) -> Polygon:
    a = np.linspace(0.0, 2 * np.pi, 6, endpoint=False)
    return Polygon(np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1))


SCENES: dict[str, Callable[[], Scene]] = {
    "bent_coupon": lambda: Scene("bent_coupon", Cylinder(0.4), _rect(0.30, 0.20)),
    "rotated_coupon": lambda: Scene(
        "rotated_coupon", Cylinder(0.4), _rect(0.30, 0.20), T_base_part=fixture_pose(spin=np.radians(30))
    ),
    "flat_coupon": lambda: Scene("flat_coupon", Flat(), _rect(0.30, 0.20)),
    "saddle_panel": lambda: Scene("saddle_panel", Saddle(0.3, 0.4), _rect(0.36, 0.26)),
    "steep_bend": lambda: Scene("steep_bend", Knee(-0.03, 0.06, np.radians(50)), box(-0.17, -0.1, 0.11, 0.1)),
    "holes_panel": lambda: Scene("holes_panel", Cylinder(1.0), _holes_panel_outline()),
    "l_panel": lambda: Scene("l_panel", Flat(), _l_outline()),
    "ripple_coupon": lambda: Scene(
        "ripple_coupon", Cylinder(0.4), _rect(0.30, 0.20), ripple_amplitude=0.0004, outlier_fraction=0.004
    ),
    "dome_panel": lambda: Scene("dome_panel", Bump(0.025, 0.07), _rect(0.32, 0.24)),
    # pointed corners: tiles centred off the part, where the fitted model has no data
    "hexagon_panel": lambda: Scene(
        "hexagon_panel", Cylinder(0.6), _hexagon_outline(0.13), T_base_part=fixture_pose(spin=np.radians(45))
    ),
    "triangle_panel": lambda: Scene("triangle_panel", Flat(), Polygon([(-0.15, -0.1), (0.15, -0.1), (0.0, 0.12)])),
    # sheets lying straight on the table, only their thickness proud of it
    "plate_on_table": lambda: Scene("plate_on_table", Flat(), _rect(0.30, 0.20), standoff=0.002),
    "coupon_on_table": lambda: Scene("coupon_on_table", Cylinder(0.4), _rect(0.30, 0.20), standoff=0.002),
    # three layers to strip: topcoat, primer, conversion coat, down to the aluminium
    "layered_panel": lambda: Scene("layered_panel", Cylinder(0.6), _rect(0.30, 0.20), coating=AERO_STACK),
    "layered_holes_panel": lambda: Scene("layered_holes_panel", Cylinder(1.0), _holes_panel_outline(), coating=AERO_STACK),
    # a flange bent 50 degrees away: it returns half the light the flat part does
    "layered_steep_bend": lambda: Scene("layered_steep_bend", Knee(-0.03, 0.06, np.radians(50)), box(-0.17, -0.1, 0.11, 0.1),
                                        coating=AERO_STACK),
    # deeply curved parts, no height field in any frame (#18)
    "leading_edge": lambda: _sheet_scene("leading_edge", LeadingEdge(radius=0.06, taper=0.2), view_spread=50.0),
    "leading_edge_r90": lambda: _sheet_scene(
        "leading_edge_r90", LeadingEdge(radius=0.09, flank=0.04), view_spread=50.0),
    "fairing": lambda: _sheet_scene("fairing", Fairing(), holes=((0.03, 0.06, 0.008),), view_spread=55.0),
    "half_cylinder": lambda: _sheet_scene("half_cylinder", WrappedCylinder(0.08, 0.30), holes=((0.02, -0.05, 0.01),),
                                          view_spread=65.0, standoff=0.02),
}


def _sheet_scene(name: str, sheet: Sheet, holes=(), **kwargs) -> "SheetScene":
    return SheetScene(name, sheet, _sheet_outline(sheet, holes), **kwargs)


SHEET_VIEWS = {"leading_edge": 1, "leading_edge_r90": 1, "fairing": 3, "half_cylinder": 3}  # views the bench scans with


def make_scene(name: str) -> Scene:
    try:
        return SCENES[name]()
    except KeyError:
        raise KeyError(f"unknown scene {name!r}; known: {', '.join(SCENES)}") from None


def rotate_scene(scene: Scene, degrees: float) -> Scene:
    """The same part clamped turned about its normal by ``degrees``."""
    Rz = np.eye(4)
    Rz[:3, :3] = geometry.rotvec_to_matrix([0.0, 0.0, np.radians(degrees)])
    return replace(scene, name=f"{scene.name}_rot{degrees:g}", T_base_part=scene.T_base_part @ Rz)


# --- rendering ---------------------------------------------------------------------------------------

L515_1024 = CameraIntrinsics(width=1024, height=768, fx=731.0, fy=731.0, ppx=511.5, ppy=383.5)
L515_DEPTH_SCALE = 0.00025


def intrinsics_for(width: int, height: int, hfov_deg: float = 70.0) -> CameraIntrinsics:
    fx = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return CameraIntrinsics(width=width, height=height, fx=fx, fy=fx, ppx=(width - 1) / 2, ppy=(height - 1) / 2)


def render(
    scene: Scene,
    T_base_camera: np.ndarray,
    intrinsics: CameraIntrinsics = L515_1024,
    depth_scale: float = L515_DEPTH_SCALE,
    depth_noise: float = 0.0005,
    seed: int = 0,
    max_range: float = 3.0,
    paint: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    coating: "CoatingState | None" = None,
) -> Capture:
    """Ray-cast the part and its fixture plate: depth along the optical axis, shaded colour (the
    part's from ``coating``, the paint left on it, when given). ``paint(p_part, on_part, rgb,
    pixel_size)`` may then change the part's colour before shading (marks the laser left,
    fakes/marks.py): points in the part frame, the pixels' footprint in metres."""
    rng = np.random.default_rng(seed)
    W, H = intrinsics.width, intrinsics.height
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    d_cam = np.stack([(u - intrinsics.ppx) / intrinsics.fx, (v - intrinsics.ppy) / intrinsics.fy, np.ones_like(u)], -1)
    d_cam = d_cam.reshape(-1, 3)
    T_part_camera = geometry.invert(scene.T_base_part) @ T_base_camera
    o = T_part_camera[:3, 3]
    d = d_cam @ T_part_camera[:3, :3].T  # not normalised: t is the depth along the optical axis

    sheet = isinstance(scene, SheetScene)
    if sheet:
        t_part, n_hit = scene.cast_part(o, d)
    else:
        zmin, zmax = scene.z_range()
        zmin -= 0.01
        zmax += 0.01
        t_part = _cast_part(scene, o, d, zmin, zmax)

    plate_z = scene.plate_z()
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plate = (plate_z - o[2]) / d[:, 2]
    hit_plate = np.isfinite(t_plate) & (t_plate > 0)
    p_plate = o + d * np.where(hit_plate, t_plate, 0.0)[:, None]
    hit_plate &= (np.abs(p_plate[:, 0]) <= scene.plate_half_size) & (np.abs(p_plate[:, 1]) <= scene.plate_half_size)

    on_part = np.isfinite(t_part)
    t = np.where(on_part, t_part, np.where(hit_plate, t_plate, np.nan))
    valid = np.isfinite(t) & (t > 0.05) & (t < max_range)
    p = o + d * np.nan_to_num(t)[:, None]

    # depth noise and paint effects
    depth = t.copy()
    if scene.ripple_amplitude > 0:
        ripple = scene.ripple_amplitude * np.sin(2 * np.pi * p[:, 0] / scene.ripple_period) * np.sin(
            2 * np.pi * p[:, 1] / (1.7 * scene.ripple_period)
        )
        depth = np.where(on_part, depth + ripple, depth)
    if depth_noise > 0:
        depth = depth + rng.normal(0.0, depth_noise, depth.shape)
    if scene.outlier_fraction > 0:
        speckle = on_part & (rng.random(depth.shape) < scene.outlier_fraction)
        depth = np.where(speckle, depth + rng.choice([-1, 1], depth.shape) * rng.uniform(0.005, 0.03, depth.shape), depth)
    depth_units = np.where(valid, np.round(depth / depth_scale), 0)
    depth_units = np.clip(depth_units, 0, 65535).astype(np.uint16)

    # Lambertian shading with the light at the camera
    n_part = n_hit if sheet else scene.surface.normal(p[:, 0], p[:, 1])
    n = np.where(on_part[:, None], n_part, np.array([0.0, 0.0, 1.0]))
    view = -d / np.linalg.norm(d, axis=1, keepdims=True)
    shade = 0.3 + 0.7 * np.clip(np.sum(n * view, axis=1), 0.0, 1.0)
    checker = ((np.floor(p[:, 0] / 0.05) + np.floor(p[:, 1] / 0.05)) % 2) * 10.0
    painted = scene.paint_rgb if scene.coating is None else scene.coating.layers[0].srgb  # as painted
    base = np.where(on_part[:, None], np.array(painted, float), np.array(scene.plate_rgb, float) + checker[:, None])
    if coating is not None and on_part.any():
        base[on_part] = coating.srgb_at(p[on_part, 0], p[on_part, 1])
    if paint is not None:
        base = paint(p, on_part, base, np.nan_to_num(t) / intrinsics.fx)
    color = np.clip(base * shade[:, None] + rng.normal(0, 2.0, base.shape), 0, 255)
    color = np.where(valid[:, None], color, 0).astype(np.uint8)

    return Capture(
        color=color.reshape(H, W, 3),
        depth=depth_units.reshape(H, W),
        intrinsics=intrinsics,
        depth_scale=depth_scale,
        T_base_camera=np.asarray(T_base_camera, dtype=float).copy(),
        source=f"fake camera, scene {scene.name}",
        meta={"scene": scene.name},
    )


def scene_capture(
    scene: "Scene | str",
    *,
    width: int = 1024,
    height: int = 768,
    view: int = 0,
    views: int = 1,
    depth_noise: float = 0.0005,
    seed: int = 0,
    coating: "CoatingState | None" = None,
) -> Capture:
    """A rendered frame of ``scene`` from one of its standard views, as the fake camera sees it."""
    scene = make_scene(scene) if isinstance(scene, str) else scene
    eye, target = scene.views(views)[view]
    T_base_camera = geometry.look_at(eye, target, (0.0, 0.0, 1.0))
    return render(scene, T_base_camera, intrinsics_for(width, height), depth_scale=L515_DEPTH_SCALE,
                  depth_noise=depth_noise, seed=seed, coating=coating)


def _cast_part(scene: Scene, o: np.ndarray, d: np.ndarray, zmin: float, zmax: float, samples: int = 80) -> np.ndarray:
    """Ray parameter of the first crossing of z = f(x, y) that lies inside the outline, or nan."""
    n = d.shape[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (zmax - o[2]) / d[:, 2]
        tb = (zmin - o[2]) / d[:, 2]
    t0 = np.clip(np.minimum(ta, tb), 0.0, None)
    t1 = np.maximum(ta, tb)
    ok = np.isfinite(t0) & np.isfinite(t1) & (t1 > t0)
    # cull rays whose path through the slab passes beside the outline's bounding box
    minx, miny, maxx, maxy = scene.outline.bounds
    margin = 0.01
    pa = o[:2] + np.nan_to_num(t0)[:, None] * d[:, :2]
    pb = o[:2] + np.nan_to_num(t1)[:, None] * d[:, :2]
    lo = np.array([minx - margin, miny - margin])
    hi = np.array([maxx + margin, maxy + margin])
    ok &= ~(((pa < lo) & (pb < lo)) | ((pa > hi) & (pb > hi))).any(axis=1)
    t_hit = np.full(n, np.nan)
    if not ok.any():
        return t_hit
    idx = np.nonzero(ok)[0]
    path = float(np.max((t1[idx] - t0[idx]) * np.linalg.norm(d[idx], axis=1)))
    samples = int(np.clip(np.ceil(path / 0.002), 12, samples))
    ts = t0[idx, None] + (t1[idx] - t0[idx])[:, None] * np.linspace(0.0, 1.0, samples)[None, :]

    def g(tt: np.ndarray, rows: np.ndarray) -> np.ndarray:
        dr = d[rows]
        if tt.ndim == 2:
            dr = dr[:, None, :]
        p = o + tt[..., None] * dr
        return p[..., 2] - scene.surface.height(p[..., 0], p[..., 1])

    gs = g(ts, idx)
    above = gs > 0
    cross = above[:, :-1] & ~above[:, 1:]
    for _ in range(2):  # the first crossing may lie outside the outline with the part behind it
        has = cross.any(axis=1)
        k = np.argmax(cross, axis=1)
        rows = idx[has]
        kk = k[has]
        a = ts[has, kk]
        b = ts[has, kk + 1]
        ga = gs[has, kk]
        gb = gs[has, kk + 1]
        for _ in range(6):  # regula falsi with the Illinois tweak is plenty for analytic fields
            m = a - ga * (b - a) / (gb - ga)
            gm = g(m, rows)
            left = gm > 0
            a = np.where(left, m, a)
            ga = np.where(left, gm, ga * 0.5)
            b = np.where(left, b, m)
            gb = np.where(left, gb * 0.5, gm)
        tm = a - ga * (b - a) / (gb - ga)
        x = o[0] + tm * d[rows, 0]
        y = o[1] + tm * d[rows, 1]
        inside = shapely.contains_xy(scene.outline, x, y)
        take = inside & np.isnan(t_hit[rows])
        t_hit[rows[take]] = tm[take]
        # drop the crossing just examined and look at the next one for rows that missed
        sel = np.nonzero(has)[0]
        cross[sel, kk] = False
        cross[sel[inside]] = False
    return t_hit


def cast_rays(scene: Scene, origin_base: np.ndarray, directions_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (metres) along each unit direction from one origin to the part or, past its outline,
    the fixture plate (nan: nothing), and whether it was the part: what a distance sensor sees."""
    T = geometry.invert(scene.T_base_part)
    o = T[:3, :3] @ np.asarray(origin_base, dtype=float) + T[:3, 3]
    d = np.atleast_2d(np.asarray(directions_base, dtype=float)) @ T[:3, :3].T
    zmin, zmax = scene.z_range()
    t_part = _cast_part(scene, o, d, zmin - 0.01, zmax + 0.01)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plate = (scene.plate_z() - o[2]) / d[:, 2]
    p_plate = o + d * np.nan_to_num(t_plate)[:, None]
    hit_plate = (np.isfinite(t_plate) & (t_plate > 0) & (np.abs(p_plate[:, 0]) <= scene.plate_half_size)
                 & (np.abs(p_plate[:, 1]) <= scene.plate_half_size))
    on_part = np.isfinite(t_part)
    t = np.where(on_part, t_part, np.where(hit_plate, t_plate, np.nan))
    return t, on_part
