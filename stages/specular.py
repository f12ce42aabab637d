"""Specular stage: each dome's GGX prefiltered ladder and the split-sum BRDF table.

Runs only when something needs it: a pixel-mode render with ``--specular on`` (the
default) of a scene where some lit surface has a specular lobe, or ``--write-maps``. Each
distinct dome map gets its ladder (:func:`stages.specular_maps.build_ladder`: level 0 the
dome itself, then the exact texel sums at α = 0.04 … 1); the BRDF table does not depend
on the dome. Both are cached (key: the map's texels hash and the ladder's version).

Product ``specular_maps``: :class:`SpecularMaps`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from stages.common.contract import Codec, Stage


@dataclass(frozen=True, eq=False)
class SpecularMaps:
    """``by_dome[k]``: the ``specular_maps.Ladder`` of ``radiance[k]``; ``table``: (n, n, 2)
    split-sum (A, B); ``sources``: content hash -> (texture path, Ladder); counts."""

    by_dome: list
    table: object
    sources: dict = field(default_factory=dict)
    built: int = 0
    cached: int = 0


@dataclass(frozen=True)
class Options:
    """What the specular stage reads of a run's options."""

    write_maps: Path | None = None
    shading: str = "vertex"
    specular: str = "on"


def _encode_ladder(ladder) -> tuple[dict, dict]:
    return {f"level{k}": lvl for k, lvl in enumerate(ladder.levels) if k}, {"alphas": list(ladder.alphas)}


def _decode_ladder(L):
    def decode(arrays: dict, meta: dict):
        from stages.specular_maps import LADDER_ALPHAS, Ladder, level_widths

        alphas = tuple(float(a) for a in meta["alphas"])
        widths = level_widths(L.shape[1])
        levels = [arrays[f"level{k}"] for k in range(1, len(alphas))]
        if alphas[1:] != LADDER_ALPHAS or [lv.shape for lv in levels] != [(max(1, w // 2), w, 3) for w in widths]:
            raise ValueError("the entry's ladder has other levels than this version builds")
        return Ladder(alphas, (L, *levels))
    return decode


def _decline(inputs: dict, opts: Options) -> str | None:
    if opts.write_maps is not None:
        return None
    if any(m.surface is not None and m.surface.has_specular for m in inputs["materials"].values()):
        return None
    return "no lit surface has a specular lobe (metalness, specular weight and F0 all 0 or no material)"


def _run(inputs: dict, opts: Options, ctx) -> dict:
    import numpy as np

    from stages import specular_maps as sm

    sources, counts = {}, {"built": 0, "cached": 0}
    for d in inputs["radiance"]:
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
    by_dome = [sources[d.map.content_hash][1] for d in inputs["radiance"]]
    return {"specular_maps": SpecularMaps(by_dome, table, sources, counts["built"], counts["cached"])}


def _describe(made: dict, opts: Options) -> str:
    m = made["specular_maps"]
    lad = m.by_dome[0]
    sizes = "/".join(str(lv.shape[1]) for lv in lad.levels[1:])
    return f"{m.built} built, {m.cached} cached, {len(lad.levels)} levels (widths {sizes})"


STAGE = Stage(
    name="specular", needs=("radiance", "materials"), makes=("specular_maps",), options=Options, run=_run,
    describe=_describe, decline=_decline, cacheable=True, version=1,
    absent="neither --shading pixel with --specular on nor --write-maps",
    summary="radiance -> GGX prefiltered ladder + split-sum table (specular reflections)",
    cache_unit=("ladder", "texels, ladder version"),
)
