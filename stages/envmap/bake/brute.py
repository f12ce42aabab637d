"""``brute``: the paper's integral taken literally, O(N_out · N_in).

Every output normal is dotted with every texel direction; the test oracle.

References
----------
Unger et al. (2003), Eq. 1; docs/conventions.md, "Texels and exactness" (texel sum with exact solid angles).
"""

from __future__ import annotations

import numpy as np

from stages.envmap import latlong

#: Bump when the numbers this method returns change.
VERSION = 1

_CHUNK_ELEMENTS = 1 << 23  # N_out x N_in products held at once (64 MiB of float64)


def irradiance_at(L: np.ndarray, N: np.ndarray) -> np.ndarray:
    """Exact texel-sum irradiance for unit normals ``N`` (M, 3) in the dome frame.

    Parameters
    ----------
    L
        Radiance (W·sr⁻¹·m⁻²), (H, W, 3), row 0 = +Y.
    N
        Unit normals, (M, 3).

    Returns
    -------
    ndarray
        Irradiance (W·m⁻²), (M, 3), accumulated in float64.

    Examples
    --------
    >>> E = irradiance_at(np.ones((64, 128, 3)), np.array([[0.0, 1.0, 0.0]]))
    >>> bool(np.allclose(E, np.pi, rtol=1e-3))  # texel quadrature: O(1/H²)
    True
    """
    H, W, _ = L.shape
    d = latlong.texel_directions(W, H).reshape(-1, 3)
    weighted = (L * latlong.row_solid_angles(W, H)[:, None, None]).reshape(-1, 3)
    N = np.asarray(N, dtype=np.float64).reshape(-1, 3)
    out = np.empty((N.shape[0], 3))
    step = max(1, _CHUNK_ELEMENTS // d.shape[0])
    for s in range(0, N.shape[0], step):
        cos = N[s : s + step] @ d.T
        np.maximum(cos, 0.0, out=cos)
        out[s : s + step] = cos @ weighted
    return out


def bake_brute(L: np.ndarray, width: int, height: int):
    """Diffuse map by direct summation; returns (E (height, width, 3), north, south)."""
    N = latlong.texel_directions(width, height).reshape(-1, 3)
    E = irradiance_at(L, N).reshape(height, width, 3)
    poles = irradiance_at(L, np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]))
    return E, poles[0], poles[1]


bake_brute.version = VERSION
