"""Interreflection: light bouncing between diffuse surfaces, per receiver (docs/occlusion.md,
"Bounces").

The visibility rays are closest-hit queries when bounces are asked for: each receiver's
K cosine-weighted rays (pdf cos θ / π) record the triangle they hit and the hit's
barycentrics. A diffuse surface of albedo ρ lit by E sends ρ/π · E back along every ray,
so the irradiance a bounce adds at receiver r is the estimator

    E_{b+1}(r) = (π/K) Σ_{rays k of r that hit a front face} ρ(h_k)/π · E_b(h_k)
               = (1/K) Σ_k Σ_{corners c of the hit triangle} β_c(h_k) · ρ_c E_b(c)

with ρ E (the radiosity, up to π) interpolated over the hit triangle's corners by the
barycentrics β. Geometry alone fixes the sparse matrix W[r, c] = (1/K) Σ_k β_c(h_k)
(receivers × face-vertex corners), so it is traced and cached once and relighting or a
material change costs only the products: each bounce is ``E_{b+1} = W (ρ ⊙ E_b[corner])``
applied to the **previous bounce only** (the D3DX PRT engine's ``ComputeBounce``
semantics; adding the running sum each pass would count light twice), summed into the
indirect part. Iterated, never solved (Sloan, Kautz, Snyder 2002, §6).

Conventions: a ray that hits a back face (the side the mesh's shading normals point
away from) brings nothing — the light on that side is not computed, as for a one-sided
surface in Mitsuba; a receiver most of whose rays hit back faces is *buried* inside
geometry: its E is filled from the receivers it shares a face with. ρ is each corner's
diffuse albedo (textured albedo at the corner, ``(1 − metallic)`` already folded in, as
the radiance primvar uses), in the working space, channel by channel.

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

from stages.geometry.mesh import element_map, fan_triangles, world_normals

#: ``--bounces auto`` stops when the last bounce added less than this share of the total E
#: (summed over every receiver and channel), or at :data:`MAX_BOUNCES`.
AUTO_SHARE = 1e-3
MAX_BOUNCES = 64
#: A receiver whose rays hit back faces more often than this is buried inside geometry.
BURIED_SHARE = 0.5
#: Bump when W changes for the same rays: part of the visibility cache key.
GATHER_VERSION = 1


@dataclass(eq=False)
class Topology:
    """The corners of every receiver mesh in one global numbering: per triangle (in
    :func:`stages.geometry.rays.world_triangles` order) its three face-vertex corners, and
    per corner the receiver element it belongs to."""

    tri_corners: np.ndarray  # (F, 3) int64 global corner indices
    corner_element: np.ndarray  # (C,) int64 global receiver element of each corner
    element_offsets: np.ndarray  # (M + 1,) start of each mesh's receivers
    corner_offsets: np.ndarray  # (M + 1,) start of each mesh's corners

    @property
    def receivers(self) -> int:
        return int(self.element_offsets[-1])

    @property
    def corners(self) -> int:
        return int(self.corner_offsets[-1])


def topology(meshes) -> Topology:
    """:class:`Topology` of ``meshes`` (receiver meshes, one element per position)."""
    tris, corner_el, e_off, c_off = [], [], [0], [0]
    for m in meshes:
        nfv = len(m.face_indices)
        i0, i1, i2, _ = fan_triangles(m.face_counts, np.arange(nfv))
        tris.append(np.stack([i0, i1, i2], axis=1).astype(np.int64) + c_off[-1])
        corner_el.append(element_map(m).astype(np.int64) + e_off[-1])
        e_off.append(e_off[-1] + len(m.local_normals[0]))
        c_off.append(c_off[-1] + nfv)
    cat = lambda a, shape: np.concatenate(a) if a else np.zeros(shape, np.int64)  # noqa: E731
    return Topology(cat(tris, (0, 3)), cat(corner_el, (0,)), np.array(e_off), np.array(c_off))


def triangle_normals(verts: np.ndarray, tris: np.ndarray, topo: Topology, normals: np.ndarray) -> np.ndarray:
    """Each triangle's unit normal (F, 3) float32, turned to the side its corners' shading
    normals ``normals`` (R, 3) point to: a ray with ``D · n > 0`` hits its back."""
    p = verts.astype(np.float64)
    n = np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])
    side = normals[topo.corner_element[topo.tri_corners]].sum(axis=1)
    n *= np.where((n * side).sum(axis=1) < 0, -1.0, 1.0)[:, None]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return n.astype(np.float32)


def gather_rows(prim: np.ndarray, u: np.ndarray, v: np.ndarray, D: np.ndarray, K: int, topo: Topology,
                tri_normal: np.ndarray, rows: int):
    """One batch of ``rows`` receivers' K rays each (receiver-major) -> (their rows of W as a
    CSR matrix (rows, C) float32, back-face hits per receiver (rows,))."""
    import scipy.sparse as sp

    hit = np.nonzero(prim >= 0)[0]
    p = prim[hit]
    back = (np.einsum("ij,ij->i", D[hit], tri_normal[p]) > 0)
    back_count = np.bincount(hit[back] // K, minlength=rows)
    front = hit[~back]
    p = prim[front]
    r = front // K
    uu, vv = u[front].astype(np.float32), v[front].astype(np.float32)
    w = np.stack([1.0 - uu - vv, uu, vv], axis=1) / np.float32(K)
    W = sp.csr_matrix((w.ravel(), (np.repeat(r, 3), topo.tri_corners[p].ravel())), shape=(rows, topo.corners),
                      dtype=np.float32)
    W.sum_duplicates()
    return W, back_count


@dataclass(eq=False)
class Gather:
    """One traced configuration's bounce operator: W (receivers × corners) float32 CSR and
    each receiver's share of rays that hit back faces."""

    W: object  # scipy.sparse.csr_matrix
    back: np.ndarray  # (R,) float32

    @property
    def buried(self) -> np.ndarray:
        return self.back > BURIED_SHARE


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
    last bounce's share of the total, the buried receivers filled."""

    indirect: list
    bounces: int
    residual: float
    buried: int
    capped: bool = False


