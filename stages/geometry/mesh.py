"""Mesh arithmetic shared by the stages: primvar element maps, normals, triangles, times.

Conventions (docs/conventions.md): USD row vectors (``p_world = p_local · L2W``), normals
by the inverse transpose of L2W, faces wound right-handed unless ``orientation`` says
leftHanded, polygons fanned from their first vertex.
"""

from __future__ import annotations

import numpy as np

from stages.common.memo import once_per_object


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


def row_norms(a: np.ndarray) -> np.ndarray:
    """Euclidean length of each row of (n, 3) ``a``: ``np.linalg.norm(a, axis=1)`` without
    its reduction over a short axis (about 15x slower). No rescaling: for
    coordinates and normals, whose squares do not overflow."""
    return np.sqrt(np.einsum("ij,ij->i", a, a))


def column_bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each column's minimum and maximum of (n, k) ``a`` (n > 0): ``a.min(axis=0)``,
    ``a.max(axis=0)``, a column at a time (numpy's reduction over a short row is about 10x
    slower on (n, 3) points)."""
    return (np.array([a[:, j].min() for j in range(a.shape[1])], a.dtype),
            np.array([a[:, j].max() for j in range(a.shape[1])], a.dtype))


def row_abs_max(a: np.ndarray) -> np.ndarray:
    """``np.abs(a).max(axis=1)`` of (n, 3) ``a`` as the columns' elementwise maxima (the same
    values, without the reduction over a short axis)."""
    return np.maximum(np.maximum(np.abs(a[:, 0]), np.abs(a[:, 1])), np.abs(a[:, 2]))


def world_normals(local: np.ndarray, l2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit world normals (n, 3) and a mask of the zero-length (or non-finite) ones, which
    are set to +Y (any direction: callers give them no light)."""
    m = np.asarray(l2w, dtype=np.float64)[:3, :3]
    n = local @ np.linalg.inv(m).T
    length = row_norms(n)[:, None]
    bad = (length[:, 0] <= 1e-30) | ~np.isfinite(length[:, 0])
    n = np.divide(n, length, out=np.zeros_like(n), where=~bad[:, None])
    n[bad] = (0.0, 1.0, 0.0)
    return n, bad


def fan_triangles(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fan triangulation of polygons: (i0, i1, i2) point indices per triangle and the face
    each triangle comes from. A mesh of one polygon size (all quads, all triangles: most
    meshes) is a reshape; mixed sizes take the general path."""
    counts = np.asarray(counts)
    if counts.size and counts.min() == counts.max():
        c = int(counts[0])
        corners = np.asarray(indices).reshape(-1, c)
        if c == 3:
            return corners[:, 0].copy(), corners[:, 1].copy(), corners[:, 2].copy(), np.arange(len(counts))
        return (np.repeat(corners[:, 0], c - 2), corners[:, 1:-1].ravel(), corners[:, 2:].ravel(),
                np.repeat(np.arange(len(counts)), c - 2))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    face_of_tri = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    s = np.take(starts, face_of_tri)
    return np.take(indices, s), np.take(indices, s + k), np.take(indices, s + k + 1), face_of_tri


def _fan_cross(points: np.ndarray, i0: np.ndarray, i1: np.ndarray, i2: np.ndarray) -> list[np.ndarray]:
    """The fan triangles' unnormalised normals ``(p1 - p0) x (p2 - p0)`` (twice their area
    vectors), as three component arrays: per-component gathers and products in blocks
    that stay in cache, over the cores (np.cross and row gathers on millions of
    triangles cost 5-10x more: every temporary of theirs goes through memory)."""
    from stages.common.threads import in_threads, split_among_cores

    P = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)
    m = len(i0)
    out = [np.empty(m) for _ in range(3)]
    block = 1 << 15

    def run(starts):
        for s0 in starts:
            t = slice(s0, min(m, s0 + block))
            j0, j1, j2 = i0[t], i1[t], i2[t]
            a, b = [], []
            for c in range(3):
                p0 = np.take(P[c], j0)
                a.append(np.take(P[c], j1) - p0)
                b.append(np.take(P[c], j2) - p0)
            np.subtract(a[1] * b[2], a[2] * b[1], out=out[0][t])
            np.subtract(a[2] * b[0], a[0] * b[2], out=out[1][t])
            np.subtract(a[0] * b[1], a[1] * b[0], out=out[2][t])

    in_threads(run, split_among_cores(list(range(0, m, block))))
    return out


def _unit_rows(out: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length; zero rows stay zero."""
    norm = row_norms(out)
    zero = ~(norm > 0)
    norm[zero] = 1.0
    out /= norm[:, None]
    out[zero] = 0.0
    return out


