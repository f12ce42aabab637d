"""Exact texel sums of a zonal kernel over a lat-long map, by FFTs along longitude.

A *zonal* kernel depends only on the angle between the output direction ``d`` and the
texel direction ``ω``: ``K(d · ω)``. The GGX lobe prefiltered with N = V = R (Karis 2013)
is one, as is the diffuse map's clamped cosine. For an output row at latitude ``a_o`` and
an input row at ``a_i``, ``d · ω = cos a_o cos a_i cos(Δlon) + sin a_o sin a_i`` depends
only on the longitude difference, so every output row is a sum over input rows of
circular correlations along longitude: real FFTs of length ``W_in`` instead of the
O(H_out W_out H_in W_in) brute sum, and equal to it up to float64 rounding (tested).

The output grid must divide the input's columns (``W_in = r · W_out`` with ``r = 1`` or
even): every output column centre then sits on an input column or half-way between two,
the kernel along longitude is symmetric about it and its spectrum real, built by a DCT of
half the samples (type I or II). Output rows below the equator reuse the kernels of the
rows above applied to the map turned upside down (``b → −b`` is the input rows reversed).

The kernel is evaluated at the texel centres: the texel sum of docs/conventions.md,
"Texels and exactness". ``weights`` gives ``Σ K(d · ω_t) Ω_t`` per output row (the DC of
the kernel spectra), so a normalised filter is ``sums / weights``.

References
----------
Karis, *Real Shading in Unreal Engine 4* (SIGGRAPH 2013 course notes), the N = V = R
prefilter; Unger et al. (2003) for the texel sum; docs/conventions.md, "Specular".
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np
import scipy.fft as sfft

from stages.envmap import latlong

_BLOCK_BYTES = 1 << 23  # target size of one block of kernel samples (8 MiB: smaller blocks fault fewer fresh pages)


class Convolver:
    """One map's longitude spectra, for convolving it with several kernels and grids.

    ``L`` is (H_in, W_in, C); each :meth:`convolve` output grid must divide ``W_in`` by 1 or
    an even factor."""

    def __init__(self, L: np.ndarray):
        self.h_in, self.w_in, self.C = L.shape
        self.omega = latlong.row_solid_angles(self.w_in, self.h_in)
        Lw = np.ascontiguousarray((L * self.omega[:, None, None]).transpose(0, 2, 1))  # (H_in, C, W_in)
        Lhat = sfft.rfft(Lw, axis=-1, workers=-1).transpose(2, 0, 1)  # (F, H_in, C)
        both = np.concatenate([Lhat, Lhat[:, ::-1]], axis=2)  # the map and the map upside down
        self.X = np.ascontiguousarray(both).view(np.float64)  # (F, H_in, 4C): re, im interleaved
        lat_in = latlong.row_latitudes(self.h_in)
        self.cos_in, self.sin_in = np.cos(lat_in), np.sin(lat_in)
        self._scratch = [{} for _ in range(min(2, os.cpu_count() or 1))]  # work arrays per thread

    def convolve(self, width: int, height: int, kernel: Callable, zero_below: float = -2.0,
                 dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
        """``Σ_t K(d · ω_t) L_t Ω_t`` at the centres of a ``width`` × ``height`` lat-long grid
        (same orientation as ``L``), shape (height, width, C), and ``Σ_t K(d · ω_t) Ω_t``
        per output row, shape (height,). ``kernel(mu, scratch)`` turns the array of cosines
        ``mu`` into kernel values in place (``scratch``: a work array of its shape) and
        returns it. Input rows whose every cosine with an output row is at most
        ``zero_below`` (where the kernel is 0: behind a clamped lobe) are skipped.

        ``dtype`` is that of the kernel samples and their DCTs (float64: equal to the brute
        sum to ~1e-14; float32 halves the memory traffic but errs by up to ~5e-5 of the
        largest value on peaked kernels); the sums over input rows are float64."""
        h_in, w_in, C, X = self.h_in, self.w_in, self.C, self.X
        if w_in % width or (w_in // width != 1 and (w_in // width) % 2):
            raise ValueError(f"output width {width} must divide the input's {w_in} by 1 or an even factor")
        r = w_in // width
        frac = 0.0 if r == 1 else 0.5
        q = np.mod(np.arange(width) * r + (r // 2 - 1 if r > 1 else 0), w_in)  # the tap at or before each centre
        n_freq, half = w_in // 2 + 1, w_in // 2
        m = np.arange(half + 1) if frac == 0.0 else np.arange(half) + 0.5
        cos_m = np.cos(2.0 * np.pi * m / w_in).astype(dtype)
        phase = np.exp(2j * np.pi * np.arange(n_freq) * frac / w_in)[:, None, None] if frac else None
        h_half = (height + 1) // 2
        lat_out = latlong.row_latitudes(height)[:h_half]
        out_top = np.zeros((h_half, width, 2 * C))
        wsum = np.zeros(h_half)
        rows = int(max(1, min(16, _BLOCK_BYTES // (len(m) * h_in * np.dtype(dtype).itemsize))))

        def block(r0: int, scratch: dict) -> None:
            r1 = min(r0 + rows, h_half)
            co, so = np.cos(lat_out[r0:r1]), np.sin(lat_out[r0:r1])
            # input rows any of whose cosines with these output rows (largest at dlon = 0) pass zero_below
            live = np.nonzero((co[:, None] * self.cos_in[None] + so[:, None] * self.sin_in[None] > zero_below)
                              .any(axis=0))[0]
            if not live.size:
                return
            lo, hi = int(live[0]), int(live[-1]) + 1
            shape = (len(m), r1 - r0, hi - lo)
            mu = _buffer(scratch, "mu", shape, dtype)
            np.multiply(cos_m[:, None, None], (co[:, None] * self.cos_in[None, lo:hi]).astype(dtype)[None], out=mu)
            mu += (so[:, None] * self.sin_in[None, lo:hi]).astype(dtype)[None]
            k = kernel(mu, _buffer(scratch, "scratch", shape, dtype))  # (M, rows, band)
            if frac == 0.0:
                K = sfft.dct(k, type=1, axis=0, workers=1, overwrite_x=True)
            else:
                K = _buffer(scratch, "K", (n_freq,) + shape[1:], dtype)
                K[half:] = 0.0
                K[:half] = sfft.dct(k, type=2, axis=0, workers=1, overwrite_x=True)
            if K.dtype != np.float64:
                K = K.astype(np.float64)
            wsum[r0:r1] = K[0] @ self.omega[lo:hi]  # each row pair's kernel summed round the circle, times Ω_i
            Ehat = np.matmul(K, X[:, lo:hi]).view(np.complex128)  # (F, rows, 2C)
            if phase is not None:
                Ehat *= phase
            Cv = sfft.irfft(Ehat, n=w_in, axis=0, workers=1)  # (W_in, rows, 2C)
            out_top[r0:r1] = Cv[q].transpose(1, 0, 2)

        starts = list(range(0, h_half, rows))
        workers = min(len(starts), os.cpu_count() or 1, len(self._scratch))
        if workers > 1:  # numpy's element-wise passes and pocketfft release the GIL: blocks in parallel
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(workers) as pool:
                list(pool.map(lambda k: [block(r0, self._scratch[k]) for r0 in starts[k::workers]], range(workers)))
        else:
            for r0 in starts:
                block(r0, self._scratch[0])
        sums = np.empty((height, width, C))
        sums[:h_half] = out_top[..., :C]
        n_mirror = height // 2
        sums[height - n_mirror:] = out_top[:n_mirror, :, C:][::-1]
        weights = np.empty(height)
        weights[:h_half] = wsum
        weights[height - n_mirror:] = wsum[:n_mirror][::-1]
        return sums, weights


def _buffer(scratch: dict, name: str, shape, dtype) -> np.ndarray:
    """A work array reused across blocks and calls (fresh memory costs page faults, more
    than the arithmetic)."""
    n = int(np.prod(shape))
    key = (name, np.dtype(dtype).str)
    buf = scratch.get(key)
    if buf is None or buf.size < n:
        buf = scratch[key] = np.empty(n, dtype)
    return buf[:n].reshape(shape)


def convolve(L: np.ndarray, width: int, height: int, kernel: Callable, zero_below: float = -2.0,
             dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`Convolver.convolve` of ``L`` for one kernel and grid."""
    return Convolver(L).convolve(width, height, kernel, zero_below, dtype)


def brute(L: np.ndarray, directions: np.ndarray, kernel: Callable[[np.ndarray], np.ndarray]
          ) -> tuple[np.ndarray, np.ndarray]:
    """The same sums taken literally at ``directions`` (n, 3): the test oracle, O(n · texels)."""
    h_in, w_in, C = L.shape
    dirs = latlong.texel_directions(w_in, h_in).reshape(-1, 3)
    omega = np.repeat(latlong.row_solid_angles(w_in, h_in), w_in)
    Lf = L.reshape(-1, C)
    sums, weights = np.empty((len(directions), C)), np.empty(len(directions))
    for s in range(0, len(directions), 64):
        mu = np.clip(directions[s:s + 64] @ dirs.T, -1.0, 1.0)
        w = kernel(mu, np.empty_like(mu)) * omega
        sums[s:s + 64], weights[s:s + 64] = w @ Lf, w.sum(axis=1)
    return sums, weights
