"""Dome texture layouts and their energy-preserving resampling to lat-long.

Every layout maps image positions to directions in the dome's local frame (DESIGN.md §2;
image x to the right, image y down in pixel coordinates, i.e. row 0 is the top):

=========================  ==============================================================
``latlong``                lon = π(1 − 2u), lat = π(0.5 − v); dω = 2π² cos(lat) du dv
``angular``                unit disk (X right, Y up), θ = π r from +Z; dω = π sin(πr)/r dX dY
``mirroredBall``           unit disk, n = (X, Y, √(1−r²)), d = reflect(−Z, n); dω = 4 dX dY
``cubeMapVerticalCross``   3x4 faces, d = normalize(c + s r + t u); dω = ds dt / (1+s²+t²)^1.5
=========================  ==============================================================

Resampling (:func:`resample`) splats power: each source pixel is cut into ``s x s``
sub-pixels, each carries ``L · dω`` bilinearly to the target pixel centres around its
direction, and a target pixel's value is the power it received over its own solid angle.
The total power ``Σ L Ω`` is so kept up to the quadrature of the sub-pixel solid angles,
which matters for a small sun: normalising by the received solid angle instead (a mean)
let the sun's power follow the sampling pattern, 4–10% off in irradiance on quarry_01_1k.

References
----------
Debevec, *Light probe image gallery* (angular maps); OpenEXR, *Environment maps*
(lat-long); UsdLux DomeLight ``inputs:texture:format``.
"""

from __future__ import annotations

import numpy as np

from stages.common.errors import IblError
from stages import latlong

LAYOUTS = ("latlong", "angular", "mirroredBall", "cubeMapVerticalCross")

#: (row, column) -> (c, r, u): face centre, image-right and image-up directions.
CROSS_FACES = {
    (0, 1): ((0, 1, 0), (-1, 0, 0), (0, 0, -1)),
    (1, 0): ((1, 0, 0), (0, 0, 1), (0, 1, 0)),
    (1, 1): ((0, 0, 1), (-1, 0, 0), (0, 1, 0)),
    (1, 2): ((-1, 0, 0), (0, 0, -1), (0, 1, 0)),
    (2, 1): ((0, -1, 0), (-1, 0, 0), (0, 0, 1)),
    (3, 1): ((0, 0, -1), (-1, 0, 0), (0, -1, 0)),
}


_FACES = list(CROSS_FACES.items())
_C = np.array([v[0] for _, v in _FACES], dtype=np.float64)
_R = np.array([v[1] for _, v in _FACES], dtype=np.float64)
_U = np.array([v[2] for _, v in _FACES], dtype=np.float64)
_FACE_ID = np.full((6, 5), -1)  # (row + 1, column + 1) -> face index; -1 off the cross
for _k, ((_r, _c), _) in enumerate(_FACES):
    _FACE_ID[_r + 1, _c + 1] = _k


def infer_layout(width: int, height: int, where: str) -> str:
    """The ``automatic`` layout: lat-long for 2:1, vertical cross for 3:4, else an IblError."""
    if width == 2 * height:
        return "latlong"
    if 4 * width == 3 * height:
        return "cubeMapVerticalCross"
    raise IblError(f"{where}: {width}x{height} is neither 2:1 (latlong) nor 3:4 (cubeMapVerticalCross), "
                   f"so the layout cannot be inferred; set inputs:texture:format")


def check_size(layout: str, width: int, height: int, where: str) -> None:
    """Refuse image sizes a layout cannot have."""
    if layout == "cubeMapVerticalCross" and (4 * width != 3 * height or width % 3):
        raise IblError(f"{where}: cubeMapVerticalCross needs a 3:4 image of square faces, got {width}x{height}")
    if layout in ("angular", "mirroredBall") and width != height:
        raise IblError(f"{where}: {layout} needs a square image, got {width}x{height}")


