"""Interreflection: light bouncing between diffuse surfaces, per receiver (docs/occlusion.md,
"Bounces").

When bounces are asked for, G of each receiver's K cosine-weighted rays (pdf cos θ / π)
are closest-hit queries that record the triangle they hit and the hit's barycentrics: all
K within :data:`GATHER_BUDGET`, every s-th past it (:func:`gather_stride`). A diffuse
surface of albedo ρ lit by E sends ρ/π · E back along every ray, so the irradiance a
bounce adds at receiver r is the estimator

    E_{b+1}(r) = (π/G) Σ_{gather rays k of r that hit a front face} ρ(h_k)/π · E_b(h_k)
               = (1/G) Σ_k Σ_{corners c of the hit triangle} β_c(h_k) · ρ_e(c) E_b(e(c))

with ρ E (the radiosity, up to π) interpolated over the hit triangle's corners by the
barycentrics β, each corner read at its receiver element e(c). Geometry alone fixes the
sparse matrix W[r, e] = (1/G) Σ_k Σ_{c: e(c) = e} β_c(h_k) (receivers × receivers: the
triangles around a vertex share its column), so it is traced and cached once and
relighting or a material change costs only the products: each bounce is
``E_{b+1} = W (ρ ⊙ E_b)``
applied to the **previous bounce only** (the D3DX PRT engine's ``ComputeBounce``
semantics; adding the running sum each pass would count light twice), summed into the
indirect part. Iterated, never solved (Sloan, Kautz, Snyder 2002, §6).

Conventions: a ray that hits a back face (the side the mesh's shading normals point
away from) brings nothing — the light on that side is not computed, as for a one-sided
surface in Mitsuba; a receiver most of whose gather rays hit back faces is *buried* inside
geometry: its E is filled from the receivers it shares a face with. ρ is each element's
diffuse albedo (the mean of its corners': textured albedo at the corner, ``(1 − metallic)``
already folded in, as the radiance primvar uses), in the working space, channel by channel.

References
----------
Sloan, Kautz, Snyder, *Precomputed Radiance Transfer for Real-Time Rendering in Dynamic,
Low-Frequency Lighting Environments*, SIGGRAPH 2002 (interreflected transfer); Microsoft
D3DX ``ID3DXPRTEngine::ComputeBounce``; Goral et al., *Modeling the Interaction of Light
Between Diffuse Surfaces*, SIGGRAPH 1984 (the linear system the bounces sum).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.common.keys import unique_keys
from stages.geometry.mesh import element_edges, element_map, fan_triangles, world_normals

#: ``--bounces auto`` stops when the last bounce added less than this share of the total E
#: (summed over every receiver and channel), or at :data:`MAX_BOUNCES`; the bounces it did
#: not take are then added as the geometric tail of the last two (:func:`interreflect`).
AUTO_SHARE = 1e-3
MAX_BOUNCES = 64  # (stages/visibility.py's --bounces limit, tested equal)
#: A receiver whose rays hit back faces more often than this is buried inside geometry.
BURIED_SHARE = 0.5
#: Bump when W changes for the same rays: part of the visibility cache key.
GATHER_VERSION = 7


@dataclass(eq=False)
class Topology:
    """The corners of every receiver mesh in one global numbering: per triangle (in
    :func:`stages.geometry.rays.world_triangles` order) its three face-vertex corners, and
    per corner the receiver element it belongs to."""

    tri_corners: np.ndarray  # (F, 3) int64 global corner indices
    corner_element: np.ndarray  # (C,) int64 global receiver element of each corner
    element_offsets: np.ndarray  # (M + 1,) start of each mesh's receivers
    corner_offsets: np.ndarray  # (M + 1,) start of each mesh's corners
    #: Per triangle of the occluders (the lit meshes' fan triangles, stages.lighting.refine):
    #: its grid level (1: its corners are read) and its sub-triangles' first global corner.
    tri_level: np.ndarray | None = None
    tri_sub: np.ndarray | None = None

    @property
    def receivers(self) -> int:
        return int(self.element_offsets[-1])

    @property
    def corners(self) -> int:
        return int(self.corner_offsets[-1])


def topology(meshes, sources=None, occluding=None) -> Topology:
    """:class:`Topology` of ``meshes`` (receiver meshes, one element per position) followed by
    the source meshes of ``sources`` (per mesh, a :class:`stages.lighting.refine.Sources` or
    None); the triangles are the meshes' own (the occluders), read from the sources where
    a triangle has them. ``occluding`` (one bool per mesh; all by default): the meshes whose
    triangles the rays hit (under light probes the moving ones), in
    :func:`stages.geometry.rays.world_triangles` order of those alone."""
    sources = sources or [None] * len(meshes)
    occluding = [True] * len(meshes) if occluding is None else list(occluding)
    extra = [s.mesh for s in sources if s is not None]
    everyone = list(meshes) + extra
    tris, corner_el, e_off, c_off = [], [], [0], [0]
    for i, m in enumerate(everyone):
        nfv = len(m.face_indices)
        if i < len(meshes):  # the occluders' triangles (a source mesh's are its parent's, subdivided)
            i0, i1, i2, _ = fan_triangles(m.face_counts, np.arange(nfv))
            tris.append(np.stack([i0, i1, i2], axis=1).astype(np.int64) + c_off[-1])
        corner_el.append(element_map(m).astype(np.int64) + e_off[-1])
        e_off.append(e_off[-1] + len(m.local_normals[0]))
        c_off.append(c_off[-1] + nfv)
    level, sub, k = [], [], len(meshes)
    for i, s in enumerate(sources):
        n = len(tris[i])
        if s is None:
            level.append(np.ones(n, np.int32))
            sub.append(np.full(n, -1, np.int64))
        else:
            level.append(s.level.astype(np.int32))
            sub.append(np.where(s.sub_corner >= 0, s.sub_corner + c_off[k], -1))
            k += 1
    keep = [i for i in range(len(meshes)) if occluding[i]]
    tris, level, sub = [tris[i] for i in keep], [level[i] for i in keep], [sub[i] for i in keep]
    return Topology(np.concatenate(tris) if tris else np.zeros((0, 3), np.int64),
                    np.concatenate(corner_el) if corner_el else np.zeros(0, np.int64), np.array(e_off),
                    np.array(c_off),
                    np.concatenate(level) if level else np.zeros(0, np.int32),
                    np.concatenate(sub) if sub else np.zeros(0, np.int64))


def triangle_frames(verts: np.ndarray, tris: np.ndarray, topo: Topology,
                    normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each occluder triangle's unit normal (F, 3) float32, turned to the side its corners'
    shading normals ``normals`` (R, 3) point to (a ray with ``D · n > 0`` hits its back),
    and the spacing of what a hit on it reads (F,) float32: its longest world edge over its
    grid level (the edge itself where it is not refined); compiled, over the cores
    (:func:`stages.kernels.native.tri_frames`)."""
    from stages.common.threads import in_threads, ranges
    from stages.kernels import native

    F = len(tris)
    tn, spacing = np.empty((F, 3), np.float32), np.empty(F, np.float32)
    args = (np.ascontiguousarray(verts, np.float32), np.ascontiguousarray(tris, np.int32),
            np.ascontiguousarray(topo.tri_corners, np.int64), np.ascontiguousarray(topo.corner_element, np.int64),
            np.ascontiguousarray(normals, np.float64), np.ascontiguousarray(topo.tri_level, np.int32), tn, spacing)
    in_threads(lambda r: native.tri_frames(*args, *r), ranges(F, 1 << 16))
    return tn, spacing


