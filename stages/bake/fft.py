"""``fft``: the exact texel sum as circular convolutions along longitude.

For a fixed pair of rows (output latitude ``a_o``, input latitude ``a_i``) the clamped
cosine ``max(0, cos a_o cos a_i cos(dlon) + sin a_o sin a_i)`` depends only on the
longitude difference, so each output row is a sum over input rows of circular
correlations, evaluated with real FFTs of length ``W_in``: O(H_out · H_in · W_in log W_in)
instead of O(H_out · W_out · H_in · W_in), and equal to ``brute`` up to float64 rounding.

The kernel is sampled at the true longitude offsets of the output columns (which may lie
between input columns) rather than phase-shifting the result: the clamped cosine has a
kink, so trigonometric interpolation would be off by ~2e-4 (docs/conventions.md, "Texels and exactness"). Where an
output column sits on an input column or half-way between two (every column, when the
input width is an even multiple of the output width) the kernel is symmetric and its
spectrum real, computed by a DCT; the other columns would each need a complex kernel
spectrum of their own, so they are taken from :mod:`stages.bake.window` instead, exact as
well. The kernel spectra depend only on the grid sizes, never on the map, and are
memoised.

References
----------
Unger et al. (2003); docs/conventions.md, "Texels and exactness".
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.fft as sfft

from stages import latlong
from stages.bake import window

#: Bump when the numbers this method returns change.
VERSION = 3

_KERNEL_BYTES = 1 << 28  # cap on memoised kernel spectra per grid (256 MiB)
_BLOCK_BYTES = 1 << 26  # target size of one block's kernel spectrum (64 MiB)


def _column_phases(w_in: int, w_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Split each output column's position in input-texel units into (integer, fraction).

    Output column ``io`` sits at input-texel coordinate ``p = (io + .5) w_in / w_out - .5``;
    returns ``floor(p) mod w_in`` and ``p - floor(p)``, the latter computed from exact
    integer remainders so that equal fractions compare equal.
    """
    num = (2 * np.arange(w_out, dtype=np.int64) + 1) * w_in - w_out  # p * 2 w_out
    den = 2 * w_out
    q = np.floor_divide(num, den)
    frac = (num - q * den) / den
    return np.mod(q, w_in), frac


def _is_symmetric(w_in: int, frac: float) -> bool:
    """Whether the kernel of this phase has a real spectrum (after a phase factor)."""
    return w_in % 2 == 0 and frac in (0.0, 0.5)


