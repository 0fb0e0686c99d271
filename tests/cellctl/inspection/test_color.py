"""sRGB, linear RGB and CIELAB against published reference values."""

import numpy as np
import pytest

from cellctl.inspection.color import delta_e, linear_to_srgb, srgb_to_lab, srgb_to_linear


@pytest.mark.parametrize("rgb, lab", [
    ((255, 255, 255), (100.0, 0.0, 0.0)),
    ((0, 0, 0), (0.0, 0.0, 0.0)),
    ((255, 0, 0), (53.24, 80.09, 67.20)),
    ((0, 255, 0), (87.73, -86.18, 83.18)),
    ((0, 0, 255), (32.30, 79.19, -107.86)),
    ((128, 128, 128), (53.59, 0.0, 0.0)),
])
def test_lab_of_known_colours(rgb, lab):
    assert np.allclose(srgb_to_lab(np.array(rgb, float)), lab, atol=0.05)


def test_linear_round_trip_and_delta_e():
    v = np.arange(256.0)
    assert np.allclose(linear_to_srgb(srgb_to_linear(v)), v, atol=1e-9)
    assert srgb_to_linear(np.array([0.0, 255.0])).tolist() == [0.0, 1.0]
    a, b = srgb_to_lab(np.array([200.0, 30, 30])), srgb_to_lab(np.array([200.0, 30, 30]))
    assert delta_e(a, b) == 0
    assert delta_e(np.array([50.0, 0, 0]), np.array([53.0, 4.0, 0])) == pytest.approx(5.0)


def test_scaled_lab_is_lab_of_the_scaled_colours():
    from cellctl.inspection.color import linear_to_lab, scaled_lab

    rng = np.random.default_rng(1)
    lin = rng.uniform(0.0, 1.0, (4, 3))
    lin[0] = (0.001, 0.002, 0.0005)  # in the linear toe of L*
    s = np.concatenate([rng.uniform(0.02, 1.5, 50), [0.0, 1.0]])
    want = linear_to_lab(s[:, None, None] * lin[None])
    assert np.allclose(scaled_lab(s, lin), want, atol=1e-9)
