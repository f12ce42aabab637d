"""Bounce sources on large triangles: a finer sampling of E where the receivers are sparse.

A bounce reads E at the hit triangle's corners. On a coarse mesh (a Cornell box's walls are
one quad each) E varies across a face far more than the blend of its corners — the corners
sit where walls meet, in each other's shadow — so the bounced light from corners alone is
biased low. Every triangle whose longest world edge exceeds ``target`` is therefore given
its own grid of *source points* at the barycentrics (i/k, j/k), i + j <= k, with k the
edge over ``target`` (at most :data:`MAX_LEVEL`): a hidden mesh per lit mesh (vertex
normals and albedo interpolated from the triangle's corners) whose points are traced,
shadowed and shaded like receivers and take part in the bounces, but are never written.
A ray that hits such a triangle reads E from the grid's sub-triangle it lands in
(:func:`stages.kernels.native.gather_rows`); other triangles read their corners as before.

The grid of level k has (k+1)(k+2)/2 points, ``p(i, j)`` at index ``j(k+1) - j(j-1)/2 + i``,
and k² sub-triangles listed row by row: in row j, for i = 0 .. k-1-j, the lower one
``p(i,j), p(i+1,j), p(i,j+1)`` and then, while i + j <= k-2, the upper one
``p(i+1,j+1), p(i,j+1), p(i+1,j)`` — sub-triangle ``2jk - j² + 2i (+1 for the upper)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from stages.geometry.mesh import column_bounds, element_map, fan_triangles, row_norms, world_points

#: The finest grid a triangle gets (2145 points, 4096 sub-triangles).
MAX_LEVEL = 64
#: A triangle is refined when its longest edge exceeds this share of the scene's diagonal.
#: Finer grids resolve the light a sunlit floor throws on a box standing on it (the
#: CornellBox's bias against the path tracer falls with the spacing; commit messages have
#: the figures).
TARGET_SHARE = 1.0 / 48
#: The source points a scene may get at most, beside its receivers: past it the spacing
#: grows (:func:`scene_sources`) so that a scene of many large triangles is not flooded.
MAX_SOURCES = 200_000


@dataclass(eq=False)
class Sources:
    """One lit mesh's hidden source mesh and how it maps back: per source point its parent
    mesh's face-vertex corners (n, 3) and barycentrics (n, 3); per triangle of the parent
    (fan order) its grid level (1: not refined) and the first corner of its sub-triangles
    within the source mesh (-1: not refined)."""

    mesh: object
    parent_corners: np.ndarray
    bary: np.ndarray
    level: np.ndarray
    sub_corner: np.ndarray


def _grid(k: int) -> tuple[np.ndarray, np.ndarray]:
    """(barycentrics (n, 3) of the level-k grid's points, its sub-triangles (k², 3) as
    point indices), in the module docstring's order."""
    idx = lambda i, j: j * (k + 1) - j * (j - 1) // 2 + i  # noqa: E731
    pts = [(1 - (i + j) / k, i / k, j / k) for j in range(k + 1) for i in range(k + 1 - j)]
    tris = []
    for j in range(k):
        for i in range(k - j):
            tris.append((idx(i, j), idx(i + 1, j), idx(i, j + 1)))
            if i + j <= k - 2:
                tris.append((idx(i + 1, j + 1), idx(i, j + 1), idx(i + 1, j)))
    return np.array(pts), np.array(tris, np.int64)


def _longest_edges(mesh, P: np.ndarray | None = None) -> np.ndarray:
    """Each fan triangle's longest world edge at the mesh's first time (F,) (``P``: its world
    points then, if known)."""
    i0, i1, i2, _ = fan_triangles(mesh.face_counts, mesh.face_indices)
    P = world_points(mesh, 0) if P is None else P
    if not len(i0):
        return np.zeros(0)
    a, b, c = (np.take(P, i, axis=0) for i in (i0, i1, i2))  # (take: faster than fancy indexing)
    return np.maximum(np.maximum(row_norms(a - b), row_norms(b - c)), row_norms(c - a))


def _levels(edge: np.ndarray, target: float) -> np.ndarray:
    # (an edge of exactly k targets, up to rounding, gets level k, not k + 1)
    level = np.clip(np.ceil(edge / max(target, 1e-300) * (1 - 1e-9)), 1, MAX_LEVEL).astype(np.int32)
    level[~np.isfinite(edge)] = 1
    return level


