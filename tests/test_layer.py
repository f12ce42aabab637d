"""The output contract: a non-destructive layer of overs, metadata, time samples, instancing."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

import schemas
from conftest import ROOT, read_primvar
from scenes import sphere_scene


def sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def all_specs(layer):
    specs = []
    layer.Traverse(layer.pseudoRoot.path, lambda p: specs.append(p))
    return [layer.GetPrimAtPath(p) for p in specs if p.IsPrimPath()]


def test_layer_holds_only_overs_and_input_is_untouched(tmp_path, run_cli):
    from pxr import Sdf

    L = np.ones((32, 64, 3))
    scene = sphere_scene(tmp_path, L, up_axis="Z")
    before = sha(scene)
    out = tmp_path / "lit.usda"
    code, stdout, _ = run_cli("run", scene, "-o", out)
    assert code == 0 and "wrote" in stdout
    assert sha(scene) == before
    layer = Sdf.Layer.FindOrOpen(str(out))
    assert list(layer.subLayerPaths) == ["./scene.usda"]
    assert layer.pseudoRoot.GetInfo("upAxis") == "Z"
    assert layer.pseudoRoot.GetInfo("metersPerUnit") == 1.0
    specs = all_specs(layer)
    assert specs and all(s.specifier == Sdf.SpecifierOver for s in specs)
    attr = layer.GetAttributeAtPath("/World/Sphere.primvars:" + schemas.PRIMVAR_IRRADIANCE)
    assert attr.GetInfo("colorSpace") == schemas.COLOR_SPACE
    prov = attr.customData[schemas.CUSTOM_DATA_KEY]
    # The default is auto; provenance names what it chose.
    assert prov["method"].startswith("auto(tolerance=0.005) -> ") and prov["diffuseMapSize"] == "256x128"
    assert len(prov["hdrHashes"][0]) == 64
    assert not list(tmp_path.glob(".lit.*"))  # no temporary left behind


def test_display_color_override_and_interpolation(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, np.ones((32, 64, 3)))
    assert run_cli("run", scene, "--display-color")[0] == 0
    out = tmp_path / "scene.ibl.usd"
    dc, interp = read_primvar(out, "/World/Sphere", "displayColor")
    Lo, interp_lo = read_primvar(out, "/World/Sphere", "ibl:radiance")
    assert np.allclose(dc, Lo) and interp == "vertex" == interp_lo


def test_env_authors_a_dome_when_the_scene_has_none(tmp_path, run_cli):
    from pxr import Sdf, Usd

    scene = sphere_scene(tmp_path, np.ones((32, 64, 3)), with_dome=False)
    code, _, err = run_cli("run", scene)
    assert code == 1 and "no DomeLight" in err and "--env" in err
    code, _, err = run_cli("run", scene, "--env", tmp_path / "scene.exr")
    assert code == 0, err
    out = tmp_path / "scene.ibl.usd"
    layer = Sdf.Layer.FindOrOpen(str(out))
    spec = layer.GetPrimAtPath(schemas.AUTHORED_DOME_PATH)
    assert spec.specifier == Sdf.SpecifierDef and spec.typeName == "DomeLight_1"
    stage = Usd.Stage.Open(str(out))
    assert stage.GetPrimAtPath(schemas.AUTHORED_DOME_PATH).GetAttribute("inputs:texture:file").Get().resolvedPath


def test_spinning_sample_carries_time_samples(tmp_path, run_cli):
    """The paper's Fig. 6: the torus turns once over 48 frames; E follows its normals."""
    from pxr import Usd

    scene = ROOT / "samples" / "spinning.usda"
    out = tmp_path / "spin.usda"
    assert run_cli("run", scene, "-o", out)[0] == 0
    stage = Usd.Stage.Open(str(out))
    from pxr import UsdGeom

    attr = stage.GetPrimAtPath("/World/Spin/Torus").GetAttribute("primvars:ibl:irradiance")
    assert attr.GetTimeSamples() == [float(t) for t in range(1, 49)]
    pv = UsdGeom.Primvar(attr)  # indexed where values repeat: read flattened, as clients do
    e1, e25 = (np.array(pv.ComputeFlattened(t)) for t in (1, 25))
    assert not np.allclose(e1, e25)  # half a turn later the lighting differs
    assert stage.GetRootLayer().startTimeCode == 1 and stage.GetRootLayer().endTimeCode == 48


def test_shared_primvar_interpolations(tmp_path, run_cli, shared):
    """faceVarying/uniform/indexed normals keep their interpolation and sizes."""
    from pxr import Usd, UsdGeom

    scene = shared / "usd/PrimvarInterpolation/primvar_interpolation.usda"
    out = tmp_path / "pi.usda"
    assert run_cli("run", scene, "-o", out, "--env", shared / "hdr/pisa.hdr")[0] == 0
    stage = Usd.Stage.Open(str(out))
    checked = 0
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("ibl:irradiance")
        values = pv.ComputeFlattened()
        mesh = UsdGeom.Mesh(prim)
        counts = np.array(mesh.GetFaceVertexCountsAttr().Get())
        need = {"vertex": len(mesh.GetPointsAttr().Get()), "varying": len(mesh.GetPointsAttr().Get()),
                "faceVarying": counts.sum(), "uniform": len(counts), "constant": 1}[pv.GetInterpolation()]
        assert len(values) == need, prim.GetPath()
        checked += 1
    assert checked >= 5


def test_native_instances_are_deinstanced(tmp_path, run_cli, shared):
    from pxr import Usd

    scene = shared / "usd/SubdivisionSurfaces/Creases_SpinningPyramids.usda"
    out = tmp_path / "sub.usda"
    code, stdout, err = run_cli("run", scene, "-o", out, "--env", shared / "hdr/pisa.hdr")
    assert code == 0, err
    stage = Usd.Stage.Open(str(out))
    lit = [p for p in stage.Traverse() if p.GetAttribute("primvars:ibl:irradiance").IsValid()]
    assert len(lit) == 3 and not any(p.IsInstanceProxy() for p in lit)
    assert all(len(p.GetAttribute("primvars:ibl:irradiance").GetTimeSamples()) > 1 for p in lit)


@pytest.mark.parametrize("k", [1, 3])
def test_indexed_primvar_values_group_bit_for_bit(k):
    """layer._indexed (the write stage's indexing of repeated primvar values) groups rows
    exactly as a byte-string np.unique does: every value read back through its index, one
    row per distinct bit pattern (-0.0 and 0.0 apart), the given indices composed."""
    from stages.usd import layer

    rng = np.random.default_rng(3)
    distinct = rng.random((500, k)).astype(np.float32)
    distinct[:2] = 0.0
    distinct[1, 0] = -0.0  # equal as floats, not as bits
    values = distinct[rng.integers(0, 500, 4000)]
    idx = rng.integers(0, 4000, 9000)
    u, ix = layer._indexed(values, idx)
    rows = values.view(np.dtype((np.void, 4 * k))).reshape(-1)
    assert len(u) == len(np.unique(rows)) and np.array_equal(u[ix].view(np.uint32), values[idx].view(np.uint32))
    same, none = layer._indexed(distinct, None)
    assert none is None and np.array_equal(same, distinct)
