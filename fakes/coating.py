"""The simulated part's paint: each layer's thickness on a texture over the part, ablated by the
tiles the laser rasters, and the colour the camera sees from what is left.

The texture is a grid in the part frame's x-y (``texel`` metres, 1 mm by default), over the
outline. Each layer has a thickness per texel (its nominal value with seeded, smooth variation,
thicker patches and edges) and an ablation efficiency per texel (weak spots where the paint is
harder to take off), so a pass with the layer's recipe leaves some paint behind and the rework
loop has something to find.

Ablation follows the logarithmic law of pulsed ablation: a pulse of fluence F (energy over the
spot's area) takes ``penetration * ln(F / threshold)`` off a layer when F exceeds the layer's
threshold, and a raster pass puts ``spot area * prf / (scan_speed * line_pitch)`` pulses on every
point. The pulses of a pass work down through the layers: what one layer does not need goes
into the next. Out of focus the spot grows (fluence falls, pulses per point rise); at an angle
the fluence on the surface falls by the cosine. The substrate is not ablated; rastering it once
it is bare is counted (``bare_rastered_m2``).

Colour: each layer lets the one below show through while it is thinner than ``opaque``; the
camera sees the composite (``srgb_at``). Ground truth for tests (``top_layer``) counts a layer as
present where it is thicker than half of ``opaque``.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import shapely
from scipy import ndimage
from shapely.geometry import Polygon, box

from cellctl.core import geometry

if TYPE_CHECKING:
    from fakes.scenes import Scene


@dataclass(frozen=True)
class CoatingLayer:
    name: str
    thickness: float  # nominal, metres
    srgb: tuple[int, int, int]  # as the camera sees it head-on under the cell's light (truth)
    threshold: float  # J/m^2: pulses below this fluence do not ablate the layer
    penetration: float  # metres a pulse takes off at e times the threshold (1 / effective absorption)
    opaque: float = 1e-6  # metres: thinner than this, the layer below shows through


@dataclass(frozen=True)
class CoatingSpec:
    """A scene's paint stack, top layer first, over its substrate."""

    layers: tuple[CoatingLayer, ...]
    substrate_srgb: tuple[int, int, int]
    substrate: str = "aluminium"
    spot_diameter: float = 100e-6  # metres, the fake scan head's focused spot


@dataclass(frozen=True)
class Variation:
    """How the paint varies over the part (config [sim.coating]); all of it from one seed."""

    thickness_variation: float = 0.08
    correlation: float = 0.03
    patches: int = 5
    patch_extra: float = 0.6
    patch_radius: float = 0.012
    edge_extra: float = 0.3
    edge_width: float = 0.004
    weak_spots: int = 4
    weak_efficiency: float = 0.65
    seed: int = 0

    @classmethod
    def from_config(cls, sim) -> "Variation":
        c = sim.coating
        return cls(thickness_variation=c.thickness_variation, correlation=c.correlation, patches=c.patches,
                   patch_extra=c.patch_extra, patch_radius=c.patch_radius, edge_extra=c.edge_extra,
                   edge_width=c.edge_width, weak_spots=c.weak_spots, weak_efficiency=c.weak_efficiency,
                   seed=sim.seed if c.seed is None else c.seed)


@dataclass(frozen=True)
class Shot:
    """One raster of a tile, as the coating sees it: where the tool was and what it ran."""

    T_base_tool: np.ndarray
    size: float
    clip: tuple[tuple[float, float], ...] | None
    passes: int
    power_w: float  # average power at the part, watts
    prf: float  # Hz
    scan_speed: float  # m/s
    line_pitch: float  # m
    focal_length: float
    depth_of_field: float
    fraction: float = 1.0  # of the raster completed (lines run from -y to +y in tile coordinates)


@dataclass
class ShotResult:
    rastered_m2: float = 0.0  # part area the raster covered
    bare_rastered_m2: float = 0.0  # ... of it already bare substrate when the raster began
    removed_m3: dict[str, float] = field(default_factory=dict)


