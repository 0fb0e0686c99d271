"""True part geometry that need not be a height field: parametric sheets and an exact ray caster.

A sheet is a map (s, t) -> (x, y, z) in the part frame over a parameter rectangle, with the part's
outline (holes allowed) in (s, t). Leading edges, fairings with steep doubly curved flanks and
cylinders wrapped half way round are sheets: no one frame sees them as a height field.

Rays are first intersected with a fine tessellation (Open3D's BVH: first hits, self-occlusion),
then solved against the exact map by Newton, so a hit is exact far below a micrometre. This code
is the ground truth the renderer and the plan scorer use; it shares nothing with cellctl's own
surface models, so a bug there cannot hide itself here.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely


class Sheet:
    """(s, t) -> part-frame points; s and t in metres (near arc length). The normal S_s x S_t points
    out of the part, toward the robot side of the fixture."""

    bounds: tuple[float, float, float, float]  # s0, s1, t0, t1

    def point(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def derivatives(self, s, t, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(s, dtype=float)
        t = np.asarray(t, dtype=float)
        ds = (self.point(s + h, t) - self.point(s - h, t)) / (2 * h)
        dt = (self.point(s, t + h) - self.point(s, t - h)) / (2 * h)
        return ds, dt

    def normal(self, s, t) -> np.ndarray:
        ds, dt = self.derivatives(s, t)
        n = np.cross(ds, dt)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _stack(x, y, z) -> np.ndarray:
    x, y, z = np.broadcast_arrays(x, y, z)
    return np.stack([x, y, z], axis=-1).astype(float)


@dataclass(frozen=True, eq=False)
class LeadingEdge(Sheet):
    """A wing or stabiliser leading edge, span along y: a nose arc of ``radius`` running to
    ``nose_angle`` either side of the apex, then straight flanks ``flank`` long going on tangent
    (their normals ``nose_angle`` from the apex's). ``taper`` changes the radius along the span
    (0.2: 10 % larger at +y, 10 % smaller at -y), as on a tapered wing."""

    radius: float = 0.06
    nose_angle: float = np.radians(70.0)
    flank: float = 0.05
    span: float = 0.30
    taper: float = 0.0

    @property
    def half_length(self) -> float:
        return self.radius * self.nose_angle + self.flank

    @property
    def bounds(self):  # type: ignore[override]
        return (-self.half_length, self.half_length, -self.span / 2, self.span / 2)

    def point(self, s, t):
        s = np.asarray(s, dtype=float)
        t = np.asarray(t, dtype=float)
        phi = self.nose_angle
        R = self.radius * (1.0 + self.taper * t / self.span)
        ss = s / self.half_length * (R * phi + self.flank)  # the same share of the section at every station
        a = np.clip(ss / R, -phi, phi)
        rest = np.maximum(np.abs(ss) - R * phi, 0.0)
        x = R * np.sin(a) + np.sign(ss) * rest * np.cos(phi)
        z = R * np.cos(a) - R - rest * np.sin(phi)
        return _stack(x, t, z)


@dataclass(frozen=True, eq=False)
class Fairing(Sheet):
    """A flap-track fairing, length along y: elliptic cross sections (half width ``half_width``,
    depth ``depth`` at the middle) out to ``flank_angle`` of the ellipse's parameter, narrowing
    toward both ends (``taper``) while the keel line curves away (``keel_radius``). The flanks are
    steep and doubly curved; s is the ellipse parameter times ``half_width``."""

    half_width: float = 0.08
    depth: float = 0.10
    flank_angle: float = np.radians(70.0)
    length: float = 0.36
    taper: float = 0.45
    keel_radius: float = 0.8

    @property
    def bounds(self):  # type: ignore[override]
        s = self.half_width * self.flank_angle
        return (-s, s, -self.length / 2, self.length / 2)

    def point(self, s, t):
        s = np.asarray(s, dtype=float)
        t = np.asarray(t, dtype=float)
        th = s / self.half_width
        k = 1.0 - self.taper * (2.0 * t / self.length) ** 2
        x = self.half_width * k * np.sin(th)
        z = self.depth * k * (np.cos(th) - 1.0) - t * t / (2.0 * self.keel_radius)
        return _stack(x, t, z)


@dataclass(frozen=True, eq=False)
class WrappedCylinder(Sheet):
    """A cylinder of ``radius`` wrapped ``wrap`` radians round its axis (y), centred on the apex:
    pi is a half cylinder, whose edges face sideways. s is arc length round the cylinder."""

    radius: float = 0.08
    length: float = 0.30
    wrap: float = np.pi

    @property
    def bounds(self):  # type: ignore[override]
        s = self.radius * self.wrap / 2
        return (-s, s, -self.length / 2, self.length / 2)

    def point(self, s, t):
        s = np.asarray(s, dtype=float)
        t = np.asarray(t, dtype=float)
        a = s / self.radius
        return _stack(self.radius * np.sin(a), t, self.radius * (np.cos(a) - 1.0))

    def derivatives(self, s, t, h: float = 0.0):
        a = np.asarray(s, dtype=float) / self.radius
        shape = np.broadcast(a, np.asarray(t)).shape
        a = np.broadcast_to(a, shape)
        ds = np.stack([np.cos(a), np.zeros(shape), -np.sin(a)], axis=-1)
        dt = np.broadcast_to(np.array([0.0, 1.0, 0.0]), shape + (3,)).copy()
        return ds, dt


# --- exact rays against a sheet ---------------------------------------------------------------------


class SheetCaster:
    """First hits and closest points on a sheet inside its outline: tessellation for the search,
    Newton on the exact map for the answer."""

    def __init__(self, sheet: Sheet, outline, step: float = 0.001):
        self.sheet = sheet
        self.outline = outline
        shapely.prepare(outline)
        s0, t0, s1, t1 = outline.bounds
        pad = 2 * step
        s0, s1, t0, t1 = s0 - pad, s1 + pad, t0 - pad, t1 + pad
        b0, b1, c0, c1 = sheet.bounds
        s0, s1, t0, t1 = max(s0, b0 - pad), min(s1, b1 + pad), max(t0, c0 - pad), min(t1, c1 + pad)
        # parameter steps that keep the tessellation's edges under ``step`` on the surface
        gs, gt = np.meshgrid(np.linspace(s0, s1, 17), np.linspace(t0, t1, 17), indexing="ij")
        ds, dt = sheet.derivatives(gs, gt)
        ns = max(2, int(np.ceil((s1 - s0) * np.linalg.norm(ds, axis=-1).max() / step)) + 1)
        nt = max(2, int(np.ceil((t1 - t0) * np.linalg.norm(dt, axis=-1).max() / step)) + 1)
        S, T = np.meshgrid(np.linspace(s0, s1, ns), np.linspace(t0, t1, nt), indexing="ij")
        self.st = np.stack([S.ravel(), T.ravel()], axis=1)
        verts = sheet.point(S, T).reshape(-1, 3)
        i, j = np.meshgrid(np.arange(ns - 1), np.arange(nt - 1), indexing="ij")
        a = (i * nt + j).ravel()
        b, c, d = a + nt, a + 1, a + nt + 1
        tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        cen = self.st[tris].mean(axis=1)
        near = shapely.contains_xy(outline.buffer(1.5 * max((s1 - s0) / (ns - 1), (t1 - t0) / (nt - 1))),
                                   cen[:, 0], cen[:, 1])
        self.tris = tris[near]
        self._verts = verts

    @cached_property
    def _scene(self):
        import open3d as o3d

        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(o3d.core.Tensor(self._verts.astype(np.float32)), o3d.core.Tensor(self.tris.astype(np.uint32)))
        return sc

    def _st_of(self, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
        tri = self.tris[prim]
        w = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)
        return np.einsum("ij,ijk->ik", w, self.st[tri])

    def _raw_hits(self, o: np.ndarray, d: np.ndarray):
        import open3d as o3d

        rays = np.hstack([o, d]).astype(np.float32)
        r = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = r["t_hit"].numpy().astype(float)
        prim = r["primitive_ids"].numpy().astype(np.int64)
        bary = r["primitive_uvs"].numpy().astype(float)
        return t, prim, bary

    def _newton_ray(self, o, d, st, t, iterations: int = 4):
        for _ in range(iterations):
            p = self.sheet.point(st[:, 0], st[:, 1])
            ds, dt = self.sheet.derivatives(st[:, 0], st[:, 1])
            J = np.stack([ds, dt, -d], axis=2)
            F = p - o - t[:, None] * d
            ok = np.abs(np.linalg.det(J)) > 1e-15
            step = np.zeros((len(o), 3))
            step[ok] = np.linalg.solve(J[ok], F[ok][..., None])[..., 0]
            st = st - step[:, :2]
            t = t - step[:, 2]
        return st, t

    def cast(self, o: np.ndarray, d: np.ndarray, max_layers: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """(t, st) of each ray's first hit inside the outline, t in units of |d|; nan where none."""
        o = np.ascontiguousarray(np.broadcast_to(o, d.shape), dtype=float)
        d = np.asarray(d, dtype=float)
        n = len(d)
        t_out = np.full(n, np.nan)
        st_out = np.full((n, 2), np.nan)
        todo = np.arange(n)
        start = np.zeros(n)
        for _ in range(max_layers):
            if todo.size == 0:
                break
            oo = o[todo] + start[todo, None] * d[todo]
            t, prim, bary = self._raw_hits(oo, d[todo])
            hit = np.isfinite(t)
            rows = todo[hit]
            if rows.size == 0:
                break
            st0 = self._st_of(prim[hit], bary[hit])
            st, tt = self._newton_ray(o[rows], d[rows], st0, start[rows] + t[hit])
            close = np.linalg.norm(st - st0, axis=1) < 0.01
            inside = close & shapely.contains_xy(self.outline, st[:, 0], st[:, 1])
            t_out[rows[inside]] = tt[inside]
            st_out[rows[inside]] = st[inside]
            # a hit on the fringe just outside the outline: look on behind it
            again = rows[~inside]
            start[again] = start[again] + t[hit][~inside] + 1e-4 / np.maximum(np.linalg.norm(d[again], axis=1), 1e-12)
            todo = again
        return t_out, st_out

    def closest(self, p: np.ndarray, iterations: int = 5) -> np.ndarray:
        """Parameters (s, t) of the closest sheet point to each of ``p``, over the tessellated part."""
        import open3d as o3d

        r = self._scene.compute_closest_points(o3d.core.Tensor(np.asarray(p, dtype=np.float32)))
        st = self._st_of(r["primitive_ids"].numpy().astype(np.int64), r["primitive_uvs"].numpy().astype(float))
        b0, b1, c0, c1 = self.sheet.bounds
        for _ in range(iterations):  # Gauss-Newton on the distance
            q = self.sheet.point(st[:, 0], st[:, 1])
            ds, dt = self.sheet.derivatives(st[:, 0], st[:, 1])
            J = np.stack([ds, dt], axis=2)
            JtJ = np.einsum("nki,nkj->nij", J, J)
            g = np.einsum("nki,nk->ni", J, p - q)
            st = st + np.linalg.solve(JtJ + 1e-18 * np.eye(2), g[..., None])[..., 0]
            st[:, 0] = np.clip(st[:, 0], b0, b1)
            st[:, 1] = np.clip(st[:, 1], c0, c1)
        return st
