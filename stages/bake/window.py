"""``window``: the exact texel sum from prefix sums along longitude.

For output row ``o`` and input row ``i`` the clamped cosine
``max(0, a cos(lon - lon_m) + b)`` (``a = cos lat_o cos lat_i``, ``b = sin lat_o sin lat_i``)
is positive on one circular window of input columns, ``|lon - lon_m| < arccos(-b/a)``,
and inside it equals ``a (cos lon cos lon_m + sin lon sin lon_m) + b``. So every term is
a window sum of ``L``, ``L cos lon_m`` or ``L sin lon_m`` along the input row, which
prefix sums give in O(1): O(H_out · W_out · H_in + H_in · W_in) in all, for any pair of
grid sizes, equal to ``brute`` up to float64 rounding (texels on the window's edge have
zero weight, so where the edge falls between equal values does not matter).

Prefix differences lose ``eps · |prefix|`` absolutely: with a one-texel sun of ``s``
times the sky, a sky-only window errs by about ``2 eps s ω_sun`` — 1e-11 of the sky's E
for a 1e9 sun on a 1024x512 map.

References
----------
Unger et al. (2003), the irradiance integral; docs/conventions.md, "Texels and exactness" (texel sum conventions).
"""

from __future__ import annotations

import numpy as np

from stages import latlong

#: Bump when the numbers this method returns change.
VERSION = 1

_CHUNK = 1 << 16  # (output row, input row, output column) triples per gather: 4.7 MiB, cache-sized


def prefix_sums(L: np.ndarray) -> np.ndarray:
    """Prefix sums along longitude of ω·L·(1, cos lon, sin lon), rows doubled for wrap.

    Returns (H_in, 2 W_in + 1, 9): channels [L(3), L cos lon(3), L sin lon(3)], each
    weighted by the texel solid angle, summed over columns [0, k) of the row repeated twice.
    """
    h_in, w_in, _ = L.shape
    omega = latlong.row_solid_angles(w_in, h_in)
    lon = latlong.column_longitudes(w_in)
    V = np.empty((h_in, w_in, 9))
    np.multiply(L, omega[:, None, None], out=V[..., 0:3])
    np.multiply(V[..., 0:3], np.cos(lon)[None, :, None], out=V[..., 3:6])
    np.multiply(V[..., 0:3], np.sin(lon)[None, :, None], out=V[..., 6:9])
    P = np.empty((h_in, 2 * w_in + 1, 9))
    P[:, 0] = 0.0
    np.cumsum(V, axis=1, out=P[:, 1:w_in + 1])
    np.add(P[:, w_in:w_in + 1], P[:, 1:w_in + 1], out=P[:, w_in + 1:])
    return P


def irradiance_rows(P: np.ndarray, w_in: int, lat_out: np.ndarray, lon_out: np.ndarray) -> np.ndarray:
    """Exact texel-sum E (len(lat_out), len(lon_out), 3) at the given output directions.

    ``P`` comes from :func:`prefix_sums`; ``lat_out`` and ``lon_out`` (radians) span a grid.
    """
    h_in = P.shape[0]
    lat_in = latlong.row_latitudes(h_in)
    a = np.cos(lat_out)[:, None] * np.cos(lat_in)[None, :]
    b = np.sin(lat_out)[:, None] * np.sin(lat_in)[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(a > 0, -b / a, np.where(b > 0, -np.inf, np.inf))
    half_width = np.arccos(np.clip(t, -1.0, 1.0)) * (w_in / (2.0 * np.pi))  # texels
    half_width[t <= -1.0] = w_in  # the whole row
    half_width[t >= 1.0] = 0.0  # nothing
    x = (np.pi - lon_out) * (w_in / (2.0 * np.pi)) - 0.5  # output longitude in input-column units
    Pf = P.reshape(-1, 9)
    base = (np.arange(h_in) * (2 * w_in + 1))[None, :, None]
    cos_o, sin_o = np.cos(lon_out), np.sin(lon_out)
    E = np.empty((len(lat_out), len(lon_out), 3))
    rows = max(1, _CHUNK // max(1, h_in * len(lon_out)))
    for r0 in range(0, len(lat_out), rows):
        r1 = min(len(lat_out), r0 + rows)
        hw = half_width[r0:r1, :, None]
        lo = np.floor(x[None, None, :] - hw).astype(np.int64) + 1
        count = np.clip(np.ceil(x[None, None, :] + hw).astype(np.int64) - lo, 0, w_in)
        start = base + np.mod(lo, w_in)
        S = Pf[start + count] - Pf[start]  # (rows, H_in, W_out, 9) window sums
        S = S.reshape(r1 - r0, h_in, -1)
        Sa = np.matmul(a[r0:r1, None, :], S).reshape(r1 - r0, len(lon_out), 9)
        Sb = np.matmul(b[r0:r1, None, :], S).reshape(r1 - r0, len(lon_out), 9)
        E[r0:r1] = (cos_o[None, :, None] * Sa[..., 3:6] + sin_o[None, :, None] * Sa[..., 6:9]
                    + Sb[..., 0:3])
    np.maximum(E, 0.0, out=E)  # rounding of prefix differences only; every term is >= 0
    return E


def bake_window(L: np.ndarray, width: int, height: int):
    """Diffuse map by window sums; returns (E (height, width, 3), north, south)."""
    h_in, w_in, _ = L.shape
    P = prefix_sums(L)
    E = irradiance_rows(P, w_in, latlong.row_latitudes(height), latlong.column_longitudes(width))
    s = np.sin(latlong.row_latitudes(h_in))[:, None]
    row_sum = P[:, w_in, 0:3]
    north = (np.maximum(s, 0.0) * row_sum).sum(axis=0)
    south = (np.maximum(-s, 0.0) * row_sum).sum(axis=0)
    return E, north, south


bake_window.version = VERSION