@dataclass(eq=False)
class Sparse:
    """A CSR matrix (rows × cols): ``indptr`` (rows + 1,) int64, ``indices`` int32 and
    ``data`` float32 (each row's columns distinct, in no particular order)."""

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    shape: tuple[int, int]

    def apply(self, X: np.ndarray) -> np.ndarray:
        """``self @ X`` for X (cols, k): (rows, k) float64, over the cores (compiled, three
        columns a pass)."""
        from stages.common.threads import in_threads, ranges
        from stages.kernels import native

        X = np.asarray(X, np.float64)
        k = X.shape[1]
        out = np.empty((self.shape[0], k))
        for j in range(0, k, 3):
            if k == 3:
                x = np.ascontiguousarray(X)
            else:  # (three columns of X, padded with zeros)
                x = np.zeros((len(X), 3))
                x[:, :min(3, k - j)] = X[:, j:j + 3]
            o = np.empty((self.shape[0], 3))
            in_threads(lambda r, x=x, o=o: native.csr_apply(self.indptr, self.indices, self.data, x, o, *r),
                       ranges(self.shape[0], 4096))
            out[:, j:j + 3] = o[:, :min(3, k - j)]
        return out

    @classmethod
    def from_entries(cls, rows: np.ndarray, cols: np.ndarray, weights: np.ndarray, shape: tuple[int, int]):
        """The matrix of entries (``rows``, ``cols``, ``weights``), repeated entries summed."""
        key = np.asarray(rows, np.int64) * shape[1] + np.asarray(cols, np.int64)
        uniq, _, inv = unique_keys(key)
        data = np.bincount(inv, np.asarray(weights, np.float64), minlength=len(uniq))
        r = uniq // shape[1]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=shape[0]))]).astype(np.int64)
        return cls(indptr, (uniq % shape[1]).astype(np.int32), data.astype(np.float32), shape)

    def row_sums(self) -> np.ndarray:
        """Each row's sum (rows,) float64."""
        rows = np.repeat(np.arange(self.shape[0]), np.diff(self.indptr))
        return np.bincount(rows, self.data.astype(np.float64), minlength=self.shape[0])