def scene_sources(meshes) -> list:
    """Every receiver mesh's :class:`Sources` (or None) at :data:`TARGET_SHARE` of the scene's
    diagonal, the spacing widened until the scene has at most :data:`MAX_SOURCES` points."""
    world = [world_points(m, 0) for m in meshes]
    target = scene_target(meshes, world)
    edges = [_longest_edges(m, P) for m, P in zip(meshes, world)]
    for _ in range(32):
        points = sum(int(((k + 1) * (k + 2) // 2)[k > 1].sum()) for k in (_levels(e, target).astype(np.int64)
                                                                        for e in edges))
        if points <= MAX_SOURCES:
            break
        target *= max(1.05, np.sqrt(points / MAX_SOURCES))
    return [sources_for(m, target, e) for m, e in zip(meshes, edges)]


def sources_for(mesh, target: float, edge: np.ndarray | None = None) -> Sources | None:
    """The :class:`Sources` of ``mesh`` (a receiver mesh) for triangles longer than
    ``target`` (world units, at its first time; ``edge``: their longest edges if known); None
    when none is."""
    nfv = len(mesh.face_indices)
    c0, c1, c2, _ = fan_triangles(mesh.face_counts, np.arange(nfv))
    level = _levels(_longest_edges(mesh) if edge is None else edge, target)
    refined = np.nonzero(level > 1)[0]
    if not len(refined):
        return None
    emap = element_map(mesh)
    # each refined triangle's grid in triangle order: its points, then its sub-triangles' corners
    lv = level[refined].astype(np.int64)
    n_b, n_c = (lv + 1) * (lv + 2) // 2, 3 * lv * lv
    p0, k0 = np.cumsum(n_b) - n_b, np.cumsum(n_c) - n_c
    sub_corner = np.full(len(level), -1, np.int64)
    sub_corner[refined] = k0
    bary = np.empty((int(n_b.sum()), 3))
    parents = np.empty((len(bary), 3), np.int64)
    faces = np.empty(int(n_c.sum()), np.int64)
    corners = np.stack([c0[refined], c1[refined], c2[refined]], axis=1)
    for k in np.unique(lv):  # one grid size at a time, its triangles at once
        b, tri = _grid(int(k))
        at = np.nonzero(lv == k)[0]
        rows = (p0[at][:, None] + np.arange(len(b))).ravel()
        bary[rows] = np.tile(b, (len(at), 1))
        parents[rows] = np.repeat(corners[at], len(b), axis=0)
        faces[(k0[at][:, None] + np.arange(tri.size)).ravel()] = (tri.ravel()[None] + p0[at][:, None]).ravel()
    point_of = np.asarray(mesh.face_indices)[parents]  # (n, 3) parent points
    local_points, local_normals = [], []
    for k in range(len(mesh.times)):
        lp = np.asarray(mesh.local_points[k] if k < len(mesh.local_points) else mesh.local_points[0], np.float64)
        local_points.append(np.einsum("nc,ncd->nd", bary, lp[point_of]))
        ln = np.asarray(mesh.local_normals[k], np.float64)[emap[parents]]
        n = np.einsum("nc,ncd->nd", bary, ln)
        local_normals.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300))
    src = dataclasses.replace(
        mesh, path=mesh.path + "#bounceSources", geometry_key=f"{mesh.geometry_key}#sources",
        face_counts=np.full(len(faces) // 3, 3, np.int64), face_indices=faces, n_points=len(bary),
        normals_interpolation="vertex", normal_indices=None, local_normals=local_normals,
        local_points=local_points, instance_roots=[], gprim=None, repaired_normals=0, zero_normals=0)
    return Sources(src, parents, bary, level, sub_corner)


def scene_target(meshes, points: list | None = None) -> float:
    """:data:`TARGET_SHARE` of the lit meshes' bounding-box diagonal at their first time
    (``points``: their world points then, if known)."""
    points = [world_points(m, 0) for m in meshes] if points is None else points
    P = [p for m, p in zip(meshes, points) if m.n_points]
    if not P:
        return np.inf
    bounds = [column_bounds(p) for p in P]
    lo, hi = np.min([b[0] for b in bounds], axis=0), np.max([b[1] for b in bounds], axis=0)
    return float(np.linalg.norm(hi - lo)) * TARGET_SHARE


def source_albedo(src: Sources, parent_rho: np.ndarray) -> np.ndarray:
    """ρ (corners, 3) of the source mesh's corners from its parent's corner albedo (nfv, 3)."""
    point_rho = np.einsum("nc,ncd->nd", src.bary, parent_rho[src.parent_corners])
    return point_rho[src.mesh.face_indices].astype(np.float32)
