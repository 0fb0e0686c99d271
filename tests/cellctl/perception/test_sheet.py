"""Deeply curved parts: the sheet model, the automatic choice of model, and the fit gate."""

import numpy as np
import pytest

from cellctl.core.errors import PlanError
from cellctl.perception.pipeline import check_fit, local_misfit_problem, perceive
from cellctl.perception.segment import segment
from cellctl.perception.surface import FitDiagnostics, residual_map
from cellctl.runtime.config import load_config

from .conftest import true_errors, truth_mask


@pytest.fixture(scope="module")
def pcfg():
    return load_config().config.perception


@pytest.fixture(scope="module")
def perceived(capture_of, pcfg):
    cache = {}

    def get(name, views=1, model="auto", w=640, h=480):
        key = (name, views, model, w)
        if key not in cache:
            caps = [capture_of(name, w, h, view=k, views=views)[1] for k in range(views)]
            cache[key] = perceive(caps, pcfg.model_copy(update={"surface_model": model}))
        return cache[key]

    return get


@pytest.mark.slow  # 6 s; the sheet model tests cover the flanks at 70 degrees
def test_the_depth_region_keeps_flanks_seen_at_77_degrees(capture_of):
    """A leading edge's flanks step by more than the edge threshold between every two pixels,
    but evenly; they are the part, not an edge."""
    scene, cap = capture_of("leading_edge")
    seg = segment(cap)
    truth = truth_mask(scene, cap)
    assert (seg.mask & truth).sum() > 0.97 * truth.sum()
    assert (seg.mask & ~truth).sum() < 0.005 * truth.sum()


@pytest.mark.parametrize("name, views, w", [("leading_edge", 1, 1024), ("leading_edge_r90", 1, 1024),
                                            ("half_cylinder", 3, 640)])
