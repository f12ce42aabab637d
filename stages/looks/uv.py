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


def _wrap(i: np.ndarray, n: int, mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Integer texel indices i and i + 1 -> their in-range indices, and 0/1 masks (0 for
    ``black`` outside; None when every texel counts)."""
    if mode == "repeat":
        a = np.mod(i, n)
        b = a + 1
        b[b == n] = 0
        return a, b, None, None
    j = i + 1
    if mode == "clamp":
        return np.clip(i, 0, n - 1), np.clip(j, 0, n - 1), None, None
    if mode == "black":
        return (np.clip(i, 0, n - 1), np.clip(j, 0, n - 1), ((i >= 0) & (i < n)).astype(np.float64),
                ((j >= 0) & (j < n)).astype(np.float64))
    out = []
    for k in (i, j):  # mirror
        period = np.mod(k, 2 * n)
        out.append(np.where(period < n, period, 2 * n - 1 - period))
    return out[0], out[1], None, None


def sample(image: np.ndarray, st: np.ndarray, wrap_s: str = "repeat", wrap_t: str = "repeat",
           scale=(1.0, 1.0, 1.0, 1.0), bias=(0.0, 0.0, 0.0, 0.0), lut: np.ndarray | None = None) -> np.ndarray:
    """Bilinear samples (n, C) of ``image`` (H, W, C), decoded, at ``st`` (n, 2); C is
    the image's channels up to 3 (scale and bias apply per channel). With ``lut``, the
    image holds integer levels and ``lut[level]`` is the decoded value (each fetched texel
    is decoded, so a 2048² JPEG stays 4 MB of bytes instead of 100 MB of floats).

    >>> img = np.zeros((2, 2, 3)); img[1, 0] = 1.0  # bottom-left texel
    >>> sample(img, np.array([[0.25, 0.25]]))[0].tolist()
    [1.0, 1.0, 1.0]
    """
    h, w = image.shape[:2]
    st = np.asarray(st, dtype=np.float64).reshape(-1, 2)
    x = st[:, 0] * w - 0.5
    y = (1.0 - st[:, 1]) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    ws = wrap_s if wrap_s in WRAP_MODES else "repeat"
    wt = wrap_t if wrap_t in WRAP_MODES else "repeat"
    c = min(image.shape[2] if image.ndim == 3 else 1, 3)
    flat = image.reshape(h * w, -1)[:, :c]
    i0, i1, mi0, mi1 = _wrap(x0, w, ws)
    j0, j1, mj0, mj1 = _wrap(y0, h, wt)
    j0, j1 = j0 * w, j1 * w
    taps = np.stack([j0 + i0, j1 + i0, j0 + i1, j1 + i1])  # (4, n)
    texels = np.take(flat, taps, axis=0)  # one gather of the flattened image for all four taps
    if lut is not None:
        texels = np.take(lut, texels)  # take: several times faster than fancy indexing
    gx, gy = 1.0 - fx, 1.0 - fy
    weights = np.stack([gx * gy, gx * fy, fx * gy, fx * fy]).astype(texels.dtype if texels.dtype == np.float32
                                                                      else np.float64)
    if mi0 is not None or mj0 is not None:  # black outside [0, 1]
        one = np.ones(len(st))
        mi0, mi1 = (one, one) if mi0 is None else (mi0, mi1)
        mj0, mj1 = (one, one) if mj0 is None else (mj0, mj1)
        weights *= np.stack([mi0 * mj0, mi0 * mj1, mi1 * mj0, mi1 * mj1])
    out = np.einsum("kn,knc->nc", weights, texels).astype(np.float64)  # float32 texels: summed in float32
    return out * np.asarray(scale, dtype=np.float64)[:c] + np.asarray(bias, dtype=np.float64)[:c]


def block_centres(image: np.ndarray, kx: int, ky: int, lut: np.ndarray | None = None) -> np.ndarray:
    """What :func:`sample` gives at the texel centres of a grid ``kx`` × ``ky`` times
    coarser than ``image`` (H, W, C), (H/ky, W/kx, C) float: the texel at each block's centre
    (odd k) or the mean of the two there (even k), per axis: bilinear weights at
    ``x = (i + ½) k − ½`` are exactly those (no wrapping: every tap is inside)."""

    def starts(k):  # the first central texel's offsets within a block
        return [k // 2] if k % 2 else [k // 2 - 1, k // 2]

    h, w = image.shape[:2]
    h, w = h - h % ky, w - w % kx
    acc = None
    for r in starts(ky):
        for c in starts(kx):
            block = image[r:h:ky, c:w:kx]  # a strided view: one texel per block
            block = lut[block] if lut is not None else block.astype(np.float32)
            acc = block if acc is None else acc + block
    n = len(starts(ky)) * len(starts(kx))
    return acc if n == 1 else acc * np.float32(1.0 / n)
