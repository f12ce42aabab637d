"""``fft``: the exact texel sum as circular convolutions along longitude.

For a fixed pair of rows (output latitude ``a_o``, input latitude ``a_i``) the clamped
cosine ``max(0, a cos(dlon) + b)`` (``a = cos a_o cos a_i``, ``b = sin a_o sin a_i``)
depends only on the longitude difference, so each output row is a sum over input rows of
circular correlations, evaluated with real FFTs of length ``W_in``:
O(H_out · H_in · W_in) products after O(H_in · W_in log W_in) transforms, instead of
O(H_out · W_out · H_in · W_in), and equal to ``brute`` up to float64 rounding.

The kernel is sampled at the true longitude offsets of the output columns (which may lie
between input columns) rather than phase-shifting the result: the clamped cosine has a
kink, so trigonometric interpolation would be off by ~2e-4 (docs/conventions.md, "Texels
and exactness"). Where an output column sits on an input column or half-way between two
(every column, when the input width is an even multiple of the output width) the sampled
kernel is symmetric and its spectrum real, and it has a closed form: the positive samples
form one window of ``n`` samples either side, so

    K[k] = a/2 (D_n[k-1] + D_n[k+1]) + b D_n[k],   D_n[k] = sum over the window of cos(k x_m)

with ``D_n`` a Dirichlet kernel, ``sin(n δk) / sin(δk/2)`` (half-way columns) or
``sin((n+½) δk) / sin(δk/2)`` (on-column), ``δ = 2π/W_in``. The per-pair work is the
pair's window ``n`` (map-independent, once per grid pair) and, per frequency, ``K`` from
three values of ``D`` and the pair's ``a/2`` and ``b``, times the map's spectra: one
compiled pass (:func:`_spectra`) that computes ``D`` a few frequencies at a time. No
kernel is ever sampled, transformed or stored.

Any other phase ``f`` (a diffuse map wider than the dome's map, or a width sharing few
factors with it) has a complex closed form instead: the lit samples are a run ``lo..hi``
whose sum of ``e^{iδkm}`` is geometric, so ``K[k] = a/2 (e^{-iδf} S[k+1] + e^{iδf}
S[k-1]) + b S[k]`` with ``S`` two lookups per pair (:func:`_general_spectra`). Its cost
is per phase, the window sums' (:mod:`stages.envmap.bake.window`, exact as well) per column, so
each phase takes the cheaper (:func:`_general_groups`; a symmetric phase of few columns
likewise, :func:`_groups`): 1024x512 -> 2048x1024 (two phases of 1024 columns) takes the
closed form, 1000 columns on a 1024-wide map (125 phases of 8) the window sums.

Cost: O(H_in W_in log W_in) for the rows' FFTs plus O(pairs x frequencies) for the
compiled product (each output row's band of input rows), then the inverse FFTs; the rows'
spectra are read where the FFT leaves them and the last inverse FFT writes into their
pages (fresh pages are costly in a fresh process). Timed by ``python -m bench.run --only
bake,fast`` (docs/bench.md). float32 products were tried: no faster, and a 7e6 relative
error on the dark texels of a one-hemisphere map, so everything stays float64 (equal to
brute to 1e-13 per texel, tested at 1e-6).

References
----------
Unger et al. (2003); docs/conventions.md, "Texels and exactness".
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from stages.common.threads import in_threads, ranges, split_among_cores
from stages.envmap import latlong
from stages.envmap.bake import window

#: Bump when the numbers this method returns change.
VERSION = 6

_CHUNK_BYTES = 1 << 20  # the complex closed form's gathered values per product (1 MiB: in cache)
_ROWS_PER_BLOCK = 16  # output rows per block of the complex closed form (32 with their flips: zgemms near full speed)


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


def _counts(frac: np.ndarray) -> dict[float, int]:
    """How many output columns each phase has (sorted; a dict, not np.unique: that imports
    numpy.ma, a noticeable part of a fresh process)."""
    counts: dict[float, int] = {}
    for f in frac.tolist():
        counts[f] = counts.get(f, 0) + 1
    return dict(sorted(counts.items()))


#: Cost of one (pair, frequency) of the complex closed form, in units of the real one's
#: (measured on 2 cores: 14 ns against 2.2 ns, the complex form being numpy gathers and
#: zgemms, the real one compiled), and of one (output row, column, input row) window
#: triple (compiled: 6-8 ns where a phase's columns are dense, up to 28 ns where they are
#: spread out). Each phase takes the cheaper of its closed form and the window sums of its
#: columns: 1000x500 from 1024x512 (125 phases of 8 columns) is window sums, 2048x1024
#: (two phases of 1024) the complex form.
_GENERAL_COST, _WINDOW_COST = 6.5, 3.6
#: ... and the prefix sums the window sums read, once per bake that takes any, per input
#: texel: (H, W + 1, 9) float64 on fresh pages (a 4096x2048 map's are 604 MB: without
#: this term, a phase of 128 columns from that map took the window sums at several times
#: the closed form's cost).
_PREFIX_COST = 25.0


def _groups(frac: np.ndarray, w_in: int, h_out: int, h_in: int, pair_freq: int) -> tuple[float, ...]:
    """The column phases the real closed form serves: symmetric kernels (maps at least 4
    wide), each where it costs less than the window sums of its columns (``pair_freq``:
    pairs x frequencies of one phase)."""
    if w_in < 4:
        return ()
    return tuple(f for f, n in _counts(frac).items()
                 if _is_symmetric(w_in, f) and pair_freq < _WINDOW_COST * h_out * n * h_in)


def _general_groups(frac: np.ndarray, w_in: int, h_out: int, h_in: int, pair_freq: int) -> tuple[float, ...]:
    """The other phases that the complex closed form serves, each where it costs less than
    the window sums of its columns (``pair_freq``: pairs x frequencies of one phase):
    phases shared by many columns (a map upsampled 2x or 4x has two or four), not the
    dozens of phases of a width that shares few factors with the map's."""
    if w_in < 4:
        return ()
    return tuple(f for f, n in _counts(frac).items()
                 if not _is_symmetric(w_in, f) and _GENERAL_COST * pair_freq < _WINDOW_COST * h_out * n * h_in)


