"""Occlusion (stages/lighting/visibility.py, stages/lighting/shadows.py, stages/geometry/rays.py): physics first.

Closed forms under a constant dome of radiance L: a unit disk at height h over an
upward-facing point leaves E = πL h²/(1 + h²); inside a closed box E = 0; beside an
infinite wall E = πL/2; a lone convex object sees no occluder, so its E is the unoccluded
bake. Then the estimator against Mitsuba's occluded reference on real HDRs and scenes.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from conftest import SHARED, read_primvar
from pipeline.run import RunOptions, run
from samples.make_samples import define_dome, define_mesh, new_stage, uv_sphere


def _quad(size=1.0, z=0.0, normal=1.0):
    s = size / 2
    pts = [(-s, -s, z), (s, -s, z), (s, s, z), (-s, s, z)]
    idx = [0, 1, 2, 3] if normal > 0 else [0, 3, 2, 1]
    return np.array(pts), np.array([4]), np.array(idx), np.tile([0, 0, normal], (4, 1))


def _disk(radius=1.0, z=1.0, n=128):
    a = 2 * np.pi * np.arange(n) / n
    pts = np.concatenate([[[0, 0, z]], np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, z)], 1)])
    idx = np.concatenate([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)])
    return pts, np.full(n, 3), idx, np.tile([0, 0, -1.0], (n + 1, 1))


def _scene(tmp, parts, texture=None, name="s"):
    path = tmp / f"{name}.usda"
    stage = new_stage(path, "Z")
    for pname, geom in parts.items():
        define_mesh(stage, f"/World/{pname}", geom, albedo=(0.5, 0.5, 0.5))
    define_dome(stage, "/World/Dome", texture)
    stage.GetRootLayer().Save()
    return path


def _E(path, tmp, prim="/World/Receiver", **kw):
    if kw.get("occlusion") == "transfer":
        kw.setdefault("bounces", 0)  # the closed forms here are of the direct light (bounces: test_bounce.py)
    out = tmp / f"out_{kw.get('occlusion', 'none')}.usda"
    res = run(RunOptions(scene=path, out=out, cache_dir=None, **kw), stream=io.StringIO())
    return read_primvar(out, prim)[0], res


@pytest.mark.parametrize("h", [0.5, 1.0, 2.0])
@pytest.mark.parametrize("model", ["transfer", "ao"])
def test_disk_at_height_h(tmp_path, h, model):
    """E = πL h²/(1 + h²); the 128-gon disk is 0.04% smaller than the circle. One of 128
    rays is 0.8% of πL: the lattice resolves the cone to within one ray, and 2048 rays to
    0.15% of πL."""
    scene = _scene(tmp_path, {"Receiver": _quad(1e-3), "Disk": _disk(1.0, h)})
    E, _ = _E(scene, tmp_path, occlusion=model)
    expected = np.pi * h * h / (1 + h * h)
    assert np.abs(E - expected).max() < np.pi / 128, (E.mean(), expected)
    E_fine, _ = _E(scene, tmp_path, occlusion=model, occlusion_rays=2048)
    assert np.abs(E_fine - expected).max() < 1.5e-3 * np.pi


def test_inside_a_closed_box_is_dark(tmp_path):
    """Every ray is blocked, the sun's too: E = 0, up to the order-8 SH truncation of the
    sky (what the exact bake has and its SH does not: 2e-5 of E here)."""
    from stages.images.io import write_exr

    L = np.ones((64, 128, 3))
    L[20, 40] = 5e4  # a sun
    write_exr(tmp_path / "sun.exr", L)
    c = np.array([[x, y, z] for x in (-2, 2) for y in (-2, 2) for z in (-2, 2)], float)  # a cube of side 4
    faces = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    box = {f"Wall{k}": (c, np.array([4]), np.array(f), np.zeros((8, 3)) + (0, 0, 1)) for k, f in enumerate(faces)}
    box["Receiver"] = _quad(0.5)
    scene = _scene(tmp_path, box, "./sun.exr")
    E_none, _ = _E(scene, tmp_path)
    E, res = _E(scene, tmp_path, occlusion="transfer")
    assert E_none.min() > 1.0 and np.abs(E).max() < 1e-4 * E_none.max()
    assert res["visibility"].meshes["/World/Receiver"].occlusion.max() == 0.0


def test_beside_an_infinite_wall_sees_half_the_sky(tmp_path):
    """An upward-facing point at distance d from a wall a thousand times d tall and wide: the
    wall takes the half-space beyond it, E = πL/2 (less 0.1% for the wall's finite size)."""
    pts, counts, idx, n = _quad(2000.0)
    R = np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]])  # the quad turned to face -X at x = 1
    wall = (pts @ R.T + np.array([1.0, 0, 0]), counts, idx, n @ R.T)
    scene = _scene(tmp_path, {"Receiver": _quad(1e-3), "Wall": wall})
    E, _ = _E(scene, tmp_path, occlusion="transfer", occlusion_rays=1024)
    assert np.abs(E / (np.pi / 2) - 1).max() < 0.01


