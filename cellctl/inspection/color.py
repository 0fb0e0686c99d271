"""Colour spaces the inspection compares in: sRGB (0-255, what cameras and configs give), linear
RGB (where light adds and shading scales), CIELAB (D65, where distance is perceptual)."""

from __future__ import annotations

import numpy as np

# sRGB primaries to CIE XYZ, D65 white (IEC 61966-2-1)
_M = np.array([[0.4124564, 0.3575761, 0.1804375],
               [0.2126729, 0.7151522, 0.0721750],
               [0.0193339, 0.1191920, 0.9503041]])
_WHITE = _M.sum(axis=1)  # XYZ of linear (1, 1, 1)


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """sRGB 0-255 (any shape ending in 3) to linear RGB 0-1."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(lin: np.ndarray) -> np.ndarray:
    """Linear RGB 0-1 to sRGB 0-255 (float; clip and round to store)."""
    c = np.clip(np.asarray(lin, dtype=np.float64), 0.0, None)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)
    return s * 255.0


def linear_to_lab(lin: np.ndarray) -> np.ndarray:
    """Linear RGB to CIELAB (L* 0-100) under D65."""
    xyz = np.asarray(lin, dtype=np.float64) @ _M.T / _WHITE
    d = 6.0 / 29.0
    f = np.where(xyz > d**3, np.cbrt(np.maximum(xyz, 0.0)), xyz / (3 * d * d) + 4.0 / 29.0)
    L = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    b = 200.0 * (f[..., 1] - f[..., 2])
    return np.stack([L, a, b], axis=-1)


def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    return linear_to_lab(srgb_to_linear(rgb))


def delta_e(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """CIE76 colour difference: Euclidean distance in CIELAB (about 2.3 is just noticeable)."""
    return np.linalg.norm(np.asarray(lab1, dtype=np.float64) - np.asarray(lab2, dtype=np.float64), axis=-1)


def scaled_lab(scale: np.ndarray, lin: np.ndarray) -> np.ndarray:
    """CIELAB of every reference ``lin`` (K, 3) scaled by every factor ``scale`` (N,): (N, K, 3).
    The same as ``linear_to_lab(scale[:, None, None] * lin)``, with the cube roots taken once per
    factor and once per reference (cbrt(s x) = cbrt(s) cbrt(x)) instead of N x K x 3 times."""
    d = 6.0 / 29.0
    xyz = np.asarray(lin, dtype=np.float64) @ _M.T / _WHITE  # (K, 3)
    s = np.asarray(scale, dtype=np.float64)[:, None, None]
    sx = s * xyz[None]
    f = np.where(sx > d**3, np.cbrt(np.maximum(s, 0.0)) * np.cbrt(np.maximum(xyz, 0.0))[None], sx / (3 * d * d) + 4.0 / 29.0)
    return np.stack([116.0 * f[..., 1] - 16.0, 500.0 * (f[..., 0] - f[..., 1]), 200.0 * (f[..., 1] - f[..., 2])], axis=-1)
