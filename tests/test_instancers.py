"""--expand-instancers: PointInstancers become per-instance meshes, each lit for its own pose.

The expected world normals come from pxr's own PointInstancer maths on the *input* stage
(ComputeInstanceTransformsAtTime with the prototype xform included, times the
instancer's local-to-world), not from our expansion.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from conftest import read_primvar
from samples.make_samples import define_dome, define_mesh, new_stage, uv_sphere
from stages.images.io import write_exr


def _instancer_scene(tmp, L, animated=False):
    from pxr import Gf, Sdf, UsdGeom, Vt

    write_exr(tmp / "env.exr", L)
    path = tmp / "inst.usda"
    stage = new_stage(path, "Y")
    pi = UsdGeom.PointInstancer.Define(stage, "/World/Rocks")
    pi.AddRotateXYZOp().Set(Gf.Vec3f(0, 30, 0))
    proto = define_mesh(stage, "/World/Rocks/Protos/Ball", uv_sphere(32, 16))
    proto.AddRotateXYZOp().Set(Gf.Vec3f(0, 0, 45))  # the prototype's own xform
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Rocks/Protos/Ball")])
    pi.CreateProtoIndicesAttr([0, 0, 0])
    pi.CreateIdsAttr([10, 11, 12])
    pos = [Gf.Vec3f(0, 0, 0), Gf.Vec3f(3, 0, 0), Gf.Vec3f(0, 3, 0)]
    if animated:
        for t in (1.0, 2.0):
            pi.CreatePositionsAttr().Set(Vt.Vec3fArray([p * t for p in pos]), t)
            pi.CreateOrientationsAttr().Set(Vt.QuathArray([Gf.Quath(1, 0, 0, 0), Gf.Quath(np.cos(t / 2), np.sin(t / 2), 0, 0),
                                                             Gf.Quath(1, 0, 0, 0)]), t)
        stage.SetStartTimeCode(1)
        stage.SetEndTimeCode(2)
    else:
        pi.CreatePositionsAttr(pos)
        half = np.sqrt(0.5)
        pi.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(1, 0, 0, 0), Gf.Quath(half, half, 0, 0),
                                                  Gf.Quath(half, 0, 0, half)]))
        pi.CreateScalesAttr([Gf.Vec3f(1, 1, 1), Gf.Vec3f(1, 2, 1), Gf.Vec3f(0.5, 0.5, 0.5)])
        pi.CreateInvisibleIdsAttr([12])
    define_dome(stage, "/World/Dome", "./env.exr")
    stage.GetRootLayer().Save()
    return path


def _expected_normals(scene, time):
    """World normals per instance from pxr's PointInstancer maths on the input stage."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(scene))
    pi = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Rocks"))
    code = Usd.TimeCode(time) if time is not None else Usd.TimeCode.Default()
    inst = np.array(pi.ComputeInstanceTransformsAtTime(code, code), dtype=np.float64).reshape(-1, 4, 4)
    l2w = np.array(pi.ComputeLocalToWorldTransform(code), dtype=np.float64)
    n = np.array(UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Rocks/Protos/Ball")).GetPrimvar("normals").Get(),
                 dtype=np.float64)
    out = []
    for m in inst:
        w = (m @ l2w)[:3, :3]
        nw = n @ np.linalg.inv(w).T
        out.append(nw / np.linalg.norm(nw, axis=1, keepdims=True))
    return out


@pytest.fixture
def env():
    from samples.make_samples import sky_with_sun

    return sky_with_sun(128, 64, sun_radiance=500.0)


def test_instancer_is_skipped_without_the_flag(tmp_path, run_cli, env):
    scene = _instancer_scene(tmp_path, env)
    code, out, err = run_cli("run", scene, "-o", tmp_path / "out.usda")
    assert code == 1 and "no meshes to light" in err
    assert not (tmp_path / "out.usda").exists()