def _window_index(a: np.ndarray, b: np.ndarray, w_in: int, frac: float) -> np.ndarray:
    """The Dirichlet kernel's column (module docstring) for each row pair: how many samples
    either side of the centre have ``a cos(δ(m - frac)) + b > 0`` (m = 1, 2, ... for frac 0;
    m - ½ = ½, 3/2, ... for frac ½), or the empty / whole-circle column. The count starts
    from ``arccos(-b/a) / δ`` and is decided by the samples themselves, not by arccos's
    rounding (:func:`stages.kernels.native.window_index`: compiled, 30x the numpy passes)."""
    from stages.kernels import native

    a, b = np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64)
    out = np.empty(a.shape, np.int64)
    native.window_index(a, b, w_in, float(frac), out)
    return out


def _window_ends(a: np.ndarray, b: np.ndarray, w_in: int, frac: float) -> tuple[np.ndarray, np.ndarray]:
    """For any phase: the first and last lit sample ``m`` (``a cos(δ(m - frac)) + b > 0``,
    ``m`` counted from the output column's input texel) of each row pair, int64; an empty
    window has ``hi = lo - 1``, a whole circle ``hi = lo + w_in - 1``. As in
    :func:`_window_index`, the samples decide, not arccos's rounding."""
    d = 2.0 * np.pi / w_in
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(a > 0, -b / np.where(a > 0, a, 1.0), 0.0)
    r = np.arccos(np.clip(t, -1.0, 1.0)) / d  # lit where |m - frac| < r
    lo = np.floor(frac - r).astype(np.int64) + 1
    hi = np.ceil(frac + r).astype(np.int64) - 1
    val = lambda m: a * np.cos(d * (m - frac)) + b  # noqa: E731
    lo = np.where(val(lo - 1) > 0, lo - 1, lo)
    lo = np.where((lo <= hi) & (val(lo) <= 0), lo + 1, lo)
    hi = np.where(val(hi + 1) > 0, hi + 1, hi)
    hi = np.where((hi >= lo) & (val(hi) <= 0), hi - 1, hi)
    full, empty = b >= a, b <= -a
    lo = np.where(full | empty, 0, lo)
    hi = np.where(full, w_in - 1, np.where(empty, -1, np.minimum(hi, lo + w_in - 1)))
    return lo, hi


