"""Render stage: the lit scene -> OpenGL frames (EXR of the radiance + display PNG).

Product ``images``: the paths written. ``vertex`` shading draws the paper's per-vertex
colours; ``pixel`` looks the diffuse map up per fragment and adds the materials' specular
lobes from the prefiltered ladder, and with ``--occlusion transfer`` shadows the dome's bright
clusters per fragment from shadow maps, and under light probes blends the probes' maps per
fragment (:mod:`stages.gl.render`, docs/rendering.md, docs/probes.md).
"""

from __future__ import annotations

from pathlib import Path

from stages.common.contract import Stage
from stages.common.options import (
    COLOR_SPACE,
    FRAMES,
    RENDER,
    SCENE_COMMANDS,
    SHADING,
    SPECULAR,
    Option,
    float_in,
    image_size,
    int_in,
    options_class,
    path,
)

#: Display tone curves (stages.images.display).
TONE_CURVES = ("none", "filmic")

IMAGE = Option("render", None, "also render with OpenGL into IMAGE.png (+ .exr), reusing this run's bake",
               parse=path, metavar="IMAGE.png")
SIZE = Option("render_size", (640, 360), "image size WxH", parse=image_size, flags=("--size",), commands=("run", RENDER))
CAMERA = Option("camera", None, "camera prim path (default: the first camera)", commands=("run", RENDER, "validate"))
EXPOSURE = Option("exposure", 0.0, "display exposure (EV) for the PNG", parse=float_in(-64.0, 64.0),
                  commands=("run", RENDER))
TONE = Option("tone", "none", "display tone curve after the exposure: none (clip at 1) or filmic (ACES fit)",
              choices=TONE_CURVES, commands=("run", RENDER))
TURNTABLE = Option("turntable", 0, "render N frames with the camera turning once around the scene's up axis",
                   parse=int_in(0, 100_000), metavar="N", commands=("run", RENDER))

REFLECTIONS = Option("reflections", "scene", "pixel shading with lobes: where a reflected ray meets the scene's "
                     "own surfaces on screen, their radiance (scene: screen-space reflections), or the dome's "
                     "alone (dome)", choices=("scene", "dome"), commands=SCENE_COMMANDS)

Options = options_class("RenderOptions", IMAGE, SIZE, SHADING, SPECULAR, REFLECTIONS, EXPOSURE, CAMERA, FRAMES,
                        TURNTABLE, TONE, COLOR_SPACE)


def frame_files(opts, times: list) -> list[Path]:
    """The PNG of each frame: ``IMAGE.png`` for one frame; ``IMAGE.0001.png``, ... numbered by
    time code for ``frames`` (by frame for a turntable or fractional codes)."""
    png = Path(opts.render)
    if len(times) == 1 and not opts.frames:
        return [png]
    out = []
    for i, t in enumerate(times):
        number = i + 1 if opts.turntable or t is None or t != int(t) else int(t)
        out.append(png.with_name(f"{png.stem}.{number:04d}.png"))
    return out


def _destinations(opts) -> list[Path]:
    times = list(opts.frames) or [None] * max(opts.turntable, 1)
    return [p for png in frame_files(opts, times) for p in (png, png.with_suffix(".exr"))]


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.gl.render import render_frames

    return {"images": render_frames(
        inputs["scene"], inputs["materials"], inputs["radiance"], inputs["diffuse_maps"], inputs["vertex_values"],
        inputs.get("specular_maps"), opts.render_size, opts.shading, opts.color_space, opts.camera, opts.frames,
        opts.turntable, opts.exposure, opts.tone, lambda times: frame_files(opts, times), ctx, inputs.get("shadows"),
        inputs.get("probe_lighting"), opts.reflections == "scene")}


def _describe(made: dict, opts) -> str:
    paths = made["images"]
    if len(paths) <= 2:
        return ", ".join(str(p) for p in paths)
    return f"{len(paths) // 2} frames: {paths[0]} ... {paths[-2]} (+ EXR)"


STAGE = Stage(
    name="render", needs=("scene", "materials", "radiance", "diffuse_maps", "vertex_values"), makes=("images",),
    may_need={"specular_maps": lambda run: run.shading == "pixel" and run.specular == "on",
              "shadows": lambda run: run.shading == "pixel" and run.occlusion == "transfer",
              "probe_lighting": lambda run: run.shading == "pixel" and run.probes != "off"},
    options=Options, run=_run, describe=_describe, destinations=_destinations,
    absent="--render IMAGE not given", summary="scene + values -> OpenGL render (EXR + PNG)",
)
