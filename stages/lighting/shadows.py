"""Shadows stage: the dome's bright sources (a sun) cast their own shadows.

A low-order SH transfer blurs a sun's shadow to nothing, so for ``--occlusion transfer``
each dome's bright texels (:func:`stages.envmap.sources.split`, the part ``hybrid`` integrates
exactly) are clustered into a few directions (:func:`stages.envmap.sources.cluster`: within 4°,
at most 8, holding 99% of their power), and every receiver casts one shadow ray per
cluster it faces, at every time the geometry or the dome turns (under one dome, receivers by
a sun's shadow edge trace :data:`PENUMBRA_RAYS` over its texels: :func:`penumbra`; docs/occlusion.md,
"Penumbrae"). Each cluster keeps its
exact diffuse map ``E_c(N) = Σ_{t ∈ c} P_t max(0, N·d_t)``; the rest of the dome (its
clipped remainder and the unclustered sources) is projected onto SH in world axes at each
dome time, for the visibility stage's occluded transfer. The shade stage then lights

    E = E_dome(N) − T_occ · L_rest,world − Σ_c (1 − V_c) E_c(N)

(all three terms per dome, times the dome's scale): the exact bake, less the sky light
the occluders take away, less the sunlight the shadow rays find blocked.

Product ``shadows``: a :class:`Shadows`. Not cached: a sun costs a few rays per vertex
(the visibility stage's K rays are what the cache saves).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages.envmap import latlong, sh, sources
from stages.envmap.diffuse_map import DiffuseMap
from stages.geometry import rays as rays_mod
from stages.geometry.mesh import element_edges, scene_times, time_index

#: Cluster directions of several lights (light probes) within this cosine (~0.8°, under a
#: 128-wide panorama's texel) share one shadow ray: a distant sun seen by many probes, its
#: centroid moved by each probe's texels.
SHARED_DIRECTION = 0.9999
#: The remainder is projected onto SH from a map at most this wide (it is smooth, and
#: the order is low): power-preserving block means.
REMAINDER_WIDTH = 256


#: A receiver whose one shadow ray toward a sun (a cluster a pixel render shadows per
#: fragment, :func:`pixel_clusters`) disagrees with a neighbour's (the two share a face edge)
#: lies by the sun's shadow edge: it traces this many rays over the cluster's texels instead
#: (:func:`penumbra_directions`), and keeps the visible share.
PENUMBRA_RAYS = 16
#: Receivers within this share of the scene's diagonal (rounded) are at one place for
#: :func:`penumbra` (the corners of several meshes at one point, each moved into its own faces).
PLACE = 1e-4


def penumbra_directions(j: np.ndarray, i: np.ndarray, P: np.ndarray, W: int, H: int,
                        n: int = PENUMBRA_RAYS) -> np.ndarray:
    """``n`` directions (dome frame) over a cluster's texels (rows ``j``, columns ``i`` of a
    ``W`` x ``H`` map, powers ``P`` (k, 3)): stratified by power (sample s takes the texel
    where the cumulative power crosses (s + 0.5)/n), each uniform in solid angle over its
    texel's cell (a fixed jitter), so each carries 1/n of the cluster's power. A shadow edge
    crossing a sun a few texels wide shadows the share of it the rays find blocked, not all or
    nothing as its one mean direction does (docs/occlusion.md, "Penumbrae")."""
    w = P.sum(axis=1)
    cdf = np.cumsum(w) / max(float(w.sum()), 1e-300)
    t = np.minimum(np.searchsorted(cdf, (np.arange(n) + 0.5) / n), len(w) - 1)
    a, b = np.random.default_rng(12345).random((2, n))
    c0, c1 = np.cos(np.pi * j[t] / H), np.cos(np.pi * (j[t] + 1) / H)
    theta = np.arccos(np.clip(c0 + b * (c1 - c0), -1.0, 1.0))
    return latlong.uv_to_direction((i[t] + a) / W, theta / np.pi)


class _LazyEdges:
    """``element_edges`` of each mesh, made only when :func:`penumbra` asks for it."""

    def __init__(self, meshes):
        self.meshes = meshes

    def __getitem__(self, i: int):
        return element_edges(self.meshes[i])


def penumbra(occl, O: np.ndarray, N: np.ndarray, ok: np.ndarray, V: np.ndarray, edges: list, bounds: np.ndarray,
             samples: list, world: np.ndarray, place: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Each cluster's visibility ``V`` (R, C) bool (one ray per receiver) as the visible share
    (R, C) float32 where it changes across a face edge: both receivers of such an edge (``edges``:
    per mesh its element pairs, ``bounds`` the meshes' first rows; both facing the cluster's
    direction in ``world`` (C, 3): a receiver turned away holds no shadow), and every receiver at the
    same place as one of them (``place`` (R,): an id per position; the corner of a mesh whose
    own neighbours agree, where another mesh's edge sees the shadow), trace the cluster's
    ``samples`` (C entries of (n, 3) world directions, or None) from their origins ``O`` and
    keep the cosine-weighted share that reaches the sky (``edges[i]``: mesh i's pairs, asked
    for only where its receivers disagree at all). Also: the receivers refined."""
    F = V.astype(np.float32)
    refined = 0
    for c, S in enumerate(samples):
        if S is None or not len(S):
            continue
        col, facing = V[:, c], ok & (N @ world[c] > 0)
        rows = []
        for i, (b0, b1) in enumerate(zip(bounds[:-1], bounds[1:])):
            seen = col[b0:b1][facing[b0:b1]]
            if not len(seen) or seen.all() or not seen.any():  # one answer over the mesh: no edge
                continue
            lo, hi = edges[i]
            d = (col[lo + b0] != col[hi + b0]) & facing[lo + b0] & facing[hi + b0]
            if d.any():
                rows.append(np.concatenate([lo[d], hi[d]]) + b0)
        if not rows:
            continue
        r = np.unique(np.concatenate(rows))
        if place is not None:  # (np.isin sorts every place; a search in the few refined ones is cheaper)
            keys = np.unique(place[r])
            r = np.nonzero(keys[np.minimum(np.searchsorted(keys, place), len(keys) - 1)] == place)[0]
        r = r[ok[r]]
        if not len(r):
            continue
        cos = np.maximum(N[r] @ S.T, 0.0)  # (m, n)
        m, n = cos.shape
        sel = np.nonzero(cos.reshape(-1) > 0)[0]
        vis = np.zeros(m * n, bool)
        vis[sel] = ~occl.occluded(np.repeat(O[r], n, axis=0)[sel], np.tile(S, (m, 1))[sel])
        w = cos.sum(axis=1)
        F[r, c] = np.where(w > 0, (cos * vis.reshape(m, n)).sum(axis=1) / np.maximum(w, 1e-30), col[r])
        refined += m
    return F, refined


