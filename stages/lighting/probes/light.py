"""The probes stage's product: each probe's diffuse map and every element's probe weights.

Product ``probe_lighting``: a :class:`ProbeLighting`. The probes' textures are read and
baked as dome textures are (:func:`stages.envmap.radiance.read_domes`,
:func:`stages.envmap.bake.bake_domes`: the same cache entries, so a probe texture used as a
dome is read and baked once). The weights (:mod:`stages.lighting.probes.weights`) are
computed per lit element (one per position, :func:`stages.geometry.mesh.per_position`) at
each time the element or the probes move, and cached on the positions, the probe layout,
the scheme and the static set's triangles.

The **static set** (what blocks a probe) is every lit mesh whose points and transform do not
change over the run's times, or the meshes under ``--probe-set PATH``. A moving mesh (an
actor) is not in it, so it never blocks its own probes; a static mesh does block its own
(a roof slab's top must not see the probes under it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.common.contract import Codec
from stages.common.digest import sha256
from stages.common.errors import IblError
from stages.geometry import rays as rays_mod
from stages.geometry.mesh import is_static, per_position, time_index
from stages.lighting.probes import weights as wmod
from stages.usd.read import at_or_under


@dataclass(eq=False)
class ProbeLighting:
    """``probes``: each probe's ``DomeRadiance`` (scene order); ``maps``: their
    ``DomeMaps``; ``meshes``: per mesh path, one :class:`~stages.lighting.probes.weights.Weights`
    per output time of the mesh (for its per-position elements); ``layout_kind`` for notes;
    ``static`` the static set's mesh paths."""

    probes: list
    maps: object
    scheme: str
    meshes: dict = field(default_factory=dict)
    layout_kind: str = ""
    static: list = field(default_factory=list)
    blocked: int = 0
    unseen: int = 0


def static_set(meshes, probe_set: str | None) -> list:
    """The meshes that block probes: under ``probe_set`` (a prim path) when given, else the static ones."""
    if probe_set:
        chosen = [m for m in meshes if at_or_under(m.path, probe_set)]
        if not chosen:
            raise IblError(f"--probe-set {probe_set}: no lit mesh at or under that path")
        return chosen
    return [m for m in meshes if is_static(m)]


def _probe_positions(probes, t) -> np.ndarray:
    """World positions (P, 3) of the probes at time ``t`` (finite: the scene reader refuses a
    non-finite probe transform)."""
    return np.stack([np.asarray(p.l2w[time_index(p.times, t)], dtype=np.float64)[3, :3]
                     for p in probes])


_CODEC = Codec(
    lambda ws: ({**{f"p{i}": w.probe for i, w in enumerate(ws)}, **{f"w{i}": w.weight for i, w in enumerate(ws)}},
                {"n": len(ws), "blocked": [w.blocked for w in ws], "unseen": [w.unseen for w in ws]}),
    lambda arrays, meta: [_checked(arrays[f"p{i}"], arrays[f"w{i}"], meta["blocked"][i], meta["unseen"][i])
                          for i in range(int(meta["n"]))],
)


def _checked(p, w, blocked, unseen):
    if p.shape != w.shape or p.ndim != 2 or not np.isfinite(w).all() or (w < 0).any():
        raise ValueError("probe weights of the wrong shape or sign")
    return wmod.Weights(p.astype(np.int32), w.astype(np.float32), int(blocked), int(unseen))


def light_scene(scene, probe_radiance, probe_maps, scheme: str, probe_set: str | None, ctx) -> ProbeLighting:
    """Weights of every lit mesh's elements at each of its times (module docstring)."""
    probes = scene.probes
    meshes = [per_position(m) for m in scene.meshes]
    static = static_set(meshes, probe_set) if scheme == "tetrahedral-visibility" else []
    occl = None
    if static:
        verts, tris = rays_mod.world_triangles(static, lambda m: 0)
        occl = rays_mod.Occluders(verts, tris)
        set_hash = rays_mod.geometry_hash(verts, tris)
    else:
        set_hash = "none"
    out = ProbeLighting(probe_radiance, probe_maps, scheme, static=[m.path for m in static])
    layouts: dict = {}
    for m in ctx.progress(meshes, "probe weights"):
        per_time = []
        for k, t in enumerate(m.times):
            pos = _probe_positions(probes, t)
            lk = pos.tobytes()
            if lk not in layouts:
                layouts[lk] = wmod.layout(pos)
            lay = layouts[lk]
            out.layout_kind = lay.kind
            P, _, G, _ = rays_mod.receivers(m, k)
            h = sha256(np.ascontiguousarray(P, np.float64).tobytes())
            h.update(np.ascontiguousarray(G, np.float64).tobytes())
            key = {"elements": h.hexdigest(), "probes": sha256(lk).hexdigest(), "scheme": scheme, "set": set_hash}

            def compute(P=P, G=G, lay=lay):
                blocked = None
                if occl is not None:
                    blocked = wmod.segment_blocker(occl, occl.origins(P, G))
                return [wmod.weights(lay, P, scheme, blocked)]

            w = ctx.cached(key, compute, _CODEC, what=f"{m.path} weights")[0]
            out.blocked += w.blocked
            out.unseen += w.unseen
            per_time.append(w)
        out.meshes[m.path] = per_time
    return out
