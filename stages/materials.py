"""Materials stage: each lit mesh's bound look -> its diffuse albedo, and its surface.

Product ``materials``: ``{mesh path: stages.looks.graph.MeshMaterial}``, bound as UsdShade
computes it and read from UsdPreviewSurface or MaterialX (:mod:`stages.looks.bind`,
docs/materials.md); textured albedo sampled per vertex and cached.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import COLOR_SPACE, options_class

Options = options_class("MaterialsOptions", COLOR_SPACE)


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.looks.bind import bind_materials

    return {"materials": bind_materials(inputs["scene"], opts.color_space, ctx)}


def _describe(made: dict, opts) -> str:
    m = made["materials"]
    models = sorted({x.surface.model for x in m.values() if x.surface is not None})
    textured = sum(x.albedo_interpolation != "constant" for x in m.values())
    return f"{len(m)} meshes, {textured} textured" + (f", {', '.join(models)}" if models else "")


STAGE = Stage(
    name="materials", needs=("scene",), makes=("materials",), options=Options, run=_run, describe=_describe,
    cacheable=True, cache_unit=("albedo set", "layers, MaterialX documents, textures, colour space"),
    version=2,  # bump when the sampled albedo values change: the key of every cached albedo set
    summary="bound looks (UsdPreviewSurface, MaterialX) -> diffuse albedo per vertex, surfaces",
)
