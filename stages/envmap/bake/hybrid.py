"""``hybrid``: the brightest texels exactly, the smooth remainder by low-order SH.

The split (:func:`stages.envmap.sources.split`) takes the texels above ``tau`` — the larger of
10x the map's median radiance and the level above which lies 1% of the sphere — as
discrete sources, integrated exactly, ``E(N) = Σ_k (L_k - tau) Ω_k max(0, N·d_k)``; the
clipped map ``min(L, tau)`` goes to SH of order ``order`` (default 8). The run reports
the texel count and the fraction of the power they carry.

Warnings
--------
Approximate only through the remainder's SH error, which :func:`stages.envmap.sh.tail_errors`
gives for the clipped map. E >= 0: the exact part is non-negative and the SH part is
clamped at 0.

References
----------
Unger et al. (2003) for the texel sum; Ramamoorthi & Hanrahan (2001) for the remainder.
"""

from __future__ import annotations

import numpy as np

from stages.envmap import latlong, sh
from stages.envmap.sources import exact_map, source_texels, split

#: Bump when the numbers this method returns change.
VERSION = 1


def bake_hybrid(L: np.ndarray, width: int, height: int, order: int = 8, parts=None, rest_lm=None):
    """Diffuse map: exact discrete sources plus SH of the clipped remainder.

    ``parts`` (:func:`split`'s result) and ``rest_lm`` (the clipped map's SH coefficients
    to ``order`` or beyond) may be passed by a caller that has them (``auto``).
    Returns (E, north, south, info) with info: tau, sources (texel count), power_fraction,
    order, the remainder's SH coefficients.
    """
    H, W, _ = L.shape
    tau, excess, clipped = split(L) if parts is None else parts
    E, north, south, info = sh.sh_irradiance(clipped, width, height, order, "none", rest_lm)
    j, _, d, P = source_texels(excess)
    if len(j):
        Es, ns, ss = exact_map(d, P, width, height)
        E += Es
        north, south = north + ns, south + ss
    omega = latlong.row_solid_angles(W, H)
    total = (L * omega[:, None, None]).sum(axis=(0, 1))
    info.update({"tau": tau, "sources": int(len(j)),
                 "power_fraction": float(np.max(P.sum(axis=0) / np.maximum(total, 1e-300))) if len(j) else 0.0})
    return E, north, south, info


bake_hybrid.version = VERSION


def summary(info: dict, L) -> str:
    """The ``bake`` command's method line: the split and the estimated error."""
    full = sh.project(L, sh.ESTIMATE_DEGREE)
    clipped = split(L)[2]
    rms, mx = sh.tail_errors(sh.project(clipped, sh.ESTIMATE_DEGREE), sh.norm2(clipped), full, info["order"])
    return (f"hybrid: {info['sources']} exact texel(s) with {info['power_fraction']:.1%} of the power, "
            f"SH {info['order']} remainder: estimated error {rms:.2%} RMS, at most {mx:.2%} max")
