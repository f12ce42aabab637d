"""Shadows stage: the dome's bright sources (a sun) cast their own shadows.

Product ``shadows``: a :class:`stages.lighting.shadows.Shadows` (docs/occlusion.md): each
dome's bright texels clustered into a few directions with their exact diffuse maps, the
rest projected onto SH, and one shadow ray per receiver and cluster. Made for the
``transfer`` model of the visibility product only; not cached. Under light probes each
probe's bright sources are split instead, their rays against the moving meshes alone.
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import RESOLUTION, options_class

Options = options_class("ShadowsOptions", RESOLUTION)


def _decline(inputs: dict, opts) -> str | None:
    vis = inputs["visibility"]
    return None if vis is not None and vis.model == "transfer" else "only --occlusion transfer gives the sun " \
        "its own shadow rays"


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.lighting.shadows import cast_shadows

    vis, probes = inputs["visibility"], inputs.get("probe_lighting")
    if probes is None:
        return {"shadows": cast_shadows(vis, inputs["radiance"], vis.order, opts.resolution, ctx)}
    # under probes: each probe's own sources, those holding 1% of its power or more
    return {"shadows": cast_shadows(vis, probes.probes, vis.order, opts.resolution, ctx, min_share=0.01)}


def _describe(made: dict, opts) -> str:
    s = made["shadows"]
    return f"{sum(len(d.maps) for d in s.domes)} source cluster(s), {s.traced / 1e6:.2f}M shadow rays"


STAGE = Stage(
    name="shadows", needs=("radiance", "visibility"), makes=("shadows",), options=Options, run=_run,
    may_need={"probe_lighting": lambda run: run.probes != "off"},
    describe=_describe, decline=_decline, absent="only --occlusion transfer gives the sun its own shadow rays",
    summary="the dome's bright sources -> their shadow rays",
)
