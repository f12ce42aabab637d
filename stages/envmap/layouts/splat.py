"""What every layout shares: power-preserving resampling between layouts (splatting),
nearest lookup, and supersampled pixel solid angles.

Resampling (:func:`resample`) splats power: each source pixel is cut into ``s x s``
sub-pixels, each carries ``L · dω`` bilinearly to the target pixel centres around its
direction, and a target pixel's value is the power it received over its own solid angle.
The total power ``Σ L Ω`` is so kept up to the quadrature of the sub-pixel solid angles,
which matters for a small sun: normalising by the received solid angle instead (a mean)
let the sun's power follow the sampling pattern, 4–10% off in irradiance on quarry_01_1k.
"""

from __future__ import annotations

import numpy as np

from stages.envmap.layouts.registry import direction_to_pixel, layout_module, pixel_to_direction


def sample_nearest(img: np.ndarray, layout: str, d: np.ndarray) -> np.ndarray:
    """The source pixel each direction falls in (no filtering)."""
    h, w = img.shape[:2]
    x, y = direction_to_pixel(layout, w, h, d)
    i = np.clip(np.floor(x).astype(np.int64), 0, w - 1)
    j = np.clip(np.floor(y).astype(np.int64), 0, h - 1)
    return img[j, i]


def supersampled_solid_angles(layout: str, width: int, height: int, supersample: int = 4) -> np.ndarray:
    """Solid angle (sr) of every pixel, (H, W), by a ``supersample``² quadrature of dω."""
    s = int(supersample)
    offs = (np.arange(s) + 0.5) / s
    out = np.empty((height, width))
    for j in range(0, height, 64):
        rows = np.arange(j, min(height, j + 64))
        ys = (rows[:, None] + offs[None, :]).ravel()
        xs = (np.arange(width)[:, None] + offs[None, :]).ravel()
        X, Y = np.meshgrid(xs, ys)
        _, dom, valid = pixel_to_direction(layout, width, height, X.ravel(), Y.ravel())
        dom = np.where(valid, dom, 0.0).reshape(len(rows), s, width, s)
        out[rows] = dom.sum(axis=(1, 3)) / (s * s)
    return out




def _tent_splat(tx, ty, W, H, wrap_x):
    """Bilinear (tent) splat of positions onto pixel centres: (indices (4, n), weights (4, n))."""
    fx, fy = tx - 0.5, ty - 0.5
    i0, j0 = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    ax, ay = fx - i0, fy - j0
    idx, wts = [], []
    for di, wx in ((0, 1.0 - ax), (1, ax)):
        i = i0 + di
        i = np.mod(i, W) if wrap_x else np.clip(i, 0, W - 1)
        for dj, wy in ((0, 1.0 - ay), (1, ay)):
            j = np.clip(j0 + dj, 0, H - 1)  # past a pole: the pole row (reflection in v)
            idx.append(j * W + i)
            wts.append(wx * wy)
    return np.stack(idx), np.stack(wts)


def _splat(img, src, dst, W, H, s, j, i):
    """Power ``L dω`` of source pixels (j, i) cut into s x s sub-pixels, tent-splatted.

    Returns (power (H*W, C), solid angle received (H*W,)).
    """
    h, w, nc = img.shape
    offs = (np.arange(s) + 0.5) / s
    X = (i[:, None, None] + offs[None, None, :]).repeat(s, axis=1).ravel()
    Y = (j[:, None, None] + offs[None, :, None]).repeat(s, axis=2).ravel()
    d, dom, valid = pixel_to_direction(src, w, h, X, Y)
    dom = dom[valid] / (s * s)
    vals = img[np.repeat(j, s * s)[valid], np.repeat(i, s * s)[valid]]
    idx, wts = _tent_splat(*direction_to_pixel(dst, W, H, d[valid]), W, H, wrap_x=layout_module(dst).WRAP_X)
    idx = idx.ravel()
    wk = (wts * dom[None, :]).ravel()
    reach = np.bincount(idx, weights=wk, minlength=H * W)
    acc = np.empty((H * W, nc))
    for c in range(nc):
        acc[:, c] = np.bincount(idx, weights=wk * np.tile(vals[:, c], 4), minlength=H * W)
    return acc, reach


def resample(img: np.ndarray, src: str, dst: str, size: tuple[int, int], supersample: int = 4,
             pixels_per_chunk: int = 1 << 16) -> np.ndarray:
    """Resample ``img`` (H, W, C) from layout ``src`` to layout ``dst`` at ``size = (W, H)``.

    Source sub-pixels are tent-splatted onto the target pixel centres, weighted by their
    solid angle. The map is split at ``tau`` = 10x its mean (per channel): the part below
    is normalised by the solid angle each target pixel received (a weighted mean: a
    constant stays exactly constant), the excess above — a sun — by the target pixel's own
    solid angle, which keeps its power exactly wherever the sampling pattern puts it.
    Target pixels outside ``dst``'s domain are 0; one that no sub-pixel reaches (finer
    than the source there) takes the source pixel at its centre direction.
    """
    h, w, nc = img.shape
    W, H = size
    s = int(supersample)
    jj, ii = np.divmod(np.arange(h * w), w)
    _, src_omega, src_valid = pixel_to_direction(src, w, h, ii + 0.5, jj + 0.5)  # centre dω: enough for tau
    src_omega = np.where(src_valid, src_omega, 0.0).reshape(h, w)
    tau = (img * src_omega[..., None]).sum(axis=(0, 1)) / max(src_omega.sum(), 1e-300) * 10.0
    base = np.minimum(img, tau)
    acc = np.zeros((H * W, nc))
    reach = np.zeros(H * W)
    for k0 in range(0, h * w, pixels_per_chunk):
        a, r = _splat(base, src, dst, W, H, s, jj[k0:k0 + pixels_per_chunk], ii[k0:k0 + pixels_per_chunk])
        acc += a
        reach += r
    omega = pixel_solid_angles(dst, W, H).ravel()
    out = np.zeros((H * W, nc))
    ok = (omega > 0) & (reach > 0)
    out[ok] = acc[ok] / reach[ok, None]
    tj, ti = np.divmod(np.arange(H * W), W)
    d, _, valid = pixel_to_direction(dst, W, H, ti + 0.5, tj + 0.5)
    holes = ~ok & valid & (omega > 0)
    if holes.any():
        out[holes] = sample_nearest(base, src, d[holes])
    excess = img - base
    bj, bi = np.nonzero((excess > 0).any(axis=-1))
    for k0 in range(0, len(bj), pixels_per_chunk):
        a, _ = _splat(excess, src, dst, W, H, s, bj[k0:k0 + pixels_per_chunk], bi[k0:k0 + pixels_per_chunk])
        out[omega > 0] += a[omega > 0] / omega[omega > 0, None]
    return out.reshape(H, W, nc)


def pixel_solid_angles(layout: str, width: int, height: int, supersample: int = 4):
    """Solid angle (sr) of every pixel, (H, W): the layout's exact formula where it has one
    (lat-long cap differences, the cube-face rectangle formula), else a ``supersample``²
    quadrature of dω."""
    mod = layout_module(layout)
    if hasattr(mod, "solid_angles"):
        return mod.solid_angles(width, height)
    return supersampled_solid_angles(layout, width, height, supersample)
