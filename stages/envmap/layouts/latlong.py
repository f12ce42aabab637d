"""``latlong``: the OpenEXR / UsdLux latitude-longitude layout (docs/conventions.md).

u = x/W, v = y/H; lon = π(1 − 2u), lat = π(0.5 − v); dω = 2π² cos(lat) du dv.
"""

from __future__ import annotations

import numpy as np

from stages.envmap import latlong

WRAP_X = True


def pixel_to_direction(width: int, height: int, x: np.ndarray, y: np.ndarray):
    u, v = x / width, y / height
    lon, lat = np.pi * (1.0 - 2.0 * u), np.pi * (0.5 - v)
    cl = np.cos(lat)
    d = np.stack([np.sin(lon) * cl, np.sin(lat), np.cos(lon) * cl], axis=-1)
    return d, 2.0 * np.pi**2 * cl / (width * height), np.ones(x.shape, bool)


def direction_to_pixel(width: int, height: int, d: np.ndarray):
    u = np.mod(0.5 - np.arctan2(d[..., 0], d[..., 2]) / (2 * np.pi), 1.0)
    v = np.arccos(np.clip(d[..., 1], -1.0, 1.0)) / np.pi
    return u * width, v * height


def solid_angles(width: int, height: int) -> np.ndarray:
    """Exact texel solid angles (cap differences), (H, W)."""
    return np.repeat(latlong.row_solid_angles(width, height)[:, None], width, axis=1)


def check_size(width: int, height: int, where: str) -> None:
    """Any size is read (a non-2:1 map is stretched, with a warning from the radiance stage)."""


def latlong_size(width: int, height: int) -> tuple[int, int]:
    return width, height