def gather_rows(prim: np.ndarray, u: np.ndarray, v: np.ndarray, D: np.ndarray, K: int, topo: Topology,
                tri_normal: np.ndarray, rows: int, corner_ok: np.ndarray | None = None, threads: bool = True,
                scratch=None, ray_mask: np.ndarray | None = None):
    """One batch of ``rows`` receivers' K rays each (receiver-major) -> (each receiver's
    entries of W: counts (rows,), columns and weights in row order; back-face hits per
    receiver (rows,)), compiled (:func:`stages.kernels.native.gather_rows`); on every core, or
    this thread alone (``threads=False``), its row-wide work arrays from ``scratch``
    (:class:`stages.common.threads.Scratch`) if given. ``ray_mask`` (rows K,) uint8: per ray
    the corners of its hit it may read (bit j: corner j; :func:`contact_mask`), None: all."""
    from stages.common.threads import in_threads, ranges, work_array
    from stages.kernels import native

    cols = work_array(scratch, "cols", (rows, 3 * K), np.int32)
    wts = work_array(scratch, "weights", (rows, 3 * K), np.float32)
    nnz = np.zeros(rows, np.int32)
    back = np.zeros(rows, np.int32)
    args = (np.ascontiguousarray(prim, np.int32), np.ascontiguousarray(u, np.float32),
            np.ascontiguousarray(v, np.float32), np.ascontiguousarray(D, np.float32), int(K),
            np.ascontiguousarray(topo.tri_corners, np.int64), np.ascontiguousarray(tri_normal, np.float32),
            np.ascontiguousarray(topo.tri_level, np.int32), np.ascontiguousarray(topo.tri_sub, np.int64),
            np.ones(topo.corners, np.uint8) if corner_ok is None else np.ascontiguousarray(corner_ok, np.uint8),
            np.ascontiguousarray(topo.corner_element, np.int64), topo.corners, cols, wts, nnz, back, topo.receivers,
            ray_mask)
    in_threads(lambda r: native.gather_rows(*args, *r), ranges(rows, 256) if threads else [(0, rows)])
    keep = np.arange(3 * K)[None, :] < nnz[:, None]
    return (nnz, cols[keep], wts[keep]), back


@dataclass(eq=False)
class Contacts:
    """What :func:`contact_mask` needs of one traced configuration: per occluder triangle its
    :func:`triangle_frames` spacing, and every receiver element's world position and unit normal (the
    positions rays leave from, :func:`stages.geometry.rays.receivers`) and how far a point is lifted
    off its surface there (the occluders' :meth:`stages.geometry.rays.Occluders.epsilon`)."""

    spacing: np.ndarray  # (F,) float32
    position: np.ndarray  # (R, 3) float64
    normal: np.ndarray  # (R, 3) float64
    lift: np.ndarray  # (R,) float64


@dataclass(eq=False)
class ContactHits:
    """The gather rays of one traced configuration that land beside a contact (those
    :func:`contact_mask` masks), as the gather read them: per ray its receiver (W's row) (n,)
    int32, the hit's world position (n, 3) float32 and its triangle's unit normal on the side
    the ray came from (n, 3) float32, the corners it read (n, 3) int64 and their weights (n, 3)
    float32 (summing to 1, the masked and buried corners 0); and the gather's rays per
    receiver. The shade stage puts the sun's own shadow at these points in place of the
    corners' blend (:func:`contact_sun`)."""

    receiver: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    corners: np.ndarray
    weights: np.ndarray
    rays: int

    @classmethod
    def empty(cls, rays: int):
        return cls(np.zeros(0, np.int32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32),
                   np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32), rays)

    @classmethod
    def join(cls, parts: list, rays: int):
        """The records of ``parts`` (receiver indices already global) in order."""
        if not parts:
            return cls.empty(rays)
        return cls(*(np.concatenate([getattr(q, f) for q in parts]) for f in
                     ("receiver", "position", "normal", "corners", "weights")), rays)


