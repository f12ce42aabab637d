"""The layout registry and the per-layout dispatch: which module implements a layout, and
its pixel <-> direction maps (the package docstring lists the layouts)."""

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


def latlong_size(layout: str, width: int, height: int) -> tuple[int, int]:
    """Lat-long (W, H) with about the source's angular resolution at its sharpest."""
    return layout_module(layout).latlong_size(width, height)
