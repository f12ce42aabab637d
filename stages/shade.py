"""Shade stage: the diffuse maps and the meshes -> every vertex's irradiance and radiance.

Product ``vertex_values``: a list of :class:`stages.lighting.shade.MeshShading`, one per lit
mesh: E(N) looked up for each world normal in each dome's map (times its factors), or in
the maps of the light probes around it by their weights (the probe_lighting product), the
paper's vertex colour Lo = (ρ/π) E, and with occlusion (the visibility product's model)
the occluded E, the visible fraction and, with ``--write-transfer``, the transfer vectors.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import COLOR_SPACE, SCENE, Option, options_class

WRITE_TRANSFER = Option("write_transfer", False, "with --occlusion transfer: also write the transfer vectors "
                        "(primvars:ibl:transfer)")

Options = options_class("ShadeOptions", SCENE, COLOR_SPACE, WRITE_TRANSFER)


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.lighting.shade import shade_scene

    values = shade_scene(str(opts.scene), inputs["scene"], inputs["materials"], inputs["radiance"],
                         inputs["diffuse_maps"], inputs.get("visibility"), inputs.get("shadows"), opts.color_space,
                         opts.write_transfer, ctx, inputs.get("probe_lighting"))
    return {"vertex_values": values}


STAGE = Stage(
    name="shade", needs=("scene", "materials", "radiance", "diffuse_maps"), makes=("vertex_values",), options=Options,
    may_need={"visibility": lambda run: run.occlusion != "none", "shadows": lambda run: run.occlusion == "transfer",
              "probe_lighting": lambda run: run.probes != "off"},
    run=_run, summary="maps + meshes -> per-vertex E, Lo",
    describe=lambda made, o: (f"{len(made['vertex_values'])} meshes, "
                              f"{sum(x.irradiance[0].shape[0] for x in made['vertex_values'])} values"),
)
