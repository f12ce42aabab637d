"""Bake methods: the fast exact method equals the brute-force texel sum (docs/conventions.md, "Texels and exactness")."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import HDRS
from stages.envmap import latlong
from stages.envmap.bake import BAKE_METHODS, bake
from stages.envmap.bake.brute import irradiance_at
from stages.envmap.radiance import read_texels
from validation import analytic


def rel_max(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("hdr", HDRS, ids=lambda p: p.stem)
def test_exact_methods_equal_brute_on_shared_hdrs(hdr):
    """Issue floor: fft within 1e-5 relative of brute at 64x32 on every shared HDR (measured ~3e-15).

    63x31 is not commensurate with any shared map's width, so fft takes those columns from
    window sums; window is checked on its own at both sizes.
    """
    L = read_texels(hdr)
    for size in [(64, 32), (63, 31)]:
        slow = bake(L, size, "brute")
        for method in ("fft", "window"):
            fast = bake(L, size, method)
            assert rel_max(fast.E, slow.E) < 1e-5, (method, size)
            assert rel_max(np.stack([fast.north, fast.south]), np.stack([slow.north, slow.south])) < 1e-5


@pytest.mark.parametrize("hdr", HDRS, ids=lambda p: p.stem)
def test_fft_is_exact_per_texel_at_the_default_size(hdr):
    """The definition of exact that ``fft`` meets (docs/conventions.md, "Texels and
    exactness"): every texel within 1e-6 of the float64 brute sum relative to that texel,
    plus 1e-12 of the map's peak for texels whose true E is 0 (spot1Lux lights one
    hemisphere only). Brute at 256x128 is O(H W h w): it runs on the brute's own
    row-by-row oracle for a band of rows through the equator, the poles and the rows where
    the closed-form windows change most; measured 1e-13 per texel. float32 spectra were
    tried and refused: 5e-6 on quarry_01_1k, 7e6 on spot1Lux's dark texels, and no faster."""
    L = read_texels(hdr)
    W, H = 256, 128
    D = bake(L, (W, H), "fft")
    rows = sorted({0, 1, H // 4, H // 2 - 1, H // 2, 3 * H // 4, H - 2, H - 1})
    d = latlong.uv_to_direction(*np.meshgrid((np.arange(W) + 0.5) / W, (np.asarray(rows) + 0.5) / H)).reshape(-1, 3)
    slow = irradiance_at(L, d).reshape(len(rows), W, 3)
    err = np.abs(D.E[rows] - slow)
    assert (err <= 1e-6 * slow + 1e-12 * slow.max()).all(), float((err / np.maximum(slow, 1e-300)).max())


@pytest.mark.parametrize("method", ["fft", "window"])
@pytest.mark.parametrize("shape", [(1, 2), (2, 4), (3, 6), (7, 13), (8, 12), (16, 32)])
@pytest.mark.parametrize("size", [(1, 1), (2, 1), (5, 3), (8, 4), (13, 7), (24, 12), (64, 32)])
def test_exact_methods_equal_brute_on_odd_grids(rng, method, shape, size):
    """Output longitudes between input longitudes, odd widths, tiny maps: still the same sum."""
    L = rng.random(shape + (3,)) ** 4 * 100
    # Relative to the total flux: on a 1x2 map both texels sit exactly 90 degrees from the
    # (1x1) output direction, where brute's cos(pi/2) = 6e-17 is rounding, not signal.
    flux = (L * latlong.row_solid_angles(shape[1], shape[0])[:, None, None]).sum()
    assert np.abs(bake(L, size, method).E - bake(L, size, "brute").E).max() < 1e-12 * flux


def test_fft_takes_incommensurate_widths_from_the_window_sums(monkeypatch):
    """63 output columns on a 512-wide map: each column would need a kernel spectrum of its
    own (the old code took ~10 s here, brute ~4 s), so fft takes them from the window sums
    (~0.2 s; the time ratio is measured by ``python -m bench.run --only bake``, not here)."""
    from stages.envmap.bake import window

    calls = []
    real = window.irradiance_rows
    monkeypatch.setattr(window, "irradiance_rows", lambda *a, **k: calls.append(len(a[3])) or real(*a, **k))
    L = np.random.default_rng(0).random((64, 128, 3))
    E = bake(L, (63, 31), "fft").E
    assert calls and calls[0] > 0
    assert np.abs(E - bake(L, (63, 31), "brute").E).max() < 1e-12 * L.sum()


def test_fft_counts_the_window_sums_prefix_sums_before_taking_them(monkeypatch, shared):
    """A small map from a large dome (1024x512 -> 32x16): the window sums' per-column cost
    is below the closed form's, but their prefix sums (the whole map x 9 doubles, fresh
    pages) are not: the closed form takes the columns (2048x1024 -> 64x32 took 0.087 s
    the other way, 0.048 s so), and gives the window sums' values."""
    from stages.envmap.bake import fft, window

    calls = []
    real = window.prefix_sums
    monkeypatch.setattr(window, "prefix_sums", lambda L: calls.append(L.shape) or real(L))
    L = read_texels(shared / "hdr/quarry_01_1k.hdr")
    assert fft.work(512, 1024, 32, 16)[1] == 0
    E = bake(L, (32, 16), "fft").E
    assert not calls
    flux = (L * latlong.row_solid_angles(1024, 512)[:, None, None]).sum()
    assert np.abs(E - bake(L, (32, 16), "window").E).max() < 1e-12 * flux


@pytest.mark.parametrize("method", sorted(BAKE_METHODS))
def test_white_furnace(method):
    """Constant L gives E = πL for every normal, up to the texel quadrature of the cosine.

    The texel sum samples max(0, N·d) at cell centres (midpoint rule in latitude): its
    error is O(1/H²), 0.5% at the poles for H = 16 and ~2e-5 for H = 256 (measured).
    """
    D = bake(np.full((256, 512, 3), 2.5), (32, 16), method)
    expect = analytic.constant_dome(D.E, 2.5)[..., None]
    assert np.abs(D.E / expect - 1).max() < 1e-4
    assert np.abs(np.stack([D.north, D.south]) / (np.pi * 2.5) - 1).max() < 1e-4


EXACT = ("brute", "fft", "window")


@pytest.mark.parametrize("method", EXACT)
def test_single_texel_is_a_clamped_cosine(method):
    """One texel of radiance L: E(N) = L Ω max(0, N·d) exactly, for the texel-sum definition."""
    W, H, i, j = 64, 32, 11, 9
    L = np.zeros((H, W, 3))
    L[j, i] = 1000.0
    D = bake(L, (48, 24), method)
    N = latlong.texel_directions(48, 24)
    d = latlong.texel_directions(W, H)[j, i]
    expect = analytic.single_texel(N, d, 1000.0, latlong.row_solid_angles(W, H)[j])
    assert np.allclose(D.E[..., 1], expect, rtol=0, atol=1e-12 * expect.max())


def test_upper_hemisphere_within_discretisation_bound():
    """L = 1 above the horizon: E = π(1 + N·up)/2 up to the texel quadrature of the clamp.

    The texel sum evaluates max(0, N·d) at cell centres; with 512 rows the midpoint-rule
    error of the clamped cosine is below 1e-4 of π (measured 2.6e-5).
    """
    L = np.zeros((512, 1024, 3))
    L[:256] = 1.0
    D = bake(L, (64, 32))
    N = latlong.texel_directions(64, 32)
    expect = analytic.upper_hemisphere(N, [0, 1, 0])
    assert np.abs(D.E[..., 0] - expect).max() < 1e-4 * np.pi


def test_unknown_method_lists_valid_ones():
    with pytest.raises(ValueError, match="valid: auto, brute, fft, hybrid, sh, window"):
        bake(np.ones((2, 4, 3)), (4, 2), "nope")


def test_lookup_matches_exact_sum_between_texels(rng):
    """Bilinear lookup of a 256x128 map of a smooth sky: within 0.05% of the exact sum."""
    from samples.make_samples import sky_with_sun

    L = sky_with_sun(256, 128, sun_radiance=1.0)  # no sun: a smooth map
    D = bake(L, (256, 128))
    N = rng.normal(size=(500, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    N[:2] = [[0, 1, 0], [0, -1, 0]]  # the poles themselves
    assert rel_max(D.lookup(N), irradiance_at(L, N)) < 5e-4


def test_sh_error_table_reproduces_known_figures(shared):
    """Issue 4's figures: SH order 2 on quarry_01_1k is about 8% RMS (docs/conventions.md; we
    measure 7.2% with clamping), order 2 on a single directional light is 3/32 = 9.4% of
    the peak at worst, windowing raises the error several-fold, and hybrid beats SH 8."""
    from validation.error_table import relative_rms

    L = read_texels(shared / "hdr/quarry_01_1k.hdr")
    exact = bake(L, (128, 64), "fft").E
    rms = {key: relative_rms(bake(L, (128, 64), "sh", order=o, window=w).E, exact)
           for key, (o, w) in {"2": (2, "none"), "2h": (2, "hann"), "8": (8, "none")}.items()}
    assert 0.06 < rms["2"] < 0.10
    assert rms["2h"] > 2 * rms["2"]
    assert relative_rms(bake(L, (128, 64), "hybrid").E, exact) < rms["8"] / 5
    one = np.zeros((64, 128, 3))
    one[20, 37] = 1.0
    ex1 = bake(one, (64, 32), "fft").E
    err = np.abs(bake(one, (64, 32), "sh", order=2).E - ex1).max() / ex1.max()
    assert abs(err - 3 / 32) < 0.01


def test_sh_estimates_match_the_measured_error(shared):
    """auto's estimates (Parseval RMS, tail max) against the measured error of the bake."""
    from stages.envmap.bake import auto
    from validation.error_table import relative_rms

    for name in ("quarry_01_1k", "pisa", "grace"):
        L = read_texels(shared / "hdr" / f"{name}.hdr")
        exact = bake(L, (128, 64), "fft").E
        for c in auto.estimate(L):
            D = bake(L, (128, 64), c["method"], order=c["order"], window="none")
            measured = relative_rms(D.E, exact)
            assert abs(c["rms"] - measured) < 0.15 * measured + 2e-4, (name, c, measured)


@pytest.mark.parametrize("hdr", HDRS, ids=lambda p: p.stem)
def test_windowed_sh_tail_estimates_match_the_measured_error(hdr):
    """tail_errors with a window (what ``bake --method sh`` prints): the Parseval RMS is the
    measured RMS error of the SH bake against the exact one (the bake clamps negative E,
    which only lowers it: within 15% above), and the max is a bound, for each window."""
    from stages.envmap import sh
    from validation.error_table import relative_rms

    L = read_texels(hdr)
    exact = bake(L, (128, 64), "fft").E
    L_lm = sh.project(L, sh.ESTIMATE_DEGREE)
    for order, kind in ((2, "none"), (4, "hann"), (8, "lanczos")):
        E = bake(L, (128, 64), "sh", order=order, window=kind).E
        rms, mx = sh.tail_errors(L_lm, sh.norm2(L), L_lm, order, w=sh.window(order, kind))
        measured = relative_rms(E, exact)
        assert measured * (1 - 1e-3) <= rms <= 1.15 * measured + 1e-4, (order, kind, rms, measured)
        assert mx >= (np.abs(E - exact).max(axis=(0, 1)) / exact.max(axis=(0, 1))).max(), (order, kind)


def test_auto_reports_its_choice(shared, monkeypatch):
    """Where estimating would cost more than a share of the exact bake, auto is the exact
    bake and says so; where the estimates are allowed to run, it takes the cheapest
    candidate within the tolerance, or fft when none is."""
    from stages.envmap.bake import auto

    L = read_texels(shared / "hdr/pisa.hdr")
    D = bake(L, (64, 32), "auto", tolerance=5e-3)
    assert D.info["chosen"] == "fft" and "the cheapest path" in D.info["reason"] and not D.info["candidates"]
    assert np.array_equal(D.E, bake(L, (64, 32), "fft").E)
    monkeypatch.setattr(auto, "ESTIMATE_SHARE", 1e9)
    venice = read_texels(shared / "hdr/venice_sunset_1k.hdr")
    D = bake(venice, (64, 32), "auto", tolerance=5e-3)
    assert D.info["chosen"] == "sh" and D.info["chosen_order"] == 8 and "<= tolerance" in D.info["reason"]
    D = bake(read_texels(shared / "hdr/grace.hdr"), (64, 32), "auto", tolerance=5e-3)
    assert D.info["chosen"] == "hybrid" and len(D.info["candidates"]) == 4
    D = bake(venice, (64, 32), "auto", tolerance=1e-6)
    assert D.info["chosen"] == "fft" and "no approximation tried was within" in D.info["reason"]
    assert np.allclose(D.E, bake(venice, (64, 32), "fft").E)


@pytest.mark.parametrize("hdr", HDRS, ids=lambda p: p.stem)
def test_auto_max_estimate_never_undershoots(hdr):
    """The max-error estimate of every candidate is at least the error measured against
    the exact bake at 256x128 (the old grid-sampled estimate undershot on every shared HDR,
    uffizi's SH 8 by half: 0.16% estimated, 0.34% measured). Measured margin: 1.2-10x."""
    from stages.envmap.bake import auto

    L = read_texels(hdr)
    exact = bake(L, (256, 128), "fft").E
    peak = exact.max(axis=(0, 1))
    for c in auto.estimate(L):
        E = bake(L, (256, 128), c["method"], order=c["order"], window="none").E
        measured = float((np.abs(E - exact).max(axis=(0, 1)) / peak).max())
        assert c["max"] + 1e-12 >= measured, (hdr.stem, c, measured)  # 1e-12: float64 rounding of both bakes


def test_auto_is_the_exact_bake_at_the_default_size(shared):
    """A 1k map at the default 256x128: the exact bake is predicted cheaper than even the
    projection an estimate needs, so auto returns fft's map itself (the time ratio is
    measured by ``python -m bench.run --only fast``)."""
    from stages.envmap.bake import auto

    L = read_texels(shared / "hdr/quarry_01_1k.hdr")
    cost = auto.predicted_seconds(*L.shape[:2], 256, 128)
    assert cost["project"] > auto.ESTIMATE_SHARE * cost["fft"]
    D = bake(L, (256, 128), "auto")
    assert D.info["chosen"] == "fft" and np.array_equal(D.E, bake(L, (256, 128), "fft").E)


@pytest.mark.parametrize("hdr", [h for h in HDRS if h.stem in ("ennis", "uffizi", "wells")] or HDRS[:1],
                         ids=lambda p: p.stem)
def test_fft_upsampled_map_is_exact_per_texel_without_window_sums(hdr, monkeypatch):
    """A diffuse map twice as wide as the dome's map puts every output column a quarter
    texel off the input grid: no symmetric kernel, so the complex closed form serves both
    phases (the window sums took 2 s at 512x256 from 256x128 and 124 s at 2048x1024 from
    1024x512; now 0.05 s and 2 s). Exact per texel as at the default size, against the
    brute oracle on rows through the poles, the equator and between."""
    from stages.envmap.bake import fft, window

    calls = []
    real = window.irradiance_rows
    monkeypatch.setattr(window, "irradiance_rows", lambda *a, **k: calls.append(len(a[3])) or real(*a, **k))
    L = read_texels(hdr)
    W, H = 2 * L.shape[1], 2 * L.shape[0]
    fft._plan.cache_clear()
    D = bake(L, (W, H), "fft")
    assert not calls
    rows = sorted({0, 1, H // 4, H // 2 - 1, H // 2, 3 * H // 4 + 3, H - 1})
    d = latlong.uv_to_direction(*np.meshgrid((np.arange(W) + 0.5) / W, (np.asarray(rows) + 0.5) / H)).reshape(-1, 3)
    slow = irradiance_at(L, d).reshape(len(rows), W, 3)
    err = np.abs(D.E[rows] - slow)
    assert (err <= 1e-6 * slow + 1e-12 * slow.max()).all(), float((err / np.maximum(slow, 1e-300)).max())


def test_fft_serves_a_phase_by_the_cheaper_exact_path():
    """The complex closed form costs the same per phase whatever the number of columns that
    share it, the window sums cost per column: a 2x-upsampled width has 2 phases (closed
    form), 300 columns on a 1024-wide map have 75 phases of 4 columns (window sums)."""
    from stages.envmap.bake import fft

    q, frac = fft._column_phases(1024, 2048)
    assert fft._general_groups(frac, 1024, 1024, 512, 512 * 300 * 513) == (0.25, 0.75)
    q, frac = fft._column_phases(1024, 300)
    assert fft._general_groups(frac, 1024, 150, 512, 75 * 300 * 513) == ()