def _blocks(lat_out: np.ndarray, lat_in: np.ndarray, rows_per_block: int = 8):
    """Give each output row (all with lat >= 0) its FFT band, and group the rows into blocks.

    A row pair needs the full kernel spectrum only when the clamp is active somewhere
    along longitude, ``|b| < a``; otherwise the kernel is ``a cos + b`` (``b >= a``) or
    zero (``a + b <= 0``) and two harmonics give it exactly. A row's band is the input rows
    ``lo .. H_in - lo`` around its partial pairs, symmetric about the equator (so that the
    flipped map shares it; ``lo = H_in``: no band). Returns the rows' ``lo`` (int64), the
    blocks ``(row_start, row_stop, lo, hi)`` of ``rows_per_block`` rows with the union of
    their bands (for the complex closed form's products; pairs outside a row's own band get
    no kernel there), the mask of the pairs in the bands and the harmonic weights ``A, B``
    (H_out_half, H_in) for every pair outside them.
    """
    a, b = window.pair_terms(lat_out, lat_in)
    partial = np.abs(b) < a
    h_in = len(lat_in)
    any_partial = partial.any(axis=1)
    first = np.argmax(partial, axis=1)
    last = h_in - 1 - np.argmax(partial[:, ::-1], axis=1)
    lo = np.where(any_partial, np.minimum(first, h_in - 1 - last), h_in).astype(np.int64)
    cols = np.arange(h_in)
    in_fft = (cols[None, :] >= lo[:, None]) & (cols[None, :] < h_in - lo[:, None])
    blocks = []
    for r0 in range(0, len(lat_out), rows_per_block):
        r1 = min(r0 + rows_per_block, len(lat_out))
        b_lo = int(lo[r0:r1].min())
        if 2 * b_lo < h_in:
            blocks.append((r0, r1, b_lo, h_in - b_lo))
    full = (b >= a) & ~in_fft
    return lo, blocks, in_fft, np.where(full, a, 0.0), np.where(full, b, 0.0)


class _Layout(NamedTuple):
    """What the sizes alone decide (:func:`_layout`)."""

    q: np.ndarray  # each output column's input texel (:func:`_column_phases`)
    frac: np.ndarray  # and its phase
    groups: tuple  # the phases of the real closed form (:func:`_groups`)
    general: tuple  # the phases of the complex closed form (:func:`_general_groups`)
    lat_out: np.ndarray  # the output rows with lat >= 0
    lo: np.ndarray  # the rows' bands, the blocks, the pairs in the bands and the harmonic
    blocks: list  # weights A, B outside them (:func:`_blocks`)
    in_fft: np.ndarray
    A: np.ndarray
    B: np.ndarray
    pf_rows: int  # pairs x frequencies of one phase in the rows' bands (the real closed form)
    pf_blocks: int  # and in the blocks (the complex)


