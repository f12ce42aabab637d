"""Stiff and extreme maps (issue 4): every method stays finite and non-negative, and within
its stated bound of ``brute`` (float64, the oracle).

Bounds, each measured with margin (x3 or more) and named here once:

* exact methods (fft, window): 1e-9 of max E; and on the side facing away from a 1e9 sun
  the sky's E within 1e-4 relative (measured 2e-10 for fft, 9e-10 for window);
* sh order n: the worst case for a directional light, 3/32 of the peak for order 2 and
  6% for order 8 (docs/conventions.md: 9.4%, 3.4%), plus a little for the discretisation;
* hybrid: 1e-3 of max E (the sun is exact; the clipped sky by SH 8), and 1e-3 relative on
  the away side;
* auto: the tolerance it was given (0.5%), on max E.
"""

from __future__ import annotations

import numpy as np
import pytest

from stages.common.errors import IblError
from stages.envmap import latlong
from stages.envmap.bake import bake
from stages.envmap.diffuse_map import DiffuseMap

EXACT = ("fft", "window")
BOUNDS = {"fft": 1e-9, "window": 1e-9, "sh2": 0.1, "sh8": 0.06, "hybrid": 1e-3, "auto": 5e-3}
METHODS = {"fft": ("fft", {}), "window": ("window", {}), "sh2": ("sh", {"order": 2}),
           "sh8": ("sh", {"order": 8}), "hybrid": ("hybrid", {}), "auto": ("auto", {})}
SIZE = (64, 32)


def _all(L, size=SIZE):
    ref = bake(L, size, "brute")
    out = {}
    for name, (method, kw) in METHODS.items():
        D = bake(L, size, method, **kw)
        for a in (D.E, D.north, D.south):
            assert np.isfinite(a).all(), name
            assert (a >= 0).all(), name
        out[name] = D
    return ref, out


def _rel(D: DiffuseMap, ref: DiffuseMap) -> float:
    return float(np.abs(D.E - ref.E).max() / max(ref.E.max(), 1e-300))


def _sun(H=64, W=128, ratio=1e6, j=20, i=37):
    L = np.full((H, W, 3), 1.0)
    L[j, i] = ratio
    return L


@pytest.mark.parametrize("ratio", [1e6, 1e9])
def test_one_texel_sun(ratio):
    L = _sun(ratio=ratio)
    ref, out = _all(L)
    for name, D in out.items():
        assert _rel(D, ref) < BOUNDS[name], name
    # The sky survives the sun: normals facing away from it see only the sky.
    d = latlong.texel_directions(128, 64)[20, 37]
    away = latlong.texel_directions(*SIZE) @ d < -0.01
    for name in EXACT + ("hybrid",):
        err = np.abs(out[name].E - ref.E)[away].max() / ref.E[away].min()
        assert err < (1e-4 if name in EXACT else 1e-3), (name, err)


def test_sun_on_the_pole_and_on_the_seam():
    for L in (_sun(j=0, i=0), _sun(j=63, i=127), _sun(j=30, i=0), _sun(j=30, i=127)):
        L = L.copy()
        if L[0, 0, 0] > 1:  # on the pole: the whole polar cap row
            L[0] = 1e6
        ref, out = _all(L)
        for name, D in out.items():
            assert _rel(D, ref) < BOUNDS[name], name
            assert np.abs(np.stack([D.north, D.south]) - np.stack([ref.north, ref.south])).max() \
                < BOUNDS[name] * ref.E.max() * 3, name


def test_all_black_map_gives_exactly_zero():
    ref, out = _all(np.zeros((32, 64, 3)))
    for name, D in out.items():
        assert not D.E.any() and not D.north.any() and not D.south.any(), name


def test_constant_map():
    ref, out = _all(np.full((64, 128, 3), 3.0))
    for name, D in out.items():
        assert _rel(D, ref) < max(BOUNDS[name], 1e-9), name
        # the texel sum of a constant is π L up to 1.3/H² (README, docs/conventions.md)
        assert np.abs(D.E / (3.0 * np.pi) - 1).max() < 1.3 / 64**2 + 1e-9, name


@pytest.mark.parametrize("shape", [(1, 2), (2, 4), (3, 6)])
def test_tiny_maps(rng, shape):
    L = rng.random(shape + (3,)) * 10
    ref, out = _all(L, (8, 4))
    for name in EXACT:
        assert _rel(out[name], ref) < 1e-12, name


