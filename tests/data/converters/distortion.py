"""Lens models in numpy, independent of OpenCV: they make distorted fixture images the converter must undo."""

from __future__ import annotations

import numpy as np


def distort_opencv(x: np.ndarray, y: np.ndarray, k1, k2, p1, p2, k3=0.0) -> tuple[np.ndarray, np.ndarray]:
    """Brown-Conrady radial-tangential model on normalised coordinates (COLMAP OPENCV = OpenCV's)."""
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def distort_fisheye(x: np.ndarray, y: np.ndarray, k1, k2, k3, k4) -> tuple[np.ndarray, np.ndarray]:
    """Equidistant fisheye model (OpenCV fisheye = COLMAP OPENCV_FISHEYE)."""
    r = np.sqrt(x * x + y * y)
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1 + k1 * t2 + k2 * t2**2 + k3 * t2**3 + k4 * t2**4)
    scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
    return x * scale, y * scale


def undistort_points(xd: np.ndarray, yd: np.ndarray, distort, coeffs, iterations: int = 50):
    """Invert ``distort`` numerically; points where the inverse does not converge come back as NaN.

    Radial-tangential: x = (x_d - tangential(x)) / radial(x) iterated; fisheye: Newton on
    theta_d = theta (1 + k1 theta^2 + ...), then r = tan(theta).
    """
    if distort is distort_fisheye:
        k1, k2, k3, k4 = coeffs
        rd = np.sqrt(xd * xd + yd * yd)
        theta = rd.copy()
        for _ in range(iterations):
            t2 = theta * theta
            f = theta * (1 + k1 * t2 + k2 * t2**2 + k3 * t2**3 + k4 * t2**4) - rd
            df = 1 + 3 * k1 * t2 + 5 * k2 * t2**2 + 7 * k3 * t2**3 + 9 * k4 * t2**4
            theta = theta - f / df
        scale = np.where(rd > 1e-12, np.tan(theta) / np.maximum(rd, 1e-12), 1.0)
        x, y = xd * scale, yd * scale
    else:
        k1, k2, p1, p2 = coeffs[:4]
        k3 = coeffs[4] if len(coeffs) > 4 else 0.0
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
            dx, dy = 2 * p1 * x * y + p2 * (r2 + 2 * x * x), p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = (xd - dx) / radial, (yd - dy) / radial
    fx, fy = distort(x, y, *coeffs)
    bad = ~(np.abs(fx - xd) + np.abs(fy - yd) < 1e-6)
    return np.where(bad, np.nan, x), np.where(bad, np.nan, y)


def bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sample img [H, W, C] at pixel coordinates (u, v) with pixel centres at +0.5; 0 outside."""
    H, W = img.shape[:2]
    x, y = u - 0.5, v - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    out = np.zeros(u.shape + img.shape[2:], dtype=np.float64)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            xi, yi = x0 + dx, y0 + dy
            ok = ((xi >= 0) & (xi < W) & (yi >= 0) & (yi < H))[..., None]
            out += np.where(ok, img[yi.clip(0, H - 1), xi.clip(0, W - 1)], 0) * wx * wy
    return out


def distorted_image(img: np.ndarray, K: np.ndarray, distort, coeffs) -> np.ndarray:
    """The image a lens with ``distort`` would take of the pinhole image ``img`` (same K), uint8."""
    H, W = img.shape[:2]
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    xd, yd = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    x, y = undistort_points(xd, yd, distort, coeffs)
    ok = np.isfinite(x) & np.isfinite(y)
    assert ok.all(), f"the test distortion does not invert at {(~ok).sum()} pixels: make it milder"
    out = bilinear(img.astype(np.float64), x * K[0, 0] + K[0, 2], y * K[1, 1] + K[1, 2])
    return (out + 0.5).clip(0, 255).astype(np.uint8)


def resample_pinhole(img: np.ndarray, K_src: np.ndarray, K_dst: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """``img`` (pinhole, K_src) seen by a pinhole camera with K_dst at the same pose, float [h, w, C]; NaN where
    that camera sees beyond ``img``."""
    h, w = hw
    H, W = img.shape[:2]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x, y = (u - K_dst[0, 2]) / K_dst[0, 0], (v - K_dst[1, 2]) / K_dst[1, 1]
    us, vs = x * K_src[0, 0] + K_src[0, 2], y * K_src[1, 1] + K_src[1, 2]
    out = bilinear(img.astype(np.float64), us, vs)
    inside = (us >= 0.5) & (us <= W - 0.5) & (vs >= 0.5) & (vs <= H - 0.5)
    return np.where(inside[..., None], out, np.nan)


def image_error(rgb: np.ndarray, reference: np.ndarray, border: int = 2) -> float:
    """Mean absolute difference over the pixels the reference covers, ``border`` pixels in from the edges."""
    diff = np.abs(rgb.astype(np.float64) - reference)[border:-border, border:-border]
    assert np.isfinite(diff).mean() > 0.5, "the reference covers too little of the image"
    return float(np.nanmean(diff))