@pytest.mark.parametrize("model", ["transfer", "ao"])
def test_a_lone_convex_object_is_the_unoccluded_bake(tmp_path, model, shared):
    """A sphere alone under quarry (sun included): no ray finds an occluder beyond the
    facets' own grazing angles, so E equals the unoccluded bake (transfer: exactly where no
    ray was blocked; ao: through the bent normal, = N there)."""
    from stages.envmap.radiance import read_texels
    from stages.images.io import write_exr

    write_exr(tmp_path / "q.exr", read_texels(shared / "hdr/quarry_01_1k.hdr"))
    scene = _scene(tmp_path, {"Receiver": uv_sphere(96, 48)}, "./q.exr")
    E0, _ = _E(scene, tmp_path)
    E, res = _E(scene, tmp_path, occlusion=model)
    vis = res["visibility"].meshes["/World/Receiver"]
    clear = vis.occlusion[0] == 1.0
    assert clear.mean() > 0.98
    assert np.allclose(E[clear], E0[clear], rtol=1e-5, atol=1e-6 * E0.max())
    rel = np.sqrt(np.mean((E - E0) ** 2)) / np.sqrt(np.mean(E0**2))
    assert rel < 2e-3


def test_default_run_is_the_paper_and_loads_no_ray_tracer(tmp_path):
    import subprocess
    import sys

    from conftest import ROOT

    scene = _scene(tmp_path, {"Receiver": _quad(1.0), "Disk": _disk(1.0, 1.0)})
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); from pipeline.cli import main\n"
            f"rc = main(['run', {str(scene)!r}, '-o', {str(tmp_path / 'd.usda')!r}, '--no-cache'])\n"
            "print('embreex' in sys.modules); sys.exit(rc)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.split()[-1:] == ["False"], out.stderr
    E_default = read_primvar(tmp_path / "d.usda", "/World/Receiver")[0]
    E_none, _ = _E(scene, tmp_path, occlusion="none")
    assert np.array_equal(E_default, E_none) and np.allclose(E_default, np.pi, rtol=2e-3)


def test_occlusion_primvars_and_provenance(tmp_path):
    from pxr import Usd, UsdGeom

    scene = _scene(tmp_path, {"Receiver": _quad(1e-3), "Disk": _disk(1.0, 1.0)})
    out = tmp_path / "o.usda"
    run(RunOptions(scene=scene, out=out, cache_dir=None, occlusion="transfer", write_transfer=True),
        stream=io.StringIO())
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/World/Receiver")
    occ = UsdGeom.PrimvarsAPI(prim).GetPrimvar("ibl:occlusion")
    tr = UsdGeom.PrimvarsAPI(prim).GetPrimvar("ibl:transfer")
    assert np.allclose(np.array(occ.Get()), 0.5, atol=0.02)  # h = 1: half the cosine-weighted sky
    assert tr.GetElementSize() == 81 and len(tr.Get()) == 81 * 4
    custom = prim.GetAttribute("primvars:ibl:irradiance").GetCustomData()["ibl"]["occlusion"]
    assert custom["model"] == "transfer" and custom["rays"] == 128 and custom["shOrder"] == 8
    # An engine relights with the transfer: Σ_j T_j L_j, L_j of a constant dome L = 1.
    T = np.array(tr.Get()).reshape(4, 81)
    L_lm = np.zeros(81)
    L_lm[0] = np.sqrt(4 * np.pi)
    E = read_primvar(out, "/World/Receiver")[0][:, 0]
    assert np.allclose(T @ L_lm, E, rtol=1e-4)


