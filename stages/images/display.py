"""Display transforms: scene-linear radiance -> the 8-bit sRGB of a PNG.

An exposure in EV (x 2^EV), then a tone curve: ``none`` clips at 1, ``filmic`` is
Narkowicz's fit of the ACES reference rendering transform; then the sRGB transfer function
(IEC 61966-2-1).
"""

from __future__ import annotations

import numpy as np

from stages.common.errors import IblError

TONE_CURVES = ("none", "filmic")


def filmic(x: np.ndarray) -> np.ndarray:
    """Narkowicz's fit of the ACES reference tone curve, linear -> [0, 1) display-linear.

    ``f(x) = x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14)``; f(0) = 0, f(∞) = 1.03 (clipped).
    Reference: K. Narkowicz, *ACES Filmic Tone Mapping Curve* (2016).

    >>> float(filmic(np.array(0.0)))
    0.0
    """
    x = np.maximum(np.asarray(x, dtype=np.float64), 0.0)
    return x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14)


def to_display(img: np.ndarray, exposure: float = 0.0, tone: str = "none") -> np.ndarray:
    """Linear radiance -> 8-bit sRGB display values: ``2^exposure``, the tone curve
    (``none``: clip at 1; ``filmic``: :func:`filmic`), then the sRGB transfer function."""
    if tone not in TONE_CURVES:
        raise IblError(f"unknown tone curve {tone!r} (valid: {', '.join(TONE_CURVES)})")
    x = np.asarray(img, dtype=np.float64) * 2.0**exposure
    x = np.clip(filmic(x) if tone == "filmic" else x, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)
