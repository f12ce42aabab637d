"""Closed-form irradiance for domes whose integral is known exactly (docs/conventions.md, "Texels and exactness").

These are the physics anchors of the test suite (a white furnace and its relatives);
they use no code from the bake.
"""

from __future__ import annotations

import numpy as np


def constant_dome(N: np.ndarray, L: float = 1.0) -> np.ndarray:
    """E = π L for every normal under a uniform dome of radiance L (W·sr⁻¹·m⁻²).

    >>> float(constant_dome(np.array([[0, 0, 1.0]]))[0])
    3.141592653589793
    """
    return np.full(np.asarray(N).shape[:-1], np.pi * L)


def upper_hemisphere(N: np.ndarray, up: np.ndarray, L: float = 1.0) -> np.ndarray:
    """E(N) = π L (1 + N·up) / 2 when L is constant on the hemisphere around ``up``, 0 below."""
    N = np.asarray(N, dtype=np.float64)
    return np.pi * L * (1.0 + N @ np.asarray(up, dtype=np.float64)) / 2.0


def single_texel(N: np.ndarray, d: np.ndarray, L: float, omega: float) -> np.ndarray:
    """E(N) = L Ω max(0, N·d) for one texel of radiance L and solid angle Ω in direction d.

    Exact for the texel-sum definition of E (the texel is evaluated at its centre).
    """
    return L * omega * np.maximum(0.0, np.asarray(N, dtype=np.float64) @ np.asarray(d, dtype=np.float64))