def test_relighting_with_another_hdr_reuses_the_tracing(tmp_path, shared):
    from stages.envmap.radiance import read_texels
    from stages.images.io import write_exr

    for name in ("quarry_01_1k", "venice_sunset_1k"):
        write_exr(tmp_path / f"{name}.exr", read_texels(shared / f"hdr/{name}.hdr"))
    scene = _scene(tmp_path, {"Receiver": uv_sphere(32, 16), "Floor": _quad(10.0, -1.0)}, "./quarry_01_1k.exr")
    cache = tmp_path / "cache"
    err = io.StringIO()
    first = run(RunOptions(scene=scene, out=tmp_path / "a.usda", cache_dir=cache, occlusion="transfer"), stream=err)
    second = run(RunOptions(scene=scene, out=tmp_path / "b.usda", cache_dir=cache, occlusion="transfer",
                            env=tmp_path / "venice_sunset_1k.exr"), stream=err)
    lines = {ln[1:12].strip(): ln for ln in err.getvalue().splitlines()[-10:]}
    assert "cached" in lines["visibility"]
    traced_first = first["visibility"].traced + first["shadows"].traced
    traced_second = second["visibility"].traced + second["shadows"].traced
    assert first["visibility"].traced > 0 and second["visibility"].traced == 0
    assert traced_second <= 0.1 * traced_first


def test_the_shadows_stage_traces_against_the_visibility_stage_s_bvh_as_against_its_own(tmp_path, shared,
                                                                                        monkeypatch):
    """A fresh run hands the visibility stage's Embree scene to the shadows stage (one BVH
    built, not two); a run whose visibility comes from the cache builds its own. The sun's
    shadow rays give the same answers and the same count (the stage's own rays, not the
    visibility stage's)."""
    from stages.envmap.radiance import read_texels
    from stages.geometry import rays as rays_mod
    from stages.images.io import write_exr

    write_exr(tmp_path / "quarry.exr", read_texels(shared / "hdr/quarry_01_1k.hdr"))
    scene = _scene(tmp_path, {"Receiver": uv_sphere(32, 16), "Floor": _quad(10.0, -1.0)}, "./quarry.exr")
    cache = tmp_path / "cache"
    built, init = [], rays_mod.Occluders.__init__
    monkeypatch.setattr(rays_mod.Occluders, "__init__", lambda self, *a, **k: (built.append(1), init(self, *a, **k))[1])
    first = run(RunOptions(scene=scene, out=tmp_path / "a.usda", cache_dir=cache, occlusion="transfer"),
                stream=io.StringIO())
    assert len(built) == 1
    second = run(RunOptions(scene=scene, out=tmp_path / "b.usda", cache_dir=cache, occlusion="transfer"),
                 stream=io.StringIO())
    assert len(built) == 2
    assert first["visibility"].traced > 0 and second["visibility"].traced == 0
    assert not first["visibility"].bvh and not second["visibility"].bvh  # taken by the shadows stage, or none
    a, b = first["shadows"], second["shadows"]
    assert a.traced == b.traced > 0 and a.meshes.keys() == b.meshes.keys()
    assert all(np.array_equal(x, y) for k in a.meshes for x, y in zip(a.meshes[k], b.meshes[k]))


def test_a_long_trace_shows_its_rays_parts_in_a_progress_bar_when_asked(tmp_path):
    """One pose of a scene is one step of the stage's own loop: the bar that moves is the
    rays' parts (and, with bounces, the closest hits'), as they are traced; none unless asked
    for (or on a terminal)."""
    scene = _scene(tmp_path, {"Receiver": uv_sphere(32, 16), "Floor": _quad(10.0, -1.0)}, None)
    shown = io.StringIO()
    run(RunOptions(scene=scene, out=tmp_path / "a.usda", cache_dir=None, occlusion="transfer"), stream=shown,
        progress=True)
    text = shown.getvalue()
    assert "visibility: rays" in text and "visibility: closest hits" in text
    quiet = io.StringIO()
    run(RunOptions(scene=scene, out=tmp_path / "b.usda", cache_dir=None, occlusion="transfer"), stream=quiet)
    assert "visibility: rays" not in quiet.getvalue()


