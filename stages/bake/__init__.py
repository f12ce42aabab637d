"""Bake stage: radiance map -> diffuse (irradiance) map.

One module per method and one registry (:data:`BAKE_METHODS`), in the manner of
colour-science's ``*_METHODS`` mappings; :func:`bake` dispatches and rejects an unknown
method by listing the valid ones.

Every method returns a :class:`DiffuseMap`: the irradiance ``E(N)`` (W·m⁻² for radiance
in W·sr⁻¹·m⁻²) at the texel centres of a lat-long grid in the dome frame, plus the two
poles, for

    E(N) = sum_ij L_ij max(0, N·d_ij) Omega_j

the texel sum of Unger et al. (2003) with exact texel solid angles (DESIGN.md §4).

References
----------
Unger, Wrenninge, Wänström, Ollila, *Real-Time Image Based Lighting in Software Using
HDR Panoramas*, 2003.
"""

from __future__ import annotations

import numpy as np

from stages.bake import brute, fft, window
from stages.bake.diffuse_map import DiffuseMap

BAKE_METHODS = {
    "fft": fft.bake_fft,
    "window": window.bake_window,
    "brute": brute.bake_brute,
}
"""Bake methods by name. ``fft`` (exact) is the default; ``window`` is exact too and is what
``fft`` uses for output widths not commensurate with the map's; ``brute`` is the oracle."""

DEFAULT_METHOD = "fft"

BAKE_VERSION = {name: fn.version for name, fn in BAKE_METHODS.items()}


def bake(L: np.ndarray, size: tuple[int, int], method: str = DEFAULT_METHOD) -> DiffuseMap:
    """Bake the diffuse map of lat-long radiance ``L`` at ``size = (width, height)``.

    Parameters
    ----------
    L
        Radiance (W·sr⁻¹·m⁻²), shape (H, W, 3), row 0 = +Y, finite and >= 0.
    size
        Output diffuse-map (width, height) in texels.
    method
        A key of :data:`BAKE_METHODS`.

    Examples
    --------
    A white furnace gives E = π up to the texel quadrature (O(1/H²); 6e-4 at H = 64):

    >>> E = bake(np.ones((64, 128, 3)), (8, 4))
    >>> bool(np.allclose(E.E, np.pi, rtol=1e-3))
    True
    """
    try:
        fn = BAKE_METHODS[method]
    except KeyError:
        raise ValueError(
            f"unknown bake method {method!r}; valid: {', '.join(sorted(BAKE_METHODS))}"
        ) from None
    width, height = size
    if width < 1 or height < 1:
        raise ValueError(f"diffuse-map size must be positive, got {width}x{height}")
    L = np.asarray(L, dtype=np.float64)
    if L.ndim != 3 or L.shape[2] != 3 or L.shape[0] < 1 or L.shape[1] < 1:
        raise ValueError(f"radiance must have shape (H, W, 3), got {L.shape}")
    E, north, south = fn(L, width, height)
    return DiffuseMap(E=E, north=north, south=south, method=method)


__all__ = ["BAKE_METHODS", "DEFAULT_METHOD", "DiffuseMap", "bake"]
