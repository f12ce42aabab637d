"""Bake stage: radiance map -> diffuse (irradiance) map.

One module per method and one registry (:data:`BAKE_METHODS`), in the manner of
colour-science's ``*_METHODS`` mappings; :func:`bake` dispatches and rejects an unknown
method by listing the valid ones.

Every method returns a :class:`DiffuseMap`: the irradiance ``E(N)`` (W·m⁻² for radiance
in W·sr⁻¹·m⁻²) at the texel centres of a lat-long grid in the dome frame, plus the two
poles, for

    E(N) = sum_ij L_ij max(0, N·d_ij) Omega_j

the texel sum of Unger et al. (2003) with exact texel solid angles (DESIGN.md §4).

References
----------
Unger, Wrenninge, Wänström, Ollila, *Real-Time Image Based Lighting in Software Using
HDR Panoramas*, 2003.
"""

from __future__ import annotations

import numpy as np

from stages.bake import auto, brute, fft, hybrid, sh, window
from stages.bake.diffuse_map import DiffuseMap

BAKE_METHODS = {
    "auto": auto.bake_auto,
    "fft": fft.bake_fft,
    "window": window.bake_window,
    "brute": brute.bake_brute,
    "sh": sh.bake_sh_method,
    "hybrid": hybrid.bake_hybrid,
}
"""Bake methods by name. ``auto`` (the default of ``run``) picks the cheapest within a
tolerance; ``fft`` and ``window`` are exact (``fft`` uses ``window`` for output widths not
commensurate with the map's); ``brute`` is the oracle; ``sh`` and ``hybrid`` approximate."""

#: Parameters each method takes (``bake(..., **params)``); others are ignored.
METHOD_PARAMS = {"auto": ("tolerance",), "sh": ("order", "window"), "hybrid": ("order",)}

DEFAULT_METHOD = "fft"

BAKE_VERSION = {name: fn.version for name, fn in BAKE_METHODS.items()}


def option_params(method: str, tolerance: float, sh_order: int, sh_window: str) -> dict:
    """``--tolerance``, ``--sh-order`` and ``--sh-window`` as :func:`bake` parameters.

    ``--sh-order`` is the ``sh`` method's: hybrid keeps its own remainder order (8).
    """
    return {"tolerance": tolerance, "order": sh_order if method == "sh" else None, "window": sh_window}


def method_key(method: str, params: dict) -> str:
    """The method plus the parameters it uses, e.g. ``sh(order=4,window=hann)``: cache keys
    and provenance."""
    used = {k: params[k] for k in METHOD_PARAMS.get(method, ()) if params.get(k) is not None}
    return method + ("(" + ",".join(f"{k}={v}" for k, v in sorted(used.items())) + ")" if used else "")


def _jsonable(info: dict) -> dict:
    out = {}
    for k, v in info.items():
        if isinstance(v, np.ndarray):
            v = v.tolist()
        elif isinstance(v, (np.floating, np.integer)):
            v = v.item()
        elif isinstance(v, list):
            v = [_jsonable(x) if isinstance(x, dict) else x for x in v]
        out[k] = v
    return out


def bake(L: np.ndarray, size: tuple[int, int], method: str = DEFAULT_METHOD, **params) -> DiffuseMap:
    """Bake the diffuse map of lat-long radiance ``L`` at ``size = (width, height)``.

    Parameters
    ----------
    L
        Radiance (W·sr⁻¹·m⁻²), shape (H, W, 3), row 0 = +Y, finite and >= 0.
    size
        Output diffuse-map (width, height) in texels.
    method
        A key of :data:`BAKE_METHODS`.

    Examples
    --------
    A white furnace gives E = π up to the texel quadrature (O(1/H²); 6e-4 at H = 64):

    >>> E = bake(np.ones((64, 128, 3)), (8, 4))
    >>> bool(np.allclose(E.E, np.pi, rtol=1e-3))
    True
    """
    try:
        fn = BAKE_METHODS[method]
    except KeyError:
        raise ValueError(
            f"unknown bake method {method!r}; valid: {', '.join(sorted(BAKE_METHODS))}"
        ) from None
    width, height = size
    if width < 1 or height < 1:
        raise ValueError(f"diffuse-map size must be positive, got {width}x{height}")
    L = np.asarray(L, dtype=np.float64)
    if L.ndim != 3 or L.shape[2] != 3 or L.shape[0] < 1 or L.shape[1] < 1:
        raise ValueError(f"radiance must have shape (H, W, 3), got {L.shape}")
    used = {k: v for k, v in params.items() if k in METHOD_PARAMS.get(method, ()) and v is not None}
    out = fn(L, width, height, **used)
    E, north, south = out[:3]
    info = _jsonable(out[3]) if len(out) > 3 else {}
    return DiffuseMap(E=E, north=north, south=south, method=method, info=info)


__all__ = ["BAKE_METHODS", "DEFAULT_METHOD", "DiffuseMap", "bake", "method_key", "option_params"]
