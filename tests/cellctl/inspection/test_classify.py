"""Every surface point judged from colour against the simulated paint's truth: with the part's
first scan, without it, under strong shading, with the margin toward paint, and what cannot be
judged (an unknown colour, a point no view sees)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cellctl.inspection.classify import EXPOSED, REMAINS, UNSEEN, classify, observe
from fakes.rework_loop import accuracy
from fakes.scenes import AERO_STACK

from .conftest import fired_state


def test_after_the_topcoat_pass_nearly_every_point_is_judged_right(fired):
    obs = observe(fired.grid, [fired.after], fired.ip)
    assert obs.seen.mean() > 0.99
    with_first = classify(fired.grid, obs, fired.refs, 0, fired.ip, fired.before_obs)
    assert with_first.shading_from == "first scan"
    assert accuracy(fired.coating, fired.surface, with_first) >= 0.985
    without = classify(fired.grid, obs, fired.refs, 0, fired.ip, None)
    assert without.shading_from.startswith("a + b cos")
    assert accuracy(fired.coating, fired.surface, without) >= 0.985
    # residue and exposed primer both present in quantity, so the score means something
    assert 0.03 < with_first.area(REMAINS) / with_first.grid.area.sum() < 0.3
    assert with_first.area(EXPOSED) > with_first.area(REMAINS)


def test_the_first_scan_refines_a_reference_that_is_off(fired):
    """The config says the topcoat is a shade bluer than it is on this part."""
    f = fired
    off = f.refs.srgb.copy()
    off[0] = (212, 222, 240)
    refs = replace(f.refs, srgb=off)
    obs = observe(f.grid, [f.after], f.ip)
    c = classify(f.grid, obs, refs, 0, f.ip, f.before_obs)
    assert np.abs(c.refs.srgb[0] - np.array(AERO_STACK.layers[0].srgb)).max() <= 3
    assert accuracy(f.coating, f.surface, c) >= 0.985


@pytest.mark.slow
def test_strong_shading_on_a_steep_bend():
    """50 degrees of bend: the flange returns half the light; shading must not read as a layer."""
    f = fired_state("layered_steep_bend")
    obs = observe(f.grid, [f.after], f.ip)
    assert np.ptp(obs.cos[obs.seen]) > 0.3
    for before in (f.before_obs, None):
        c = classify(f.grid, obs, f.refs, 0, f.ip, before)
        assert accuracy(f.coating, f.surface, c) >= 0.98, c.shading_from


def test_the_margin_leans_toward_paint():
    """Texels showing topcoat and primer mixed in steps: with no margin the nearer reference wins
    (the switch near half and half); with the margin, a texel goes to the primer only when it is
    ``color_margin`` nearer to it, so the switch moves toward the primer side."""
    from cellctl.inspection.classify import InspectParams, Observation, References, TexelGrid
    from cellctl.runtime.config import load_config
    from fakes.scenes import make_scene

    config = load_config().config
    refs = References.from_stack(config, "aero_3layer")
    grid = TexelGrid.build(make_scene("flat_coupon").surface_model(), 0.005)
    n = len(grid.uv)
    m = np.linspace(0.0, 1.0, n)  # share of topcoat in each texel's light
    lin = m[:, None] * refs.linear[0] + (1 - m)[:, None] * refs.linear[1]
    obs = Observation(lin, np.ones(n, bool), np.ones(n), np.zeros(n, int), (np.eye(4),))
    ip = InspectParams.from_config(config)

    def switch(margin: float) -> float:
        c = classify(grid, obs, refs, 0, replace(ip, color_margin=margin), None)
        assert (c.category[m > 0.6] == REMAINS).all() and (c.category[m < 0.2] == EXPOSED).all()
        return float(m[c.category == REMAINS].min())

    plain, leaning = switch(0.0), switch(6.0)
    assert 0.35 < plain < 0.65
    assert leaning < plain - 0.03


def test_an_unknown_colour_counts_as_paint_and_unseen_points_are_not_judged(fired):
    f = fired
    cap = f.after
    color = cap.color.copy()
    h, w = color.shape[:2]
    color[h // 2 - 10:h // 2 + 10, w // 2 - 10:w // 2 + 10] = (25, 20, 120)  # a blue marker line on the part
    marked = replace(cap, color=color)
    obs = observe(f.grid, [marked], f.ip)
    c = classify(f.grid, obs, f.refs, 0, f.ip, f.before_obs)
    assert c.unknown.sum() * f.ip.texel**2 > 1e-4
    assert (c.category[c.unknown] == REMAINS).all()
    # a view that sees only part of the panel: the rest is not judged
    depth = cap.depth.copy()
    depth[:, : w // 2] = 0
    half = replace(cap, depth=depth)
    obs = observe(f.grid, [half], f.ip)
    c = classify(f.grid, obs, f.refs, 0, f.ip, f.before_obs)
    share = (c.category == UNSEEN).mean()
    assert 0.3 < share < 0.7 and (c.top[c.category == UNSEEN] == -1).all()
