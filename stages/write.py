"""Write stage: the per-vertex values -> the output USD layer (docs/output.md).

Product ``layer``: a :class:`stages.usd.layer.WrittenLayer`. The layer sublayers the scene
and holds only ``over``s with the primvars named in ``schemas``, written atomically.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import COLOR_SPACE, METHOD, SCENE, Option, options_class, path

OUT = Option("out", None, "output layer (default: <scene stem>.ibl.usd beside the scene, binary usdc; "
             "a .usda name writes text); one scene only", parse=path, flags=("-o", "--output"))
DISPLAY_COLOR = Option("display_color", False, "also override primvars:displayColor with the radiance")

Options = options_class("WriteOptions", SCENE, OUT, DISPLAY_COLOR, COLOR_SPACE, METHOD)


def _out(opts):
    from stages.usd.layer import output_for

    return output_for(opts.scene, opts.out)


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.usd.layer import write_run_layer

    return {"layer": write_run_layer(_out(opts), str(opts.scene), inputs["scene"], inputs["radiance"], inputs["diffuse_maps"],
                                     inputs["vertex_values"], inputs.get("visibility"), inputs.get("dome_sh"),
                                     opts.color_space, opts.display_color, ctx.tx)}


STAGE = Stage(
    name="write", needs=("scene", "radiance", "diffuse_maps", "vertex_values"), makes=("layer",),
    may_need={"dome_sh": lambda run: run.method == "sh", "visibility": lambda run: run.occlusion != "none"},
    options=Options, run=_run, describe=lambda made, o: str(made["layer"].path),
    destinations=lambda o: [_out(o)], absent="--maps-only given",
    summary="per-vertex values -> output USD layer",
)
