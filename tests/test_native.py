"""The compiled loops (stages/kernels/_native.c) against the numpy computations they replace, and
their checks: bad sizes, types and indices raise, never read or write out of bounds."""

from __future__ import annotations

import numpy as np
import pytest

from stages.geometry.mesh import fan_triangles, smooth_normals
from stages.kernels import native


def _fan_reference(points, counts, indices):
    """Area-weighted vertex normals the slow way: every fan triangle's cross product added
    onto its three vertices with np.add.at, then unit rows."""
    keep = counts >= 3
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    kept = np.concatenate([indices[s:s + c] for s, c in zip(starts[keep], counts[keep])]) if keep.any() else indices[:0]
    i0, i1, i2, _ = fan_triangles(counts[keep], kept)
    cross = np.cross(points[i1] - points[i0], points[i2] - points[i0])
    out = np.zeros_like(points)
    for i in (i0, i1, i2):
        np.add.at(out, i, cross)
    norm = np.linalg.norm(out, axis=1)
    return np.where(norm[:, None] > 0, out / np.where(norm > 0, norm, 1)[:, None], 0.0)


@pytest.mark.parametrize("dtype", [np.int32, np.int64])
def test_fan_normals_equal_the_numpy_sums(rng, dtype):
    """Random polygons of 0 to 8 corners (points, lines and empty faces add nothing), shared
    and unused points: equal to float64 rounding."""
    points = rng.normal(size=(400, 3))
    counts = rng.integers(0, 9, 2000)
    indices = rng.integers(0, 380, counts.sum())  # points 380.. are used by no face: normal 0
    got = smooth_normals(points, counts.astype(dtype), indices.astype(dtype))
    want = _fan_reference(points, counts, indices)
    assert got.shape == (400, 3) and got.dtype == np.float64
    assert np.abs(got - want).max() < 1e-12
    assert np.all(got[380:] == 0)
    assert np.allclose(np.linalg.norm(got[:380], axis=1), 1.0)


def test_fan_normals_of_an_octahedron_point_outwards():
    """A closed octahedron, wound right-handed: each vertex's four faces sum to its axis."""
    points = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
    faces = []
    for x in (0, 1):
        for y in (2, 3):
            for z in (4, 5):
                tri = [x, y, z]
                if np.linalg.det(points[tri]) < 0:  # outward: (p1 - p0) x (p2 - p0) along p0 + p1 + p2
                    tri = [x, z, y]
                faces += tri
    N = smooth_normals(points, np.full(8, 3), np.array(faces))
    assert np.allclose(N, points, atol=1e-15)


def test_fan_normals_reject_bad_topology(rng):
    points = rng.normal(size=(10, 3))
    out = np.empty_like(points)
    with pytest.raises(ValueError, match="do not add up"):
        native.fan_normals(points, np.array([3, 3]), np.arange(5), out)
    with pytest.raises(ValueError, match="do not add up"):
        native.fan_normals(points, np.array([3, -1, 3]), np.arange(5), out)
    with pytest.raises(ValueError, match="outside the points"):
        native.fan_normals(points, np.array([3]), np.array([0, 1, 10]), out)
    with pytest.raises(ValueError, match="outside the points"):
        native.fan_normals(points, np.array([3]), np.array([0, -1, 2]), out)
    with pytest.raises(TypeError, match="int32 or int64"):
        native.fan_normals(points, np.array([3.0]), np.arange(3), out)
    with pytest.raises(ValueError, match="like points"):
        native.fan_normals(points, np.array([3]), np.arange(3), out[:5])
    with pytest.raises(TypeError, match="points"):
        native.fan_normals(points.astype(np.float32), np.array([3]), np.arange(3), out)