def test_moving_geometry_is_traced_at_each_pose_and_still_geometry_once(tmp_path):
    from pxr import Gf, Usd, UsdGeom

    path = tmp_path / "anim.usda"
    stage = new_stage(path, "Z")
    define_mesh(stage, "/World/Receiver", _quad(1e-3), albedo=(0.5,) * 3)
    disk = define_mesh(stage, "/World/Disk", _disk(1.0, 0.0))
    op = disk.AddTranslateOp()
    for t, h in ((1, 0.5), (2, 1.0), (3, 1.0), (4, 2.0)):
        op.Set(Gf.Vec3d(0, 0, h), t)
    dome = define_dome(stage, "/World/Dome", None)
    rot = dome.AddRotateZOp()
    rot.Set(0.0, 1)
    rot.Set(90.0, 4)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(4)
    stage.GetRootLayer().Save()
    out = tmp_path / "o.usda"
    res = run(RunOptions(scene=path, out=out, cache_dir=None, occlusion="transfer", bounces=0), stream=io.StringIO())
    vis = res["visibility"]
    assert vis.times == [1.0, 2.0, 3.0, 4.0] and vis.configurations == 3  # 2 and 3: the same pose
    for t, h in ((1, 0.5), (2, 1.0), (4, 2.0)):
        E = read_primvar(out, "/World/Receiver", time=t)[0]
        assert np.abs(E - np.pi * h * h / (1 + h * h)).max() < np.pi / 128
    # A static scene under a turning dome is traced once.
    stage = Usd.Stage.Open(str(path))
    UsdGeom.Xformable(stage.GetPrimAtPath("/World/Disk")).ClearXformOpOrder()
    stage.GetRootLayer().Save()
    res = run(RunOptions(scene=path, out=out, cache_dir=None, occlusion="transfer"), stream=io.StringIO())
    assert res["visibility"].configurations == 1


def test_degenerate_triangles_and_huge_coordinates(tmp_path, run_cli):
    pts, counts, idx, n = _quad(1.0)
    pts = np.concatenate([pts, [[5, 5, 1], [5, 5, 1], [5, 5, 1]]])  # a zero-area triangle above
    geom = (pts, np.array([4, 3]), np.concatenate([idx, [4, 5, 6]]), np.concatenate([n, np.tile([0, 0, 1], (3, 1))]))
    scene = _scene(tmp_path, {"Receiver": geom})
    E, _ = _E(scene, tmp_path, occlusion="transfer")
    assert np.isfinite(E).all() and np.allclose(E[:4], np.pi, rtol=2e-3)
    far = _quad(1.0)
    scene = _scene(tmp_path, {"Receiver": (far[0] + 1e16, *far[1:])}, name="far")
    code, _, err = run_cli("run", scene, "--occlusion", "transfer", "--no-cache")
    assert code == 1 and err.count("error:") == 1 and "beyond what float32 ray tracing resolves" in err


