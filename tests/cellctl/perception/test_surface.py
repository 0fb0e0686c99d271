import numpy as np
import pytest

from cellctl.core.errors import PlanError
from cellctl.perception.pipeline import check_fit, perceive
from cellctl.perception.surface import fit_poly3, fit_surface
from cellctl.runtime.config import load_config


@pytest.fixture(scope="module")
def pcfg():
    return load_config().config.perception


def true_error(scene, surface):
    _, p, _ = scene.points_on_part(0.002)
    loc = surface.to_local(p)
    return loc[:, 2] - surface.field.height(loc[:, 0], loc[:, 1])


def test_spline_is_within_0_3_mm_rms_on_a_noisy_bent_coupon(capture_of, pcfg):
    scene, cap = capture_of("bent_coupon", 640, 480, noise=0.0005)
    s = perceive([cap], pcfg).surface
    rms = float(np.sqrt(np.mean(true_error(scene, s) ** 2)))
    assert rms < 0.0003
    assert s.fit.rms < 0.0006 and s.fit.misfit < 0.0001  # the residual is (averaged) sensor noise, not misfit


def test_spline_beats_the_cubic_on_a_saddle(capture_of, pcfg):
    scene, cap = capture_of("saddle_panel", 640, 480)
    spline = perceive([cap], pcfg).surface
    poly = perceive([cap], pcfg.model_copy(update={"surface_model": "poly3"})).surface
    e_s = np.sqrt(np.mean(true_error(scene, spline) ** 2))
    e_p = np.sqrt(np.mean(true_error(scene, poly) ** 2))
    assert e_s < 0.5 * e_p, (e_s, e_p)


def test_poly3_matches_scikit_learn():
    from sklearn.linear_model import LinearRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import PolynomialFeatures

    rng = np.random.default_rng(1)
    uv = rng.uniform(-0.1, 0.1, (500, 2))
    w = 0.3 * uv[:, 0] ** 3 - 2 * uv[:, 0] * uv[:, 1] + 0.1 * uv[:, 1] + rng.normal(0, 1e-5, 500)
    field = fit_poly3(np.column_stack([uv, w]))
    ref = make_pipeline(PolynomialFeatures(3), LinearRegression()).fit(uv, w)
    test = rng.uniform(-0.1, 0.1, (50, 2))
    assert np.allclose(field.height(test[:, 0], test[:, 1]), ref.predict(test), atol=1e-9)


@pytest.mark.parametrize("model", ["spline", "poly3"])
def test_gradient_and_normal_agree_with_finite_differences(capture_of, pcfg, model):
    _, cap = capture_of("dome_panel", 320, 240)
    s = perceive([cap], pcfg.model_copy(update={"surface_model": model})).surface
    u, v, h = np.array([0.01, -0.03]), np.array([0.02, 0.0]), 1e-5
    gu, gv = s.field.gradient(u, v)
    fu = (s.field.height(u + h, v) - s.field.height(u - h, v)) / (2 * h)
    fv = (s.field.height(u, v + h) - s.field.height(u, v - h)) / (2 * h)
    assert np.allclose(gu, fu, atol=1e-5) and np.allclose(gv, fv, atol=1e-5)
    n = s.normal(u, v)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    eye = cap.T_base_camera[:3, 3]
    assert np.all(np.sum(n * (eye - s.point(u, v)), axis=1) > 0), "normals point out of the part, toward the camera"


def test_outline_has_the_holes(capture_of, pcfg):
    scene, cap = capture_of("holes_panel", 640, 480)
    s = perceive([cap], pcfg).surface
    assert len(s.domain.interiors) >= 2  # the round hole and the cut-out at least
    assert s.domain.area == pytest.approx(scene.outline.area, rel=0.01)


def test_fit_over_tolerance_is_refused(capture_of, pcfg):
    _, cap = capture_of("steep_bend", 320, 240)
    poly = perceive([cap], pcfg.model_copy(update={"surface_model": "poly3"})).surface
    with pytest.raises(PlanError, match=r"surface fit misfit .* exceeds perception.fit_tolerance"):
        check_fit(poly, pcfg)


def test_too_few_points():
    with pytest.raises(PlanError, match="at least 30 points"):
        fit_surface(np.zeros((5, 3)), np.ones(3))


def test_three_views_fuse(capture_of, pcfg):
    caps = [capture_of("saddle_panel", 320, 240, view=k, views=3)[1] for k in range(3)]
    r = perceive(caps, pcfg)
    assert [v.registration.fitness > 0.9 for v in r.views[1:]] == [True, True]
    assert r.surface.fit.rms < 0.001


def test_noise_alone_is_no_misfit(capture_of, pcfg):
    """A noisy capture of a smooth part is planned on; a model that cannot follow the part is not."""
    _, noisy = capture_of("bent_coupon", 320, 240, noise=0.002)
    s = perceive([noisy], pcfg).surface
    assert s.fit.rms > 0.0015 and s.fit.misfit < 0.0002
    check_fit(s, pcfg)
