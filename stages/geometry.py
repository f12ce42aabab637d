"""Mesh arithmetic shared by the stages: primvar element maps, normals, triangles, times.

Conventions (docs/conventions.md): USD row vectors (``p_world = p_local · L2W``), normals
by the inverse transpose of L2W, faces wound right-handed unless ``orientation`` says
leftHanded, polygons fanned from their first vertex.
"""

from __future__ import annotations

import numpy as np


def element_count(interpolation: str, n_points: int, face_counts: np.ndarray) -> int:
    """Number of primvar elements a mesh needs for ``interpolation``.

    >>> element_count("faceVarying", 4, np.array([3, 3]))
    6
    """
    return {
        "constant": 1,
        "uniform": len(face_counts),
        "vertex": n_points,
        "varying": n_points,
        "faceVarying": int(face_counts.sum()),
    }[interpolation]


def face_varying_map(interpolation: str, face_counts: np.ndarray, face_indices: np.ndarray) -> np.ndarray:
    """For each face-vertex, the index of the element a primvar of ``interpolation`` uses."""
    if interpolation in ("vertex", "varying"):
        return face_indices
    if interpolation == "faceVarying":
        return np.arange(face_indices.size)
    if interpolation == "uniform":
        return np.repeat(np.arange(face_counts.size), face_counts)
    return np.zeros(face_indices.size, dtype=np.int64)  # constant


def world_normals(local: np.ndarray, l2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit world normals (n, 3) and a mask of the zero-length (or non-finite) ones, which
    are set to +Y (any direction: callers give them no light)."""
    m = np.asarray(l2w, dtype=np.float64)[:3, :3]
    n = local @ np.linalg.inv(m).T
    length = np.linalg.norm(n, axis=1, keepdims=True)
    bad = (length[:, 0] <= 1e-30) | ~np.isfinite(length[:, 0])
    n = np.divide(n, length, out=np.zeros_like(n), where=~bad[:, None])
    n[bad] = (0.0, 1.0, 0.0)
    return n, bad


def fan_triangles(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fan triangulation of polygons: (i0, i1, i2) point indices per triangle and the face
    each triangle comes from."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    face_of_tri = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    s = starts[face_of_tri]
    return indices[s], indices[s + k], indices[s + k + 1], face_of_tri


def smooth_normals(points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unit; zero where a vertex touches no area).

    Each polygon is fanned from its first vertex; the unnormalised cross products
    (twice the triangle areas) are summed onto the vertices, right-handed winding.

    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.]])
    >>> smooth_normals(pts, np.array([3]), np.array([0, 1, 2])).tolist()[0]
    [0.0, 0.0, 1.0]
    """
    i0, i1, i2, _ = fan_triangles(counts, indices)
    fn = np.cross(points[i1] - points[i0], points[i2] - points[i0])
    out = np.zeros_like(points)
    for corner in (i0, i1, i2):
        for c in range(3):
            out[:, c] += np.bincount(corner, weights=fn[:, c], minlength=len(points))
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)


def triangulate(face_counts: np.ndarray) -> np.ndarray:
    """Fan triangulation over face-vertex (corner) indices: (n_tri, 3)."""
    corners = np.arange(int(np.sum(face_counts)))
    i0, i1, i2, _ = fan_triangles(face_counts, corners)
    return np.stack([i0, i1, i2], axis=1)


def first_time(meshes):
    """The first output time of ``meshes``: their earliest time sample, None if all are static."""
    return min((t for m in meshes for t in m.times if t is not None), default=None)


def time_index(times: list, time) -> int:
    """Index of ``time`` in an output-time list; 0 (the one value) for static data."""
    return times.index(time) if time in times else 0


def world_points(mesh, k: int = 0) -> np.ndarray:
    """World positions (n_points, 3) of a ``scene.MeshData`` at its time index ``k``."""
    l2w = np.asarray(mesh.l2w[k], dtype=np.float64)
    return np.asarray(mesh.local_points[k], dtype=np.float64) @ l2w[:3, :3] + l2w[3, :3]