#: A pixel render shadows per fragment (from a shadow map each) the clusters holding at
#: least this share of the clusters' power; the rest keep their per-vertex shadow rays.
PIXEL_SHARE = 0.05


def pixel_clusters(maps: list) -> list[int]:
    """The indices of the clusters (their exact diffuse ``maps``) a pixel render shadows per
    fragment: those holding at least :data:`PIXEL_SHARE` of the clusters' power (a sun, not
    the bright clouds beside it)."""
    # ∫ E_c(N) dN = π × the cluster's power for a cluster's exact diffuse map
    power = np.array([float((m.E.mean(axis=2) * latlong.row_solid_angles(m.E.shape[1], m.E.shape[0])[:, None]).sum())
                      for m in maps]) if maps else np.zeros(0)
    total = power.sum()
    return [int(c) for c in np.nonzero(power >= PIXEL_SHARE * total)[0]] if total > 0 else []


@dataclass(eq=False)
class DomeSources:
    """One dome's split: cluster directions (C, 3) in the dome frame, their exact diffuse
    maps, and the rest's SH coefficients in world axes per dome time (T, nc, 3); ``pixel``
    the clusters a pixel render shadows per fragment (:func:`pixel_clusters`)."""

    directions: np.ndarray
    maps: list
    rest_world_lm: np.ndarray
    power_share: float  # of the dome's power held by the clusters
    pixel: list = field(default_factory=list)
    #: the first ``pixel`` cluster's texels: (rows, columns, their radiance above the split's
    #: threshold (m, 3)) of the dome's map, for its share of a pixel render's reflection
    sun_texels: tuple | None = None
    #: per cluster, :func:`penumbra_directions` over its texels (n, 3), dome frame, for the
    #: ``pixel`` clusters (the suns); None for the others
    penumbra: list = field(default_factory=list)


