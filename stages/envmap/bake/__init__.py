"""Bake stage: radiance map -> diffuse (irradiance) map.

One module per method and one registry (:data:`BAKE_METHODS`), in the manner of
colour-science's ``*_METHODS`` mappings: each entry names its implementation, the
parameters it takes, whether it is exact, its help text, the notes a run prints about it
and the settings ``validate --sweep`` tries. :func:`bake` dispatches and rejects an
unknown method by listing the valid ones; the CLI builds ``--method``'s choices from the
registry without importing numpy (implementations load on first use).

Every method returns a :class:`DiffuseMap`: the irradiance ``E(N)`` (W·m⁻² for radiance
in W·sr⁻¹·m⁻²) at the texel centres of a lat-long grid in the dome frame, plus the two
poles, for

    E(N) = sum_ij L_ij max(0, N·d_ij) Omega_j

the texel sum of Unger et al. (2003) with exact texel solid angles (docs/conventions.md,
"Texels and exactness").

Product ``diffuse_maps``: a :class:`DomeMaps` (one map per dome; domes with the same
texels share one bake, cached on disk by texel hash, layout, method, size and version).

References
----------
Unger, Wrenninge, Wänström, Ollila, *Real-Time Image Based Lighting in Software Using
HDR Panoramas*, 2003.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from stages.common.contract import Codec
from stages.common.registry import Registry, resolve


def _no_notes(info: dict) -> list[str]:
    return []


def _exact_summary(name: str):
    return lambda info, L: f"{name} (exact texel sum)"


@dataclass(frozen=True)
class BakeMethod:
    """One bake method: where it lives and what the rest of the tool needs to know of it.

    ``impl`` is ``"module:function"``, called as ``fn(L, width, height, **params)`` and
    returning ``(E, north, south[, info])``; ``params`` the :func:`bake` parameters it
    takes; ``notes(source_name, info)`` the run-summary lines; ``summary(info, L)`` the
    ``bake`` command's ``method:`` line; ``sweep`` the ((width, height), params) settings
    ``validate --sweep`` times.
    """

    name: str
    impl: str
    params: tuple[str, ...]
    exact: bool
    help: str
    notes: Callable[[dict], list[str]] = _no_notes
    summary: Callable[[dict, Any], str] | str | None = None
    sweep: tuple = ()

    @property
    def fn(self) -> Callable:
        return resolve(self.impl)

    @property
    def version(self) -> int:
        """The implementation's ``version`` (part of every cache key)."""
        return self.fn.version

    def summary_line(self, info: dict, L) -> str:
        s = self.summary
        if s is None:
            return _exact_summary(self.name)(info, L)
        return resolve(s)(info, L)


def _auto_notes(info: dict) -> list[str]:
    return [f"auto chose {info['reason']}"] + _hybrid_notes(info) + _sh_notes(info)


def _hybrid_notes(info: dict) -> list[str]:
    if not info.get("sources"):
        return []
    return [f"hybrid took {info['sources']} texel(s) carrying {info['power_fraction']:.1%} of the power "
            "as exact sources"]


def _sh_notes(info: dict) -> list[str]:
    if not info.get("clamped_texels"):
        return []
    return [f"SH went negative at {info['clamped_texels']} diffuse-map texel(s), clamped to 0"]