def test_expanded_instances_are_lit_for_their_own_pose(tmp_path, run_cli, env):
    from pxr import Sdf, Usd, UsdGeom

    from stages.envmap.bake.brute import irradiance_at
    from stages.envmap.radiance import read_texels

    scene = _instancer_scene(tmp_path, env)
    before = hashlib.sha256(scene.read_bytes()).hexdigest()
    out = tmp_path / "out.usda"
    code, stdout, err = run_cli("run", scene, "-o", out, "--expand-instancers")
    assert code == 0, err
    assert "expanded 2 of 3 instances (1 prototypes) into /World/Rocks_expanded" in stdout
    assert hashlib.sha256(scene.read_bytes()).hexdigest() == before

    composed = Usd.Stage.Open(str(out))
    assert UsdGeom.Imageable(composed.GetPrimAtPath("/World/Rocks")).ComputeVisibility() == "invisible"
    names = [p.GetName() for p in composed.GetPrimAtPath("/World/Rocks_expanded").GetChildren()]
    assert names == ["instance_0000", "instance_0001"]  # id 12 is invisible: left out

    L = read_texels(tmp_path / "env.exr")
    expected = _expected_normals(scene, None)
    for i in range(2):
        mesh_path = f"/World/Rocks_expanded/instance_{i:04d}/Ball"
        E, interp = read_primvar(out, mesh_path)
        assert interp == "vertex"
        exact = irradiance_at(L, expected[i])
        assert np.abs(E - exact).max() / exact.max() < 5e-3, i
    # Different poses give different lighting (the test would pass trivially otherwise).
    E0, _ = read_primvar(out, "/World/Rocks_expanded/instance_0000/Ball")
    E1, _ = read_primvar(out, "/World/Rocks_expanded/instance_0001/Ball")
    assert np.abs(E0 - E1).max() > 0.1 * E0.max()

    layer = Sdf.Layer.FindOrOpen(str(out))
    defs = []
    layer.Traverse(Sdf.Path.absoluteRootPath,
                   lambda p: defs.append(str(p)) if p.IsPrimPath() and layer.GetPrimAtPath(p).specifier
                   == Sdf.SpecifierDef else None)
    assert defs and all(d.startswith("/World/Rocks_expanded") for d in defs)


def test_animated_instancer_gives_time_sampled_transforms_and_primvars(tmp_path, run_cli, env):
    from stages.envmap.bake.brute import irradiance_at
    from stages.envmap.radiance import read_texels

    scene = _instancer_scene(tmp_path, env, animated=True)
    out = tmp_path / "out.usda"
    code, stdout, err = run_cli("run", scene, "-o", out, "--expand-instancers")
    assert code == 0, err
    L = read_texels(tmp_path / "env.exr")
    for t in (1.0, 2.0):
        expected = _expected_normals(scene, t)
        E, _ = read_primvar(out, "/World/Rocks_expanded/instance_0001/Ball", time=t)
        exact = irradiance_at(L, expected[1])
        assert np.abs(E - exact).max() / exact.max() < 5e-3, t
    a = read_primvar(out, "/World/Rocks_expanded/instance_0001/Ball", time=1.0)[0]
    b = read_primvar(out, "/World/Rocks_expanded/instance_0001/Ball", time=2.0)[0]
    assert np.abs(a - b).max() > 0.01 * a.max()


def test_open_chess_set_pawns_are_expanded(tmp_path, run_cli, shared):
    from pxr import Usd, UsdGeom

    out = tmp_path / "chess.usda"
    code, stdout, err = run_cli("run", shared / "usd/OpenChessSet/chess_set.usda", "-o", out,
                                "--env", shared / "hdr/pisa.hdr", "--expand-instancers")
    assert code == 0, err
    assert "skipped /ChessSet/White/Pawns" not in stdout
    assert "expanded 8 of 8 instances (1 prototypes) into /ChessSet/White/Pawns_expanded" in stdout
    stage = Usd.Stage.Open(str(out))
    pawns = [p for p in stage.Traverse() if "Pawns_expanded" in str(p.GetPath())
             and UsdGeom.PrimvarsAPI(p).GetPrimvar("ibl:irradiance")]
    assert len(pawns) == 32  # 2 colours x 8 pawns x (Geom_Top, Geom_Body)
    # Each expanded pawn stands where the instancer put it (bounding-box centres differ).
    cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render"])
    centres = {tuple(np.round(cache.ComputeWorldBound(p).ComputeCentroid(), 3)) for p in pawns
               if p.GetName() == "Render" and "Geom_Body" in str(p.GetPath())}
    assert len(centres) == 16
