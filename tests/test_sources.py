"""The sun/sky split's weighted quantiles (stages/envmap/sources.py): the O(n) bracketed selection
against the full descending sort it replaced, on the shared HDRs and on adversarial data."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import HDRS
from stages.envmap import latlong, sources


def _by_full_sort(v, w, target):
    """The definition: values in decreasing order, the first whose running weight reaches
    ``target`` (the last one when none does)."""
    order = np.argsort(v)[::-1]
    cum = np.cumsum(w[order])
    return float(v[order[min(int(np.searchsorted(cum, target)), len(order) - 1)]])


@pytest.mark.parametrize("hdr", HDRS, ids=lambda p: p.stem)
def test_split_thresholds_equal_the_full_sort_on_the_shared_hdrs(hdr):
    from stages.envmap.radiance import read_texels

    L = read_texels(hdr)
    _check_thresholds(L)  # as read: RGBE's quantised texels tie
    _check_thresholds(L * (1 + 1e-4 * np.random.default_rng(0).random(L.shape)))  # tie-free, as EXRs are


def _check_thresholds(L):
    H, W, _ = L.shape
    om = np.repeat(latlong.row_solid_angles(W, H)[:, None], W, axis=1).ravel()
    for c in range(3):
        v = np.ascontiguousarray(L.reshape(-1, 3)[:, c])
        for target in (0.5 * 4 * np.pi, sources.TOP_SOLID_ANGLE * 4 * np.pi):
            assert sources.value_at_weight(v, om, target) == _by_full_sort(v, om, target)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40_000), levels=st.sampled_from([0, 2, 7, 1000]),
       zeros=st.floats(0.0, 0.99), fraction=st.sampled_from([0.0, 1e-6, 0.01, 0.5, 0.999, 1.0, 2.0]))
def test_value_at_weight_is_the_full_sort_on_any_data(seed, n, levels, zeros, fraction):
    """Ties (values quantised to a few levels, many zeros), weights spanning 12 decades,
    targets at 0, inside, at and past the total weight: the same value as the full sort,
    and where the target is the total weight itself (which of the last values reaches it is
    then decided by the order of the floating-point sums, the full sort's or ours), a value
    that meets the definition to within that rounding."""
    rng = np.random.default_rng(seed)
    v = rng.lognormal(0.0, 3.0, n)
    if levels:
        v = np.round(v * levels) / levels
    v[rng.random(n) < zeros] = 0.0
    w = 10.0 ** rng.uniform(-12, 0, n)
    total = float(w.sum())
    target = fraction * total
    got = sources.value_at_weight(v, w, target, sample=8)
    if fraction != 1.0:
        assert got == _by_full_sort(v, w, target)
    eps = 1e-9 * total
    assert w[v > got].sum() < target + eps  # the weight strictly above it has not reached the target
    assert w[v >= got].sum() >= target - eps or got == v.min()  # with it, the target is reached (or never is)