@dataclass(eq=False)
class Shadows:
    """Product ``shadows``: per dome, its :class:`DomeSources`; per mesh path, the cluster
    visibility per traced time, per dome: ``meshes[path][q]`` (T, n, C_q), the share of each
    cluster that reaches the receiver: bool under several lights (one ray per cluster), float32
    under one dome, where :func:`penumbra` refines the receivers by a shadow edge."""

    domes: list[DomeSources]
    times: list
    meshes: dict[str, list] = field(default_factory=dict)
    traced: int = 0
    directions: int = 0  # distinct shadow-ray directions traced at the last time
    #: per traced time, for one dome with bounces: the bounce gather's contact records
    #: (``bounce.ContactHits``) whose corners disagree about some cluster's shadow, (their
    #: indices (m,), each one's own shadow ray per cluster (m, C) bool: lit)
    contacts: dict = field(default_factory=dict)
    penumbra: int = 0  # receiver-cluster pairs by a shadow edge that traced PENUMBRA_RAYS rays


def split_dome(dome, order: int, size: tuple[int, int], min_share: float = 0.0) -> DomeSources:
    """Cluster one dome's bright sources and project the rest (module docstring); clusters
    holding under ``min_share`` of the map's power go back to the rest (a shaded light
    probe's "brightest" texels are a lit wall, no sun)."""
    L = dome.map.L
    tau, excess, clipped = sources.split(L)
    j, i, d, P = sources.source_texels(excess)
    clusters, rest = sources.cluster(d, P)
    if min_share > 0 and clusters:
        total = float((L * latlong.row_solid_angles(L.shape[1], L.shape[0])[:, None, None]).sum())
        big = sum(1 for c in clusters if float(c.powers.sum()) >= min_share * total)
        if big < len(clusters):  # the clusters come brightest first: keep the first ``big``
            clusters, rest = sources.cluster(d, P, max_clusters=big) if big else ([], np.ones(len(d), bool))
    rest_map = clipped.copy()
    rest_map[j[rest], i[rest]] += excess[j[rest], i[rest]]
    W, H = size
    maps = [DiffuseMap(*sources.exact_map(c.directions, c.powers, W, H), method="sources") for c in clusters]
    small = latlong.block_mean(rest_map, REMAINDER_WIDTH)
    h, w, _ = small.shape
    dirs = latlong.texel_directions(w, h).reshape(-1, 3)
    weighted = small.reshape(-1, 3) * np.repeat(latlong.row_solid_angles(w, h), w)[:, None]
    rest_lm = np.stack([sh.basis(dirs @ np.linalg.inv(m), order) @ weighted for m in dome.world_to_dome])
    total = (L * latlong.row_solid_angles(L.shape[1], L.shape[0])[:, None, None]).sum(axis=(0, 1))
    held = sum((c.power for c in clusters), np.zeros(3))
    dirs_c = np.array([c.direction for c in clusters]).reshape(-1, 3)
    pixel = pixel_clusters(maps)
    sun_texels = None
    if pixel and clusters[pixel[0]].index is not None:
        k = clusters[pixel[0]].index
        sun_texels = (j[k], i[k], excess[j[k], i[k]].astype(np.float32))
    Hm, Wm = L.shape[:2]
    pen = [penumbra_directions(j[c.index], i[c.index], P[c.index], Wm, Hm) if k in pixel else None
           for k, c in enumerate(clusters)]
    return DomeSources(dirs_c, maps, rest_lm, float(np.max(held / np.maximum(total, 1e-300))), pixel, sun_texels,
                       pen)


