"""Export stage: the diffuse maps (and the specular ladder) -> EXR files in ``--write-maps DIR``.

Product ``map_files``: the paths written (names and index: :mod:`stages.envmap.map_files`).
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import WRITE_MAPS, options_class

Options = options_class("ExportMapsOptions", WRITE_MAPS)


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.envmap.map_files import export_maps

    maps = inputs["diffuse_maps"]
    files = export_maps(opts.write_maps, {(src, h): m for h, (src, m) in maps.sources.items()}, ctx.tx,
                        inputs.get("specular_maps"))
    return {"map_files": files}


STAGE = Stage(
    name="export_maps", needs=("diffuse_maps",), makes=("map_files",), options=Options, run=_run,
    may_need={"specular_maps": lambda o: o.write_maps is not None},
    describe=lambda made, o: (f"{sum(p.suffix == '.exr' for p in made['map_files'])} EXR"
                              + "".join(f", {n} JSON index" for n in [sum(p.suffix == '.json'
                                                                          for p in made['map_files'])] if n)),
    absent="--write-maps DIR not given",
    summary="diffuse maps and the specular ladder -> EXR files (+ JSON index, split-sum table)",
)
