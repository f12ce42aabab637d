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

from stages.envmap import latlong

#: Bump when the numbers this method returns change.
VERSION = 1

def pair_terms(lat_out: np.ndarray, lat_in: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The clamped cosine's two coefficients for every (output row, input row) pair:
    ``a = cos lat_o cos lat_i`` and ``b = sin lat_o sin lat_i``, (len(lat_out), len(lat_in))."""
    return np.cos(lat_out)[:, None] * np.cos(lat_in)[None, :], np.sin(lat_out)[:, None] * np.sin(lat_in)[None, :]


def prefix_sums(L: np.ndarray) -> np.ndarray:
    """Prefix sums along longitude of ω·L·(1, cos lon, sin lon).

    Returns (H_in, W_in + 1, 9): channels [L(3), L cos lon(3), L sin lon(3)], each weighted
    by the texel solid angle, summed over columns [0, k) of the row (a window that wraps
    past the last column is the row's tail plus its head).
    """
    from stages.kernels import native

    h_in, w_in, _ = L.shape
    lon = latlong.column_longitudes(w_in)
    P = np.empty((h_in, w_in + 1, 9))
    L = np.ascontiguousarray(L if L.dtype in (np.float32, np.float64) else L.astype(np.float64))
    native.prefix_sums(L, np.ascontiguousarray(latlong.row_solid_angles(w_in, h_in), dtype=np.float64),
                       np.cos(lon), np.sin(lon), P)  # one compiled pass (numpy's cumsum: a 2x-sized temporary)
    return P


def irradiance_rows(P: np.ndarray, w_in: int, lat_out: np.ndarray, lon_out: np.ndarray) -> np.ndarray:
    """Exact texel-sum E (len(lat_out), len(lon_out), 3) at the given output directions.

    ``P`` comes from :func:`prefix_sums`; ``lat_out`` and ``lon_out`` (radians) span a grid.
    Per (output row, input row) the window's half width in texels, then per output column
    its two prefix-sum rows: one compiled pass (:func:`stages.kernels.native.window_rows`, ~5 ns a
    triple against the ~300 of the numpy gathers it replaced), the output rows shared out
    over the cores.
    """
    from stages.common.threads import in_threads, ranges
    from stages.kernels import native

    h_in = P.shape[0]
    lat_in = latlong.row_latitudes(h_in)
    a, b = pair_terms(lat_out, lat_in)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(a > 0, -b / a, np.where(b > 0, -np.inf, np.inf))
    half_width = np.arccos(np.clip(t, -1.0, 1.0)) * (w_in / (2.0 * np.pi))  # texels
    half_width[t <= -1.0] = w_in  # the whole row
    half_width[t >= 1.0] = 0.0  # nothing
    x = np.ascontiguousarray((np.pi - lon_out) * (w_in / (2.0 * np.pi)) - 0.5)  # in input-column units
    n = len(lat_out)
    E = np.empty((n, len(lon_out), 3))
    P = np.ascontiguousarray(P, dtype=np.float64)
    args = (P, half_width, np.ascontiguousarray(a), np.ascontiguousarray(b), x,
            np.ascontiguousarray(np.cos(lon_out)), np.ascontiguousarray(np.sin(lon_out)), E)
    in_threads(lambda p: native.window_rows(*args, *p), ranges(n))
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
