"""Dome texture layouts: one module per layout, one registry, and resampling to lat-long.

Every layout maps image positions to directions in the dome's local frame
(docs/conventions.md, "Dome orientation"; image x to the right, image y down in pixel
coordinates, i.e. row 0 is the top):

=========================  ==============================================================
``latlong``                lon = π(1 − 2u), lat = π(0.5 − v); dω = 2π² cos(lat) du dv
``angular``                unit disk (X right, Y up), θ = π r from +Z; dω = π sin(πr)/r dX dY
``mirroredBall``           unit disk, n = (X, Y, √(1−r²)), d = reflect(−Z, n); dω = 4 dX dY
``cubeMapVerticalCross``   3x4 faces, d = normalize(c + s r + t u); dω = ds dt / (1+s²+t²)^1.5
=========================  ==============================================================

A layout module defines ``pixel_to_direction(W, H, x, y) -> (d, dω per unit pixel area,
valid)``, ``direction_to_pixel(W, H, d) -> (x, y)``, ``check_size(W, H, where)``,
``latlong_size(W, H)``, ``WRAP_X`` and optionally an exact ``solid_angles(W, H)``; the
registry :data:`LAYOUTS` names it lazily (the CLI lists the names without numpy), and
:mod:`stages.envmap.layouts.splat` holds what every layout shares (power-preserving
resampling, nearest lookup, supersampled solid angles).

References
----------
Debevec, *Light probe image gallery* (angular maps); OpenEXR, *Environment maps*
(lat-long); UsdLux DomeLight ``inputs:texture:format``.
"""

from __future__ import annotations

from stages.envmap.layouts.registry import (  # noqa: F401 (the package's interface)
    LAYOUTS,
    check_size,
    direction_to_pixel,
    infer_layout,
    latlong_size,
    layout_module,
    pixel_to_direction,
)


def pixel_solid_angles(layout: str, width: int, height: int, supersample: int = 4):
    """Solid angle (sr) of every pixel, (H, W) (:func:`stages.envmap.layouts.splat.pixel_solid_angles`)."""
    from stages.envmap.layouts import splat

    return splat.pixel_solid_angles(layout, width, height, supersample)


def sample_nearest(img, layout: str, d):
    """The source pixel each direction falls in (no filtering)."""
    from stages.envmap.layouts import splat

    return splat.sample_nearest(img, layout, d)


def resample(img, src: str, dst: str, size: tuple[int, int], supersample: int = 4, pixels_per_chunk: int = 1 << 16):
    """Resample ``img`` (H, W, C) from layout ``src`` to layout ``dst`` at ``size = (W, H)``
    (:func:`stages.envmap.layouts.splat.resample`)."""
    from stages.envmap.layouts import splat

    return splat.resample(img, src, dst, size, supersample, pixels_per_chunk)


def to_latlong(img, layout: str, supersample: int = 4):
    """Any layout -> lat-long at :func:`latlong_size` (lat-long is returned as it is)."""
    if layout == "latlong":
        return img
    h, w = img.shape[:2]
    return resample(img, layout, "latlong", latlong_size(layout, w, h), supersample)