_SQUARES = lambda widths: tuple(((w, w // 2), {}) for w in widths)  # noqa: E731

BAKE_METHODS = Registry("bake method", {
    "auto": BakeMethod(
        "auto", "stages.envmap.bake.auto:bake_auto", ("tolerance",), exact=False,
        help="the cheapest method within --tolerance", notes=_auto_notes, summary="stages.envmap.bake.auto:summary",
        sweep=tuple(((256, 128), {"tolerance": t}) for t in (0.05, 0.01, 0.005, 0.001))),
    "fft": BakeMethod(
        "fft", "stages.envmap.bake.fft:bake_fft", (), exact=True,
        help="exact texel sum by FFTs along longitude", sweep=_SQUARES((32, 64, 128, 256, 512))),
    "window": BakeMethod(
        "window", "stages.envmap.bake.window:bake_window", (), exact=True,
        help="exact texel sum by prefix sums over each row's lit window, any grid size"),
    "sh": BakeMethod(
        "sh", "stages.envmap.bake.sh:bake_sh_method", ("order", "window"), exact=False,
        help="spherical harmonics of --sh-order with --sh-window", notes=_sh_notes, summary="stages.envmap.bake.sh:summary",
        sweep=tuple(((256, 128), {"order": n, "window": w}) for w in ("none", "hann") for n in (2, 4, 8))),
    "hybrid": BakeMethod(
        "hybrid", "stages.envmap.bake.hybrid:bake_hybrid", ("order",), exact=False,
        help="the brightest texels exactly, the rest by SH 8", notes=_hybrid_notes,
        summary="stages.envmap.bake.hybrid:summary", sweep=(((256, 128), {}),)),
    "brute": BakeMethod(
        "brute", "stages.envmap.bake.brute:bake_brute", (), exact=True,
        help="the paper's texel sum taken literally, O(N_out N_in): the test oracle", sweep=_SQUARES((16, 32))),
})
"""Bake methods by name. ``auto`` (the default of ``run``) picks the cheapest within a
tolerance; ``fft`` and ``window`` are exact (``fft`` uses ``window`` for output widths not
commensurate with the map's); ``brute`` is the oracle; ``sh`` and ``hybrid`` approximate."""

DEFAULT_METHOD = "fft"


def option_params(method: str, tolerance: float, sh_order: int, sh_window: str) -> dict:
    """``--tolerance``, ``--sh-order`` and ``--sh-window`` as :func:`bake` parameters.

    ``--sh-order`` is the ``sh`` method's: hybrid keeps its own remainder order (8).
    """
    return {"tolerance": tolerance, "order": sh_order if method == "sh" else None, "window": sh_window}


def used_params(method: str, params: dict) -> dict:
    """The parameters of ``params`` that ``method`` takes (and that are set)."""
    return {k: params[k] for k in BAKE_METHODS.lookup(method).params if params.get(k) is not None}


def method_key(method: str, params: dict) -> str:
    """The method plus the parameters it uses, e.g. ``sh(order=4,window=hann)``: cache keys
    and provenance."""
    used = used_params(method, params)
    return method + ("(" + ",".join(f"{k}={v}" for k, v in sorted(used.items())) + ")" if used else "")


def _jsonable(info: dict) -> dict:
    import numpy as np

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


def bake(L, size: tuple[int, int], method: str = DEFAULT_METHOD, **params):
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

    >>> import numpy as np
    >>> E = bake(np.ones((64, 128, 3)), (8, 4))
    >>> bool(np.allclose(E.E, np.pi, rtol=1e-3))
    True
    """
    import numpy as np

    from stages.envmap.diffuse_map import DiffuseMap

    if method not in BAKE_METHODS:
        raise ValueError(f"unknown bake method {method!r}; valid: {', '.join(sorted(BAKE_METHODS))}")
    entry = BAKE_METHODS[method]
    width, height = size
    if width < 1 or height < 1:
        raise ValueError(f"diffuse-map size must be positive, got {width}x{height}")
    L = np.asarray(L, dtype=np.float64)
    if L.ndim != 3 or L.shape[2] != 3 or L.shape[0] < 1 or L.shape[1] < 1:
        raise ValueError(f"radiance must have shape (H, W, 3), got {L.shape}")
    used = {k: v for k, v in params.items() if k in entry.params and v is not None}
    out = entry.fn(L, width, height, **used)
    E, north, south = out[:3]
    info = _jsonable(out[3]) if len(out) > 3 else {}
    return DiffuseMap(E=E, north=north, south=south, method=method, info=info)


def __getattr__(name: str):
    if name == "DiffuseMap":  # the type, without importing numpy for the CLI's registry
        from stages.envmap.diffuse_map import DiffuseMap

        return DiffuseMap
    raise AttributeError(name)


# ---- the stage ----------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class DomeMaps:
    """Product ``diffuse_maps``: the :class:`DiffuseMap` of each dome (``by_dome[k]`` for
    ``radiance[k]``), the method key and map size they were baked with, and how many were
    baked by this run and how many came from the cache."""

    by_dome: list
    method_key: str
    size: tuple[int, int]
    baked: int = 0
    cached: int = 0
    sources: dict = field(default_factory=dict)  # content hash -> (texture path, DiffuseMap)

    @property
    def label(self) -> str:
        """The method for provenance: for auto, what it chose (``auto(...) -> hybrid``)."""
        chosen = sorted({m.info.get("chosen", "") for m in self.by_dome} - {""})
        return self.method_key + (" -> " + "/".join(chosen) if chosen else "")


def _encode(dmap) -> tuple[dict, dict]:
    return ({"E": dmap.E, "north": dmap.north, "south": dmap.south},
            {"method": dmap.method, "info": dmap.info})


def _decoder(size: tuple[int, int]):
    def decode(arrays: dict, meta: dict):
        from stages.envmap.diffuse_map import DiffuseMap

        W, H = size
        if arrays["E"].shape != (H, W, 3) or arrays["north"].shape != (3,) or arrays["south"].shape != (3,):
            raise ValueError(f"a {W}x{H} diffuse map was expected, the entry has E of shape {arrays['E'].shape}")
        return DiffuseMap(E=arrays["E"], north=arrays["north"], south=arrays["south"], method=str(meta["method"]),
                          info=dict(meta.get("info", {})))
    return decode


def bake_domes(radiance, size: tuple[int, int], method: str, tolerance: float, sh_order: int, sh_window: str,
               ctx) -> DomeMaps:
    """The bake stage's product: the diffuse map of each distinct dome texture of
    ``radiance`` by ``method``, cached on the texels, layout, method and size."""
    from pathlib import Path

    entry = BAKE_METHODS.lookup(method)
    params = option_params(method, tolerance, sh_order, sh_window)
    mkey = method_key(method, params)
    codec = Codec(_encode, _decoder(tuple(size)))
    sources: dict = {}
    counts = {"baked": 0, "cached": 0}
    said: dict[str, list[str]] = {}
    for d in radiance:
        h = d.map.content_hash
        if h in sources:
            continue

        def compute(m=d.map):  # reads the texels only here: a cached bake never loads them
            counts["baked"] += 1
            return bake(m.L, size, method, **params)

        key = {"texels": h, "layout": d.map.layout, "method": mkey, "size": list(size),
               "method_version": entry.version}
        before = counts["baked"]
        dmap = ctx.cached(key, compute, codec, what=Path(d.map.source).name or "untextured dome")
        counts["cached"] += counts["baked"] == before
        sources[h] = (d.map.source, dmap)
        name = Path(d.map.source).name or "untextured dome"
        for line in entry.notes(dmap.info):
            said.setdefault(line, []).append(name)
    for line, names in said.items():  # one line for many maps that say the same (a probe grid's)
        ctx.note(f"{names[0]}: {line}" if len(names) == 1 else f"{len(names)} maps ({names[0]} .. {names[-1]}): {line}")
    by_dome = [sources[d.map.content_hash][1] for d in radiance]
    return DomeMaps(by_dome, mkey, tuple(size), counts["baked"], counts["cached"], sources)


__all__ = ["BAKE_METHODS", "DEFAULT_METHOD", "DiffuseMap", "DomeMaps", "bake", "bake_domes", "method_key",
           "option_params"]