def pixel_to_direction(layout: str, width: int, height: int, x: np.ndarray, y: np.ndarray):
    """Directions of image positions (x, y in pixels, y down) and dω per unit pixel area.

    Returns ``(d (n, 3), domega (n,), valid (n,))``; positions outside the layout's
    domain (outside the disk, off the cross) are invalid.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if layout == "latlong":
        u, v = x / width, y / height
        lon, lat = np.pi * (1.0 - 2.0 * u), np.pi * (0.5 - v)
        cl = np.cos(lat)
        d = np.stack([np.sin(lon) * cl, np.sin(lat), np.cos(lon) * cl], axis=-1)
        return d, 2.0 * np.pi**2 * cl / (width * height), np.ones(x.shape, bool)
    if layout in ("angular", "mirroredBall"):
        X, Y = 2.0 * x / width - 1.0, 1.0 - 2.0 * y / height
        r2 = X * X + Y * Y
        valid = r2 <= 1.0
        area = 4.0 / (width * height)  # (dX dY) per pixel
        if layout == "mirroredBall":
            nz = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
            d = np.stack([2 * nz * X, 2 * nz * Y, 2 * nz * nz - 1.0], axis=-1)
            return d, np.full(x.shape, 4.0 * area), valid
        r = np.sqrt(np.minimum(r2, 1.0))
        theta = np.pi * r
        with np.errstate(invalid="ignore", divide="ignore"):
            k = np.where(r > 0, np.sin(theta) / r, np.pi)
        d = np.stack([k * X, k * Y, np.cos(theta)], axis=-1)
        return d, np.pi * k * area, valid
    if layout == "cubeMapVerticalCross":
        w = width // 3
        col = np.clip(np.floor(x / w).astype(np.int64), -1, 3)
        row = np.clip(np.floor(y / w).astype(np.int64), -1, 4)
        face = _FACE_ID[row + 1, col + 1]
        valid = face >= 0
        f = np.where(valid, face, 0)
        s = 2.0 * (x - col * w) / w - 1.0
        t = 1.0 - 2.0 * (y - row * w) / w
        d = _C[f] + s[..., None] * _R[f] + t[..., None] * _U[f]
        n = np.sqrt((d * d).sum(axis=-1))
        d /= n[..., None]
        dom = np.where(valid, (2.0 / w) ** 2 / n**3, 0.0)
        return d, dom, valid
    raise IblError(f"unknown texture layout {layout!r} (known: {', '.join(LAYOUTS)})")


def direction_to_pixel(layout: str, width: int, height: int, d: np.ndarray):
    """Image position (x, y in pixels, y down) of unit directions ``d`` (n, 3)."""
    d = np.asarray(d, dtype=np.float64)
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    if layout == "latlong":
        u = np.mod(0.5 - np.arctan2(dx, dz) / (2 * np.pi), 1.0)
        v = np.arccos(np.clip(dy, -1.0, 1.0)) / np.pi
        return u * width, v * height
    if layout in ("angular", "mirroredBall"):
        if layout == "angular":
            r = np.arccos(np.clip(dz, -1.0, 1.0)) / np.pi
            h = np.hypot(dx, dy)
            with np.errstate(invalid="ignore", divide="ignore"):
                X = np.where(h > 0, r * dx / h, 0.0)
                Y = np.where(h > 0, r * dy / h, 0.0)
        else:
            n = d + np.array([0.0, 0.0, 1.0])
            nn = np.linalg.norm(n, axis=-1)
            with np.errstate(invalid="ignore", divide="ignore"):
                X = np.where(nn > 0, n[..., 0] / nn, 1.0)
                Y = np.where(nn > 0, n[..., 1] / nn, 0.0)
        return (X + 1.0) * 0.5 * width, (1.0 - Y) * 0.5 * height
    if layout == "cubeMapVerticalCross":
        w = width // 3
        x = np.zeros(d.shape[:-1])
        y = np.zeros(d.shape[:-1])
        axis = np.argmax(np.abs(d), axis=-1)
        sign = np.sign(np.take_along_axis(d, axis[..., None], axis=-1)[..., 0])
        for (fr, fc), (c, r, u) in CROSS_FACES.items():
            ca = int(np.flatnonzero(c)[0])
            m = (axis == ca) & (sign == c[ca])
            dc = d[m] @ np.asarray(c, float)
            s = (d[m] @ np.asarray(r, float)) / dc
            t = (d[m] @ np.asarray(u, float)) / dc
            x[m] = fc * w + (np.clip(s, -1, 1) + 1.0) * 0.5 * w
            y[m] = fr * w + (1.0 - np.clip(t, -1, 1)) * 0.5 * w
        return x, y
    raise IblError(f"unknown texture layout {layout!r} (known: {', '.join(LAYOUTS)})")


def sample_nearest(img: np.ndarray, layout: str, d: np.ndarray) -> np.ndarray:
    """The source pixel each direction falls in (no filtering)."""
    h, w = img.shape[:2]
    x, y = direction_to_pixel(layout, w, h, d)
    i = np.clip(np.floor(x).astype(np.int64), 0, w - 1)
    j = np.clip(np.floor(y).astype(np.int64), 0, h - 1)
    return img[j, i]


def pixel_solid_angles(layout: str, width: int, height: int, supersample: int = 4) -> np.ndarray:
    """Solid angle (sr) of every pixel, (H, W).

    Exact for lat-long (cap differences) and the cross (the cube-face rectangle formula
    ``atan2(s t, √(1 + s² + t²))``); a ``supersample``² quadrature of dω for the disks.
    """
    if layout == "latlong":
        return np.repeat(latlong.row_solid_angles(width, height)[:, None], width, axis=1)
    if layout == "cubeMapVerticalCross":
        w = width // 3
        e = 2.0 * np.arange(w + 1) / w - 1.0
        F = np.arctan2(e[:, None] * e[None, :], np.sqrt(1.0 + e[:, None] ** 2 + e[None, :] ** 2))
        face = F[1:, 1:] - F[:-1, 1:] - F[1:, :-1] + F[:-1, :-1]  # symmetric in s and t
        out = np.zeros((height, width))
        for (r, c) in CROSS_FACES:
            out[r * w:(r + 1) * w, c * w:(c + 1) * w] = face
        return out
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
    idx, wts = _tent_splat(*direction_to_pixel(dst, W, H, d[valid]), W, H, wrap_x=dst == "latlong")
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


def latlong_size(layout: str, width: int, height: int) -> tuple[int, int]:
    """Lat-long (W, H) with about the source's angular resolution at its sharpest."""
    if layout == "latlong":
        return width, height
    if layout == "cubeMapVerticalCross":
        face = width // 3
        return 4 * face, 2 * face  # 90° per face width
    return width, max(1, height // 2)  # angular / mirror ball: radius (N/2 px) spans 180°


def to_latlong(img: np.ndarray, layout: str, supersample: int = 4) -> np.ndarray:
    """Any layout -> lat-long at :func:`latlong_size` (lat-long is returned as it is)."""
    if layout == "latlong":
        return img
    h, w = img.shape[:2]
    return resample(img, layout, "latlong", latlong_size(layout, w, h), supersample)