def contact_mask(occl, O: np.ndarray, D: np.ndarray, prim, u, v, t, topo: Topology, tri_normal: np.ndarray,
                 corner_ok: np.ndarray, contacts: Contacts, scratch=None):
    """Per ray of a batch, the corners of its hit that the ray's origin can see (uint8, bit j:
    corner j; docs/occlusion.md, "Contacts"), or None where no ray needs it: a ray that hits
    closer than the spacing of what it reads, in a (sub-)triangle with a corner buried inside
    geometry, lands beside a contact (a box standing on a floor, a piece on a board), where the
    corners around it lie on different sides of the occluder and their E differs by the
    occluder's shadow; a corner behind the occluder, seen from the ray's origin (the segment to
    the corner's element, lifted off its surface, is blocked), is not read. The other rays
    read every corner that is not buried. Also those rays' records, the ones that read some
    corner of a front face (:class:`ContactHits` with ``receiver`` the ray's index in the batch),
    or None."""
    from stages.common.threads import work_array
    from stages.kernels import native

    m = len(prim)
    rays = work_array(scratch, "contact_rays", (m,), np.int64)
    corners = work_array(scratch, "contact_corners", (m, 3), np.int64)
    bary = work_array(scratch, "contact_weights", (m, 3), np.float32)
    n = native.contact_rays(prim, u, v, t, np.ascontiguousarray(topo.tri_corners, np.int64),
                            np.ascontiguousarray(topo.tri_level, np.int32), np.ascontiguousarray(topo.tri_sub, np.int64),
                            corner_ok, contacts.spacing, rays, corners, bary)
    if n == 0:
        return None, None
    k, c, b = rays[:n], corners[:n], bary[:n]
    O, D = np.ascontiguousarray(O, np.float32), np.ascontiguousarray(D, np.float32)
    # the segments from each ray's origin to its corners' elements, lifted off their surface
    seg_o, seg_d = (work_array(scratch, f"segment_{x}", (3 * n, 3), np.float32) for x in "od")
    seg_t, zero = (work_array(scratch, f"segment_{x}", (3 * n,), dt) for x, dt in (("t", np.float32), ("zero", np.uint8)))
    native.contact_segments(k, c, O, np.ascontiguousarray(topo.corner_element, np.int64),
                            np.ascontiguousarray(contacts.position, np.float64),
                            np.ascontiguousarray(contacts.normal, np.float64),
                            np.ascontiguousarray(contacts.lift, np.float64), seg_o, seg_d, seg_t, zero)
    hit = occl.hits_once(seg_o, seg_d, seg_t, out=work_array(scratch, "segment_hit", (3 * n,), np.int32))
    # the seen corners' bits, and the rays as gather_rows reads them: front faces only, buried
    # and unseen corners weightless
    mask = np.empty(m, np.uint8)
    out_k, out_c = np.empty(n, np.int32), np.empty((n, 3), np.int64)
    out_p, out_n, out_w = (np.empty((n, 3), np.float32) for _ in range(3))
    kept = native.contact_finish(hit, zero, k, c, b, np.ascontiguousarray(corner_ok, np.uint8), O, D,
                                 np.ascontiguousarray(t, np.float32), np.ascontiguousarray(prim, np.int32),
                                 np.ascontiguousarray(tri_normal, np.float32), mask, out_k, out_p, out_n, out_c, out_w)
    near = ContactHits(out_k[:kept], out_p[:kept], out_n[:kept], out_c[:kept], out_w[:kept], 0)
    return mask, near


#: The closest-hit rays a scene's bounce gather traces at most (receivers × gather rays; a
#: closest hit costs about 1.5 occlusion queries in Embree): past it the gather reads every
#: s-th of each receiver's K rays (s a power of two, at least MIN_GATHER_RAYS left) and the
#: other rays stay occlusion queries for the transfer (docs/occlusion.md, "Bounces"; the
#: bench's OpenChessSet line has the time it buys).
GATHER_BUDGET = 16_000_000
MIN_GATHER_RAYS = 16


