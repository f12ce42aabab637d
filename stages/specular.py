"""Specular stage: each dome's radiance -> its GGX prefiltered ladder and the split-sum table.

Product ``specular_maps``: a :class:`stages.envmap.specular.SpecularMaps` (docs/specular.md),
made only where a pixel render shows specular lobes (``--shading pixel`` with ``--specular
on``) of a scene where some lit surface has one, or for ``--write-maps``; both cached.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import SHADING, SPECULAR, WRITE_MAPS, options_class

Options = options_class("SpecularOptions", WRITE_MAPS, SHADING, SPECULAR)


def _decline(inputs: dict, opts) -> str | None:
    if opts.write_maps is not None:
        return None
    if any(m.surface is not None and m.surface.has_specular for m in inputs["materials"].values()):
        return None
    return "no lit surface has a specular lobe (metalness, specular weight and F0 all 0 or no material)"


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.envmap.specular import prefilter_domes

    return {"specular_maps": prefilter_domes(inputs["radiance"], ctx)}


def _describe(made: dict, opts) -> str:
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
