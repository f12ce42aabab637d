"""Bake stage: each dome's radiance -> its diffuse (irradiance) map, W·m⁻².

Product ``diffuse_maps``: a :class:`stages.envmap.bake.DomeMaps`, one map per distinct dome
texture, by the method ``--method`` names (docs/bake-methods.md: exact ones equal to the
texel sum, approximate ones with their error reported), cached on disk.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import METHOD, RESOLUTION, SH_ORDER, SH_WINDOW, TOLERANCE, options_class

Options = options_class("BakeOptions", RESOLUTION, METHOD, TOLERANCE, SH_ORDER, SH_WINDOW)


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.envmap.bake import bake_domes

    return {"diffuse_maps": bake_domes(inputs["radiance"], opts.resolution, opts.method, opts.tolerance,
                                       opts.sh_order, opts.sh_window, ctx)}


def _describe(made: dict, opts) -> str:
    m = made["diffuse_maps"]
    size = f"{m.size[0]}x{m.size[1]} {m.method_key}"
    return f"{m.baked} baked, {m.cached} cached, {size}" if m.baked else size


STAGE = Stage(
    name="bake", needs=("radiance",), makes=("diffuse_maps",), options=Options, run=_run, describe=_describe,
    cacheable=True, summary="radiance -> diffuse (irradiance) maps", cache_unit=("map", "texels, method, size"),
)
