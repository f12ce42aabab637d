"""Sampling a ``UsdUVTexture`` at texture coordinates, as UsdPreviewSurface defines it.

``st = (0, 0)`` is the lower-left corner of the image (UsdPreviewSurface spec), so pixel
coordinates are ``x = s W − 0.5`` and ``y = (1 − t) H − 0.5`` (row 0 is the top), sampled
bilinearly after the wrap mode: ``repeat`` (the fallback, also for ``useMetadata``),
``mirror``, ``clamp`` (edge texels) or ``black`` (0 outside [0, 1]). The result is
``texel · scale + bias`` per channel.

References
----------
UsdPreviewSurface specification, *UsdUVTexture* (inputs file, st, wrapS, wrapT, scale,
bias, sourceColorSpace).
"""

from __future__ import annotations

import numpy as np

WRAP_MODES = ("repeat", "mirror", "clamp", "black")


def _wrap(i: np.ndarray, n: int, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Integer texel indices -> in-range indices and a 0/1 mask (0 for ``black`` outside)."""
    inside = (i >= 0) & (i < n)
    if mode == "clamp":
        return np.clip(i, 0, n - 1), np.ones(i.shape)
    if mode == "black":
        return np.clip(i, 0, n - 1), inside.astype(np.float64)
    if mode == "mirror":
        period = np.mod(i, 2 * n)
        return np.where(period < n, period, 2 * n - 1 - period), np.ones(i.shape)
    return np.mod(i, n), np.ones(i.shape)  # repeat


def sample(image: np.ndarray, st: np.ndarray, wrap_s: str = "repeat", wrap_t: str = "repeat",
           scale=(1.0, 1.0, 1.0, 1.0), bias=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """Bilinear samples (n, 3) of ``image`` (H, W, 3), decoded, at ``st`` (n, 2).

    >>> img = np.zeros((2, 2, 3)); img[1, 0] = 1.0  # bottom-left texel
    >>> sample(img, np.array([[0.25, 0.25]]))[0].tolist()
    [1.0, 1.0, 1.0]
    """
    h, w = image.shape[:2]
    st = np.asarray(st, dtype=np.float64).reshape(-1, 2)
    x = st[:, 0] * w - 0.5
    y = (1.0 - st[:, 1]) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    ws = wrap_s if wrap_s in WRAP_MODES else "repeat"
    wt = wrap_t if wrap_t in WRAP_MODES else "repeat"
    out = np.zeros((len(st), 3))
    for dx, wx in ((0, 1.0 - fx), (1, fx)):
        i, mi = _wrap(x0 + dx, w, ws)
        for dy, wy in ((0, 1.0 - fy), (1, fy)):
            j, mj = _wrap(y0 + dy, h, wt)
            out += (wx * wy * mi * mj)[:, None] * image[j, i, :3]
    return out * np.asarray(scale, dtype=np.float64)[:3] + np.asarray(bias, dtype=np.float64)[:3]
