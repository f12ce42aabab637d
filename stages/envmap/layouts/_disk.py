"""What the two disk layouts (angular, mirroredBall) share: the unit disk of a square image."""

from __future__ import annotations

import numpy as np

from stages.common.errors import IblError

WRAP_X = False


def disk_coordinates(width: int, height: int, x: np.ndarray, y: np.ndarray):
    """(X, Y, r², valid, dX dY per pixel) for image positions: X right, Y up, unit disk."""
    X, Y = 2.0 * x / width - 1.0, 1.0 - 2.0 * y / height
    r2 = X * X + Y * Y
    return X, Y, r2, r2 <= 1.0, 4.0 / (width * height)


def disk_to_pixel(width: int, height: int, X: np.ndarray, Y: np.ndarray):
    return (X + 1.0) * 0.5 * width, (1.0 - Y) * 0.5 * height


def check_square(name: str, width: int, height: int, where: str) -> None:
    if width != height:
        raise IblError(f"{where}: {name} needs a square image, got {width}x{height}")


def latlong_size(width: int, height: int) -> tuple[int, int]:
    """The radius (N/2 pixels) spans 180°."""
    return width, max(1, height // 2)
