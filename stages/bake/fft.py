"""``fft``: the exact texel sum as circular convolutions along longitude.

For a fixed pair of rows (output latitude ``a_o``, input latitude ``a_i``) the clamped
cosine ``max(0, cos a_o cos a_i cos(dlon) + sin a_o sin a_i)`` depends only on the
longitude difference, so each output row is a sum over input rows of circular
correlations, evaluated with real FFTs of length ``W_in``: O(H_out · H_in · W_in log W_in)
instead of O(H_out · W_out · H_in · W_in), and equal to ``brute`` up to float64 rounding.

The kernel is sampled at the true longitude offsets of the output columns (which may lie
between input columns) rather than phase-shifting the result: the clamped cosine has a
kink, so trigonometric interpolation would be off by ~2e-4 (DESIGN.md §4). The kernel
spectra depend only on the grid sizes, never on the map, and are memoised.

References
----------
Unger et al. (2003); DESIGN.md §4.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.fft as sfft

from stages import latlong

#: Bump when the numbers this method returns change.
VERSION = 2

_KERNEL_BYTES = 1 << 28  # cap on memoised kernel spectra per grid (256 MiB)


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


def nbytes_per_group(h_out: int, h_in: int, w_in: int, frac: float) -> int:
    """Memory (bytes) of one phase group's kernel spectra."""
    return h_out * h_in * (w_in // 2 + 1) * (8 if _is_symmetric(w_in, frac) else 16)


def _kernel_spectrum(lat_out: np.ndarray, lat_in: np.ndarray, w_in: int, frac: float) -> np.ndarray:
    """Spectrum over m of the kernel k[m] = max(0, a cos(2 pi (m - frac)/w_in) + b).

    Returns complex conj(rfft(k)) of shape (w_in//2 + 1, H_out, H_in). For ``frac`` in
    {0, 1/2} the kernel is symmetric about ``frac`` and the spectrum is real after the
    phase ``exp(2 pi i k frac / w_in)``; that real part is returned instead (float64) and
    computed with a DCT over half the samples (type I for frac = 0, type II for 1/2).
    """
    a = np.cos(lat_out)[:, None, None] * np.cos(lat_in)[None, :, None]
    b = np.sin(lat_out)[:, None, None] * np.sin(lat_in)[None, :, None]
    nfreq = w_in // 2 + 1
    if _is_symmetric(w_in, frac):
        half = w_in // 2
        m = np.arange(half + 1) if frac == 0.0 else np.arange(half) + 0.5
        k = a * np.cos(2.0 * np.pi * m / w_in)[None, None, :] + b
        np.maximum(k, 0.0, out=k)
        if frac == 0.0:
            R = sfft.dct(k, type=1, axis=-1, workers=-1)
        else:
            R = np.zeros(a.shape[:2] + (nfreq,))
            R[..., :half] = sfft.dct(k, type=2, axis=-1, workers=-1)
        return np.ascontiguousarray(np.moveaxis(R, -1, 0))
    c = np.cos(2.0 * np.pi * (np.arange(w_in) - frac) / w_in)[None, None, :]
    k = a * c + b
    np.maximum(k, 0.0, out=k)
    return np.ascontiguousarray(np.moveaxis(np.conj(sfft.rfft(k, axis=-1, workers=-1)), -1, 0))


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
            lo, hi = int(cols[0]), int(cols[-1]) + 1
            blocks.append((r0, r1, lo, hi))
            in_fft[r0:r1, lo:hi] = True
    full = (b >= a) & ~in_fft
    return blocks, np.where(full, a, 0.0), np.where(full, b, 0.0)


@lru_cache(maxsize=4)
def _plan(h_half: int, h_out: int, w_out: int, h_in: int, w_in: int):
    """Memoised kernel spectra and harmonic weights for one grid pair (map-independent).

    Spectra are None (built on the fly, block by block) when they would exceed the cap.
    """
    q, frac = _column_phases(w_in, w_out)
    groups = tuple(float(f) for f in np.unique(frac))
    lat_out = latlong.row_latitudes(h_out)[:h_half]
    lat_in = latlong.row_latitudes(h_in)
    blocks, A, B = _blocks(lat_out, lat_in)
    nbytes = sum(nbytes_per_group(r1 - r0, hi - lo, w_in, f) for f in groups for r0, r1, lo, hi in blocks)
    spectra = None
    if nbytes <= _KERNEL_BYTES:
        spectra = {(f, blk): _kernel_spectrum(lat_out[blk[0]:blk[1]], lat_in[blk[2]:blk[3]], w_in, f)
                   for f in groups for blk in blocks}
    return q, frac, groups, lat_out, blocks, A, B, spectra


def _rhs(Lhat: np.ndarray, w_in: int, frac: float, real_kernel: bool) -> np.ndarray:
    """Right-hand side for one phase group: the spectra of the map and of its row flip.

    For a real (symmetric) kernel the phase ``exp(2 pi i k frac / w_in)`` is folded in
    and real and imaginary parts are stacked, so the contraction is a real matmul:
    (F, H_in, 12) float64 laid out [Re X, Re X_flip, Im X, Im X_flip]; otherwise
    (F, H_in, 6) complex.
    """
    if not real_kernel:
        return np.concatenate([Lhat, Lhat[:, ::-1]], axis=2)
    X = Lhat * np.exp(2j * np.pi * np.arange(Lhat.shape[0]) * frac / w_in)[:, None, None] if frac else Lhat
    out = np.empty(Lhat.shape[:2] + (12,))
    out[..., 0:3] = X.real
    out[..., 3:6] = X.real[:, ::-1]
    out[..., 6:9] = X.imag
    out[..., 9:12] = X.imag[:, ::-1]
    return out


def bake_fft(L: np.ndarray, width: int, height: int):
    """Diffuse map by longitude-FFT convolution; returns (E (height, width, 3), north, south).

    Only output rows with latitude >= 0 are computed: a row at -lat sees the map flipped
    upside down exactly as the row at +lat sees the map, so the flipped map rides along
    as three extra channels. Row pairs where the clamp is inactive use two harmonics.
    """
    h_in, w_in, _ = L.shape
    omega = latlong.row_solid_angles(w_in, h_in)
    Lw = np.empty((h_in, 3, w_in))  # rows contiguous along longitude: the fastest rfft layout
    np.multiply(L.transpose(0, 2, 1), omega[:, None, None], out=Lw)
    Lhat = np.ascontiguousarray(sfft.rfft(Lw, axis=-1, workers=-1).transpose(2, 0, 1))  # (F, H_in, 3)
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

    # FFT part, block by block.
    for f in groups:
        cols = np.nonzero(frac == f)[0]
        real_kernel = _is_symmetric(w_in, f)
        rhs = _rhs(Lhat, w_in, f, real_kernel)
        for blk in blocks:
            r0, r1, lo, hi = blk
            K = spectra[(f, blk)] if spectra is not None else \
                _kernel_spectrum(lat_out[r0:r1], lat_in[lo:hi], w_in, f)
            P = np.matmul(K, rhs[:, lo:hi])  # (F, rows, 12 real or 6 complex)
            Ehat = P[..., :6] + 1j * P[..., 6:] if real_kernel else P
            C = sfft.irfft(Ehat, n=w_in, axis=0, workers=-1)  # (w_in, rows, 6)
            half[r0:r1, cols] += C[q[cols]].transpose(1, 0, 2)

    E = np.empty((height, width, 3))
    E[:h_half] = half[:, :, :3]
    n_mirror = height // 2
    E[height - n_mirror:] = half[:n_mirror, :, 3:][::-1]
    s = np.sin(lat_in)[:, None]
    north = (np.maximum(s, 0.0) * Z0).sum(axis=0)
    south = (np.maximum(-s, 0.0) * Z0).sum(axis=0)
    return E, north, south


bake_fft.version = VERSION
