"""``angular``: Debevec's angular map. The direction makes angle θ = π·r with +Z:
d = (sin θ · X/r, sin θ · Y/r, cos θ); centre +Z, rim −Z, right +X, up +Y;
dω = π sin(πr)/r dX dY."""

from __future__ import annotations

import numpy as np

from stages.envmap.layouts._disk import WRAP_X, check_square, disk_coordinates, disk_to_pixel, latlong_size  # noqa: F401


def pixel_to_direction(width: int, height: int, x: np.ndarray, y: np.ndarray):
    X, Y, r2, valid, area = disk_coordinates(width, height, x, y)
    r = np.sqrt(np.minimum(r2, 1.0))
    theta = np.pi * r
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(r > 0, np.sin(theta) / r, np.pi)
    d = np.stack([k * X, k * Y, np.cos(theta)], axis=-1)
    return d, np.pi * k * area, valid


def direction_to_pixel(width: int, height: int, d: np.ndarray):
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    r = np.arccos(np.clip(dz, -1.0, 1.0)) / np.pi
    h = np.hypot(dx, dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        X = np.where(h > 0, r * dx / h, 0.0)
        Y = np.where(h > 0, r * dy / h, 0.0)
    return disk_to_pixel(width, height, X, Y)


def check_size(width: int, height: int, where: str) -> None:
    check_square("angular", width, height, where)