def gather_stride(receivers: int, K: int) -> int:
    """The stride s of the rays the bounce gather reads for ``receivers`` points of ``K``
    rays each (:data:`GATHER_BUDGET`): 1 (every ray) for a scene within the budget."""
    s = 1
    while receivers * -(-K // s) > GATHER_BUDGET and -(-K // (2 * s)) >= MIN_GATHER_RAYS:
        s *= 2
    return s


def ray_order(K: int, stride: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The K-point lattice of :func:`stages.geometry.rays.lattice` with every ``stride``-th
    point first: (u0, v0, G), the gather's G rays the first G (a rank-1 lattice of their
    own, as even over the hemisphere as the whole)."""
    from stages.geometry.rays import lattice

    u0, v0 = lattice(K)
    first = np.arange(0, K, stride)
    order = np.concatenate([first, np.setdiff1d(np.arange(K), first)])
    return u0[order], v0[order], len(first)


#: Past the budget the indirect E is averaged over each receiver and its edge neighbours whose
#: normals lie within this cosine of its own (about 25°: not across a crease).
RING_COS = 0.9


@dataclass(eq=False)
class Ring:
    """Each receiver's ring (:func:`ring_operator`): the ring's edges ``lo``, ``hi`` (e,)
    int64 (each once) and each receiver's ring size, itself included (n,)."""

    lo: np.ndarray
    hi: np.ndarray
    size: np.ndarray

    def apply(self, E: np.ndarray) -> np.ndarray:
        """``E`` (n, c) averaged over each receiver's ring, equal weights: (n, c) float64."""
        E = np.asarray(E, np.float64)
        n = len(self.size)
        out = E.copy()
        for c in range(E.shape[1]):
            out[:, c] += np.bincount(self.lo, E[self.hi, c], n) + np.bincount(self.hi, E[self.lo, c], n)
        return out / self.size[:, None]


def ring_operator(mesh, k: int = 0) -> Ring:
    """The average over each of ``mesh``'s receivers (one element per position) and the
    receivers it shares a face edge with whose world normals at time index ``k`` are within
    :data:`RING_COS` of its own, equal weights: applied to the indirect E of a gather from a
    few rays a receiver, it spreads the noise over the ring (docs/occlusion.md, "Bounces")."""
    n = len(mesh.local_normals[k])
    lo, hi = element_edges(mesh)  # an edge two faces share counts once
    N, _ = world_normals(mesh.local_normals[k], mesh.l2w[k])
    keep = (N[lo] * N[hi]).sum(axis=1) > RING_COS
    lo, hi = lo[keep], hi[keep]
    return Ring(lo, hi, 1.0 + np.bincount(lo, minlength=n) + np.bincount(hi, minlength=n))


@dataclass(eq=False)
class FirstHits:
    """One mesh's gather rays, traced as closest hits before the rest: per receiver its G
    rays' triangle (n, G) int32 (-1: sky), barycentrics u, v and distance t (n, G) float32,
    and its share of them that hit a back face (n,) float32 (the buried test)."""

    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    t: np.ndarray
    back: np.ndarray


def first_hits(occl, receivers: list, tri_normal: np.ndarray, u0: np.ndarray, v0: np.ndarray,
               progress=None) -> list[FirstHits]:
    """The closest hits of the gather rays (lattice ``u0``, ``v0``) of each mesh's
    :func:`stages.geometry.rays.receivers` (P, N, G, receives) in ``receivers``, over the cores
    (every mesh's parts on one pool; ``progress``: a bar over them)."""
    from stages.geometry import rays as rays_mod
    from stages.kernels import native
    from stages.kernels import rays as rays_kernel

    G = len(u0)
    outs, eps = [], []
    for P, _, _, _ in receivers:
        n = len(P)
        outs.append(FirstHits(np.full((n, G), -1, np.int32), np.zeros((n, G), np.float32),
                              np.zeros((n, G), np.float32), np.full((n, G), np.inf, np.float32),
                              np.zeros(n, np.float32)))
        eps.append(occl.epsilon(P))
    tn = np.ascontiguousarray(tri_normal, np.float32)

    def one(g, sel, scratch):
        P, N, Gn, _ = receivers[g]
        out = outs[g]
        O, D = rays_kernel.make_rays(P[sel], N[sel], Gn[sel], eps[g][sel], sel, u0, v0, rays_mod.R2, threads=False,
                                     scratch=scratch)
        hit, hu, hv, ht = occl.closest_once(O, D, scratch=scratch, distances=True)
        out.prim[sel], out.u[sel] = hit.reshape(-1, G), hu.reshape(-1, G)
        out.v[sel], out.t[sel] = hv.reshape(-1, G), ht.reshape(-1, G)
        count = scratch.get("back", (len(sel),), np.int32)
        native.back_hits(hit, D, tn, G, count, 0, len(sel))
        out.back[sel] = count / G

    rays_mod.in_parts_over(occl, [np.nonzero(r[3])[0] for r in receivers], G, one, progress=progress)
    return outs


def stack_rows(rows: list, n: int, corners: int) -> Sparse:
    """One mesh's (n, ``corners``) rows of W (its columns: the receivers of the scene) from its
    batches ``[(receiver indices ascending, entries)]``."""
    counts = np.zeros(n, np.int64)
    for sel, (nnz, _, _) in rows:
        counts[sel] = nnz
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    indices = np.concatenate([c for _, (_, c, _) in rows]) if rows else np.zeros(0, np.int32)
    data = np.concatenate([w for _, (_, _, w) in rows]) if rows else np.zeros(0, np.float32)
    return Sparse(indptr, indices, data, (n, corners))


@dataclass(eq=False)
class RowBlocks:
    """A (rows × cols) operator kept as its row blocks (one :class:`Sparse` per traced mesh,
    stacked in order): never joined, so a scene's W is held once, not twice while it is
    copied."""

    blocks: list
    shape: tuple[int, int]

    def apply(self, X: np.ndarray) -> np.ndarray:
        """``self @ X`` for X (cols, 3): (rows, 3) float64."""
        out = np.empty((self.shape[0], 3))
        a = 0
        for blk in self.blocks:
            out[a:a + blk.shape[0]] = blk.apply(X)
            a += blk.shape[0]
        return out

    def row_sums(self) -> np.ndarray:
        return np.concatenate([blk.row_sums() for blk in self.blocks]) if self.blocks else np.zeros(0)


def join_gathers(per_mesh_W: list, per_mesh_back: list, contacts: ContactHits | None = None) -> Gather:
    """The scene's :class:`Gather` from each mesh's rows and back-face shares (and its
    :class:`ContactHits`, receivers in the scene's numbering)."""
    rows = sum(w.shape[0] for w in per_mesh_W)
    back = np.concatenate(per_mesh_back).astype(np.float32) if per_mesh_back else np.zeros(0, np.float32)
    return Gather(RowBlocks(list(per_mesh_W), (rows, rows)), back, contacts)


_CONTACT_FIELDS = {"receiver": (np.int32, ()), "position": (np.float32, (3,)), "normal": (np.float32, (3,)),
                   "corners": (np.int64, (3,)), "weights": (np.float32, (3,))}


def encode_gather(g) -> dict:
    out = {"W.back": g.back}
    for i, blk in enumerate(g.W.blocks):
        out.update({f"W.{i}.indptr": blk.indptr, f"W.{i}.indices": blk.indices, f"W.{i}.data": blk.data})
    if g.contacts is not None:
        out.update({f"contacts.{f}": getattr(g.contacts, f) for f in _CONTACT_FIELDS})
        out["contacts.rays"] = np.array([g.contacts.rays], np.int64)
    return out


def decode_gather(arrays: dict, topo: Topology):
    """A cached :class:`Gather`, checked against ``topo`` (ValueError: a bad entry): one block
    per traced mesh, as :func:`topology` numbers them."""
    R = topo.receivers
    back = arrays["W.back"]
    if back.shape != (R,):
        raise ValueError("the entry's bounce operator does not fit the receivers")
    blocks = []
    for i in range(len(topo.element_offsets) - 1):
        n = int(topo.element_offsets[i + 1] - topo.element_offsets[i])
        indptr, indices, data = (arrays[f"W.{i}.{k}"] for k in ("indptr", "indices", "data"))
        if indptr.dtype != np.int64 or indices.dtype != np.int32 or data.dtype != np.float32 \
                or indptr.shape != (n + 1,) or indices.shape != data.shape or indptr[0] != 0 \
                or indptr[-1] != len(data) or (np.diff(indptr) < 0).any() \
                or (len(indices) and (indices.min() < 0 or indices.max() >= R)):
            raise ValueError("the entry's bounce operator does not fit the receivers")
        blocks.append(Sparse(indptr, indices, data, (n, R)))
    contacts = None
    if "contacts.rays" in arrays:
        got = {f: arrays[f"contacts.{f}"] for f in _CONTACT_FIELDS}
        n = len(got["receiver"])
        if any(a.dtype != dt or a.shape != (n,) + sh for a, (dt, sh) in
               ((got[f], _CONTACT_FIELDS[f]) for f in _CONTACT_FIELDS)) \
                or (n and (got["receiver"].min() < 0 or got["receiver"].max() >= R or got["corners"].min() < 0
                           or got["corners"].max() >= topo.corners)):
            raise ValueError("the entry's contact records do not fit the receivers")
        contacts = ContactHits(**got, rays=int(arrays["contacts.rays"][0]))
    return Gather(RowBlocks(blocks, (R, R)), back, contacts)


@dataclass(eq=False)
class Gather:
    """One traced configuration's bounce operator: W (receivers × receivers, as row blocks)
    and each receiver's share of rays that hit back faces."""

    W: RowBlocks
    back: np.ndarray  # (R,) float32
    contacts: ContactHits | None = None

    @property
    def buried(self) -> np.ndarray:
        return self.back > BURIED_SHARE


def element_albedo(topo: Topology, corner_rho: np.ndarray) -> np.ndarray:
    """ρ (R, 3) of each receiver element: the mean of its corners' (C, 3) albedo (a textured
    albedo differs between the corners of one vertex only across a UV seam)."""
    n = np.bincount(topo.corner_element, minlength=topo.receivers).astype(np.float64)
    s = np.stack([np.bincount(topo.corner_element, corner_rho[:, c], minlength=topo.receivers) for c in range(3)], 1)
    return (s / np.maximum(n, 1)[:, None]).astype(np.float32)


def corner_albedo(mesh, material, working: str) -> np.ndarray:
    """ρ (nfv, 3) float32 of each face-vertex corner of ``mesh``, in ``working``."""
    from stages.geometry.mesh import face_varying_map
    from stages.images import color
    from stages.looks.graph import constant_material

    material = constant_material() if material is None else material
    albedo = np.asarray(material.albedo, np.float64)
    if not color.is_identity(material.albedo_color_space, working):
        albedo = color.to_working(albedo, material.albedo_color_space, working)
    nfv = len(mesh.face_indices)
    if material.albedo_interpolation == "constant" or albedo.ndim == 1:
        return np.broadcast_to(albedo.reshape(-1)[:3].astype(np.float32), (nfv, 3)).copy()
    emap = face_varying_map(material.albedo_interpolation, mesh.face_counts, mesh.face_indices)
    return albedo[emap].astype(np.float32)


@dataclass(eq=False)
class Bounced:
    """The indirect E per mesh (T, n, 3) float32, per traced time; the bounces taken, the
    last bounce's share of the total, and per traced time the plan ``(bounces, tail)`` that
    made it (:func:`apply_plan` repeats it on other light, such as transfer vectors)."""

    indirect: list
    bounces: int
    residual: float
    plans: list
    capped: bool = False


def _bounce_sum(W, E0: np.ndarray, rho: np.ndarray, cap: int, auto: bool, first: np.ndarray | None = None):
    """(Σ of up to ``cap`` bounces of E0 (R, 3), bounces taken, tail factor, last share);
    ``first`` (R, 3) added to the first bounce (:func:`interreflect`)."""
    Eb, total = E0, np.zeros_like(E0)
    base = float(E0.sum())
    b, before, residual, tail = 0, base, 0.0, 0.0
    while b < cap:
        Eb = W.apply(rho * Eb)
        if b == 0 and first is not None:
            Eb = np.maximum(Eb + first, 0.0)
        total += Eb
        b += 1
        added = float(Eb.sum())
        residual = added / max(base + float(total.sum()), 1e-300)
        if auto and residual < AUTO_SHARE:
            # The bounces decay geometrically once their shape settles (the ratio is W's
            # leading eigenvalue times ρ): the bounces left sum to E_b r/(1 - r).
            r = added / before if before > 0 else 0.0
            if 0.0 < r < 1.0:
                tail = r / (1.0 - r)
                total += Eb * tail
            break
        before = added
    return total, b, tail, residual


def interreflect(topo: Topology, gathers: list, direct: list, rho: np.ndarray, bounces,
                 first: list | None = None) -> Bounced:
    """Sum the bounces of ``direct`` (per mesh (T, n, 3) E of the first bounce's source, per
    traced time ``gathers[t]``) with corner albedo ``rho`` (C, 3): ``bounces`` of them, or
    for ``"auto"`` until the last adds less than :data:`AUTO_SHARE` of the total (at most
    :data:`MAX_BOUNCES`), the bounces not taken added as their geometric tail. ``first``:
    per traced time a correction (R, 3) or None added to the first bounce (the sun's own
    shadow at the contact hits, ``stages.lighting.shade``), carried by the later bounces."""
    T, R = len(gathers), topo.receivers
    out = [np.zeros((T, d.shape[1], 3), np.float32) for d in direct]
    auto = bounces == "auto"
    cap = MAX_BOUNCES if auto else int(bounces)
    taken, residual, capped, plans = 0, 0.0, False, []
    for t, g in enumerate(gathers):
        E0 = np.concatenate([d[t] for d in direct], axis=0).astype(np.float64) if direct else np.zeros((R, 3))
        total, b, tail, res = _bounce_sum(g.W, E0, rho, cap, auto, None if first is None else first[t])
        capped |= auto and b == cap and tail == 0.0
        residual = max(residual, res)
        taken = max(taken, b)
        plans.append((b, tail))
        for i, _ in enumerate(direct):
            out[i][t] = total[topo.element_offsets[i]:topo.element_offsets[i + 1]]
    return Bounced(out, taken, residual, plans, capped)


def apply_plan(topo: Topology, gathers: list, plans: list, direct: list, rho: np.ndarray) -> list:
    """The bounces of ``plans`` (from :func:`interreflect`) applied to other light: ``direct``
    per mesh (T, n, k) (k columns, each lit through the same ρ channel ``rho`` (C,)) -> the
    indirect part per mesh (T, n, k) float32. Linear: the same operator as E's bounces, so
    transfer vectors bounced so relight to the bounced E."""
    out = [np.zeros(d.shape, np.float32) for d in direct]
    rho3 = np.repeat(rho[:, None], 3, axis=1)  # (R, 3): one channel's albedo per receiver
    for t, (g, (b, tail)) in enumerate(zip(gathers, plans)):
        X = np.concatenate([d[t] for d in direct], axis=0).astype(np.float64)
        k = X.shape[1]
        for j in range(0, k, 3):
            cols = X[:, j:j + 3]
            pad = np.zeros((len(X), 3))
            pad[:, :cols.shape[1]] = cols
            total = np.zeros_like(pad)
            Eb = pad
            for _ in range(b):
                Eb = g.W.apply(rho3 * Eb)
                total += Eb
            total += Eb * tail
            for i in range(len(direct)):
                a, z = topo.element_offsets[i], topo.element_offsets[i + 1]
                out[i][t][:, j:j + 3] = total[a:z, :cols.shape[1]]
    return out


@dataclass(eq=False)
class Fill:
    """How ``mesh``'s buried receivers are filled (:func:`fill_operator`): the receivers
    ``rows`` (f,) and their (f, n) averages of the unburied receivers they share a face with."""

    rows: np.ndarray
    W: Sparse

    def apply(self, E: np.ndarray) -> None:
        """Fill, in place, the rows of ``E`` (n, k)."""
        E[self.rows] = self.W.apply(E).astype(E.dtype)


def fill_operator(mesh, buried: np.ndarray) -> Fill | None:
    """The :class:`Fill` of ``buried`` (n,) receivers of ``mesh``: each buried receiver that
    shares a face with unburied ones gets the mean, over its faces, of each face's unburied
    receivers' mean; None where none is buried or none can be filled."""
    if not buried.any():
        return None
    emap = element_map(mesh)
    counts = np.asarray(mesh.face_counts, np.int64)
    starts = np.cumsum(counts) - counts
    face = np.repeat(np.arange(len(counts)), counts)
    good = ~buried[emap]
    cnt = np.bincount(face[good], minlength=len(counts))
    sel = np.nonzero(buried[emap] & (cnt > 0)[face])[0]  # a buried receiver's corners on faces with good ones
    if not len(sel):
        return None
    n = len(buried)
    ecnt = np.bincount(emap[sel], minlength=n)
    f = face[sel]
    rep = np.repeat(np.arange(len(sel)), counts[f])
    j = starts[f][rep] + (np.arange(len(rep)) - np.repeat(np.cumsum(counts[f]) - counts[f], counts[f]))
    use = good[j]
    rep, j = rep[use], j[use]
    e = emap[sel][rep]
    w = 1.0 / (ecnt[e] * cnt[face[j]])
    rows = unique_keys(emap[sel])[0]
    local = np.searchsorted(rows, e)
    return Fill(rows, Sparse.from_entries(local, emap[j], w, (len(rows), n)))


def world_element_normals(meshes, index_of) -> np.ndarray:
    """Every receiver's unit world shading normal (R, 3) at its time index ``index_of(mesh)``."""
    out = [world_normals(m.local_normals[index_of(m)], m.l2w[index_of(m)])[0] for m in meshes]
    return np.concatenate(out) if out else np.zeros((0, 3))