def _srgb_to_linear(rgb) -> np.ndarray:
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(lin: np.ndarray) -> np.ndarray:
    c = np.clip(lin, 0.0, None)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055) * 255.0


class CoatingState:
    """The paint on one simulated part; mutated by ``apply``, read by the renderer and checkers."""

    def __init__(self, scene: "Scene", spec: CoatingSpec, variation: Variation = Variation(), texel: float = 0.001):
        self.scene = scene
        self.spec = spec
        self.variation = variation
        self.texel = texel
        minx, miny, maxx, maxy = scene.outline.bounds
        self.x0, self.y0 = minx, miny
        self.nx = int(np.ceil((maxx - minx) / texel))
        self.ny = int(np.ceil((maxy - miny) / texel))
        gx = minx + (np.arange(self.nx) + 0.5) * texel
        gy = miny + (np.arange(self.ny) + 0.5) * texel
        X, Y = np.meshgrid(gx, gy)  # (ny, nx)
        self.xy = np.stack([X, Y], axis=-1)
        self.inside = shapely.contains_xy(scene.outline, X, Y)
        z = scene.surface.height(X, Y)
        gxx, gyy = scene.surface.gradient(X, Y)
        self.area = np.where(self.inside, texel * texel * np.sqrt(1 + gxx**2 + gyy**2), 0.0)
        self.p_base = geometry.transform_points(scene.T_base_part, np.stack([X, Y, z], -1).reshape(-1, 3)).reshape(
            self.ny, self.nx, 3)
        self.n_base = scene.surface.normal(X, Y) @ scene.T_base_part[:3, :3].T
        rng = np.random.default_rng(variation.seed)
        self.thickness = np.stack([self._thickness(layer, rng) for layer in spec.layers])  # (L, ny, nx)
        self.efficiency = np.stack([self._efficiency(rng) for _ in spec.layers])
        self.initial = self.thickness.copy()
        # texels just outside the outline (a hole's rim, an edge) take the paint of the nearest texel on
        # the part, so a ray that hits the part next to its edge never shows bare metal that is not there
        _, (ni, nj) = ndimage.distance_transform_edt(~self.inside, return_indices=True)
        self._nearest = (ni, nj)
        self.rastered_m2 = 0.0
        self.bare_rastered_m2 = 0.0
        self.shots = 0
        self._lock = threading.RLock()  # the laser's thread ablates while the camera's renders
        self._lin = np.stack([_srgb_to_linear(layer.srgb) for layer in spec.layers] + [_srgb_to_linear(spec.substrate_srgb)])

    def copy(self) -> "CoatingState":
        """An independent copy of the paint as it is now (for trying a plan without firing it)."""
        import copy as _copy

        with self._lock:
            other = _copy.copy(self)
            other.thickness = self.thickness.copy()
        other._lock = threading.RLock()
        return other

    # --- the paint as made ------------------------------------------------------------------------
    def _smooth(self, rng: np.random.Generator, length: float) -> np.ndarray:
        noise = rng.standard_normal((self.ny, self.nx))
        f = ndimage.gaussian_filter(noise, sigma=max(length / self.texel, 0.5), mode="reflect")
        s = f[self.inside].std() if self.inside.any() else 1.0
        return f / (s if s > 0 else 1.0)

    def _bumps(self, rng: np.random.Generator, count: int, radius: float) -> np.ndarray:
        out = np.zeros((self.ny, self.nx))
        idx = np.flatnonzero(self.inside)
        if count <= 0 or idx.size == 0:
            return out
        for k in rng.choice(idx, size=min(count, idx.size), replace=False):
            c = self.xy.reshape(-1, 2)[k]
            r = radius * rng.uniform(0.6, 1.4)
            d2 = np.sum((self.xy - c) ** 2, axis=-1)
            out = np.maximum(out, np.exp(-d2 / (2 * r * r)))
        return out

    def _thickness(self, layer: CoatingLayer, rng: np.random.Generator) -> np.ndarray:
        v = self.variation
        t = 1.0 + v.thickness_variation * self._smooth(rng, v.correlation)
        t += v.patch_extra * self._bumps(rng, v.patches, v.patch_radius)
        if v.edge_extra > 0:
            edge = ndimage.distance_transform_edt(self.inside) * self.texel
            t += v.edge_extra * np.exp(-edge / v.edge_width)
        return np.where(self.inside, layer.thickness * np.clip(t, 0.2, None), 0.0)

    def _efficiency(self, rng: np.random.Generator) -> np.ndarray:
        v = self.variation
        e = 1.0 + 0.03 * self._smooth(rng, v.correlation)
        e -= (1.0 - v.weak_efficiency) * self._bumps(rng, v.weak_spots, v.patch_radius)
        return np.clip(e, 0.05, None)

    # --- truth ---------------------------------------------------------------------------------------
    def top_layer(self) -> np.ndarray:
        """Index of the topmost layer present at each texel (len(layers) = bare substrate; -1 off the part)."""
        L = len(self.spec.layers)
        floor = np.array([0.5 * layer.opaque for layer in self.spec.layers])[:, None, None]
        present = self.thickness > floor
        top = np.where(present.any(axis=0), np.argmax(present, axis=0), L)
        return np.where(self.inside, top, -1)

    def area_where(self, mask: np.ndarray) -> float:
        return float(self.area[mask & self.inside].sum())

    def part_area(self) -> float:
        return float(self.area.sum())

    def at(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Texel indices (row, col) of part-frame points, clipped to the grid."""
        j = np.clip(np.floor((np.asarray(x) - self.x0) / self.texel).astype(int), 0, self.nx - 1)
        i = np.clip(np.floor((np.asarray(y) - self.y0) / self.texel).astype(int), 0, self.ny - 1)
        return i, j

    def linear_rgb(self) -> np.ndarray:
        """The composite colour of every texel, linear RGB (ny, nx, 3)."""
        L = len(self.spec.layers)
        out = np.zeros((self.ny, self.nx, 3))
        through = np.ones((self.ny, self.nx))
        with self._lock:
            thickness = self.thickness.copy()
        for k in range(L):
            a = np.clip(thickness[k] / self.spec.layers[k].opaque, 0.0, 1.0)
            out += (through * a)[..., None] * self._lin[k]
            through *= 1.0 - a
        out += through[..., None] * self._lin[L]
        return out

    def srgb_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """sRGB 0-255 (float) the camera sees head-on at part-frame points."""
        i, j = self.at(x, y)
        ni, nj = self._nearest
        return _linear_to_srgb(self.linear_rgb()[ni[i, j], nj[i, j]])

    # --- ablation ------------------------------------------------------------------------------------
    def raster_mask(self, shot: Shot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col) of the texels the shot rasters and their height off its focal plane (m)."""
        T = np.asarray(shot.T_base_tool, dtype=float)
        c = T[:3, 3] + shot.focal_length * T[:3, 2]
        c_part = geometry.transform_points(geometry.invert(self.scene.T_base_part), c[None])[0]
        reach = shot.size * 0.75 + 0.01
        i0, j0 = self.at(c_part[0] - reach, c_part[1] - reach)
        i1, j1 = self.at(c_part[0] + reach, c_part[1] + reach)
        ii, jj = np.mgrid[int(i0):int(i1) + 1, int(j0):int(j1) + 1]
        ii, jj = ii.ravel(), jj.ravel()
        keep = self.inside[ii, jj]
        ii, jj = ii[keep], jj[keep]
        d = self.p_base[ii, jj] - c
        x, y, h = d @ T[:3, 0], d @ T[:3, 1], d @ T[:3, 2]
        half = shot.size / 2
        sel = (np.abs(x) <= half) & (np.abs(y) <= half) & (y <= -half + shot.fraction * shot.size)
        if shot.clip is not None and sel.any():
            poly = Polygon(shot.clip)
            if not poly.is_valid:
                poly = shapely.make_valid(poly)
            poly = poly.intersection(box(-half, -half, half, half))
            k = np.flatnonzero(sel)
            sel[k] = shapely.contains_xy(poly, x[k], y[k]) | shapely.intersects_xy(poly.boundary, x[k], y[k])
        return ii[sel], jj[sel], h[sel]

    def apply(self, shot: Shot) -> ShotResult:
        """Ablate what the shot rasters; returns the areas for the checkers."""
        with self._lock:
            return self._apply(shot)

    def _apply(self, shot: Shot) -> ShotResult:
        ii, jj, h = self.raster_mask(shot)
        res = ShotResult()
        self.shots += 1
        if ii.size == 0:
            return res
        area = self.area[ii, jj]
        bare = ~(self.thickness[:, ii, jj] > 0).any(axis=0)
        res.rastered_m2 = float(area.sum())
        res.bare_rastered_m2 = float(area[bare].sum())
        self.rastered_m2 += res.rastered_m2
        self.bare_rastered_m2 += res.bare_rastered_m2
        T = np.asarray(shot.T_base_tool, dtype=float)
        cos = np.abs(self.n_base[ii, jj] @ T[:3, 2])
        spot = np.pi * (self.spec.spot_diameter / 2) ** 2
        z_r = 1.58 * shot.depth_of_field / 2  # the spot area grows 10 % at the edge of the depth of field
        grow = 1.0 + (h / z_r) ** 2
        fluence = shot.power_w / shot.prf / (spot * grow) * cos
        pulses = spot * grow * shot.prf / (shot.scan_speed * shot.line_pitch) * shot.passes
        for k, layer in enumerate(self.spec.layers):
            t = self.thickness[k, ii, jj]
            with np.errstate(divide="ignore"):
                per_pulse = layer.penetration * np.log(np.maximum(fluence, 1e-12) / layer.threshold)
            per_pulse = np.clip(per_pulse, 0.0, None) * self.efficiency[k, ii, jj]
            can = per_pulse * pulses
            took = np.minimum(t, can)
            self.thickness[k, ii, jj] = t - took
            res.removed_m3[layer.name] = float((took * area).sum())
            # what this layer did not need works on the next one
            with np.errstate(divide="ignore", invalid="ignore"):
                used = np.where(per_pulse > 0, took / per_pulse, np.where(t > 0, pulses, 0.0))
            pulses = np.clip(pulses - used, 0.0, None)
        return res


def shot_from(T_base_tool: np.ndarray, size: float, clip: Sequence | None, passes: int, recipe, nominal_power: float,
              focal_length: float, depth_of_field: float, fraction: float = 1.0, power: float | None = None) -> Shot:
    """A Shot from a recipe-like object (power, prf, scan_speed, line_pitch); ``power`` (a fraction
    of nominal) overrides the recipe's, as the source's set-point does."""
    p = recipe.power if power is None else power
    return Shot(T_base_tool=np.asarray(T_base_tool, dtype=float), size=size,
                clip=None if clip is None else tuple(tuple(c) for c in clip), passes=passes,
                power_w=p * nominal_power, prf=recipe.prf, scan_speed=recipe.scan_speed,
                line_pitch=recipe.line_pitch, focal_length=focal_length, depth_of_field=depth_of_field,
                fraction=fraction)


def fire_plan(coating: CoatingState, plan, recipe, nominal_power: float, passes: int | None = None) -> ShotResult:
    """Every tile of ``plan`` rastered with ``recipe``, in order (no robot, no time): the bench's and
    the capture tool's way of running a plan on the simulated paint."""
    total = ShotResult()
    for t in plan.tiles:
        s = shot_from(t.T_base_tool(), t.size, t.clip, passes or recipe.passes, recipe, nominal_power,
                      plan.focal_length, plan.depth_of_field)
        r = coating.apply(s)
        total.rastered_m2 += r.rastered_m2
        total.bare_rastered_m2 += r.bare_rastered_m2
        for k, v in r.removed_m3.items():
            total.removed_m3[k] = total.removed_m3.get(k, 0.0) + v
    return total
