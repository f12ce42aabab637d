"""``auto``: the cheapest method whose estimated error meets a tolerance.

Candidates, cheapest first: SH order 2, 4, 8, hybrid (exact sun + SH 8 remainder), then
``fft`` (exact: always acceptable). Each approximate candidate's error is *estimated*,
without running the exact bake, from one SH projection of the map to degree
:data:`stages.bake.sh.ESTIMATE_DEGREE`:

* relative RMS of E over the sphere, by Parseval over the SH tail past the order (for
  hybrid: the tail of the clipped remainder, relative to the whole map's E);
* relative max, the tail evaluated on a 32x16 grid of normals over the peak of E there.

A candidate is chosen when both are within ``tolerance`` (default 0.5%): the RMS is what
the tolerance means; the max keeps the 0.5% per-vertex accuracy floor of ``run``. The
choice, the estimates of every candidate tried and the reason are returned in ``info``.
"""

from __future__ import annotations

import numpy as np

from stages import spherical_harmonics as sh
from stages.bake import fft, hybrid
from stages.sources import split

#: Bump when the numbers this method returns change.
VERSION = 1

DEFAULT_TOLERANCE = 5e-3
CANDIDATES = (("sh", 2), ("sh", 4), ("sh", 8), ("hybrid", 8))
_CHECK = (32, 16)


def _projections(L: np.ndarray):
    """(full map's L_lm, hybrid split, clipped map's L_lm), both projected to ESTIMATE_DEGREE."""
    parts = split(L)
    return sh.project(L, sh.ESTIMATE_DEGREE), parts, sh.project(parts[2], sh.ESTIMATE_DEGREE)


def estimate(L: np.ndarray, projections=None) -> list[dict]:
    """Estimated (rms, max) error of each approximate candidate, cheapest first."""
    full, _, rem = _projections(L) if projections is None else projections
    out = []
    for method, order in CANDIDATES:
        rms, mx = sh.tail_errors(full if method == "sh" else rem, full, order, _CHECK)
        out.append({"method": method, "order": order, "rms": rms, "max": mx})
    return out


def bake_auto(L: np.ndarray, width: int, height: int, tolerance: float = DEFAULT_TOLERANCE):
    """Diffuse map by the cheapest candidate within ``tolerance``; returns (E, north, south, info).

    The projections and the split made for the estimates are reused by the bake chosen.
    """
    proj = _projections(L)
    full, parts, rem = proj
    tried = estimate(L, proj)
    for c in tried:
        if c["rms"] <= tolerance and c["max"] <= tolerance:
            if c["method"] == "sh":
                E, north, south, info = sh.sh_irradiance(L, width, height, c["order"], "none", full)
            else:
                E, north, south, info = hybrid.bake_hybrid(L, width, height, c["order"], parts, rem)
            name = f"sh order {c['order']}" if c["method"] == "sh" else f"hybrid (SH {c['order']} remainder)"
            reason = (f"{name}: estimated error {c['rms']:.2%} RMS, {c['max']:.2%} max "
                      f"<= tolerance {tolerance:.2%}")
            info.update({"chosen": c["method"], "chosen_order": c["order"], "estimated_rms": c["rms"],
                         "estimated_max": c["max"], "reason": reason, "candidates": tried})
            return E, north, south, info
    E, north, south = fft.bake_fft(L, width, height)
    best = min(tried, key=lambda c: max(c["rms"], c["max"]))
    reason = (f"fft (exact): no approximation within {tolerance:.2%} (best: {best['method']} "
              f"order {best['order']}, {best['rms']:.2%} RMS, {best['max']:.2%} max)")
    return E, north, south, {"chosen": "fft", "chosen_order": None, "estimated_rms": 0.0,
                             "estimated_max": 0.0, "reason": reason, "candidates": tried}


bake_auto.version = VERSION


def summary(info: dict, L) -> str:
    """The ``bake`` command's method line: what auto chose and why."""
    return f"auto -> {info['reason']}"