def test_shade_rows_checks_sizes():
    n = 8
    local = np.ones((n, 3), np.float32)
    cells, base, inv = np.zeros((5 * 9, 16), np.float32), np.zeros(5, np.float32), np.ones(5, np.float32)
    E, Ed, bad = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, bool)
    A, s = np.eye(3, dtype=np.float32), np.ones(3, np.float32)
    native.shade_rows(local, A, cells, base, inv, s, s, True, E, Ed, bad, 0, n)  # 4 x 8 map: consistent
    assert np.all(E == 0) and not bad.any()
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.shade_rows(local, A, cells, base, inv, s, s, True, E, Ed, bad, 0, n + 1)
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.shade_rows(local, A, cells[:-1], base, inv, s, s, True, E, Ed, bad, 0, n)
    with pytest.raises(TypeError, match="Ed"):
        native.shade_rows(local, A, cells, base, inv, s, s, True, E, Ed.astype(np.float64), bad, 0, n)
    with pytest.raises(ValueError, match="read-only"):
        native.shade_rows(local, A, cells, base, inv, s, s, True, E, Ed, np.broadcast_to(bad, (n,)), 0, n)


def _dirichlet_reference(w: int, on_column: bool) -> np.ndarray:
    """D[k + 1, n], k = -1 .. w/2 + 1: sin(m πk/w) / sin(πk/w) with m = 2n + 1 (on a
    column) or 2n, summed directly as the window's cosines; column w/2 + 1 empty, w/2 + 2
    the whole circle."""
    half = w // 2
    k = np.arange(-1, half + 2)[:, None]
    D = np.zeros((len(k), half + 3))
    for n in range(half + 1):
        offsets = np.arange(-n, n + 1) if on_column else np.arange(-n, n) + 0.5  # the window's samples
        D[:, n] = np.cos(2 * np.pi * k[:, 0, None] * offsets[None, :] / w).sum(axis=1)
    D[1, half + 2] = w
    return D


@pytest.mark.parametrize("on_column", [True, False])
def test_dirichlet_spectra_equal_the_direct_sums(rng, on_column):
    """Random windows and factors, bands of every width (none, one row of an odd map, all),
    an odd frequency range: each K summed from cosines of the window's samples."""
    w, h_in, rows = 12, 9, 5
    F, N = w // 2 + 1, w // 2 + 3
    lo = np.array([0, 2, 4, 9, 3], dtype=np.int64)  # 4: the middle row alone; 9: no band
    n = rng.integers(0, N, (rows, h_in))
    half_a, b = rng.normal(size=(rows, h_in)), rng.normal(size=(rows, h_in))
    R = rng.normal(size=(h_in, F, 6))
    out = np.full((F, rows, 12), np.nan)
    native.dirichlet_spectra(w, on_column, lo, n, half_a, b, R, out, 0, F)
    D = _dirichlet_reference(w, on_column)
    want = np.zeros_like(out)
    for o in range(rows):
        for i in range(lo[o], h_in - lo[o]):
            K = half_a[o, i] * (D[:-2, n[o, i]] + D[2:, n[o, i]]) + b[o, i] * D[1:-1, n[o, i]]
            want[:, o, :6] += K[:, None] * R[i]
            want[:, o, 6:] += K[:, None] * R[h_in - 1 - i]
    assert np.abs(out - want).max() < 1e-12 * np.abs(want).max()
    part = np.full_like(out, np.nan)
    native.dirichlet_spectra(w, on_column, lo, n, half_a, b, R, part, 2, 5)  # 3 frequencies: a pair and one alone
    assert np.abs(part[2:5] - want[2:5]).max() < 1e-12 * np.abs(want).max() and np.isnan(part[:2]).all()


