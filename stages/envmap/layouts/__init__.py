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

from stages.common.errors import IblError
from stages.common.registry import Registry

#: Layouts by their ``inputs:texture:format`` token -> the module implementing it.
LAYOUTS = Registry("texture layout", {
    "latlong": "stages.envmap.layouts.latlong",
    "angular": "stages.envmap.layouts.angular",
    "mirroredBall": "stages.envmap.layouts.mirrored_ball",
    "cubeMapVerticalCross": "stages.envmap.layouts.vertical_cross",
})


def layout_module(name: str):
    """The module implementing layout ``name`` (an IblError listing the valid ones otherwise)."""
    import importlib

    return importlib.import_module(LAYOUTS.lookup(name))


def infer_layout(width: int, height: int, where: str) -> str:
    """The ``automatic`` layout: lat-long for 2:1, vertical cross for 3:4, else an IblError."""
    if width == 2 * height:
        return "latlong"
    if 4 * width == 3 * height:
        return "cubeMapVerticalCross"
    raise IblError(f"{where}: {width}x{height} is neither 2:1 (latlong) nor 3:4 (cubeMapVerticalCross), "
                   f"so the layout cannot be inferred; set inputs:texture:format")


def check_size(layout: str, width: int, height: int, where: str) -> None:
    """Refuse image sizes a layout cannot have."""
    layout_module(layout).check_size(width, height, where)


def pixel_to_direction(layout: str, width: int, height: int, x, y):
    """Directions of image positions (x, y in pixels, y down) and dω per unit pixel area.

    Returns ``(d (n, 3), domega (n,), valid (n,))``; positions outside the layout's
    domain (outside the disk, off the cross) are invalid.
    """
    import numpy as np

    return layout_module(layout).pixel_to_direction(width, height, np.asarray(x, dtype=np.float64),
                                                    np.asarray(y, dtype=np.float64))


def direction_to_pixel(layout: str, width: int, height: int, d):
    """Image position (x, y in pixels, y down) of unit directions ``d`` (n, 3)."""
    import numpy as np

    return layout_module(layout).direction_to_pixel(width, height, np.asarray(d, dtype=np.float64))


def pixel_solid_angles(layout: str, width: int, height: int, supersample: int = 4):
    """Solid angle (sr) of every pixel, (H, W): the layout's exact formula where it has one
    (lat-long cap differences, the cube-face rectangle formula), else a ``supersample``²
    quadrature of dω."""
    from stages.envmap.layouts import splat

    mod = layout_module(layout)
    if hasattr(mod, "solid_angles"):
        return mod.solid_angles(width, height)
    return splat.supersampled_solid_angles(layout, width, height, supersample)


def latlong_size(layout: str, width: int, height: int) -> tuple[int, int]:
    """Lat-long (W, H) with about the source's angular resolution at its sharpest."""
    return layout_module(layout).latlong_size(width, height)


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
