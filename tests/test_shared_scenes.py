"""Every scene in ../shared/data/usd runs (with --env where it has no dome)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import read_primvar

SCENES = [
    ("SmallObjectTest/test.usda", False),
    ("McUsd/McUsd.usda", False),
    ("CornellBox/usdpreviewsurface/cornell-box.usda", True),
    ("CornellBox/display-color/cornell-box.usda", True),
    ("Teapot/Teapot.usd", True),
    ("PrimvarInterpolation/primvar_interpolation.usda", True),
    ("SubdivisionSurfaces/Creases_SpinningPyramids.usda", True),
    ("OpenChessSet/chess_set.usda", True),
    ("USDZ/AnimatedTriangle.usdz", True),
    ("USDZ/BoxAnimated.usdz", True),
    ("USDZ/CesiumMan.usdz", True),
]


@pytest.mark.parametrize("rel,needs_env", SCENES, ids=[s[0].split("/")[-1] for s in SCENES])
def test_shared_scene_runs(tmp_path, run_cli, shared, rel, needs_env):
    from pxr import Usd, UsdGeom

    args = ["run", shared / "usd" / rel, "-o", tmp_path / "out.usda"]
    if needs_env:
        args += ["--env", shared / "hdr" / "quarry_01_1k.hdr"]
    code, out, err = run_cli(*args)
    assert code == 0, err
    stage = Usd.Stage.Open(str(tmp_path / "out.usda"))
    lit = 0
    for prim in stage.Traverse():
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("ibl:irradiance")
        if pv:
            times = pv.GetAttr().GetTimeSamples()
            code_ = Usd.TimeCode(times[len(times) // 2]) if times else Usd.TimeCode.Default()
            v = np.array(pv.ComputeFlattened(code_), dtype=np.float64)
            assert np.isfinite(v).all() and (v >= 0).all() and v.max() > 0, prim.GetPath()
            lit += 1
    assert lit >= 1


def test_mcusd_dome_is_stretched_with_a_warning_and_srgb_decoded(tmp_path, run_cli, shared):
    from stages.envmap.radiance import load_radiance_map, read_texels

    code, out, err = run_cli("run", shared / "usd/McUsd/McUsd.usda", "-o", tmp_path / "m.usda")
    assert code == 0 and "not 2:1" in out and "stretched" in out
    png = shared / "usd/McUsd/McUsd_materials/tex/_domelight.png"
    import OpenImageIO as oiio

    raw = oiio.ImageInput.open(str(png)).read_image(0, 0, 0, 3, "uint8").astype(np.float64) / 255
    lin = read_texels(png)
    expect = np.where(raw <= 0.04045, raw / 12.92, ((raw + 0.055) / 1.055) ** 2.4)
    assert np.allclose(lin, expect) and not np.allclose(lin, raw)
    assert load_radiance_map(str(png), "latlong").L.shape == (128, 128, 3)


def test_point_instancers_are_listed_as_skipped(tmp_path, run_cli, shared):
    code, out, _ = run_cli("run", shared / "usd/OpenChessSet/chess_set.usda", "-o", tmp_path / "c.usda",
                           "--env", shared / "hdr/pisa.hdr")
    assert code == 0
    assert "skipped /ChessSet/White/Pawns: PointInstancer" in out


def test_small_object_sun_lights_the_side_facing_it(tmp_path, run_cli, shared):
    """SmallObjectTest (Z-up, rotateX:Zup = 90): the brightest vertex faces the sun."""
    from pxr import Usd, UsdGeom

    from stages.envmap import latlong
    from stages.envmap.radiance import read_texels

    code, _, err = run_cli("run", shared / "usd/SmallObjectTest/test.usda", "-o", tmp_path / "s.usda")
    assert code == 0, err
    L = read_texels(shared / "usd/SmallObjectTest/StinsonBeach.hdr")
    j, i = np.unravel_index(np.argmax(L.sum(-1)), L.shape[:2])
    sun_local = latlong.texel_directions(L.shape[1], L.shape[0])[j, i]
    rot = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0.0]])  # rotateX 90, written out: +Y -> +Z
    sun_world = sun_local @ rot
    E, _ = read_primvar(tmp_path / "s.usda", "/TestMesh")
    stage = Usd.Stage.Open(str(tmp_path / "s.usda"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/TestMesh"))
    from stages.geometry.mesh import smooth_normals

    N = smooth_normals(np.array(mesh.GetPointsAttr().Get(), dtype=np.float64),
                       np.array(mesh.GetFaceVertexCountsAttr().Get()), np.array(mesh.GetFaceVertexIndicesAttr().Get()))
    assert int(np.argmax(E.sum(1))) == int(np.argmax(N @ sun_world))