@lru_cache(maxsize=8)
def _layout(h_half: int, h_out: int, w_out: int, h_in: int, w_in: int) -> _Layout:
    """What the sizes alone decide, for the bake and the cost model (:class:`_Layout`)."""
    q, frac = _column_phases(w_in, w_out)
    lat_out = latlong.row_latitudes(h_out)[:h_half]
    lat_in = latlong.row_latitudes(h_in)
    lo, blocks, in_fft, A, B = _blocks(lat_out, lat_in, _ROWS_PER_BLOCK)
    n_freq = w_in // 2 + 1
    pf_rows = int(np.maximum(h_in - 2 * lo, 0).sum()) * n_freq
    pf_blocks = sum((r1 - r0) * (hi - b_lo) for r0, r1, b_lo, hi in blocks) * n_freq
    groups = _groups(frac, w_in, h_out, h_in, pf_rows)
    general = _general_groups(frac, w_in, h_out, h_in, pf_blocks)
    left = {f: n for f, n in _counts(frac).items() if f not in groups + general}
    if left and w_in >= 4 and all(_is_symmetric(w_in, f) for f in left):
        # The window sums' own cost includes their prefix sums, paid once for every phase
        # left to them: where the real closed form costs less than all of it, it takes
        # those phases. (Not the complex form: for the few columns this is about, its
        # fixed costs exceed its model; a phase only it could take keeps the prefix sums
        # paid for anyway.)
        windows = _PREFIX_COST * h_in * w_in + sum(_WINDOW_COST * h_out * n * h_in for n in left.values())
        if pf_rows * len(left) < windows:
            groups += tuple(left)
    return _Layout(q, frac, groups, general, lat_out, lo, blocks, in_fft, A, B, pf_rows, pf_blocks)


@lru_cache(maxsize=4)
def _plan(h_half: int, h_out: int, w_out: int, h_in: int, w_in: int):
    """Map-independent part for one grid pair: :func:`_layout` and each row pair's window:
    its Dirichlet column for a symmetric phase (:func:`_window_index`, every pair of the
    half grid), its first and last lit sample for any other (:func:`_window_ends`, per
    block). A few MB at most."""
    layout = _layout(h_half, h_out, w_out, h_in, w_in)
    a, b = window.pair_terms(layout.lat_out, latlong.row_latitudes(h_in))
    index = {f: _window_index(a, b, w_in, f) for f in layout.groups}
    for f in layout.general:
        for blk in layout.blocks:
            r0, r1, b_lo, hi = blk
            index[(f, blk)] = _window_ends(a[r0:r1, b_lo:hi], b[r0:r1, b_lo:hi], w_in, f)
    return layout, index


