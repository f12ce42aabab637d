"""The latitude-longitude texel convention shared by every stage.

Conventions (docs/conventions.md, "Dome orientation", "Texels and exactness"; OpenEXR lat-long spec, UsdLux DomeLight):

* image coordinates ``u`` in [0, 1) left to right, ``v`` in [0, 1] top to bottom;
  row 0 (``v = 0``) is the +Y pole;
* ``lon = pi (1 - 2u)``, ``lat = pi (0.5 - v)``,
  ``d = (sin lon cos lat, sin lat, cos lon cos lat)`` in the dome's local frame, so the
  image centre is +Z, ``u = 0.25`` is +X and the ``u = 0`` seam is -Z;
* texel ``(i, j)`` is the cell ``u in [i/W, (i+1)/W)``, ``v in [j/H, (j+1)/H)`` with its
  centre at ``((i + .5)/W, (j + .5)/H)`` and exact solid angle
  ``Omega_j = (2 pi / W)(cos(pi j/H) - cos(pi (j+1)/H))`` (sr); these sum to 4 pi.

References
----------
UsdLux DomeLight documentation; OpenEXR "Environment maps" (latlong layout).
"""

from __future__ import annotations

import numpy as np


def row_latitudes(height: int) -> np.ndarray:
    """Latitude (radians) of every texel-centre row, row 0 nearest +Y.

    >>> row_latitudes(2).round(4).tolist()
    [0.7854, -0.7854]
    """
    v = (np.arange(height, dtype=np.float64) + 0.5) / height
    return np.pi * (0.5 - v)


def column_longitudes(width: int) -> np.ndarray:
    """Longitude (radians) of every texel-centre column; column W/4 faces +X."""
    u = (np.arange(width, dtype=np.float64) + 0.5) / width
    return np.pi * (1.0 - 2.0 * u)


def row_solid_angles(width: int, height: int) -> np.ndarray:
    """Exact solid angle (sr) of one texel in each row, shape (height,).

    >>> float(row_solid_angles(8, 4).sum() * 8 / (4 * np.pi))
    1.0
    """
    theta = np.pi * np.arange(height + 1, dtype=np.float64) / height
    return (2.0 * np.pi / width) * (np.cos(theta[:-1]) - np.cos(theta[1:]))


def uv_to_direction(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit direction(s) in the dome frame for image coordinates (u, v); shape (..., 3)."""
    lon = np.pi * (1.0 - 2.0 * np.asarray(u, dtype=np.float64))
    lat = np.pi * (0.5 - np.asarray(v, dtype=np.float64))
    cl = np.cos(lat)
    return np.stack([np.sin(lon) * cl, np.sin(lat), np.cos(lon) * cl], axis=-1)


def direction_to_uv(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image coordinates (u in [0,1), v in [0,1]) of direction(s) ``d`` (..., 3).

    ``d`` need not be unit length but must be non-zero.

    >>> [round(float(x), 4) for x in direction_to_uv(np.array([1.0, 0, 0]))]
    [0.25, 0.5]
    """
    d = np.asarray(d, dtype=np.float64)
    n = np.linalg.norm(d, axis=-1)
    u = np.mod(0.5 - np.arctan2(d[..., 0], d[..., 2]) / (2.0 * np.pi), 1.0)
    v = np.arccos(np.clip(d[..., 1] / n, -1.0, 1.0)) / np.pi
    return u, v


def texel_directions(width: int, height: int) -> np.ndarray:
    """Unit direction of every texel centre, shape (height, width, 3)."""
    lat = row_latitudes(height)[:, None]
    lon = column_longitudes(width)[None, :]
    cl = np.cos(lat)
    return np.stack(np.broadcast_arrays(np.sin(lon) * cl, np.sin(lat), np.cos(lon) * cl), axis=-1)


def block_mean(L: np.ndarray, width: int) -> np.ndarray:
    """A lat-long map reduced by an integer factor to at most ``width`` columns, each block
    its power over its own solid angle (power kept exactly)."""
    H, W, _ = L.shape
    k = 1
    while W // k > width and W % (2 * k) == 0 and H % (2 * k) == 0:
        k *= 2
    if k == 1:
        return L
    omega = row_solid_angles(W, H)
    P = (L * omega[:, None, None]).reshape(H // k, k, W // k, k, L.shape[2]).sum(axis=(1, 3))
    om = omega.reshape(H // k, k).sum(axis=1) * k
    return P / om[:, None, None]
