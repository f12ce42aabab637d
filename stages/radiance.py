"""Radiance stage: every dome's texture -> its linear lat-long radiance map (W·sr⁻¹·m⁻²).

Product ``radiance``: a list of :class:`stages.envmap.radiance.DomeRadiance`, one per dome:
the map (any supported layout resampled to lat-long, colour converted to the working
space, checked for bad texels: docs/dome-textures.md) with the dome's frame and factors
per time sample (docs/conventions.md). Maps are cached on the file's bytes and the
reader's options.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import COLOR_SPACE, MAX_MAP_WIDTH, SANITIZE, options_class

Options = options_class("RadianceOptions", SANITIZE, COLOR_SPACE, MAX_MAP_WIDTH)


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.envmap.radiance import read_domes

    return {"radiance": read_domes(inputs["scene"], opts.sanitize, opts.color_space, opts.max_map_width, ctx)}


def _describe(made: dict, opts) -> str:
    from pathlib import Path

    return ", ".join(sorted({f"{Path(d.map.source).name or 'untextured'} {d.map.shape[1]}x{d.map.shape[0]}"
                             for d in made["radiance"]}))


STAGE = Stage(
    name="radiance", needs=("scene",), makes=("radiance",), options=Options, run=_run, describe=_describe,
    summary="dome textures -> linear lat-long radiance", cacheable=True,
    cache_unit=("map", "file content, reader options"),
    version=1,  # bump when what the reader makes of a file changes: the key of every cached map
)