def _contact_shadows(occl, hits, topo, V: np.ndarray, world: np.ndarray):
    """For the gather's contact records ``hits`` (``bounce.ContactHits``) whose cell's corners,
    read or not (the one under the box is on the shadow's side too), disagree about some
    cluster's shadow (``V`` (R, C) bool per receiver element: lit), each one's own shadow ray
    per cluster direction ``world`` (C, 3) it faces: (their indices (m,), lit (m, C) bool)
    (docs/occlusion.md, "The sun beside contacts"). The sun's shadow edge from a box's
    vertical edge runs through the box's foot, so the cells beside the foot mix lit and
    shadowed corners at any grid spacing."""
    if not len(hits.receiver) or not len(world):
        return np.zeros(0, np.int64), np.zeros((0, len(world)), bool)
    Ve = V[topo.corner_element[hits.corners]]  # (n, 3, C): the cell's corners, read or not
    mixed = np.nonzero((Ve.any(axis=1) != Ve.all(axis=1)).any(axis=1))[0]
    P = hits.position[mixed].astype(np.float64)
    n = hits.normal[mixed].astype(np.float64)
    O = P + occl.epsilon(P)[:, None] * n
    lit = np.zeros((len(mixed), len(world)), bool)
    for c, dw in enumerate(world):
        sel = np.nonzero(n @ dw > 0)[0]
        lit[sel, c] = ~occl.occluded(O[sel], np.broadcast_to(dw, (len(sel), 3)))
    return mixed, lit


