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


def face_normals(points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Unit geometric normal of each polygon (the sum of its fan's cross products,
    right-handed; zero for a degenerate face), (n_faces, 3)."""
    i0, i1, i2, face = fan_triangles(counts, indices)
    fn = np.cross(points[i1] - points[i0], points[i2] - points[i0])
    out = np.stack([np.bincount(face, weights=fn[:, c], minlength=len(counts)) for c in range(3)], axis=1)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)


def largest_face_normals(points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """For each point, the unit geometric normal of the largest face that uses it (zero
    for a point no face with area uses), (n_points, 3)."""
    i0, i1, i2, face = fan_triangles(counts, indices)
    fn = np.cross(points[i1] - points[i0], points[i2] - points[i0])
    area_vec = np.stack([np.bincount(face, weights=fn[:, c], minlength=len(counts)) for c in range(3)], axis=1)
    area = np.linalg.norm(area_vec, axis=1)
    corner_face = np.repeat(np.arange(len(counts)), counts)
    order = np.lexsort((area[corner_face], indices))  # by point, then by face area
    last = np.ones(len(order), bool)
    last[:-1] = indices[order][1:] != indices[order][:-1]
    pick = order[last]
    out = np.zeros((len(points), 3))
    f = corner_face[pick]
    out[indices[pick]] = np.divide(area_vec[f], area[f][:, None], out=np.zeros((len(f), 3)),
                                   where=area[f][:, None] > 0)
    return out


def repair_normals(normals: np.ndarray, normal_indices: np.ndarray | None, interpolation: str,
                   points: np.ndarray, counts: np.ndarray, indices: np.ndarray, left_handed: bool):
    """Normals with zero-length (or non-finite) entries, authored or computed (faces whose
    area-weighted sum cancels at a vertex): each such entry takes the geometric normal of
    its face (faceVarying, uniform) or of the largest face using the point (vertex,
    varying), wound as the mesh is. Indexed normals with a bad referenced value are
    flattened first. Returns (normals, indices, how many were replaced, how many stay zero:
    those whose faces have no area either, which cover no surface).

    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.]])
    >>> n, _, k, _ = repair_normals(np.zeros((3, 3)), None, "vertex", pts, np.array([3]), np.array([0, 1, 2]), False)
    >>> k, n[0].tolist()
    (3, [0.0, 0.0, 1.0])
    """
    length = np.linalg.norm(normals, axis=1) if len(normals) else np.zeros(0)
    bad = ~(length > 1e-30)  # NaN lengths are bad too
    if not bad.any() or interpolation == "constant":
        return normals, normal_indices, 0, 0
    if normal_indices is not None:
        if not bad[normal_indices].any():
            return normals, normal_indices, 0, 0
        normals, bad, normal_indices = normals[normal_indices], bad[normal_indices], None
    if interpolation in ("vertex", "varying"):
        geo = largest_face_normals(points, counts, indices)
    elif interpolation == "uniform":
        geo = face_normals(points, counts, indices)
    else:  # faceVarying
        geo = face_normals(points, counts, indices)[np.repeat(np.arange(len(counts)), counts)]
    if left_handed:
        geo = -geo
    fixed = bad & (np.linalg.norm(geo, axis=1) > 0)
    normals = normals.copy()
    normals[fixed] = geo[fixed]
    return normals, normal_indices, int(fixed.sum()), int((bad & ~fixed).sum())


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
