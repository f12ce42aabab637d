"""Property-based fuzzing (hypothesis) of the two readers that meet untrusted files: the
image reader (every dome-texture format) and the USD scene reader. Whatever the bytes, the
result is a good map or scene, or an IblError: never another exception, never a crash.

The examples are derived deterministically (``derandomize``), so a failure reproduces.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stages.common.errors import IblError

FUZZ = settings(max_examples=100, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _seed_images(d):
    """One small valid file per format the radiance stage reads."""
    from conftest import write_image
    from stages.images.io import write_exr

    rng = np.random.default_rng(7)
    L = rng.random((8, 16, 3)).astype(np.float32)
    files = {"exr": write_exr(d / "a.exr", L)}
    for ext, fmt in (("hdr", "float"), ("pfm", "float"), ("tif", "float"), ("png", "uint8"), ("jpg", "uint8")):
        pixels = L if fmt == "float" else (L * 255).astype(np.uint8)
        files[ext] = write_image(d / f"a.{ext}", pixels, fmt)
    return {k: p.read_bytes() for k, p in files.items()}


@st.composite
def _mutated(draw, data: bytes):
    """``data`` with a few bytes changed, a span cut out or repeated, or truncated."""
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "truncate", "cut", "repeat", "huge"]))
        if not b:
            break
        i = draw(st.integers(0, len(b) - 1))
        if kind == "flip":
            b[i] = draw(st.integers(0, 255))
        elif kind == "truncate":
            del b[i:]
        elif kind == "cut":
            del b[i:i + draw(st.integers(1, 64))]
        elif kind == "repeat":
            b[i:i] = b[i:i + draw(st.integers(1, 64))]
        else:  # a header number made enormous (sizes, counts, offsets)
            b[i:i + 4] = b"\xff\xff\xff\x7f"
    return bytes(b)


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return _seed_images(tmp_path_factory.mktemp("seeds"))


@pytest.mark.parametrize("ext", ["exr", "hdr", "pfm", "tif", "png", "jpg"])
def test_image_reader_gives_a_map_or_one_error(ext, seeds, tmp_path):
    from stages.envmap.radiance import load_radiance_map

    @FUZZ
    @given(data=_mutated(seeds[ext]))
    def check(data):
        path = tmp_path / f"fuzz.{ext}"
        path.write_bytes(data)
        try:
            m = load_radiance_map(str(path), "latlong", sanitize="zero")
        except IblError as exc:
            assert str(exc).startswith(str(path)) or "fuzz" in str(exc), exc
            return
        assert m.L.ndim == 3 and m.L.shape[2] == 3 and np.isfinite(m.L).all() and (m.L >= 0).all()

    check()


_SCENE = b'''#usda 1.0
(
    upAxis = "Y"
)
def Xform "World"
{
    def Mesh "Tri" (prepend apiSchemas = ["MaterialBindingAPI"])
    {
        int[] faceVertexCounts = [3, 3]
        int[] faceVertexIndices = [0, 1, 2, 0, 2, 3]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
        normal3f[] primvars:normals = [(0, 0, 1), (0, 0, 1), (0, 0, 1), (0, 0, 1)] (interpolation = "vertex")
        color3f[] primvars:displayColor = [(0.5, 0.4, 0.3)]
        uniform token subdivisionScheme = "none"
        rel material:binding = </World/M>
    }
    def Material "M"
    {
        token outputs:surface.connect = </World/M/S.outputs:surface>
        def Shader "S"
        {
            uniform token info:id = "UsdPreviewSurface"
            color3f inputs:diffuseColor = (0.2, 0.6, 0.8)
            token outputs:surface
        }
    }
    def DomeLight "Dome"
    {
        float inputs:intensity = 1
        float inputs:exposure = 0
    }
}
'''


def test_usd_reader_gives_a_scene_or_one_error(tmp_path):
    from stages.usd.scene import read_scene

    @FUZZ
    @given(data=_mutated(_SCENE))
    def check(data):
        path = tmp_path / "fuzz.usda"
        path.write_bytes(data)
        try:
            scene = read_scene(path)
        except IblError:
            return
        for m in scene.meshes:
            assert all(np.isfinite(p).all() for p in m.local_points)

    check()


def test_usdc_reader_gives_a_scene_or_one_error(tmp_path):
    from pxr import Sdf

    from stages.usd.scene import read_scene

    text = tmp_path / "seed.usda"
    text.write_bytes(_SCENE)
    Sdf.Layer.FindOrOpen(str(text)).Export(str(tmp_path / "seed.usdc"))
    seed = (tmp_path / "seed.usdc").read_bytes()

    @FUZZ
    @given(data=_mutated(seed))
    def check(data):
        path = tmp_path / "fuzz.usdc"
        path.write_bytes(data)
        try:
            read_scene(path)
        except IblError:
            return

    check()