def test_dirichlet_spectra_check_their_inputs(rng):
    w, h_in, rows = 8, 6, 2
    F = w // 2 + 1
    lo, n = np.zeros(rows, np.int64), np.zeros((rows, h_in), np.int64)
    a, R, out = np.zeros((rows, h_in)), np.zeros((h_in, F, 6)), np.empty((F, rows, 12))
    native.dirichlet_spectra(w, True, lo, n, a, a, R, out, 0, F)
    with pytest.raises(ValueError, match="outside the table"):
        native.dirichlet_spectra(w, True, lo, n + w // 2 + 3, a, a, R, out, 0, F)
    with pytest.raises(ValueError, match="before row 0"):
        native.dirichlet_spectra(w, True, lo - 1, n, a, a, R, out, 0, F)
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.dirichlet_spectra(w + 2, True, lo, n, a, a, R, out, 0, F)
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.dirichlet_spectra(w, True, lo, n, a, a, R, out, 0, F + 1)
    with pytest.raises(TypeError, match="half_a"):
        native.dirichlet_spectra(w, True, lo, n, a.astype(np.float32), a, R, out, 0, F)


def _window_index_reference(a, b, w_in, frac):
    """The window count in numpy: arccos's estimate, then the samples' own signs."""
    half, d = w_in // 2, 2.0 * np.pi / w_in
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(a > 0, -b / np.where(a > 0, a, 1.0), 0.0)
    n = np.clip(np.ceil(np.arccos(np.clip(t, -1.0, 1.0)) / d + frac).astype(np.int64) - 1, 0, half)
    val = lambda m: a * np.cos(d * (m - frac)) + b  # noqa: E731
    n = np.where((n > 0) & (val(n) <= 0), n - 1, n)
    n = np.where((n < half) & (val(n + 1) > 0), n + 1, n)
    return np.where(b >= a, half + 2, np.where(b <= -a, half + 1, n))


@pytest.mark.parametrize("frac", [0.0, 0.5])
def test_window_index_counts_the_lit_samples(rng, frac):
    """Random pairs and pairs whose window ends on a sample (a cos(δ(m - frac)) + b = 0 to
    rounding): the numpy count, and directly the lit samples' count."""
    w = 64
    a = rng.uniform(0, 1, 4000)
    b = rng.uniform(-1.2, 1.2, 4000)
    d = 2 * np.pi / w
    m = rng.integers(1, w // 2, 1000)
    b[:1000] = -a[:1000] * np.cos(d * (m - frac))  # boundary cases
    out = np.empty(a.shape, np.int64)
    native.window_index(a, b, w, frac, out)
    assert np.array_equal(out, _window_index_reference(a, b, w, frac))
    partial = np.abs(b) < a
    samples = np.arange(1, w // 2 + 1) - frac  # right of the centre, at δ(m - frac)
    lit = (a[:, None] * np.cos(d * samples[None, :]) + b[:, None] > 0).sum(axis=1)
    assert np.array_equal(out[partial], lit[partial])
    assert np.all(out[b >= a] == w // 2 + 2) and np.all(out[(b <= -a) & (b < a)] == w // 2 + 1)


def test_window_and_prefix_loops_check_their_inputs(rng):
    from stages.envmap import latlong
    from stages.envmap.bake import window

    L = rng.random((4, 8, 3)).astype(np.float32)
    P = window.prefix_sums(L)
    assert P.shape == (4, 9, 9) and np.allclose(P[:, -1, :3], L.sum(axis=1) * latlong.row_solid_angles(8, 4)[:, None])
    hw, a = np.ones((2, 4)), np.ones((2, 4))
    x, c = np.zeros(5), np.ones(5)
    E = np.empty((2, 5, 3))
    native.window_rows(P, hw, a, a, x, c, c, E, 0, 2)
    with pytest.raises(ValueError, match="half width"):
        native.window_rows(P, hw * 9, a, a, x, c, c, E, 0, 2)  # wider than the row
    with pytest.raises(ValueError, match="half width"):
        native.window_rows(P, hw * np.nan, a, a, x, c, c, E, 0, 2)
    with pytest.raises(ValueError, match="far outside"):
        native.window_rows(P, hw, a, a, x + 1e9, c, c, E, 0, 2)
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.window_rows(P, hw, a, a, x, c, c, E, 0, 3)
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.prefix_sums(L, np.ones(4), np.ones(7), np.ones(8), np.empty((4, 9, 9)))
    with pytest.raises(TypeError, match="float32 or float64"):
        native.prefix_sums(L.astype(np.float16), np.ones(4), np.ones(8), np.ones(8), np.empty((4, 9, 9)))


def test_ray_loops_check_their_inputs():
    m, K = 3, 4
    P = np.zeros((m, 3))
    one, u = np.zeros(m), np.linspace(0.1, 0.9, K)
    O, D = np.empty((m * K, 3), np.float32), np.empty((m * K, 3), np.float32)
    native.make_rays(P, P + [0, 0, 1], P, one, one, u, u, 0.7, 0.5, O, D, 0, m)
    assert np.allclose(np.linalg.norm(D, axis=1), 1, atol=1e-6) and (D[:, 2] > 0).all()
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.make_rays(P, P, P, one, one, u, u[:-1], 0.7, 0.5, O, D, 0, m)
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.make_rays(P, P, P, one, one, u, u, 0.7, 0.5, O, D, 0, m + 1)
    hit = np.full(m * K, -1, np.int32)
    vis, bent, T = np.empty(m, np.float32), np.empty((m, 3), np.float32), np.empty((m, 9), np.float32)
    native.accumulate(hit, D, P + [0, 0, 1], K, 2, vis, bent, T, 0, m)
    assert np.all(vis == 1) and np.all(T == 0) and np.allclose(bent, [0, 0, 1])
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.accumulate(hit, D, P, K, 3, vis, bent, T, 0, m)  # 9 coefficients are order 2
    with pytest.raises(TypeError, match="hit"):
        native.accumulate(hit.astype(np.int64), D, P, K, 2, vis, bent, T, 0, m)


def test_tri_frames_equal_the_numpy_normals_and_spacings(rng):
    """The occluder triangles' turned unit normals and grid spacings (stages.lighting.bounce,
    triangle_frames) against float64 numpy: the cross product flipped to the side of its
    corners' summed shading normals, the longest edge over the level; bad indices raise."""
    V, F, R = 50, 80, 60
    verts = rng.normal(size=(V, 3)).astype(np.float32)
    tris = np.stack([rng.choice(V, 3, replace=False) for _ in range(F)]).astype(np.int32)
    tri_corners = rng.integers(0, 3 * F, (F, 3)).astype(np.int64)
    corner_element = rng.integers(0, R, 3 * F).astype(np.int64)
    normals = rng.normal(size=(R, 3))
    level = rng.integers(1, 5, F).astype(np.int32)
    tn, sp = np.empty((F, 3), np.float32), np.empty(F, np.float32)
    native.tri_frames(verts, tris, tri_corners, corner_element, normals, level, tn, sp, 0, F)
    p = verts.astype(np.float64)[tris]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    side = normals[corner_element[tri_corners]].sum(axis=1)
    n *= np.where((n * side).sum(axis=1) < 0, -1.0, 1.0)[:, None]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    edge = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2).max(axis=1)
    assert np.allclose(tn, n, atol=1e-6) and np.allclose(sp, edge / level, rtol=1e-6)
    tri_corners[3, 1] = 3 * F  # a corner past the end
    with pytest.raises(ValueError, match="out of range"):
        native.tri_frames(verts, tris, tri_corners, corner_element, normals, level, tn, sp, 0, F)
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.tri_frames(verts, tris, tri_corners, corner_element, normals, level, tn, sp, 0, F + 1)


def _element_reference(mesh, inset):
    """Element positions, corner counts and unit geometric normals the numpy way (bincounts
    over the corners, np.maximum.at for the faces' reach): what element_frames replaced."""
    from stages.geometry.mesh import _unit_rows, element_map, face_area_vectors, row_norms, world_points

    emap, n_el, pts = element_map(mesh), len(mesh.local_normals[0]), world_points(mesh, 0)
    corners = pts[mesh.face_indices]
    count = np.bincount(emap, minlength=n_el)
    pos = np.stack([np.bincount(emap, corners[:, c], minlength=n_el) for c in range(3)], axis=1)
    pos /= np.maximum(count, 1)[:, None]
    corner_face = np.repeat(np.arange(len(mesh.face_counts)), mesh.face_counts)
    centroid = np.stack([np.bincount(corner_face, corners[:, c], minlength=len(mesh.face_counts))
                         for c in range(3)], axis=1) / mesh.face_counts[:, None]
    mean_c = np.stack([np.bincount(emap, centroid[corner_face, c], minlength=n_el) for c in range(3)], axis=1)
    mean_c /= np.maximum(count, 1)[:, None]
    reach = np.zeros(n_el)
    np.maximum.at(reach, emap, row_norms(corners - centroid[corner_face]))
    at_centroid = row_norms(mean_c - pos) <= 1e-6 * np.maximum(reach, 1e-300)
    first = np.full(n_el, -1)
    starts = np.concatenate([[0], np.cumsum(mesh.face_counts)[:-1]])
    first[emap[starts][::-1]] = starts[::-1]
    target = mean_c.copy()
    sel = at_centroid & (first >= 0)
    target[sel] = corners[first[sel]]
    pos += inset * (target - pos)
    area = face_area_vectors(pts, mesh.face_counts, mesh.face_indices)
    g = np.stack([np.bincount(emap, area[corner_face, c], minlength=n_el) for c in range(3)], axis=1)
    return pos, count, _unit_rows(g)


@pytest.mark.parametrize("interpolation", ["vertex", "faceVarying", "uniform"])
def test_element_frames_equal_the_numpy_bincounts(rng, interpolation):
    """stages.geometry.mesh.element_frames (the receivers' positions, inset into their faces,
    and geometric normals) against the numpy computation it replaced, on a mixed polygon mesh
    (triangles, quads, a pentagon, an unused point) of each interpolation, turned and moved."""
    from stages.geometry.mesh import element_frames, element_map
    from stages.usd.scene import MeshData

    counts = np.array([3, 4, 5, 4, 3])
    idx = np.array([0, 1, 2, 1, 3, 4, 2, 2, 4, 5, 6, 7, 3, 8, 9, 4, 9, 10, 5])
    P = rng.normal(size=(12, 3))
    n_el = {"vertex": 12, "faceVarying": len(idx), "uniform": len(counts)}[interpolation]
    l2w = np.eye(4)
    l2w[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0] * 2.0
    l2w[3, :3] = [1.0, -2.0, 0.5]
    mesh = MeshData(path="/M", geometry_key="m", face_counts=counts, face_indices=idx, n_points=12,
                    normals_interpolation=interpolation, normal_indices=None, normals_source="test", times=[None],
                    local_normals=[rng.normal(size=(n_el, 3))], l2w=[l2w], local_points=[P])
    assert element_map(mesh).max() <= n_el - 1
    for inset in (0.0, 1e-3, 0.5):
        pos, count, G = element_frames(mesh, 0, inset)
        rp, rc, rg = _element_reference(mesh, inset)
        assert np.array_equal(count, rc) and np.allclose(pos, rp, atol=1e-12) and np.allclose(G, rg, atol=1e-12)
    bad = MeshData(**{**mesh.__dict__, "face_indices": np.where(idx == 10, 12, idx)})
    with pytest.raises(ValueError, match="out of range"):
        element_frames(bad, 0, 0.0)


def test_contact_segments_and_finish_equal_the_numpy_computation(rng):
    """stages.lighting.bounce.contact_mask's compiled halves against the numpy they replaced:
    the segments from each contact ray's origin to its corners' elements, lifted off their
    surface by the occluders' epsilon at each element (float64, then float32), and from their traced answers the
    mask bits and the kept rays' records (front faces with some weight left, weights summing
    to 1); out-of-range indices raise."""
    m, n, C, R, F, diag = 40, 25, 30, 20, 12, 7.5
    O = rng.normal(size=(m, 3)).astype(np.float32)
    D = rng.normal(size=(m, 3)).astype(np.float32)
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    t = rng.uniform(0.1, 2, m).astype(np.float32)
    prim = rng.integers(0, F, m).astype(np.int32)
    tri_normal = rng.normal(size=(F, 3)).astype(np.float32)
    k = np.sort(rng.choice(m, n, replace=False)).astype(np.int64)
    c = rng.integers(0, C, (n, 3)).astype(np.int64)
    bary = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    element = rng.integers(0, R, C).astype(np.int64)
    pos, nrm = rng.normal(size=(R, 3)) * 3, rng.normal(size=(R, 3))
    ok = (rng.uniform(size=C) > 0.3).astype(np.uint8)
    lift = 1e-5 * diag + 2e-6 * np.abs(pos).max(axis=1)  # Occluders.epsilon at each element
    sO, sD = np.empty((3 * n, 3), np.float32), np.empty((3 * n, 3), np.float32)
    st, zero = np.empty(3 * n, np.float32), np.empty(3 * n, np.uint8)
    native.contact_segments(k, c, O, element, pos, nrm, lift, sO, sD, st, zero)
    e = element[c]
    eps = lift[e]
    d = (pos[e] + eps[..., None] * nrm[e] - np.repeat(O.astype(np.float64)[k][:, None], 3, axis=1)).reshape(-1, 3)
    length = np.linalg.norm(d, axis=1)
    assert np.array_equal(sO, np.repeat(O[k], 3, axis=0))
    assert np.allclose(sD, d / length[:, None], atol=1e-7) and np.allclose(st, length * 0.999, rtol=1e-7)
    assert not zero.any()
    hit = np.where(rng.uniform(size=3 * n) < 0.4, 0, -1).astype(np.int32)
    mask = np.zeros(m, np.uint8)
    out = (np.empty(n, np.int32), np.empty((n, 3), np.float32), np.empty((n, 3), np.float32),
           np.empty((n, 3), np.int64), np.empty((n, 3), np.float32))
    kept = native.contact_finish(hit, zero, k, c, bary, ok, O, D, t, prim, tri_normal, mask, *out)
    seen = (hit == -1).reshape(n, 3)
    want = np.full(m, 7, np.uint8)
    want[k] = (seen * [1, 2, 4]).sum(axis=1)
    assert np.array_equal(mask, want)
    w = bary * (seen & (ok[c] > 0))
    keep = ((D[k] * tri_normal[prim[k]]).sum(axis=1) <= 0) & (w.sum(axis=1) > 0)
    assert 0 < kept == keep.sum() < n
    assert np.array_equal(out[0][:kept], k[keep])
    assert np.allclose(out[1][:kept], O[k][keep] + t[k][keep, None] * D[k][keep], atol=1e-6)
    assert np.array_equal(out[2][:kept], tri_normal[prim[k]][keep]) and np.array_equal(out[3][:kept], c[keep])
    assert np.allclose(out[4][:kept], w[keep] / w[keep].sum(axis=1, keepdims=True), atol=1e-7)
    c[4, 2] = C  # a corner past the end
    with pytest.raises(ValueError, match="out of range"):
        native.contact_segments(k, c, O, element, pos, nrm, lift, sO, sD, st, zero)
    with pytest.raises(ValueError, match="out of range"):
        native.contact_finish(hit, zero, k, c, bary, ok, O, D, t, prim, tri_normal, mask, *out)
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.contact_segments(k, c[:-1], O, element, pos, nrm, lift, sO, sD, st, zero)
    with pytest.raises(ValueError, match="inconsistent sizes"):
        native.contact_segments(k, c, O, element, pos, nrm, lift[:-1], sO, sD, st, zero)
