"""Mesh arithmetic (stages/geometry/mesh.py) checked against its own full computations."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SHARED
from stages.geometry.mesh import largest_face_normals, repair_normals, smooth_normals


def _meshes():
    rng = np.random.default_rng(0)
    counts = rng.integers(3, 7, size=3000)
    yield "random polygons", rng.random((2000, 3)), counts, rng.integers(0, 2000, size=counts.sum())
    path = SHARED / "usd/OpenChessSet/assets/Pawn/Pawn_geom.usd"
    if path.is_file():
        from pxr import Usd, UsdGeom

        stage = Usd.Stage.Open(str(path))
        mesh = next(UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
        yield ("OpenChessSet pawn", np.array(mesh.GetPointsAttr().Get(), float),
               np.array(mesh.GetFaceVertexCountsAttr().Get()), np.array(mesh.GetFaceVertexIndicesAttr().Get()))


@pytest.mark.parametrize("name, points, counts, indices", list(_meshes()), ids=lambda x: x if isinstance(x, str) else "")
def test_largest_face_normals_of_some_points_equal_those_of_all(name, points, counts, indices):
    """Limited to a mask of points, the largest face's normal of each is the one the full
    computation gives (ties resolved the same way), and the other points get zero."""
    full = largest_face_normals(points, counts, indices)
    only = np.random.default_rng(1).random(len(points)) < 0.05
    part = largest_face_normals(points, counts, indices, only=only)
    assert np.array_equal(part[only], full[only]) and not part[~only].any()


def test_repair_gives_a_cancelled_vertex_normal_its_largest_face():
    """Three faces meet at the origin: one facing +z with twice the area of each of the two
    facing -z, so the smooth normal there cancels; repair gives that point the normal of
    the largest face (+z) and leaves the others as they were."""
    points = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [1, -1, 0.]])
    counts, indices = np.array([3, 3, 3]), np.array([0, 1, 2, 0, 4, 3, 0, 5, 4])
    n = smooth_normals(points, counts, indices)
    assert not n[0].any()
    fixed, _, k, zero = repair_normals(n, None, "vertex", points, counts, indices, False)
    assert (k, zero) == (1, 0)
    assert np.array_equal(fixed[0], [0, 0, 1.0]) and np.array_equal(fixed[1:], n[1:])


def test_once_per_object_makes_a_result_once_per_object_and_arguments_read_only():
    """stages.common.memo.once_per_object (world_points, receivers, element_edges): the same
    object and arguments get the very same read-only arrays; other arguments or another
    object compute anew; the result is forgotten with its object."""
    import gc
    import weakref

    import numpy as np

    from stages.common.memo import once_per_object

    calls = []

    class Thing:
        pass

    @once_per_object
    def made(obj, k=0):
        calls.append(k)
        return np.arange(3) + k, np.zeros(2)

    a, b = Thing(), Thing()
    first = made(a, 1)
    assert made(a, 1) is first and calls == [1]
    assert not first[0].flags.writeable and not first[1].flags.writeable
    assert made(a, 2)[0][0] == 2 and made(b, 1) is not first and calls == [1, 2, 1]
    gone = weakref.ref(first[0])
    del a, first
    gc.collect()
    assert gone() is None  # the object's results went with it
