"""The compiled loops (stages/_native.c) against the numpy computations they replace, and
their checks: bad sizes, types and indices raise, never read or write out of bounds."""

from __future__ import annotations

import numpy as np
import pytest

from stages import native
from stages.geometry import fan_triangles, smooth_normals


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
