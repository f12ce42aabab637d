"""Specular stage: each dome's GGX prefiltered ladder and the split-sum BRDF table.

Runs only when something needs it: a pixel-mode render with ``--specular on`` (the
default) of a scene where some lit surface has a specular lobe, or ``--write-maps``. Each
distinct dome map gets its ladder (:func:`stages.envmap.ladder.build_ladder`: level 0 the
dome itself, then the exact texel sums at α = 0.04 … 1); the BRDF table does not depend
on the dome. Both are cached (key: the map's texels hash and the ladder's version).

Product ``specular_maps``: :class:`SpecularMaps`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from stages.common.contract import Codec


@dataclass(frozen=True, eq=False)
class SpecularMaps:
    """``by_dome[k]``: the ``specular_maps.Ladder`` of ``radiance[k]``; ``table``: (n, n, 2)
    split-sum (A, B); ``sources``: content hash -> (texture path, Ladder); counts."""

    by_dome: list
    table: object
    sources: dict = field(default_factory=dict)
    built: int = 0
    cached: int = 0


def _encode_ladder(ladder) -> tuple[dict, dict]:
    return {f"level{k}": lvl for k, lvl in enumerate(ladder.levels) if k}, {"alphas": list(ladder.alphas)}


def _decode_ladder(L):
    def decode(arrays: dict, meta: dict):
        from stages.envmap.ladder import LADDER_ALPHAS, Ladder, level_widths

        alphas = tuple(float(a) for a in meta["alphas"])
        widths = level_widths(L.shape[1])
        levels = [arrays[f"level{k}"] for k in range(1, len(alphas))]
        if alphas[1:] != LADDER_ALPHAS or [lv.shape for lv in levels] != [(max(1, w // 2), w, 3) for w in widths]:
            raise ValueError("the entry's ladder has other levels than this version builds")
        return Ladder(alphas, (L, *levels))
    return decode


def prefilter_domes(radiance, ctx) -> SpecularMaps:
    """The specular stage's product: each distinct dome texture's GGX ladder and the
    split-sum table, both cached."""
    import numpy as np

    from stages.envmap import ladder as sm

    sources, counts = {}, {"built": 0, "cached": 0}
    for d in radiance:
        h = d.map.content_hash
        if h in sources:
            continue

        def compute(m=d.map):
            counts["built"] += 1
            return sm.build_ladder(m.L)

        before = counts["built"]
        name = Path(d.map.source).name or "untextured dome"
        ladder = ctx.cached({"texels": h, "layout": d.map.layout, "ladder_version": sm.VERSION,
                             "alphas": list(sm.LADDER_ALPHAS), "widths": list(sm.level_widths(d.map.shape[1]))},
                            compute, Codec(_encode_ladder, _decode_ladder(d.map.L)), what=f"{name} ladder")
        counts["cached"] += counts["built"] == before
        sources[h] = (d.map.source, ladder)

    def table_decode(arrays: dict, meta: dict):
        t = arrays["table"]
        if t.shape != (sm.LUT_SIZE, sm.LUT_SIZE, 2):
            raise ValueError(f"a {sm.LUT_SIZE}² table was expected, the entry has {t.shape}")
        return t

    table = ctx.cached({"table": "split-sum GGX, Smith separable, Schlick", "size": sm.LUT_SIZE,
                        "ladder_version": sm.VERSION}, lambda: np.asarray(sm.brdf_table()),
                       Codec(lambda t: ({"table": t}, {}), table_decode), what="split-sum table")
    by_dome = [sources[d.map.content_hash][1] for d in radiance]
    return SpecularMaps(by_dome, table, sources, counts["built"], counts["cached"])
