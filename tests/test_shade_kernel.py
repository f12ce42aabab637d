"""The blocked float32 shade kernel (every run) against the float64 reference lookup."""

from __future__ import annotations

import numpy as np
import pytest

from stages.envmap.bake import bake
from stages.kernels import shade as shade_kernel
from stages.lighting.shade import shade_mesh
from stages.looks.graph import MeshMaterial
from stages.usd.scene import MeshData


class _Dome:
    def __init__(self, w2d, scale, diffuse, times=(None,)):
        self.times = list(times)
        self.world_to_dome = np.asarray([w2d] * len(self.times))
        self.scale = np.asarray([scale] * len(self.times), dtype=np.float64)
        self.diffuse = np.asarray([diffuse] * len(self.times), dtype=np.float64)


def _mesh(normals, l2w, albedo, interpolation="constant", n_faces=1):
    n = len(normals)
    return MeshData(path="/m", geometry_key="/m", face_counts=np.full(n_faces, 3), face_indices=np.arange(3 * n_faces) % n,
                    n_points=n, normals_interpolation="vertex", normal_indices=None, normals_source="test",
                    times=[None], local_normals=[normals], l2w=[l2w]), MeshMaterial(albedo, interpolation, "test")


@pytest.mark.parametrize("albedo_kind", ["constant", "vertex"])
def test_kernel_equals_the_numpy_path(rng, monkeypatch, albedo_kind):
    """Two domes (rotated, coloured, one with diffuse 0.5), a sheared and mirrored
    transform, zero and NaN normals: the same E and Lo to float32 precision."""
    n = 5000
    N = rng.normal(size=(n, 3))
    N[:3] = 0.0
    N[3] = np.nan
    l2w = np.eye(4)
    l2w[:3, :3] = [[1.5, 0.2, 0], [0, -1.0, 0.3], [0.1, 0, 2.0]]
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    domes = [_Dome(rot, [1.0, 2.0, 0.5], 1.0), _Dome(np.eye(3), [0.3, 0.3, 0.3], 0.5)]
    maps = [bake(rng.random((32, 64, 3)) * 5, (64, 32), "fft"), bake(rng.random((16, 32, 3)), (32, 16), "fft")]
    albedo = np.array([0.8, 0.5, 0.2]) if albedo_kind == "constant" else rng.random((n, 3))
    mesh, material = _mesh(N, l2w, albedo, albedo_kind, n_faces=n)
    monkeypatch.setattr(shade_kernel, "_MIN_PART", 1000)  # shared out over the threads
    ref = shade_mesh(mesh, domes, maps, reference=True, material=material)
    got = shade_mesh(mesh, domes, maps, material=material)
    assert got.degenerate_normals == ref.degenerate_normals == 4
    assert got.radiance_interpolation == ref.radiance_interpolation
    for a, b in ((got.irradiance, ref.irradiance), (got.radiance, ref.radiance)):
        assert a.shape == b.shape and a.dtype == np.float32
        assert np.all(np.isfinite(a))
        assert np.abs(a - b).max() <= 2e-6 * np.abs(b).max()
    assert np.all(got.irradiance[0, :4] == 0)


def test_kernel_is_used_for_every_mesh_and_keeps_the_furnace(rng, monkeypatch):
    calls = []
    real = shade_kernel.shade_dome
    monkeypatch.setattr(shade_kernel, "shade_dome", lambda *a: calls.append(1) or real(*a))
    dmap = bake(np.ones((64, 128, 3)), (16, 8), "fft")  # quadrature error 6e-4 at H = 64
    small, material = _mesh(rng.normal(size=(10, 3)), np.eye(4), np.array([0.5, 0.5, 0.5]))
    out = shade_mesh(small, [_Dome(np.eye(3), [1, 1, 1], 1.0)], [dmap], material=material)
    assert calls and np.allclose(out.irradiance, np.pi, rtol=1e-3)  # white furnace through the kernel
    shade_mesh(small, [_Dome(np.eye(3), [1, 1, 1], 1.0)], [dmap], reference=True, material=material)
    assert len(calls) == 1


def test_atan2_polynomial_matches_numpy(rng):
    """Every octant, the axes, signed zeros and huge / tiny magnitudes: within 3.5e-7 rad (a
    few float32 roundings of a result up to π; 200,000 samples peak at 3.3e-7)."""
    x = np.concatenate([rng.normal(size=200000), [0, 0, -0.0, 1, -1, 0, 1e30, -1e-30, 3]]).astype(np.float32)
    y = np.concatenate([rng.normal(size=200000), [0, 1, -0.0, 0, 0, -1, 1e-30, 1e30, -3]]).astype(np.float32)
    d = np.abs(shade_kernel.atan2(y, x).astype(np.float64) - np.arctan2(y.astype(np.float64), x.astype(np.float64)))
    assert np.minimum(d, 2 * np.pi - d).max() < 3.5e-7