def _pair_factors(lat_out: np.ndarray, lat_in: np.ndarray, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The row pairs' ``a/2`` and ``b`` with the input rows' solid angles in them,
    ``(cos_o cos_i ω_i / 2, sin_o sin_i ω_i)``, (H_out_half, H_in) each."""
    return (0.5 * np.cos(lat_out)[:, None] * (np.cos(lat_in) * omega)[None, :],
            np.sin(lat_out)[:, None] * (np.sin(lat_in) * omega)[None, :])


def _irfft_rows(Ehat: np.ndarray, w_in: int, room: np.ndarray | None = None) -> np.ndarray:
    """``np.fft.irfft(Ehat, n=w_in, axis=0)`` for (F, rows, 6) spectra, the rows shared out
    over the cores (numpy's FFT releases the GIL). ``room``: a float64 array no longer
    needed and large enough, to write into instead of fresh pages (which cost a page fault each)."""
    rows = Ehat.shape[1]
    shape = (w_in,) + Ehat.shape[1:]
    n = int(np.prod(shape))
    out = room.reshape(-1)[:n].reshape(shape) if room is not None and room.size >= n else np.empty(shape)
    in_threads(lambda p: np.fft.irfft(Ehat[:, p[0]:p[1]], n=w_in, axis=0, out=out[:, p[0]:p[1]]),
               ranges(rows, 32768 // w_in))  # a thread pays for itself past ~32k outputs
    return out


def _phase(n_freq: int, w_in: int, frac: float) -> np.ndarray:
    """exp(2 pi i k frac / w_in), k = 0..n_freq-1: the real kernels' phase factor."""
    return np.exp(2j * np.pi * np.arange(n_freq) * frac / w_in)


def _spectra(w_in: int, index: np.ndarray, lo: np.ndarray, R64: np.ndarray, factors: tuple, f: float) -> np.ndarray:
    """``sum_i K_oi[k] ω_i L̂_i[k]`` over each output row's band (``lo``, :func:`_blocks`),
    for the map and for the map flipped upside down, for the symmetric phase ``f``:
    (F, H_out_half, 12), the map's 6 values (re, im of RGB) then the flipped map's.
    ``R64`` (H_in, F, 6) holds the rows' spectra (re, im of RGB), ``index`` (H_out_half,
    H_in) each pair's window, ``factors`` the pairs' ``a/2, b`` with ω_i in them
    (:func:`_pair_factors`).

    ``K_oi[k] = a_oi (D[k-1] + D[k+1]) / 2 + b_oi D[k]`` at the pair's window ``n``,
    ``a = cos_o cos_i``, ``b = sin_o sin_i``. The flipped map's pairs are the map's (the
    bands are symmetric about the equator), so each K multiplies both rows' spectra. K is
    never stored: one compiled pass (:func:`stages.kernels.native.dirichlet_spectra`) computes D a
    few frequencies at a time, combines the pair's three values and adds K times the 12
    values into accumulators held in registers; the frequencies are shared out over the
    cores. (It replaced gathers of the Dirichlet values from a table, their combination
    into K and a 12-column matrix product per frequency and block of 16 rows, most of its time
    the gathers and combinations going through
    memory, and the blocks' bands 23% wider than the rows'.)
    """
    from stages.kernels import native

    F = R64.shape[1]
    out = np.empty((F, len(lo), 12))
    half_a, b = factors
    in_threads(lambda p: native.dirichlet_spectra(w_in, f == 0.0, lo, index, half_a, b, R64, out, *p), ranges(F))
    return out


def _general_spectra(ends: dict, R: np.ndarray, factors: tuple, in_fft: np.ndarray, w_in: int, tasks: list) -> dict:
    """The complex closed form, for a phase ``f`` whose kernel is not symmetric: (F, 2 rows,
    3) complex per block ``key = (f, (r0, r1, lo, hi))`` of ``tasks``, the flipped map's
    rows after the map's (``R`` (H_in, F, 3) complex: the rows' spectra; ``factors`` the
    pairs' ``a/2, b`` with the solid angles in them (:func:`_pair_factors`), zero outside
    each row's own band (``in_fft``: those pairs are in the harmonic part); the flipped map
    by G's columns reversed, as in :func:`_spectra`).

    The output column's sum ``C[q] = sum_m κ(m) L(q + m)``, ``κ(m) = a cos(δ(m - f)) + b``
    on the pair's lit samples ``lo..hi`` (:func:`_window_ends`), has the spectrum
    ``G[k] L̂[k]`` with ``G[k] = a/2 (e^{-iδf} S[k+1] + e^{iδf} S[k-1]) + b S[k]`` and
    ``S[k] = sum_{m=lo}^{hi} e^{iδkm} = P[k, hi+1] - P[k, lo]``, ``P[k, m] = e^{iδkm} /
    (e^{iδk} - 1)`` (``P[0, m] = m``): a geometric sum, so two lookups per pair and
    frequency, then one complex product per frequency. ``e^{iδkm}`` comes from a table of
    the ``w_in`` roots of unity at ``km mod w_in`` (exact integer reduction).
    """
    F = R.shape[1]
    d = 2.0 * np.pi / w_in
    roots = np.exp(1j * d * np.arange(w_in))
    m_min = min(int(ends[key][0].min()) for key in tasks)
    m_max = max(int(ends[key][1].max()) for key in tasks) + 1
    m_vals = np.arange(m_min, m_max + 1, dtype=np.int64)
    out = {key: np.empty((F, 2 * (key[1][1] - key[1][0]), 3), np.complex128) for key in tasks}
    pick = {key: ((ends[key][1] + 1 - m_min).ravel(), (ends[key][0] - m_min).ravel()) for key in tasks}
    masked = {}
    for key in tasks:
        r0, r1, lo, hi = key[1]
        masked[key[1]] = tuple(np.where(in_fft[r0:r1, lo:hi], x[r0:r1, lo:hi], 0.0) for x in factors)
    widest = max(ends[key][0].size for key in tasks)
    step = min(F, max(8, _CHUNK_BYTES // (16 * max(widest, len(m_vals))) - 2))

    def run(chunks):
        for k0 in chunks:
            k1 = min(F, k0 + step)
            m = k1 - k0
            k = np.arange(k0 - 1, k1 + 1, dtype=np.int64)  # rows of P: frequencies k0 - 1 .. k1
            r = roots[np.mod(k, w_in)] - 1.0
            r[k == 0] = 1.0
            P = roots[np.mod(k[:, None] * m_vals[None, :], w_in)] / r[:, None]
            P[k == 0] = m_vals  # S[0] = hi + 1 - lo: the window's length
            for key in tasks:
                f = key[0]
                shape = (m + 2,) + ends[key][0].shape
                S = (np.take(P, pick[key][0], axis=1) - np.take(P, pick[key][1], axis=1)).reshape(shape)
                half_a, b = masked[key[1]]
                r = shape[1]
                GG = np.empty((m, 2 * r, shape[2]), np.complex128)
                G = np.multiply(S[2:], np.exp(-1j * d * f), out=GG[:, :r])
                G += S[:m] * np.exp(1j * d * f)
                G *= half_a
                G += S[1:m + 1] * b
                GG[:, r:] = G[:, :, ::-1]  # the flipped map's rows
                lo, hi = key[1][2:]
                np.matmul(GG, R[lo:hi, k0:k1].transpose(1, 0, 2), out=out[key][k0:k1])

    in_threads(run, split_among_cores(list(range(0, F, step))))
    return out


def _add_columns(half: np.ndarray, C: np.ndarray, r0: int, r1: int, q: np.ndarray, cols: np.ndarray) -> None:
    """Add a block's circular sums ``C`` (w_in, 2 rows, 3) at the input texels ``q`` of the
    output columns ``cols`` to ``half`` (rows, width, 6: the map's RGB, the flipped map's)."""
    n = r1 - r0
    half[r0:r1, cols, :3] += C[q[cols], :n].transpose(1, 0, 2)
    half[r0:r1, cols, 3:] += C[q[cols], n:].transpose(1, 0, 2)


def bake_fft(L: np.ndarray, width: int, height: int):
    """Diffuse map by longitude-FFT convolution; returns (E (height, width, 3), north, south).

    Only output rows with latitude >= 0 are computed: a row at -lat sees the map flipped
    upside down exactly as the row at +lat sees the map, which the flipped band beside the
    map's (:func:`_spectra`) gives in the same product. Row pairs where the clamp is inactive use
    two harmonics.
    """
    h_in, w_in, _ = L.shape
    omega = latlong.row_solid_angles(w_in, h_in)
    # The rows' spectra, unweighted (the solid angles go into the kernels' row factors):
    # (H_in, F, 3), the only map-sized array made (fresh pages cost a page fault each).
    R = np.empty((h_in, w_in // 2 + 1, 3), np.complex128)  # C order, whatever L's
    # numpy's FFT releases the GIL: the rows shared out over the cores
    in_threads(lambda p: np.fft.rfft(L[p[0]:p[1]], axis=1, out=R[p[0]:p[1]]), ranges(h_in, 64))
    n_freq = R.shape[1]
    h_half = (height + 1) // 2
    layout, index = _plan(h_half, height, width, h_in, w_in)
    q, frac, groups, general, lat_out = layout.q, layout.frac, layout.groups, layout.general, layout.lat_out
    lat_in = latlong.row_latitudes(h_in)

    # Harmonic part, exact for every pair outside the FFT bands: the DC and first
    # longitude harmonic of each row, sum_i L_i (1, cos lon_i, sin lon_i).
    Z0 = R[:, 0].real * omega[:, None]
    if w_in >= 2:
        Z1 = R[:, 1] * omega[:, None] * np.exp(1j * np.pi * (1.0 - 1.0 / w_in))  # sum_i L_i exp(i lon_i)
        Zc, Zs = Z1.real, Z1.imag
    else:
        Zc, Zs = Z0, np.zeros_like(Z0)
    flip = lambda Z: np.concatenate([Z, Z[::-1]], axis=1)  # noqa: E731  (H_in, 6)
    lon_out = latlong.column_longitudes(width)
    # per output row (cos, sin, 1) coefficients (rows, 3, 6), times (cos lon, sin lon, 1) of
    # each output column: one product into (rows, width, 6), no broadcast temporaries
    coef = np.stack([layout.A @ flip(Zc), layout.A @ flip(Zs), layout.B @ flip(Z0)], axis=1)
    half = np.stack([np.cos(lon_out), np.sin(lon_out), np.ones(width)], axis=1) @ coef

    # FFT part: every row's band, for the map and for its flip in one pass.
    factors = _pair_factors(lat_out, lat_in, omega)
    for f in groups:
        Ehat = _spectra(w_in, index[f], layout.lo, R.view(np.float64), factors, f).view(np.complex128)  # (F, rows, 6)
        if f:
            Ehat *= _phase(n_freq, w_in, f)[:, None, None]
        cols = np.nonzero(frac == f)[0]
        # (w_in, rows, 6): the circular sums at every input column; into R's pages once the
        # last phase has read R (3 MB of the 14 a fresh bake of quarry touched)
        last = f == groups[-1] and not general
        C = _irfft_rows(Ehat, w_in, R.view(np.float64) if last else None)
        step = w_in // width
        if cols.size == width and np.array_equal(q, q[0] + step * np.arange(width)):
            half += C[q[0]::step][:width].transpose(1, 0, 2)  # every column (the usual case): strided, no gather
        else:
            half[:, cols] += C[q[cols]].transpose(1, 0, 2)
    if general:
        tasks = [(f, blk) for f in general for blk in layout.blocks]
        spectra = _general_spectra(index, R, factors, layout.in_fft, w_in, tasks)
        for f, (r0, r1, b_lo, hi) in tasks:
            C = np.fft.irfft(spectra[(f, (r0, r1, b_lo, hi))], n=w_in, axis=0)
            _add_columns(half, C, r0, r1, q, np.nonzero(frac == f)[0])

    E = np.empty((height, width, 3))
    E[:h_half] = half[:, :, :3]
    n_mirror = height // 2
    E[height - n_mirror:] = half[:n_mirror, :, 3:][::-1]
    np.maximum(E, 0.0, out=E)  # every term is >= 0: what is below is FFT rounding (~1e-14 of the peak)
    # Columns of phases shared by too few columns for the closed form to pay, and maps
    # too narrow for it: window sums are exact.
    other = np.nonzero(~np.isin(frac, groups + general))[0]
    if other.size:
        P = window.prefix_sums(L)
        E[:, other] = window.irradiance_rows(P, w_in, latlong.row_latitudes(height), lon_out[other])
    s = np.sin(lat_in)[:, None]
    north = (np.maximum(s, 0.0) * Z0).sum(axis=0)
    south = (np.maximum(-s, 0.0) * Z0).sum(axis=0)
    return E, north, south


bake_fft.version = VERSION


@lru_cache(maxsize=64)
def work(h_in: int, w_in: int, width: int, height: int) -> tuple[int, int]:
    """The operation counts of :func:`bake_fft` for these sizes, for cost models: (row
    pairs x frequencies of the closed-form products, output columns left to the window
    sums). O(height x h_in), no map needed; memoised (µs on a repeat)."""
    lay = _layout((height + 1) // 2, height, width, h_in, w_in)
    return (int(lay.pf_rows * len(lay.groups) + _GENERAL_COST * lay.pf_blocks * len(lay.general)),
            int((~np.isin(lay.frac, lay.groups + lay.general)).sum()))
