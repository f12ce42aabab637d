"""``sh``: irradiance from spherical harmonics of order n, with optional windowing.

The radiance map is projected onto real spherical harmonics up to degree ``n`` by the
same texel sum as the exact methods (``L_lm = Σ L_ij Y_lm(d_ij) Ω_j``, separable: an
rfft along each row, then associated Legendre functions per row), convolved with the
clamped cosine, ``E_lm = A_l w_l L_lm`` (Ramamoorthi & Hanrahan 2001), and evaluated at
the output texel centres and poles.

Basis (for exported coefficients): real, orthonormal SH in the dome frame with polar
axis +Y, ``cos θ = d_y`` and azimuth ``φ = atan2(d_x, d_z)`` (the lat-long longitude),
``Y_l0 = N̄_l0 P̄_l(cos θ)``, ``Y_l,m>0 = √2 P̄_lm cos(mφ)``, ``Y_l,m<0 = √2 P̄_l|m| sin(|m|φ)``,
no Condon-Shortley phase; coefficients ordered by l, then m = -l..l.

Windows ``w_l`` (:mod:`stages.envmap.sh`): ``none``; ``hann`` ``(1 + cos(π l / (n + 1))) / 2``;
``lanczos`` ``sinc(l / (n + 1))``; ``auto`` narrows a Hann window (cut-off from 4(n+1)
down by 10% steps) until the result is non-negative on the output grid, as Filament's
cmgen does. Without a window that achieves it, negative E is clamped to 0, as engines do.

Warnings
--------
Approximate. Order 2 has, for a directional light, a worst error of 9.4% of the peak and
goes negative (-4%); on quarry_01_1k (an unclipped sun) about 8% relative RMS. Use
:func:`~stages.envmap.sh.tail_errors` (Parseval over the SH tail, and a
Cauchy-Schwarz bound of the max) before trusting it.

References
----------
Ramamoorthi & Hanrahan, *An Efficient Representation for Irradiance Environment Maps*,
SIGGRAPH 2001; Sloan, *Stupid Spherical Harmonics Tricks*, GDC 2008 (windowing);
Filament ``cmgen`` (``--sh-window``).
"""

from __future__ import annotations

import numpy as np

from stages.envmap.sh import (  # noqa: F401  (the SH library, under the method's name)
    ESTIMATE_DEGREE,
    WINDOWS,
    cosine_lobe,
    evaluate_grid,
    irradiance_coefficients,
    legendre,
    norm2,
    project,
    tail_errors,
    window,
)
from stages.envmap.sh import sh_irradiance as bake_sh

#: Bump when the numbers this method returns change.
VERSION = 1


def bake_sh_method(L: np.ndarray, width: int, height: int, order: int = 2, window: str = "none"):
    """:func:`bake_sh` under the registry's parameter names (``window``, not ``window_kind``)."""
    return bake_sh(L, width, height, order, window)


bake_sh_method.version = VERSION


def summary(info: dict, L) -> str:
    """The ``bake`` command's method line: order, window and the estimated error."""
    L_lm = project(L, ESTIMATE_DEGREE)
    rms, _ = tail_errors(L_lm, norm2(L), L_lm, info["order"],
                         w=window(info["order"], info["window"], info.get("cutoff")))
    return (f"sh order {info['order']}, window {info['window']}: estimated error {rms:.2%} RMS"
            + (f"; negative at {info['clamped_texels']} texel(s), clamped to 0" if info["clamped_texels"] else ""))
