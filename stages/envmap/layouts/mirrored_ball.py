"""``mirroredBall``: an orthographic photo of a mirror sphere. n = (X, Y, √(1−r²)),
d = reflect((0, 0, −1), n) = (0, 0, −1) + 2 n_z n; centre +Z (behind the camera), rim −Z,
right +X (a mirror image); dω = 4 dX dY."""

from __future__ import annotations

import numpy as np

from stages.envmap.layouts._disk import WRAP_X, check_square, disk_coordinates, disk_to_pixel, latlong_size  # noqa: F401


def pixel_to_direction(width: int, height: int, x: np.ndarray, y: np.ndarray):
    X, Y, r2, valid, area = disk_coordinates(width, height, x, y)
    nz = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    d = np.stack([2 * nz * X, 2 * nz * Y, 2 * nz * nz - 1.0], axis=-1)
    return d, np.full(x.shape, 4.0 * area), valid


def direction_to_pixel(width: int, height: int, d: np.ndarray):
    n = d + np.array([0.0, 0.0, 1.0])
    nn = np.linalg.norm(n, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        X = np.where(nn > 0, n[..., 0] / nn, 1.0)
        Y = np.where(nn > 0, n[..., 1] / nn, 0.0)
    return disk_to_pixel(width, height, X, Y)


def check_size(width: int, height: int, where: str) -> None:
    check_square("mirroredBall", width, height, where)
