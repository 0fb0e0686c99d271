"""Residue regions: specks under min_area left alone, small clean islands filled, the margin
grown within the part."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import Point

from cellctl.inspection.classify import (
    EXPOSED,
    REMAINS,
    Classification,
    InspectParams,
    References,
    TexelGrid,
)
from cellctl.inspection.residue import residue_map
from cellctl.runtime.config import load_config
from fakes.scenes import make_scene


@pytest.fixture(scope="module")
def setup():
    config = load_config().config
    surface = make_scene("flat_coupon").surface_model()
    grid = TexelGrid.build(surface, 0.001)
    return config, surface, grid, References.from_stack(config, "aero_3layer")


def judged(grid, refs, remains: np.ndarray) -> Classification:
    n = len(grid.uv)
    cat = np.where(remains, REMAINS, EXPOSED)
    return Classification(grid, refs, 0, np.where(remains, 0, 1), cat, np.zeros(n, bool), np.zeros((n, 4)),
                          np.ones(n), "test")


def test_specks_are_ignored_islands_filled_and_the_margin_grown(setup):
    config, surface, grid, refs = setup
    uv = grid.uv
    blob = shapely.contains_xy(Point(0.0, 0.0).buffer(0.02), uv[:, 0], uv[:, 1])  # 12.6 cm2 of residue
    island = np.zeros(len(uv), bool)
    island[np.argsort(np.hypot(uv[:, 0] - 0.005, uv[:, 1]))[:2]] = True  # a clean pore in it, 2 mm2
    speck = np.zeros(len(uv), bool)
    speck[np.argsort(np.hypot(uv[:, 0] - 0.1, uv[:, 1] - 0.05))[:3]] = True  # 3 texels: 3 mm2 < min_area
    remains = (blob & ~island) | speck
    ip = InspectParams.from_config(config)
    r = residue_map(judged(grid, refs, remains), surface.domain, ip.min_area, ip.margin)
    assert island.any() and speck.sum() == 3 and ip.min_area > 3e-6
    assert r.ignored[speck].all() and not r.ignored[blob].any()
    assert r.remains[island].all()  # filled: rastered with the blob, no sliver left out
    assert r.pieces == 1
    assert r.residue_area == pytest.approx(np.pi * 0.02**2, rel=0.03)
    assert r.rework_area == pytest.approx(np.pi * (0.02 + ip.margin) ** 2, rel=0.03)
    assert r.rework.within(surface.domain.buffer(1e-9))


def test_the_margin_stops_at_the_part_edge(setup):
    config, surface, grid, refs = setup
    uv = grid.uv
    minx, miny, maxx, maxy = surface.domain.bounds
    edge = (uv[:, 0] > maxx - 0.01) & (np.abs(uv[:, 1]) < 0.02)  # residue along the right edge
    r = residue_map(judged(grid, refs, edge), surface.domain, 4e-6, 0.003)
    assert r.rework.bounds[2] <= maxx + 1e-9
    assert r.rework_area == pytest.approx(0.013 * 0.046, rel=0.05)


def test_nothing_left_is_an_empty_region(setup):
    config, surface, grid, refs = setup
    r = residue_map(judged(grid, refs, np.zeros(len(grid.uv), bool)), surface.domain, 4e-6, 0.002)
    assert r.residue_area == 0 and r.rework.is_empty and r.pieces == 0
    assert r.summary()["residue_fraction"] == 0


def test_the_band_reaches_less_far_onto_bare_substrate_when_asked(setup):
    config, surface, grid, refs = setup
    uv = grid.uv
    blob = shapely.contains_xy(Point(0.0, 0.0).buffer(0.015), uv[:, 0], uv[:, 1])
    n = len(uv)
    bare = (uv[:, 0] > 0.0) & ~blob  # right of the blob the part is bare already
    cat = np.where(blob, REMAINS, np.where(bare, 2, EXPOSED))
    c = Classification(grid, refs, 2, np.where(blob, 2, np.where(bare, 3, 2)), cat, np.zeros(n, bool),
                       np.zeros((n, 4)), np.ones(n), "test")
    wide = residue_map(c, surface.domain, 4e-6, 0.003)
    narrow = residue_map(c, surface.domain, 4e-6, 0.003, substrate_margin=0.001)
    on_bare = shapely.box(0.0, -0.1, 0.2, 0.1).difference(wide.regions)

    def band(r):
        return r.rework.difference(r.regions)

    assert band(narrow).intersection(on_bare).area < 0.5 * band(wide).intersection(on_bare).area
    assert band(narrow).difference(on_bare).area == pytest.approx(band(wide).difference(on_bare).area, rel=0.05)
    assert narrow.rework.contains(narrow.regions.buffer(0.001 - 0.0005 - 1e-4))  # less the smoothing: half a texel