def test_sheet_model_agrees_with_the_true_surface(perceived, capture_of, pcfg, name, views, w):
    """Flanks at 77 degrees lose a pixel or two at their edge, some millimetres there: the leading
    edges at the bench's 1024 x 768 (the seen report asks for more views of them anyway)."""
    r = perceived(name, views, w=w, h=w * 3 // 4)
    scene = capture_of(name, w, w * 3 // 4)[0]
    assert r.surface.model == "sheet"
    err, ang, w, inside = true_errors(scene, r.surface)
    assert w[inside].sum() > 0.97 * w.sum(), "the model's outline covers the part"
    e = np.abs(err[inside])
    assert np.sqrt(np.mean(e**2)) < 0.00015 and np.percentile(e, 99) < 0.0005  # DOF/2 is 2 mm
    assert np.percentile(ang[inside], 95) < 1.5
    check_fit(r.surface, pcfg)


@pytest.mark.slow
def test_fairing_from_three_views_at_full_resolution(perceived, capture_of, pcfg):
    r = perceived("fairing", 3, w=1024, h=768)
    err, ang, w, inside = true_errors(capture_of("fairing", 1024, 768)[0], r.surface)
    assert r.surface.model == "sheet" and w[inside].sum() > 0.98 * w.sum()
    assert np.percentile(np.abs(err[inside]), 99) < 0.0003 and np.percentile(ang[inside], 99) < 2.0


def test_a_height_field_over_a_leading_edge_is_refused(perceived, pcfg):
    """Today's model on a leading edge: the P-spline height field over the cloud's principal
    plane. Its flanks turn 70 degrees from its axis; it must be refused, not planned."""
    r = perceived("leading_edge", 1, "spline")
    assert r.surface.model == "spline"
    with pytest.raises(PlanError, match=r"height field over a part turning up to 7\d deg .* over \d+ cm\^2 .* near \("):
        check_fit(r.surface, pcfg)


@pytest.mark.parametrize("name", ["bent_coupon", "steep_bend", "dome_panel", "holes_panel"])
def test_auto_keeps_the_height_field_where_the_part_is_one(perceived, name):
    auto, spline = perceived(name, 1, "auto"), perceived(name, 1, "spline")
    assert auto.surface.model == "spline"
    u, v = np.meshgrid(np.linspace(-0.05, 0.05, 5), np.linspace(-0.05, 0.05, 5))
    assert np.array_equal(auto.surface.point(u, v), spline.surface.point(u, v))


def test_sheet_interface_is_consistent(perceived):
    s = perceived("half_cylinder", 3).surface
    c = s.domain.representative_point()
    u = c.x + np.linspace(-0.08, 0.08, 9)
    v = np.full_like(u, c.y)
    p = s.point(u, v)
    su, sv = s.tangents(u, v)
    h = 1e-6
    assert np.allclose(su, (s.point(u + h, v) - s.point(u - h, v)) / (2 * h), atol=1e-5)
    assert np.allclose(np.linalg.norm(np.cross(su, sv), axis=1), s.area_element(u, v))
    assert 0.9 < np.median(np.linalg.norm(su, axis=1)) < 1.1, "(u, v) are near arc length"
    n = s.normal(u, v)
    eyes = s.cloud.eyes
    assert np.all(np.max(np.einsum("ij,kj->ik", n, eyes) - np.sum(n * p, axis=1)[:, None], axis=1) > 0), \
        "each normal faces some camera: out of the part"
    # points off the surface along the normal project back to where they came from
    q = p + 0.004 * n
    uvd = s.project(q)
    assert np.allclose(uvd[:, :2], np.stack([u, v], 1), atol=1e-6) and np.allclose(uvd[:, 2], 0.004, atol=1e-6)
    # rays from a camera meet the surface where project() puts them on it
    eye = eyes[1]
    hit = s.intersect(eye, p - eye)
    assert np.allclose(s.point(hit[:, 0], hit[:, 1]), eye + hit[:, 2:] * (p - eye), atol=1e-7)
    # from a point near the surface, the crossing along a line through it, either way
    back = s.intersect(q, -n, from_origin=True)
    assert np.allclose(back[:, 2], 0.004, atol=1e-6)


def test_the_measured_cloud_rides_with_the_model(perceived):
    r = perceived("half_cylinder", 3)
    mc = r.surface.cloud
    assert mc is r.measured and set(np.unique(mc.view)) == {0, 1, 2} and len(mc.eyes) == 3
    d = np.abs(r.surface.project(mc.points[::20])[:, 2])
    assert np.percentile(d, 99) < 0.001
    assert np.percentile(mc.incidence(), 50) < 40 and np.all(mc.area > 0)


def test_local_gate_finds_a_small_misfit_that_the_average_hides():
    rng = np.random.default_rng(3)
    uv = rng.uniform(-0.15, 0.15, (60_000, 2))
    r = rng.normal(0, 0.0005, len(uv))
    patch = (np.abs(uv[:, 0] - 0.1) < 0.01) & (np.abs(uv[:, 1] + 0.05) < 0.01)  # 4 cm^2 a model misses by 1 mm
    r[patch] += 0.001
    p = np.column_stack([uv, np.zeros(len(uv))])
    noisy = residual_map(uv, r - np.where(patch, 0.001, 0.0), p)
    assert noisy.worst(0.0005)[1] == 0.0, "noise alone fails no cell"
    m = residual_map(uv, r, p)
    worst, area, at = m.worst(0.0005)
    assert worst > 0.0006 and 1.5e-4 < area < 5e-4 and np.allclose(at[:2], [0.1, -0.05], atol=0.012)
    assert float(np.sqrt(np.mean(np.where(patch, 0.001, 0.0) ** 2))) < 0.0001  # the average: a tenth of a mm

    class Surf:
        model = "test"
        fit = FitDiagnostics(0.0, 0.0, 0.0, len(uv), local=m)

    class P:
        fit_tolerance = 0.0005

    assert "systematic residual up to" in local_misfit_problem(Surf(), P())
