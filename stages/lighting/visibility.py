"""Visibility stage: what each lit vertex sees of the sky, by rays against the scene.

For every irradiance element (receiver) and every time at which the geometry changes,
K cosine-weighted low-discrepancy rays about the shading normal are traced against every
lit mesh (:mod:`stages.geometry.rays`: Embree, back faces block, origins offset along the
geometric normal). From the occluded rays ω_k (pdf cos/π):

* the **visible fraction** ``V̄ = 1 − (occluded count)/K``, the cosine-weighted share of
  the hemisphere that reaches the sky (``primvars:ibl:occlusion``);
* the **bent normal**, the mean of the visible directions, estimated as the hemisphere's
  mean ``(2/3) N`` less the occluded rays' (so exactly N where nothing blocks; ``ao``:
  E = V̄ · E(bent));
* the **occluded transfer** ``T_occ,j = (π/K) Σ_{occluded k} Y_j(ω_k)`` (``transfer``): the
  SH projection of (1 − V) × clamped cosine (Sloan, Kautz and Snyder 2002) in world
  orientation. The full transfer vector is ``T_j = A_l Y_j(N) − T_occ,j`` (analytic where
  nothing blocks, so a convex object's transfer has no sampling noise at all), and the sky
  light that occluders take away is ``T_occ · L_world`` for the dome's SH radiance
  ``L_world`` (docs/conventions.md, "Spherical harmonics", in world axes).

Receivers are one per position (:func:`stages.geometry.mesh.per_position`): normals shared by
far-apart corners (indexed or uniform ones, a ground plane's single normal) become one
element per corner, so that occlusion can vary over the surface.

Product ``visibility``: a :class:`Visibility`. Cacheable, keyed on the geometry (every
mesh's world triangles and shading normals at each time) and the ray settings, never on
a dome: relighting an asset with another HDR reuses it. Only the times at which some
geometry changes are traced; others reuse the previous result.

References
----------
Sloan, Kautz, Snyder, *Precomputed Radiance Transfer for Real-Time Rendering in Dynamic,
Low-Frequency Lighting Environments*, SIGGRAPH 2002; Landis, *Production-Ready Global
Illumination*, SIGGRAPH course 2002 (ambient occlusion and bent normals).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.common.contract import Codec
from stages.common.digest import sha256
from stages.geometry import rays as rays_mod
from stages.geometry.mesh import is_static, per_position, scene_times, time_index
from stages.kernels import rays as rays_kernel
from stages.lighting import bounce


@dataclass(eq=False)
class MeshVisibility:
    """One mesh's visibility per traced time (``times[k]``, None = the default time):
    visible fraction (T, n) float32, bent normal (T, n, 3) float32 (world), occluded
    transfer (T, n, (order+1)²) float32 or None (``ao``)."""

    times: list
    occlusion: np.ndarray
    bent: np.ndarray
    transfer_occluded: np.ndarray | None = None

    def at(self, time) -> int:
        return time_index(self.times, time)


@dataclass(eq=False)
class Visibility:
    """Product ``visibility``: per mesh path, its :class:`MeshVisibility`; the settings; the
    times traced and how many rays were cast."""

    model: str
    rays: int
    order: int
    meshes: dict[str, MeshVisibility] = field(default_factory=dict)
    times: list = field(default_factory=list)
    traced: int = 0  # rays this run cast (0 when every configuration came from the cache)
    configurations: int = 0
    #: The lit meshes with one irradiance element per position
    #: (:func:`stages.geometry.mesh.per_position`), in the scene's order: the receivers every
    #: occluded consumer (shadows, shade, validation) shades, made once here.
    receivers: list = field(default_factory=list)
    #: ``--bounces``: 0 (none), N or "auto"; with bounces the rays were closest-hit queries
    #: and ``gathers[k]`` is the bounce operator (:class:`stages.lighting.bounce.Gather`) of
    #: traced time ``times[k]``, over the corners of ``topology``.
    bounces: int | str = 0
    gathers: list = field(default_factory=list)
    topology: object = None
    #: Per receiver mesh, its hidden bounce sources (stages.lighting.refine.Sources) or None.
    sources: list = field(default_factory=list)
    #: The paths of the meshes the rays hit: every lit mesh, or under light probes only the
    #: moving ones (the probes already hold the static set's shadows and bounces).
    occluders: list = field(default_factory=list)
    #: With bounces: the gather reads every ``gather_stride``-th ray (``bounce.gather_stride``:
    #: 1 within the closest-hit budget), its indirect E then filtered over each receiver's ring.
    gather_stride: int = 1
    #: Per traced time, the occluders' world triangles (:func:`stages.geometry.rays.world_triangles`
    #: of :attr:`occluders`: vertices, triangles), made for the cache key: the shadows stage
    #: traces against the same.
    triangles: dict = field(default_factory=dict)
    #: The Embree scene (:class:`stages.geometry.rays.Occluders`) of a scene traced at one time,
    #: left for the shadows stage to take (``pop``) and trace its sun rays against, rather
    #: than build the same BVH again; empty when the visibility came from the cache.
    bvh: dict = field(default_factory=dict)

    @property
    def lit(self) -> list:
        """The receivers and then every source mesh: what is traced, shadowed and shaded."""
        return list(self.receivers) + [s.mesh for s in self.sources if s is not None]


def _normals_hash(meshes, index_of) -> str:
    h = sha256()
    for m in meshes:
        k = index_of(m)
        h.update(np.ascontiguousarray(m.local_normals[k], np.float32).tobytes())
        h.update(np.ascontiguousarray(m.l2w[k], np.float64).tobytes())
        h.update(repr((m.normals_interpolation, m.orientation)).encode())
        if m.normal_indices is not None:
            h.update(np.ascontiguousarray(m.normal_indices, np.int64).tobytes())
    return h.hexdigest()


def trace_mesh(occl: rays_mod.Occluders, mesh, k: int, K: int, order: int | None, gather=None, receivers=None,
               first=None):
    """(visible fraction (n,), bent normal (n, 3), occluded transfer (n, nc) or None) of
    one mesh at time index ``k`` (:mod:`stages.lighting.visibility` docstring); with
    ``gather`` = (topology, triangle normals, corners not buried or None, and optionally the
    ``bounce.Contacts`` that mask the corners beside contacts and the ray order
    ``bounce.ray_order`` (u0, v0, G)), also the mesh's rows of the bounce operator W (n, C)
    from the order's first G rays, closest hits (``first``: their ``bounce.FirstHits``,
    traced here if None; the other rays stay occlusion queries), and its back-face hits per
    receiver (n,), and its gather rays beside contacts (``bounce.ContactHits``, its own receiver
    indices). ``receivers``: the mesh's :func:`stages.geometry.rays.receivers` at ``k`` if
    already made."""
    return trace_meshes(occl, [mesh], [k], K, order, gather, None if receivers is None else [receivers],
                        None if first is None else [first])[0]


def trace_meshes(occl: rays_mod.Occluders, meshes: list, ks: list, K: int, order: int | None, gather=None,
                 receivers: list | None = None, firsts: list | None = None, progress=None) -> list:
    """:func:`trace_mesh` of each of ``meshes`` (at time indices ``ks``; ``receivers`` and
    ``firsts`` per mesh if already made), every mesh's parts on one pool: no barrier between
    the meshes, so a small mesh does not leave a core idle. A mesh's first hits are dropped
    from ``firsts`` once its parts are done (its rows hold them). ``progress``: a bar over
    the parts (:func:`stages.geometry.rays.in_parts_over`)."""
    import threading

    rec = [rays_mod.receivers(m, k) for m, k in zip(meshes, ks)] if receivers is None else list(receivers)
    nc = None if order is None else (order + 1) ** 2
    outs = []
    for P, N, _, _ in rec:
        n = len(P)
        outs.append((np.ones(n, np.float32), N.astype(np.float32), None if nc is None else np.zeros((n, nc), np.float32),
                     np.zeros(n, np.float32)))
    eps = [occl.epsilon(r[0]) for r in rec]
    gk = 0
    if gather is None:
        u0, v0 = rays_mod.lattice(K)
    else:
        topo, tn, corner_ok, contacts, lat = (tuple(gather) + (None, None))[:5]
        if corner_ok is None:
            contacts = None
        u0, v0, gk = lat if lat is not None else (*rays_mod.lattice(K), K)
        firsts = bounce.first_hits(occl, rec, tn, u0[:gk], v0[:gk]) if firsts is None else firsts
    groups = [np.nonzero(r[3])[0] for r in rec]
    per_part = rays_mod.part_size(occl, sum(len(g) for g in groups), K)
    left = [-(-len(g) // per_part) for g in groups]  # each mesh's parts still to trace
    chunks = [[] for _ in groups]  # each mesh's parts' rows of W, until its last part is done
    stacked = [None] * len(groups)
    lock = threading.Lock()

    def stack(g, done):  # a mesh's rows of W and contact records, once its parts are all traced
        done.sort(key=lambda c: c[0][0])
        near = bounce.ContactHits.join([r[1] for _, r in done if r[1] is not None], gk)
        stacked[g] = (bounce.stack_rows([(sel, r[0]) for sel, r in done], len(rec[g][0]), gather[0].corners), near)

    def one(g, sel, scratch):
        P, N, G, _ = rec[g]
        occ_frac, bent, t_occ, back = outs[g]
        first = firsts[g] if gather is not None else None
        O, D = rays_kernel.make_rays(P[sel], N[sel], G[sel], eps[g][sel], sel, u0, v0, rays_mod.R2, threads=False,
                                     scratch=scratch)
        m = len(sel)
        hit = scratch.get("hit", (m * K,), np.int32)
        if gather is None:
            occl.hits_once(O, D, out=hit)
        else:  # the first gk rays' closest hits were traced before; the rest are occlusion queries
            hit.reshape(m, K)[:, :gk] = first.prim[sel]
            if gk < K:
                occl.hits_once(O, D, out=hit, skip=(K, gk))
                O3, D3 = O.reshape(m, K, 3), D.reshape(m, K, 3)
                Og, Dg = np.ascontiguousarray(O3[:, :gk]).reshape(-1, 3), np.ascontiguousarray(D3[:, :gk]).reshape(-1, 3)
            else:
                Og, Dg = O, D
            prim, hu, hv, ht = (np.ascontiguousarray(a[sel]).reshape(-1) for a in (first.prim, first.u, first.v, first.t))
            mask, near = (None, None) if contacts is None else \
                bounce.contact_mask(occl, Og, Dg, prim, hu, hv, ht, topo, tn, corner_ok, contacts, scratch)
            if near is not None:
                near.receiver = sel[near.receiver // gk].astype(np.int32)  # the mesh's own receiver index
            row, back_count = bounce.gather_rows(prim, hu, hv, Dg, gk, topo, tn, m, corner_ok, threads=False,
                                                 scratch=scratch, ray_mask=mask)
            back[sel] = back_count / gk
            done = None
            with lock:
                chunks[g].append((sel, (row, near)))
                left[g] -= 1
                if not left[g]:
                    done, chunks[g], firsts[g] = chunks[g], None, None  # (the mesh's hits are in its rows now)
            if done is not None:
                stack(g, done)
        v, b, t = rays_kernel.accumulate(hit, D, N[sel], K, order, threads=False)
        occ_frac[sel], bent[sel] = v, b
        if t is not None:
            t_occ[sel] = t

    rays_mod.in_parts_over(occl, groups, K, one, counted=K - gk, per_part=per_part, progress=progress)
    if gather is None:
        return [o[:3] for o in outs]
    for g in range(len(groups)):
        if stacked[g] is None:  # (a mesh with no receiving element)
            stack(g, [])
    return [(o[0], o[1], o[2], stacked[g][0], o[3], stacked[g][1]) for g, o in enumerate(outs)]


def _codec(meshes, nc: int | None, topo=None) -> Codec:
    def encode(value) -> tuple[dict, dict]:
        per_mesh, gather = value if topo is not None else (value, None)
        arrays = {}
        for i, (o, b, t) in enumerate(per_mesh):
            arrays[f"{i}.occlusion"], arrays[f"{i}.bent"] = o, b
            if t is not None:
                arrays[f"{i}.transfer"] = t
        if gather is not None:
            arrays.update(bounce.encode_gather(gather))
        return arrays, {"meshes": [m.path for m in meshes]}

    def decode(arrays: dict, meta: dict) -> list:
        if meta.get("meshes") != [m.path for m in meshes]:
            raise ValueError("the entry is of other meshes")
        out = []
        for i, m in enumerate(meshes):
            n = len(m.local_normals[0])
            o, b = arrays[f"{i}.occlusion"], arrays[f"{i}.bent"]
            t = arrays.get(f"{i}.transfer") if nc is not None else None
            if o.shape != (n,) or b.shape != (n, 3) or (nc is not None and (t is None or t.shape != (n, nc))):
                raise ValueError(f"mesh {m.path}: {n} elements expected")
            out.append((o, b, t))
        if topo is None:
            return out
        return out, bounce.decode_gather(arrays, topo)

    return Codec(encode, decode, read_all=True)


def trace_scene(scene, model: str, rays: int, order: int, ctx, bounces: int | str = 0,
                moving_only: bool = False) -> Visibility:
    """The visibility stage's product: ``rays`` rays per receiver of every lit mesh of
    ``scene`` at every time the geometry changes, with the transfer of SH ``order`` for the
    ``transfer`` model and, with ``bounces``, each configuration's bounce operator
    (:mod:`stages.lighting.bounce`); cached per configuration on the geometry and the ray
    settings. ``moving_only`` (under light probes) traces against the moving meshes alone:
    an actor shadows itself and the set, and with bounces lights itself and the set by
    the light it reflects; the probes hold the rest."""
    meshes = [per_position(m) for m in scene.meshes]
    blockers = [m for m in meshes if not is_static(m)] if moving_only else meshes
    order = order if model == "transfer" else None
    nc = None if order is None else (order + 1) ** 2
    times = scene_times(meshes)
    sources = []
    if bounces and not moving_only:  # (under probes the actors' corners are read: their points carry no weights)
        from stages.lighting import refine

        sources = refine.scene_sources(meshes)
    topo = bounce.topology(meshes, sources, [any(m is b for b in blockers) for m in meshes]) if bounces else None
    vis = Visibility(model, rays, order if order is not None else 0, times=times, receivers=meshes,
                     bounces=bounces, topology=topo, sources=sources, occluders=[m.path for m in blockers])
    traced_meshes = vis.lit if bounces else meshes
    if topo is not None:
        vis.gather_stride = bounce.gather_stride(topo.receivers, rays)
    results, previous = [], None
    for t in ctx.progress(times, "visibility"):
        def index_of(m, t=t):
            return time_index(m.times, t)

        verts, tris = rays_mod.world_triangles(blockers, index_of)
        vis.triangles[t] = (verts, tris)
        key = {"geometry": rays_mod.geometry_hash(verts, tris), "normals": _normals_hash(traced_meshes, index_of),
               "model": model, "rays": rays, "order": order}
        if topo is not None:
            key["gather"] = bounce.GATHER_VERSION
        if previous is not None and key == previous[0]:
            results.append(previous[1])
            if topo is not None:
                vis.gathers.append(previous[2][1])
            continue

        def compute(verts=verts, tris=tris, index_of=index_of, t=t):
            def bar(parts):  # the rays' parts as they are traced
                return ctx.progress(parts, "visibility: rays")

            occl = rays_mod.Occluders(verts, tris)
            if len(times) == 1:  # (one BVH: more would be held at once)
                vis.bvh[t] = occl
            if topo is None:
                out = trace_meshes(occl, meshes, [index_of(m) for m in meshes], rays, order, progress=bar)
                vis.traced += occl.rays
                return out
            normals = bounce.world_element_normals(traced_meshes, index_of)
            tn, spacing = bounce.triangle_frames(verts, tris, topo, normals)
            # which points lie inside geometry, first: their corners hold no light for the bounces
            rec = [rays_mod.receivers(m, index_of(m)) for m in traced_meshes]
            # the gather's rays (every ray, or every s-th past the budget) as closest hits first:
            # their back-face share finds the buried points, whose corners hold no light
            lattice = bounce.ray_order(rays, vis.gather_stride)
            first = bounce.first_hits(occl, rec, tn, lattice[0][:lattice[2]], lattice[1][:lattice[2]],
                                      lambda parts: ctx.progress(parts, "visibility: closest hits"))
            buried = np.concatenate([f.back for f in first]) > bounce.BURIED_SHARE
            ok = (~buried[topo.corner_element]).astype(np.uint8)
            P_all = np.concatenate([r[0] for r in rec])
            contacts = bounce.Contacts(spacing, P_all, np.concatenate([r[1] for r in rec]), occl.epsilon(P_all))
            gather = (topo, tn, ok, contacts, lattice)
            traced = trace_meshes(occl, traced_meshes, [index_of(m) for m in traced_meshes], rays, order, gather, rec,
                                  first, progress=bar)
            vis.traced += occl.rays
            off = topo.element_offsets
            for i, r in enumerate(traced):  # the contact records' receivers in the scene's numbering
                r[5].receiver = (r[5].receiver + off[i]).astype(np.int32)
            return [r[:3] for r in traced], bounce.join_gathers([r[3] for r in traced], [r[4] for r in traced],
                                                               bounce.ContactHits.join([r[5] for r in traced], lattice[2]))

        value = ctx.cached(key, compute, _codec(traced_meshes, nc, topo))
        per_mesh = value if topo is None else value[0]
        vis.configurations += 1
        results.append(per_mesh)
        if topo is not None:
            vis.gathers.append(value[1])
        previous = (key, per_mesh, value)
    def per_time(arrays):  # (T, ...): one configuration's arrays as a view, not a copy
        return arrays[0][None] if len(arrays) == 1 else np.stack(arrays)

    for i, m in enumerate(traced_meshes):
        vis.meshes[m.path] = MeshVisibility(
            times=list(times), occlusion=per_time([r[i][0] for r in results]),
            bent=per_time([r[i][1] for r in results]),
            transfer_occluded=None if nc is None else per_time([r[i][2] for r in results]))
    return vis