def nbytes_per_group(h_out: int, h_in: int, w_in: int) -> int:
    """Memory (bytes) of one phase group's (real) kernel spectra."""
    return h_out * h_in * (w_in // 2 + 1) * 8


def _kernel_spectrum(a: np.ndarray, b: np.ndarray, w_in: int, frac: float) -> np.ndarray:
    """Real spectrum over m of the kernel k[m] = max(0, a cos(2 pi (m - frac)/w_in) + b).

    ``a`` and ``b`` are (rows, cols) weights of the row pairs; ``frac`` is 0 or 1/2, where
    the kernel is symmetric about ``frac`` and its spectrum is real after the phase
    ``exp(2 pi i k frac / w_in)``. Returns that real part, (w_in//2 + 1, rows, cols)
    float64, computed with a DCT over half the samples (type I for frac = 0, type II for
    1/2) along the first axis, so the result needs no transpose.
    """
    nfreq = w_in // 2 + 1
    half = w_in // 2
    m = np.arange(half + 1) if frac == 0.0 else np.arange(half) + 0.5
    c = np.cos(2.0 * np.pi * m / w_in)
    k = np.multiply(c[:, None, None], a[None], out=np.empty((len(c),) + a.shape))
    k += b[None]
    np.maximum(k, 0.0, out=k)
    if frac == 0.0:
        return sfft.dct(k, type=1, axis=0, workers=-1, overwrite_x=True)
    R = np.zeros((nfreq,) + a.shape)
    R[:half] = sfft.dct(k, type=2, axis=0, workers=-1, overwrite_x=True)
    return R


def _blocks(lat_out: np.ndarray, lat_in: np.ndarray, rows_per_block: int = 8):
    """Split output rows (all with lat >= 0) into blocks and give each its FFT band.

    A row pair needs the full kernel spectrum only when the clamp is active somewhere
    along longitude, ``|b| < a``; otherwise the kernel is ``a cos + b`` (``b >= a``) or
    zero (``a + b <= 0``) and two harmonics give it exactly. Returns a list of
    ``(row_start, row_stop, band_lo, band_hi)`` and the harmonic weights ``A, B``
    (H_out_half, H_in) for every pair outside the blocks' bands.
    """
    a = np.cos(lat_out)[:, None] * np.cos(lat_in)[None, :]
    b = np.sin(lat_out)[:, None] * np.sin(lat_in)[None, :]
    partial = np.abs(b) < a
    blocks = []
    in_fft = np.zeros_like(partial)
    for r0 in range(0, len(lat_out), rows_per_block):
        r1 = min(r0 + rows_per_block, len(lat_out))
        cols = np.nonzero(partial[r0:r1].any(axis=0))[0]
        if cols.size:
            # Symmetric about the equator (so the flipped map shares the band).
            lo = min(int(cols[0]), len(lat_in) - 1 - int(cols[-1]))
            hi = len(lat_in) - lo
            blocks.append((r0, r1, lo, hi))
            in_fft[r0:r1, lo:hi] = True
    full = (b >= a) & ~in_fft
    return blocks, np.where(full, a, 0.0), np.where(full, b, 0.0)


def _rows_per_block(h_in: int, w_in: int) -> int:
    """Output rows per block: 8, fewer where one block's kernel (built on the fly when the
    memoised spectra would pass the cap) would exceed 64 MiB — 1 row for a 4096x2048 map."""
    per_row = 2 * h_in * (w_in // 2 + 1) * 8  # bytes: the row and its flip, full band
    return int(max(1, min(8, _BLOCK_BYTES // per_row)))


@lru_cache(maxsize=4)
def _plan(h_half: int, h_out: int, w_out: int, h_in: int, w_in: int):
    """Memoised kernel spectra and harmonic weights for one grid pair (map-independent).

    Each block's spectrum is stacked with its copy for the row-flipped map, (F, 2 rows,
    band): the band is symmetric about the equator, so the flipped map's band is the
    band of the map with the kernel's input rows reversed, and the map's spectrum is used
    as it is. Spectra are None (built on the fly, block by block) over the cap.
    """
    q, frac = _column_phases(w_in, w_out)
    groups = tuple(float(f) for f in np.unique(frac) if _is_symmetric(w_in, float(f)))
    lat_out = latlong.row_latitudes(h_out)[:h_half]
    lat_in = latlong.row_latitudes(h_in)
    blocks, A, B = _blocks(lat_out, lat_in, _rows_per_block(h_in, w_in))
    nbytes = 2 * sum(nbytes_per_group(r1 - r0, hi - lo, w_in) for _ in groups for r0, r1, lo, hi in blocks)
    spectra = None
    if nbytes <= _KERNEL_BYTES:
        spectra = {(f, blk): _stacked_spectrum(lat_out, lat_in, blk, w_in, f) for f in groups for blk in blocks}
    return q, frac, groups, lat_out, blocks, A, B, spectra


def _stacked_spectrum(lat_out, lat_in, blk, w_in, frac) -> np.ndarray:
    """[K; K with input rows reversed] for one block: (F, 2 (r1 - r0), hi - lo)."""
    r0, r1, lo, hi = blk
    a = np.cos(lat_out[r0:r1])[:, None] * np.cos(lat_in[lo:hi])[None, :]
    b = np.sin(lat_out[r0:r1])[:, None] * np.sin(lat_in[lo:hi])[None, :]
    # Reversing the (symmetric) band's input rows keeps a and negates b.
    return _kernel_spectrum(np.concatenate([a, a]), np.concatenate([b, -b]), w_in, frac)


def _phase(n_freq: int, w_in: int, frac: float) -> np.ndarray:
    """exp(2 pi i k frac / w_in), k = 0..n_freq-1: the real kernels' phase factor."""
    return np.exp(2j * np.pi * np.arange(n_freq) * frac / w_in)


def bake_fft(L: np.ndarray, width: int, height: int):
    """Diffuse map by longitude-FFT convolution; returns (E (height, width, 3), north, south).

    Only output rows with latitude >= 0 are computed: a row at -lat sees the map flipped
    upside down exactly as the row at +lat sees the map, which the stacked kernels
    (:func:`_plan`) give in the same product. Row pairs where the clamp is inactive use
    two harmonics.
    """
    h_in, w_in, _ = L.shape
    omega = latlong.row_solid_angles(w_in, h_in)
    Lw = np.empty((h_in, 3, w_in))  # rows contiguous along longitude: the fastest rfft layout
    np.multiply(L.transpose(0, 2, 1), omega[:, None, None], out=Lw)
    Lhat = np.ascontiguousarray(sfft.rfft(Lw, axis=-1, workers=-1).transpose(2, 0, 1))  # (F, H_in, 3)
    X = Lhat.view(np.float64)  # (F, H_in, 6), re and im interleaved: what a real kernel multiplies
    n_freq = Lhat.shape[0]
    h_half = (height + 1) // 2
    q, frac, groups, lat_out, blocks, A, B, spectra = _plan(h_half, height, width, h_in, w_in)
    lat_in = latlong.row_latitudes(h_in)

    # Harmonic part, exact for every pair outside the FFT bands: the DC and first
    # longitude harmonic of each row, sum_i L_i (1, cos lon_i, sin lon_i).
    Z0 = Lhat[0].real
    if w_in >= 2:
        Z1 = Lhat[1] * np.exp(1j * np.pi * (1.0 - 1.0 / w_in))  # sum_i L_i exp(i lon_i)
        Zc, Zs = Z1.real, Z1.imag
    else:
        Zc, Zs = Z0, np.zeros_like(Z0)
    flip = lambda Z: np.concatenate([Z, Z[::-1]], axis=1)  # noqa: E731  (H_in, 6)
    lon_out = latlong.column_longitudes(width)
    half = ((A @ flip(Zc))[:, None, :] * np.cos(lon_out)[None, :, None]
            + (A @ flip(Zs))[:, None, :] * np.sin(lon_out)[None, :, None]
            + (B @ flip(Z0))[:, None, :])

    # FFT part, block by block: rows r0:r1 for the map and for its flip in one product.
    for f in groups:
        cols = np.nonzero(frac == f)[0]
        phase = _phase(n_freq, w_in, f)[:, None, None] if f else None
        for blk in blocks:
            r0, r1, lo, hi = blk
            K = spectra[(f, blk)] if spectra is not None else _stacked_spectrum(lat_out, lat_in, blk, w_in, f)
            Ehat = np.matmul(K, X[:, lo:hi]).view(np.complex128)  # (F, 2 rows, 3)
            if phase is not None:
                Ehat *= phase
            C = sfft.irfft(Ehat, n=w_in, axis=0, workers=-1)  # (w_in, 2 rows, 3)
            n = r1 - r0
            half[r0:r1, cols, :3] += C[q[cols], :n].transpose(1, 0, 2)
            half[r0:r1, cols, 3:] += C[q[cols], n:].transpose(1, 0, 2)

    E = np.empty((height, width, 3))
    E[:h_half] = half[:, :, :3]
    n_mirror = height // 2
    E[height - n_mirror:] = half[:n_mirror, :, 3:][::-1]
    # Columns whose kernel is not symmetric (widths not commensurate with the map's):
    # one kernel spectrum per column would cost more than brute; window sums are exact.
    other = np.nonzero(~np.isin(frac, groups))[0]
    if other.size:
        P = window.prefix_sums(L)
        E[:, other] = window.irradiance_rows(P, w_in, latlong.row_latitudes(height), lon_out[other])
    s = np.sin(lat_in)[:, None]
    north = (np.maximum(s, 0.0) * Z0).sum(axis=0)
    south = (np.maximum(-s, 0.0) * Z0).sum(axis=0)
    return E, north, south


bake_fft.version = VERSION