def cast_shadows(vis, domes, order: int, size: tuple[int, int], ctx, min_share: float = 0.0) -> Shadows:
    """The shadows stage's product: each dome split (:func:`split_dome`, the rest in SH of
    ``order``, the clusters' exact maps of ``size``) and every receiver's shadow ray per
    cluster it faces, at every time the geometry changes, against the visibility product's
    occluders. ``domes`` may be light probes (their ``DomeRadiance``): then each probe is
    split, and the shadow ray of a direction several probes' clusters share (a distant sun
    each of them sees) is traced once; ``min_share``: :func:`split_dome`'s."""
    meshes = vis.lit
    blocking = set(vis.occluders) if vis.occluders else {m.path for m in meshes}
    blockers = [m for m in meshes if m.path in blocking]
    split_by_hash: dict = {}
    dome_sources = []
    for dome in domes:
        key = (dome.map.content_hash, dome.path)
        if key not in split_by_hash:
            split_by_hash[key] = split_dome(dome, order, size, min_share)
        dome_sources.append(split_by_hash[key])
    times = scene_times(meshes)
    out = Shadows(dome_sources, times)
    per_time = []
    edges = _LazyEdges(meshes) if len(domes) == 1 else []
    for t in ctx.progress(times, "shadows"):
        got = vis.triangles.get(t) if vis.occluders else None  # (the visibility stage's: the same occluders)
        verts, tris = got if got is not None else rays_mod.world_triangles(blockers, lambda m, t=t: time_index(m.times, t))
        occl = vis.bvh.pop(t, None) if got is not None else None  # the visibility stage's BVH of them
        if occl is None:
            occl = rays_mod.Occluders(verts, tris)
        occl.rays = 0  # (this stage's rays)
        traced: dict = {}  # direction (rounded) -> its shadow rays' answer, shared by the lights
        # Every mesh's receivers in one batch: one Embree call per cluster, not per mesh.
        rec = [rays_mod.receivers(m, time_index(m.times, t)) for m in meshes]
        P, N, G, ok = (np.concatenate([r[i] for r in rec]) for i in range(4))
        O = occl.origins(P, G)
        bounds = np.cumsum([0] + [len(r[0]) for r in rec])
        per_dome, world_dirs = [], []
        for dome, src in zip(domes, dome_sources):
            j = time_index(dome.times, t)
            world = src.directions @ np.linalg.inv(dome.world_to_dome[j])
            world /= np.maximum(np.linalg.norm(world, axis=1, keepdims=True), 1e-30)
            world_dirs.append(world)
            V = np.ones((len(P), len(world)), bool)
            for c, dw in enumerate(world):
                key = next((k for k in traced if float(np.dot(k, dw)) > SHARED_DIRECTION), None)
                if key is None:
                    col = np.ones(len(P), bool)
                    sel = np.nonzero(ok & (N @ dw > 0))[0]
                    col[sel] = ~occl.occluded(O[sel], np.broadcast_to(dw, (len(sel), 3)))
                    key = tuple(dw)
                    traced[key] = col
                V[:, c] = traced[key]
            per_dome.append(V)
        ti = vis.times.index(t) if vis.gathers and t in vis.times else None
        if len(domes) == 1 and ti is not None and vis.gathers[ti].contacts is not None:
            out.contacts[len(per_time)] = _contact_shadows(occl, vis.gathers[ti].contacts, vis.topology, per_dome[0],
                                                           world_dirs[0])
        if len(domes) == 1 and dome_sources[0].pixel:  # a sun: its penumbra
            j = time_index(domes[0].times, t)
            to_world = np.linalg.inv(domes[0].world_to_dome[j])
            samples = [None if S is None else S @ to_world for S in dome_sources[0].penumbra]
            samples = [None if S is None else S / np.maximum(np.linalg.norm(S, axis=1, keepdims=True), 1e-30)
                       for S in samples]
            q = np.round(P / max(occl.diagonal * PLACE, 1e-30)).astype(np.int64)  # (a hash: a collision only refines more)
            place = (q[:, 0] * 73856093) ^ (q[:, 1] * 19349663) ^ (q[:, 2] * 83492791)
            per_dome[0], refined = penumbra(occl, O, N, ok, per_dome[0], edges, bounds, samples, world_dirs[0], place)
            out.penumbra += refined
        per_time.append([[V[bounds[i]:bounds[i + 1]] for V in per_dome] for i in range(len(meshes))])
        out.directions = len(traced)
        out.traced += occl.rays
    for i, m in enumerate(meshes):
        out.meshes[m.path] = [np.stack([per_time[t][i][q] for t in range(len(times))]) for q in range(len(domes))]
    if len(domes) == 1:
        src, dome = dome_sources[0], domes[0]
        name = dome.map.source.rsplit("/", 1)[-1] or "untextured dome"
        ctx.note(f"{name}: {len(src.maps)} bright source cluster(s) with {src.power_share:.1%} of the power cast "
                 "their own shadow rays")
        if out.penumbra:
            ctx.note(f"{out.penumbra} receiver(s) by a bright source's shadow edge traced {PENUMBRA_RAYS} rays over "
                     "its texels: they keep the share of it that reaches them")
        own = sum(len(c[0]) for c in out.contacts.values())
        if own:
            ctx.note(f"{own} bounce ray(s) landing beside a contact where a cluster's shadow edge crosses what they "
                     "read took the shadow at their own hit")
    elif domes:
        counts = [len(d.maps) for d in dome_sources]
        shares = [d.power_share for d in dome_sources]
        ctx.note(f"{len(domes)} lights: {min(counts)}-{max(counts)} bright source cluster(s) each, with "
                 f"{min(shares):.0%}-{max(shares):.0%} of their power, cast their own shadow rays "
                 f"({out.directions} distinct direction(s) traced)")
    return out