def interreflect(topo: Topology, gathers: list, direct: list, rho: np.ndarray, bounces) -> Bounced:
    """Sum the bounces of ``direct`` (per mesh (T, n, 3) E of the first bounce's source, per
    traced time ``gathers[t]``) with corner albedo ``rho`` (C, 3): ``bounces`` of them, or
    for ``"auto"`` until the last adds less than :data:`AUTO_SHARE` of the total (at most
    :data:`MAX_BOUNCES`)."""
    T = len(gathers)
    R = topo.receivers
    out = [np.zeros((T, d.shape[1], 3), np.float32) for d in direct]
    auto = bounces == "auto"
    cap = MAX_BOUNCES if auto else int(bounces)
    taken, residual, capped = 0, 0.0, False
    ce = topo.corner_element
    for t, g in enumerate(gathers):
        E0 = np.concatenate([d[t] for d in direct], axis=0).astype(np.float64) if direct else np.zeros((R, 3))
        Eb, total_ind = E0, np.zeros_like(E0)
        base = float(E0.sum())
        b = 0
        while b < cap:
            Eb = np.asarray(g.W @ (rho * Eb[ce]), np.float64)
            total_ind += Eb
            b += 1
            added = float(Eb.sum())
            residual = added / max(base + float(total_ind.sum()), 1e-300)
            if auto and residual < AUTO_SHARE:
                break
        else:
            capped = auto and cap > 0
        taken = max(taken, b)
        for i, _ in enumerate(direct):
            a, z = topo.element_offsets[i], topo.element_offsets[i + 1]
            out[i][t] = total_ind[a:z]
    return Bounced(out, taken, residual, 0, capped)


def fill_buried(mesh, E: np.ndarray, buried: np.ndarray) -> int:
    """Replace, in place, the E (n, 3) of ``buried`` (n,) receivers of ``mesh`` with the mean
    of the unburied receivers they share a face with; how many were filled."""
    if not buried.any():
        return 0
    emap = element_map(mesh)
    face = np.repeat(np.arange(len(mesh.face_counts)), mesh.face_counts)
    good = ~buried[emap]
    nf = len(mesh.face_counts)
    cnt = np.bincount(face[good], minlength=nf).astype(np.float64)
    sums = np.stack([np.bincount(face[good], E[emap[good], c], minlength=nf) for c in range(3)], axis=1)
    face_mean = sums / np.maximum(cnt, 1)[:, None]
    has = cnt > 0
    sel = buried[emap] & has[face]
    n_el = len(E)
    ecnt = np.bincount(emap[sel], minlength=n_el).astype(np.float64)
    esum = np.stack([np.bincount(emap[sel], face_mean[face[sel], c], minlength=n_el) for c in range(3)], axis=1)
    fill = buried & (ecnt > 0)
    E[fill] = (esum[fill] / ecnt[fill][:, None]).astype(E.dtype)
    return int(fill.sum())


def world_element_normals(meshes, index_of) -> np.ndarray:
    """Every receiver's unit world shading normal (R, 3) at its time index ``index_of(mesh)``."""
    out = [world_normals(m.local_normals[index_of(m)], m.l2w[index_of(m)])[0] for m in meshes]
    return np.concatenate(out) if out else np.zeros((0, 3))