def smooth_normals(points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unit; zero where a vertex touches no area), (n, 3) float64.

    Each polygon is fanned from its first vertex; the unnormalised cross products
    (twice the triangle areas) are summed onto the vertices, right-handed winding. One
    compiled pass (:func:`stages.kernels.native.fan_normals`, about 10x the numpy gathers and bincounts it
    replaced). Counts that do not add up to the indices, or
    an index outside the points, raise ValueError.

    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.]])
    >>> smooth_normals(pts, np.array([3]), np.array([0, 1, 2])).tolist()[0]
    [0.0, 0.0, 1.0]
    """
    from stages.kernels import native

    P = np.ascontiguousarray(points, dtype=np.float64)
    out = np.empty_like(P)
    native.fan_normals(P, _indices(counts), _indices(indices), out)  # one pass over the faces, compiled
    return out


def _indices(a) -> np.ndarray:
    """Integer indices as a contiguous int32 or int64 array (USD's int32 stays as it is)."""
    a = np.asarray(a)
    return np.ascontiguousarray(a if a.dtype in (np.int32, np.int64) else a.astype(np.int64))


def face_area_vectors(points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Each polygon's sum of its fan's cross products (twice its area vector for a planar
    polygon), right-handed, (n_faces, 3)."""
    i0, i1, i2, face = fan_triangles(counts, indices)
    fn = _fan_cross(points, i0, i1, i2)
    return np.stack([np.bincount(face, weights=fn[c], minlength=len(counts)) for c in range(3)], axis=1)


def face_normals(points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Unit geometric normal of each polygon (the sum of its fan's cross products,
    right-handed; zero for a degenerate face), (n_faces, 3)."""
    return _unit_rows(face_area_vectors(points, counts, indices))


def largest_face_normals(points: np.ndarray, counts: np.ndarray, indices: np.ndarray,
                         only: np.ndarray | None = None) -> np.ndarray:
    """For each point, the unit geometric normal of the largest face that uses it (zero
    for a point no face with area uses), (n_points, 3). ``only`` (a mask over the points)
    limits the work to those points (the others get zero): the sort is over their corners
    alone (few points are repaired, so this is cheap)."""
    area_vec = face_area_vectors(points, counts, indices)
    area = row_norms(area_vec)
    corner_face = np.repeat(np.arange(len(counts)), counts)
    if only is not None:
        keep = np.nonzero(only[indices])[0]  # in corner order, so ties resolve as over all corners
        corner_face, indices = corner_face[keep], indices[keep]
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
    length = row_norms(normals) if len(normals) else np.zeros(0)
    bad = ~(length > 1e-30)  # NaN lengths are bad too
    if not bad.any() or interpolation == "constant":
        return normals, normal_indices, 0, 0
    if normal_indices is not None:
        if not bad[normal_indices].any():
            return normals, normal_indices, 0, 0
        normals, bad, normal_indices = normals[normal_indices], bad[normal_indices], None
    if interpolation in ("vertex", "varying"):
        geo = largest_face_normals(points, counts, indices, only=bad)
    elif interpolation == "uniform":
        geo = face_normals(points, counts, indices)
    else:  # faceVarying
        geo = face_normals(points, counts, indices)[np.repeat(np.arange(len(counts)), counts)]
    if left_handed:
        geo = -geo
    fixed = bad & (row_norms(geo) > 0)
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


def scene_times(meshes) -> list:
    """The times at which any mesh's geometry may change: their time samples, or [None]."""
    return sorted({t for m in meshes for t in m.times if t is not None}) or [None]


def time_index(times: list, time) -> int:
    """Index of ``time`` in an output-time list; 0 (the one value) for static data."""
    return times.index(time) if time in times else 0


def is_static(mesh) -> bool:
    """Whether a ``scene.MeshData``'s world geometry is the same at every one of its times
    (its points and transform never change)."""
    if len(mesh.l2w) <= 1 and len(mesh.local_points) <= 1:
        return True
    l0, p0 = np.asarray(mesh.l2w[0]), np.asarray(mesh.local_points[0])
    return all(np.array_equal(np.asarray(a), l0) for a in mesh.l2w) and \
        all(np.array_equal(np.asarray(p), p0) for p in mesh.local_points)


@once_per_object  # the refinement, the occluders, the receivers and the renderer ask for the same
def world_points(mesh, k: int = 0) -> np.ndarray:
    """World positions (n_points, 3) of a ``scene.MeshData`` at its time index ``k`` (made once
    per mesh object and time; a read-only array)."""
    l2w = np.asarray(mesh.l2w[k], dtype=np.float64)
    return np.asarray(mesh.local_points[k], dtype=np.float64) @ l2w[:3, :3] + l2w[3, :3]


def element_map(mesh) -> np.ndarray:
    """For each face-vertex of ``mesh`` (a ``scene.MeshData``), the index of its normal
    element (the irradiance primvar's element)."""
    emap = face_varying_map(mesh.normals_interpolation, mesh.face_counts, mesh.face_indices)
    return emap if mesh.normal_indices is None else mesh.normal_indices[emap]


#: Where an element's light is measured: this fraction of the way from its position to
#: the mean centroid of its faces. A vertex on an edge or in a corner, where another
#: surface meets it (a wall on the floor, a piece on the board), lies on that surface's
#: plane; moved this little into its own faces it lies above it, so rays from it neither
#: hit that plane at t = 0 nor start behind it (no acne, no leak). An element that is its
#: face's centroid already (uniform, or one faceVarying value per face) moves towards the
#: face's first corner instead: a foliage card's two crossing quads meet at their
#: centroids, where the other quad's plane would pass through the receiver. 1e-3 of a
#: face's size moves E by far less than any bake error.
INSET = 1e-3


def per_position(mesh):
    """``mesh`` (a ``scene.MeshData``) with one normal element per position, for lighting
    that varies over a surface (occlusion, probes): vertex normals stay as they are (indexed
    ones expanded to one per point); uniform, constant or faceVarying-indexed normals (one
    value shared by far-apart corners, such as a ground plane's single normal) become one
    faceVarying element per corner."""
    import dataclasses

    if mesh.normals_interpolation in ("vertex", "varying") and mesh.normal_indices is None:
        return mesh
    if mesh.normals_interpolation in ("vertex", "varying"):  # indexed per point: one element per point
        idx = np.asarray(mesh.normal_indices)
        return dataclasses.replace(mesh, normal_indices=None, local_normals=[np.asarray(n)[idx] for n in mesh.local_normals])
    if mesh.normals_interpolation == "faceVarying" and mesh.normal_indices is None:
        return mesh
    emap = element_map(mesh)
    return dataclasses.replace(mesh, normals_interpolation="faceVarying", normal_indices=None,
                               local_normals=[np.asarray(n)[emap] for n in mesh.local_normals])


def element_frames(mesh, k: int = 0, inset: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per normal element at time index ``k``: its world position (n, 3), how many corners use
    it (n,) (0: unused) and its unit geometric normal (n, 3) (:func:`element_positions`,
    :func:`element_geometric_normals`), in one compiled pass over the corners
    (:func:`stages.kernels.native.element_frames`)."""
    from stages.kernels import native

    n_el = len(mesh.local_normals[k])
    pos, count, area = np.empty((n_el, 3)), np.empty(n_el, np.int64), np.empty((n_el, 3))
    native.element_frames(np.ascontiguousarray(world_points(mesh, k)), np.ascontiguousarray(mesh.face_counts, np.int64),
                          np.ascontiguousarray(mesh.face_indices, np.int64),
                          np.ascontiguousarray(element_map(mesh), np.int64), float(inset), pos, count, area)
    det = np.linalg.det(np.asarray(mesh.l2w[k], dtype=np.float64)[:3, :3])
    if (mesh.orientation == "leftHanded") != (det < 0):
        area = -area
    return pos, count, _unit_rows(area)


def element_positions(mesh, k: int = 0, inset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World position of each normal element at time index ``k``: the mean of the corners
    that use it (the point for vertex interpolation, the corner for faceVarying, the
    centroid for uniform), moved ``inset`` of the way towards the mean centroid of the
    faces that use it (towards the first corner of the first face whose first corner it is,
    where it is that centroid already); and how many corners use it (0: unused)."""
    pos, count, _ = element_frames(mesh, k, inset)
    return pos, count


def element_geometric_normals(mesh, k: int = 0) -> np.ndarray:
    """Unit world-space geometric normal of each normal element at time index ``k``: the
    area-weighted sum of the normals of the faces that use it, wound as the mesh is (zero
    where those faces have no area)."""
    return element_frames(mesh, k)[2]


@once_per_object  # the shadows stage's penumbrae and the shade stage's rings ask for the same
def element_edges(mesh) -> tuple[np.ndarray, np.ndarray]:
    """The distinct pairs of normal elements that share a face edge of ``mesh``: (lo, hi)
    (e,) int64 each, lo < hi (made once per mesh object; read-only arrays)."""
    n = len(mesh.local_normals[0])
    emap = element_map(mesh)
    counts = np.asarray(mesh.face_counts, np.int64)
    starts = np.cumsum(counts) - counts
    nxt = np.arange(1, len(emap) + 1)  # each corner's next around its face: the face's first after its last
    used = counts > 0
    nxt[(starts + counts - 1)[used]] = starts[used]
    a, b = emap, emap[nxt]
    keep = a != b
    edge = np.sort(np.minimum(a[keep], b[keep]).astype(np.int64) * n + np.maximum(a[keep], b[keep]))
    if len(edge):  # distinct, ascending (a sort: several times faster than unique_keys' argsort)
        edge = edge[np.concatenate([[True], edge[1:] != edge[:-1]])]
    return edge // n, edge % n
