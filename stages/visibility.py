"""Visibility stage: what each lit vertex sees of the sky, by rays against the scene.

Product ``visibility``: a :class:`stages.lighting.visibility.Visibility` (docs/occlusion.md):
per receiver, the visible fraction, the bent normal and, for ``--occlusion transfer``, the
occluded SH transfer. It carries the model and ray settings to the stages that use it
(shadows, shade, write), so the ``--occlusion*`` options are declared and read here alone.
Under light probes (docs/probes.md) the rays hit the moving meshes alone: the probes already
hold the static set's shadows and reflected light; the bounces are then the light the
actors reflect, onto themselves and onto the set.
Cached on the geometry and the ray settings, never on a dome.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import SCENE_COMMANDS, USE_PROBES, Option, int_in, options_class

#: Occlusion models: ``none`` is the paper's unoccluded lookup, unchanged.
MODELS = ("none", "ao", "transfer")

OCCLUSION = Option(
    "occlusion", "none", "none: the paper's unoccluded lookup; ao: visible fraction x E(bent normal); "
    "transfer: shadowed SH transfer plus shadow rays for the bright sources", choices=MODELS, commands=SCENE_COMMANDS,
    check=lambda o: "--write-transfer needs --occlusion transfer"
    if getattr(o, "write_transfer", False) and o.occlusion != "transfer" else None)
# The defaults were chosen from the error against Mitsuba's occluded reference, against
# rays and order (docs/occlusion.md); the limits bound a run's memory (rays x receivers).
OCCLUSION_RAYS = Option("occlusion_rays", 128, "rays per vertex for --occlusion",
                        parse=int_in(1, 16384), metavar="K", commands=SCENE_COMMANDS)
OCCLUSION_ORDER = Option("occlusion_order", 8, "SH order of --occlusion transfer",
                         parse=int_in(0, 12), metavar="N", commands=SCENE_COMMANDS)

#: The most bounces ``--bounces`` takes (and where ``auto`` stops with a warning):
#: stages.lighting.bounce.MAX_BOUNCES, spelled here so that the CLI needs no numpy.
MAX_BOUNCES = 64


def _bounces(text: str):
    """``auto`` or a whole number 0..MAX_BOUNCES."""
    if text == "auto":
        return text
    return int_in(0, MAX_BOUNCES)(text)


BOUNCES = Option(
    "bounces", None, "with --occlusion transfer: light bounces between surfaces, N or auto (until the last adds "
    "< 0.1% of E, at most 64); default auto there, 0 is the shadowed direct light alone", parse=_bounces,
    metavar="N|auto", commands=SCENE_COMMANDS,
    check=lambda o: "--bounces needs --occlusion transfer" if o.bounces is not None and o.occlusion != "transfer"
    else None)

Options = options_class("VisibilityOptions", OCCLUSION, OCCLUSION_RAYS, OCCLUSION_ORDER, BOUNCES, USE_PROBES)


def bounces_of(opts):
    """The bounces a run takes: ``--bounces``, else ``auto`` for ``transfer`` and 0 otherwise."""
    if opts.bounces is not None:
        return opts.bounces
    return "auto" if opts.occlusion == "transfer" else 0


def _decline(inputs: dict, opts) -> str | None:
    return "--occlusion none: the paper's unoccluded model" if opts.occlusion == "none" else None


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.lighting.visibility import trace_scene

    scene = inputs["scene"]
    under_probes = opts.probes == "on" and bool(scene.probes)
    bounces = bounces_of(opts)
    return {"visibility": trace_scene(scene, opts.occlusion, opts.occlusion_rays, opts.occlusion_order, ctx, bounces,
                                      moving_only=under_probes)}


def _describe(made: dict, opts) -> str:
    v = made["visibility"]
    what = f"{opts.occlusion}, {opts.occlusion_rays} rays" + (f", SH {v.order}" if opts.occlusion == "transfer" else "")
    what += ", closest hits for bounces" if v.bounces else ""
    traced = f", {v.traced / 1e6:.1f}M rays traced" if v.traced else ""
    return f"{len(v.meshes)} meshes, {v.configurations} configuration(s), {what}{traced}"


STAGE = Stage(
    name="visibility", needs=("scene",), makes=("visibility",), options=Options, run=_run, describe=_describe,
    decline=_decline, cacheable=True, version=6, cache_unit=("configuration", "geometry, normals, ray settings"),
    absent="--occlusion none: the paper's unoccluded model", summary="rays against the scene -> visibility per vertex",
)