@pytest.mark.slow
def test_8192x4096_map():
    """fft on a 8192x4096 map (one sun texel on a constant sky) against the analytic
    answer: π (whose texel sum is off by up to 1.3/H² = 7.7e-8 here) plus the sun's
    clamped cosine, which is exact."""
    H, W = 4096, 8192
    L = np.ones((H, W, 3))
    j, i = 1000, 3000
    L[j, i] = 1e6
    D = bake(L, SIZE, "fft")
    N = latlong.texel_directions(*SIZE)
    d = latlong.texel_directions(W, H)[j, i]
    expect = np.pi + (1e6 - 1) * latlong.row_solid_angles(W, H)[j] * np.maximum(0.0, N @ d)
    assert np.abs(D.E[..., 0] - expect).max() < 1.3 / H**2 * np.pi


def test_half_float_max_and_denormals():
    for value in (65504.0, 5.96e-8, 1e-300):
        L = np.full((16, 32, 3), value)
        L[5, 9] = value * 7
        ref, out = _all(L, (16, 8))
        for name in EXACT:
            assert _rel(out[name], ref) < 1e-12, (name, value)
        assert ref.E.max() > 0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, -1.0])
def test_bad_texels_never_reach_a_bake(tmp_path, bad):
    """The radiance stage refuses them (the count and first texel named) or, with
    --sanitize, replaces them: a bake never sees a NaN, Inf or negative texel."""
    from stages.envmap.radiance import load_radiance_map
    from stages.images.io import write_exr

    L = np.ones((16, 32, 3))
    L[4, 6, 2] = bad
    write_exr(tmp_path / "bad.exr", L, finite_only=False)  # the bad input under test
    with pytest.raises(IblError, match="1 bad texel.*column 6, row 4"):
        load_radiance_map(str(tmp_path / "bad.exr"))
    for mode in ("zero", "mean"):
        m = load_radiance_map(str(tmp_path / "bad.exr"), sanitize=mode)
        assert np.isfinite(m.L).all() and (m.L >= 0).all()
        for _name, (method, kw) in METHODS.items():
            D = bake(m.L, (16, 8), method, **kw)
            assert np.isfinite(D.E).all() and (D.E >= 0).all()


def test_normals_at_poles_seam_zero_and_non_unit():
    from stages.geometry.mesh import world_normals

    rng = np.random.default_rng(1)
    D = bake(rng.random((32, 64, 3)) + 0.5, (32, 16), "fft")
    # Exactly at the poles the lookup returns the exact pole values.
    assert np.allclose(D.lookup(np.array([[0, 1.0, 0], [0, -1.0, 0]])), [D.north, D.south])
    # Continuity across the u = 0 seam (-Z): either side agrees with the seam.
    eps = 1e-7
    seam = D.lookup(np.array([[0, 0.3, -1.0]]) / np.hypot(0.3, 1.0))
    left = D.lookup(np.array([[eps, 0.3, -1.0]]) / np.hypot(0.3, 1.0))
    right = D.lookup(np.array([[-eps, 0.3, -1.0]]) / np.hypot(0.3, 1.0))
    assert np.allclose(seam, left, rtol=1e-5) and np.allclose(seam, right, rtol=1e-5)
    # Near the poles the lookup is continuous (no jump from the last row to the pole).
    near = D.lookup(np.array([[1e-6, 1.0, 0]]) / np.linalg.norm([1e-6, 1.0, 0]))
    assert np.allclose(near, D.north, rtol=1e-4)
    # Zero-length normals are flagged (E = 0 in the shade stage); non-unit ones normalised.
    n, bad = world_normals(np.array([[0, 0, 0], [0, 0, 5.0], [1e-40, 0, 0], [np.nan, 0, 0]]), np.eye(4))
    assert bad.tolist() == [True, False, True, True]
    assert np.allclose(n[1], [0, 0, 1])


def test_rotating_the_map_is_rotating_the_normals(rng):
    """Rolling the map by k input columns = rotating about +Y by k·2π/W: the diffuse map
    rolls by the same angle (k W_out / W_in output columns), to rounding, for every method."""
    L = rng.random((32, 128, 3)) ** 8 * 100
    k = 4  # 4 input columns = 2 output columns at 64 wide
    for name, (method, kw) in METHODS.items():
        a = bake(L, SIZE, method, **kw).E
        b = bake(np.roll(L, k, axis=1), SIZE, method, **kw).E
        assert np.allclose(b, np.roll(a, k * SIZE[0] // 128, axis=1), rtol=1e-9, atol=1e-9 * a.max()), name
