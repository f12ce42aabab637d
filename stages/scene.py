"""Scene stage: a USD stage -> plain data (meshes, domes, cameras, stage metadata).

Product ``scene``: a :class:`stages.usd.scene.SceneData` (read there, once: no later stage
touches USD until the write stage authors the output layer). With ``--env HDR`` every
dome's texture is replaced by the HDR, or a ``DomeLight_1`` is authored for it in a scene
without a dome.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import FRAMES, SCENE, SCENE_COMMANDS, Option, options_class, path

ENV = Option("env", None, "HDR lat-long file: lights a scene without a dome (authors a DomeLight_1) "
             "or overrides every dome's texture", parse=path, commands=SCENE_COMMANDS)
EXPAND_INSTANCERS = Option(
    "expand_instancers", False, "expand PointInstancers into per-instance meshes in the output layer "
    "(otherwise they are listed as skipped)", commands=SCENE_COMMANDS)

Options = options_class("SceneOptions", SCENE, ENV, EXPAND_INSTANCERS, FRAMES)


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.usd.scene import load_scene

    return {"scene": load_scene(opts.scene, opts.env, opts.expand_instancers, opts.frames, ctx)}


def _describe(made: dict, opts) -> str:
    s = made["scene"]
    return (f"{len(s.meshes)} meshes, {len(s.domes)} domes, {len(s.skipped)} skipped"
            + (f", {len(s.expanded)} instancers expanded" if s.expanded else ""))


STAGE = Stage(
    name="scene", needs=(), makes=("scene",), options=Options, run=_run, describe=_describe,
    summary="USD -> meshes, domes, cameras, metadata",
)