def test_kernel_rays_equal_the_numpy_reference():
    from stages.geometry import rays
    from stages.kernels import rays as rays_kernel

    rng = np.random.default_rng(5)
    N = rng.standard_normal((50, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    P, G = rng.standard_normal((50, 3)), N.copy()
    idx = np.arange(7, 57)
    u0, v0 = rays.lattice(64)
    O, D = rays_kernel.make_rays(P, N, G, np.full(50, 1e-3), idx, u0, v0, rays.R2)
    ref = rays.cosine_directions(N, idx, 64).reshape(-1, 3)
    assert np.abs(D - ref).max() < 1e-6 and np.allclose(O, np.repeat(P + 1e-3 * G, 64, axis=0), atol=1e-6)
    assert ((D.reshape(50, 64, 3) * N[:, None]).sum(-1) >= -1e-6).all()  # the upper hemisphere
    from stages.envmap import sh

    hit = np.where(rng.random(50 * 64) < 0.4, 0, -1).astype(np.int32)
    vis, bent, T = rays_kernel.accumulate(hit, D, N, 64, 4)
    occluded = (hit != -1).reshape(50, 64)
    Y = sh.basis(D.astype(np.float64), 4).reshape(25, 50, 64)
    assert np.allclose(T, (Y * occluded).sum(-1).T * np.pi / 64, atol=1e-5)
    assert np.allclose(vis, 1 - occluded.mean(1))


_SCENES = {
    "sky_sun": ("samples/sky_sun.usda", None, 0.01),
    "cornell": ("usd/CornellBox/usdpreviewsurface/cornell-box.usda", "hdr/quarry_01_1k.hdr", 0.02),
    "mcusd": ("usd/McUsd/McUsd.usda", None, 0.02),
}


@pytest.mark.parametrize("name", list(_SCENES))
def test_transfer_against_mitsubas_occluded_reference(name, tmp_path, run_cli):
    """The issue's floors at the default rays and order: sky_sun <= 1% RMS, CornellBox with
    quarry and McUsd <= 2% (README, "Occlusion", for the measured table)."""
    import json

    from conftest import ROOT

    path, env, limit = _SCENES[name]
    if not path.startswith("samples") and not SHARED.is_dir():
        pytest.skip("../shared/data is absent")
    scene = ROOT / path if path.startswith("samples") else SHARED / path
    args = ["validate", scene, "-o", tmp_path / "rep", "--occlusion", "transfer", "--bounces", "0",
            "--cache-dir", tmp_path / "c"]  # the direct model against the direct reference
    if env:
        args += ["--env", SHARED / env]
    code, out, err = run_cli(*args)
    if code == 1 and "libLLVM" in err:
        pytest.skip("Mitsuba's LLVM backend is unavailable")
    assert code == 0, err
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    total = rep["total_error"]
    assert total["rms"] < limit, total


def test_bent_normals_are_written_unit_and_in_object_space(tmp_path, run_cli):
    """With --occlusion the layer carries primvars:ibl:bentNormal (issue 27): unit vectors in
    the mesh's own space, so on a convex sphere turned 90 degrees about X they follow its
    local normals (a world-space bent normal would be 90 degrees off)."""
    from pxr import Usd, UsdGeom

    from scenes import sphere_scene

    scene = sphere_scene(tmp_path, np.ones((32, 64, 3)), mesh_rotate=(90.0, 0.0, 0.0))
    out = tmp_path / "out.usda"
    code, _, err = run_cli("run", scene, "--occlusion", "ao", "-o", out)
    assert code == 0, err
    stage = Usd.Stage.Open(str(out))  # held: the prim lives only as long as its stage
    api = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Sphere"))
    pv = api.GetPrimvar("ibl:bentNormal")
    assert pv and str(pv.GetTypeName()) == "normal3f[]"
    b = np.array(pv.ComputeFlattened(), dtype=np.float64)
    n = np.array(api.GetPrimvar("normals").ComputeFlattened(), dtype=np.float64)
    assert np.allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-5)
    assert (np.einsum("ij,ij->i", b, n / np.linalg.norm(n, axis=1, keepdims=True)) > 0.97).all()


@pytest.mark.parametrize("scene_path", ["samples/courtyard.usda", "chess"])
def test_the_compiled_embree_caller_answers_as_embreex(scene_path):
    """The rays traced by the extension through Embree's own library equal embreex's on a real
    scene: every occlusion answer (unbounded and with a tfar) and every closest hit (a scene
    built without embreex's robust flag missed 92 of 50,528 grazing hits on the courtyard)."""
    from conftest import ROOT
    from stages.geometry import rays
    from stages.geometry.mesh import per_position
    from stages.kernels import rays as rays_kernel
    from stages.usd.scene import read_scene

    if scene_path == "chess":
        path = SHARED / "usd/OpenChessSet/chess_set.usda"
        if not path.exists():
            pytest.skip("the shared OpenChessSet is absent")
    else:
        path = ROOT / scene_path
    scene = read_scene(path, expand_instancers=True)
    meshes = [per_position(m) for m in scene.meshes]
    verts, tris = rays.world_triangles(meshes, lambda m: 0)
    ours, theirs = rays.Occluders(verts, tris), rays.Occluders(verts, tris, native=False)
    assert ours.native and not theirs.native
    O, D = [], []
    for m in meshes[:4]:
        P, N, G, ok = rays.receivers(m, 0)
        idx = np.nonzero(ok)[0][:20000]
        u0, v0 = rays.lattice(32)
        o, d = rays_kernel.make_rays(P[idx], N[idx], G[idx], ours.epsilon(P)[idx], idx, u0, v0, rays.R2)
        O.append(o)
        D.append(d)
    O, D = np.concatenate(O), np.concatenate(D)
    a, b = ours.hits(O, D), theirs.hits(O, D)
    assert 0.05 < (a != -1).mean() < 0.95 and np.array_equal(a, b)
    tfar = np.full(len(O), 0.02 * ours.diagonal, np.float32)
    assert np.array_equal(ours.hits(O, D, tfar), theirs.hits(O, D, tfar))
    for mine, embreex in zip(rays.closest(ours, O, D), rays.closest(theirs, O, D)):
        assert np.array_equal(mine, embreex)  # triangle, u, v: the same BVH, the same hits
    n = 50000
    p1, _, _, t1 = ours.closest_once(O[:n], D[:n], distances=True)
    p2, u2, v2, t2 = theirs.closest_once(O[:n], D[:n], distances=True)
    assert np.array_equal(t1, t2) and np.array_equal(np.isinf(t1), p1 < 0)  # the hit distances too
    h = p2 >= 0
    X = ((1 - u2 - v2)[h, None] * verts[tris[p2[h], 0]] + u2[h, None] * verts[tris[p2[h], 1]]
         + v2[h, None] * verts[tris[p2[h], 2]])
    assert np.allclose(O[:n][h] + t2[h, None] * D[:n][h], X, atol=1e-4 * ours.diagonal)
