"""Probes stage: the scene's light probes -> their diffuse maps and every element's weights.

Product ``probe_lighting``: a :class:`stages.lighting.probes.light.ProbeLighting`
(docs/probes.md): each ``IblLightProbe``'s texture read and baked as a dome's is, and per
lit element (one per position) at each output time the probe weights of ``--probe-scheme``,
with the leaks through the static set taken out by default. The shade stage then lights
each element by ``E = Σ_i w_i E_i(N)`` instead of the domes. Declined for ``--probes off``
and in a scene without probes.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import (
    COLOR_SPACE,
    MAX_MAP_WIDTH,
    METHOD,
    RESOLUTION,
    SANITIZE,
    SCENE_COMMANDS,
    SH_ORDER,
    SH_WINDOW,
    TOLERANCE,
    USE_PROBES,
    Option,
    options_class,
    registry_names,
)
from stages.lighting.probes import DEFAULT_SCHEME

PROBE_SCHEME = Option("probe_scheme", DEFAULT_SCHEME, "how probes are blended by position (docs/probes.md)",
                      choices=registry_names("stages.lighting.probes", "SCHEMES"), commands=SCENE_COMMANDS)
PROBE_SET = Option("probe_set", None, "the prim whose meshes block probes (leaks): default every mesh that does "
                   "not move", metavar="PATH", commands=SCENE_COMMANDS)

Options = options_class("ProbesOptions", USE_PROBES, PROBE_SCHEME, PROBE_SET, SANITIZE, COLOR_SPACE, MAX_MAP_WIDTH,
                        RESOLUTION, METHOD, TOLERANCE, SH_ORDER, SH_WINDOW)


def _decline(inputs: dict, opts) -> str | None:
    if opts.probes == "off":
        return "--probes off: the domes light every element"
    if not inputs["scene"].probes:
        return "the scene has no IblLightProbe prims"
    return None


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.envmap.bake import bake_domes
    from stages.envmap.radiance import read_domes
    from stages.lighting.probes.light import light_scene

    scene = inputs["scene"]
    radiance = read_domes(scene, opts.sanitize, opts.color_space, opts.max_map_width, ctx, lights=scene.probes)
    maps = bake_domes(radiance, opts.resolution, opts.method, opts.tolerance, opts.sh_order, opts.sh_window, ctx)
    return {"probe_lighting": light_scene(scene, radiance, maps, opts.probe_scheme, opts.probe_set, ctx)}


def _describe(made: dict, opts) -> str:
    p = made["probe_lighting"]
    blocked = f", {p.blocked} element(s) with blocked probes" if p.blocked else ""
    return f"{len(p.probes)} probes ({p.layout_kind}), {opts.probe_scheme}{blocked}"


STAGE = Stage(
    name="probes", needs=("scene",), makes=("probe_lighting",), options=Options, run=_run, describe=_describe,
    decline=_decline, cacheable=True, cache_unit=("entry", "probe texels, element positions, probe layout"),
    absent="the shade stage alone uses probes", summary="light probes -> their diffuse maps and per-element weights",
)
