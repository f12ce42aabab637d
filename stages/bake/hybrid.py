"""``hybrid``: the brightest texels exactly, the smooth remainder by low-order SH.

The split is by radiance: ``tau`` is the larger of 10x the map's median radiance (per
channel, solid-angle weighted; the median, because a sun drags the mean up with it) and
the radiance above which lies 1% of the sphere's solid angle (so at most ~1% of the
texels become discrete sources). The excess ``max(L - tau, 0)`` — a sun — is integrated exactly as discrete
sources, ``E(N) = Σ_k (L_k - tau) Ω_k max(0, N·d_k)``, over the few texels that have one;
the clipped map ``min(L, tau)`` is smooth enough for SH of order ``order`` (default 8).
The run reports the texel count and the fraction of the power they carry.

Warnings
--------
Approximate only through the remainder's SH error, which :func:`stages.spherical_harmonics.estimated_error`
gives for the clipped map. E >= 0: the exact part is non-negative and the SH part is
clamped at 0.

References
----------
Unger et al. (2003) for the texel sum; Ramamoorthi & Hanrahan (2001) for the remainder;
the sun/sky split is common practice in production IBL (e.g. importance-sampled
"sun + environment" in path tracers).
"""

from __future__ import annotations

import numpy as np

from stages import latlong
from stages import spherical_harmonics as sh

#: Bump when the numbers this method returns change.
VERSION = 1

MEDIAN_FACTOR = 10.0
TOP_SOLID_ANGLE = 1e-2  # fraction of 4π


def split(L: np.ndarray):
    """(tau (3,), excess (H, W, 3), clipped (H, W, 3)) — see the module docstring."""
    H, W, _ = L.shape
    omega = latlong.row_solid_angles(W, H)
    om = np.repeat(omega[:, None], W, axis=1).ravel()
    flat = L.reshape(-1, 3)
    tau = np.empty(3)
    for c in range(3):
        order = np.argsort(flat[:, c])[::-1]
        cum = np.cumsum(om[order]) / (4 * np.pi)
        median = flat[order[min(int(np.searchsorted(cum, 0.5)), len(order) - 1)], c]
        top = flat[order[min(int(np.searchsorted(cum, TOP_SOLID_ANGLE)), len(order) - 1)], c]
        tau[c] = max(MEDIAN_FACTOR * median, top)
    excess = np.maximum(L - tau, 0.0)
    return tau, excess, L - excess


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
    j, i = np.nonzero((excess > 0).any(axis=-1))
    omega = latlong.row_solid_angles(W, H)
    d = latlong.texel_directions(W, H)[j, i]  # (K, 3)
    P = excess[j, i] * omega[j][:, None]  # power (K, 3)
    if len(j):
        dirs = np.concatenate([latlong.texel_directions(width, height).reshape(-1, 3), [[0, 1.0, 0], [0, -1.0, 0]]])
        exact = np.empty((len(dirs), 3))
        rows = max(64, (1 << 21) // max(len(j), 1))  # a cosine block of ~16 MB, reused (no fresh pages)
        buf = np.empty((rows, len(j)))
        dT = np.ascontiguousarray(d.T)
        for k0 in range(0, len(dirs), rows):
            k1 = min(k0 + rows, len(dirs))
            cos = np.matmul(dirs[k0:k1], dT, out=buf[:k1 - k0])
            np.maximum(cos, 0.0, out=cos)
            exact[k0:k1] = cos @ P
        E += exact[:-2].reshape(height, width, 3)
        north, south = north + exact[-2], south + exact[-1]
    total = (L * omega[:, None, None]).sum(axis=(0, 1))
    info.update({"tau": tau, "sources": int(len(j)),
                 "power_fraction": float(np.max(P.sum(axis=0) / np.maximum(total, 1e-300))) if len(j) else 0.0})
    return E, north, south, info


bake_hybrid.version = VERSION


def summary(info: dict, L) -> str:
    """The ``bake`` command's method line: the split and the estimated error."""
    rms, mx = sh.tail_errors(sh.project(split(L)[2], sh.ESTIMATE_DEGREE), sh.project(L, sh.ESTIMATE_DEGREE),
                             info["order"])
    return (f"hybrid: {info['sources']} exact texel(s) with {info['power_fraction']:.1%} of the power, "
            f"SH {info['order']} remainder: estimated error {rms:.2%} RMS, {mx:.2%} max")
