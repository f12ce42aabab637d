"""Interreflection (stages/lighting/bounce.py, docs/occlusion.md "Bounces"), against closed
forms: the spherical cavity (an integrating sphere with an opening), the white furnace,
a closed box; ``--bounces 0`` is the shadowed direct light alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import read_primvar
from samples.make_samples import define_dome, define_mesh, new_stage


def cavity(alpha_deg: float, n_lon: int = 96, n_lat: int = 48):
    """(points, counts, indices, normals) of a unit sphere less the polar cap of half-angle
    ``alpha_deg`` about +Y, normals inward."""
    a = np.radians(alpha_deg)
    theta = np.linspace(a, np.pi, n_lat + 1)[:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    rings = [np.stack([np.sin(t) * np.sin(lon), np.full_like(lon, np.cos(t)), np.sin(t) * np.cos(lon)], 1)
             for t in theta]
    P = np.concatenate(rings + [np.array([[0.0, -1.0, 0.0]])])
    counts, idx = [], []
    for r in range(n_lat - 1):
        a0, b0 = r * n_lon, (r + 1) * n_lon
        for i in range(n_lon):
            j = (i + 1) % n_lon
            counts.append(4)
            idx += [a0 + i, a0 + j, b0 + j, b0 + i]
    pole, a0 = len(P) - 1, (n_lat - 1) * n_lon
    for i in range(n_lon):
        counts.append(3)
        idx += [a0 + i, a0 + (i + 1) % n_lon, pole]
    return P, np.array(counts), np.array(idx), -P


def cavity_scene(tmp: Path, rho, alpha: float = 60.0, **kw) -> Path:
    path = tmp / "cavity.usda"
    stage = new_stage(path)
    define_mesh(stage, "/World/Cavity", cavity(alpha, **kw), albedo=tuple(rho))
    define_dome(stage, "/World/Dome", None)  # a constant dome of radiance 1
    stage.GetRootLayer().Save()
    return path


def inner(layer: Path, alpha: float, name="ibl:irradiance") -> np.ndarray:
    """The primvar at the cavity's vertices at least 15° below its rim."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(layer))  # held: a prim of an expired stage is invalid
    P = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cavity")).GetPointsAttr().Get())
    E, _ = read_primvar(layer, "/World/Cavity", name)
    return E[np.degrees(np.arccos(np.clip(P[:, 1], -1, 1))) > alpha + 15]


def exact(rho, alpha: float, bounces: float) -> np.ndarray:
    """E = πLf Σ_{k<=bounces} (ρ(1 − f))^k, f = (1 − cos α)/2 (L = 1)."""
    f = (1 - np.cos(np.radians(alpha))) / 2
    r = np.asarray(rho) * (1 - f)
    return np.pi * f * (1 / (1 - r) if bounces == np.inf else sum(r**k for k in range(int(bounces) + 1)))


@pytest.mark.parametrize("bounces", ["1", "2", "auto"])
def test_spherical_cavity_matches_its_closed_form_bounce_by_bounce(tmp_path, run_cli, bounces):
    rho, alpha = (0.6, 0.4, 0.2), 60.0
    scene = cavity_scene(tmp_path, rho, alpha)
    out = tmp_path / "out.usda"
    code, _, err = run_cli("run", scene, "-o", out, "--occlusion", "transfer", "--occlusion-rays", "256",
                           "--bounces", bounces, "--no-cache")
    assert code == 0, err
    E = inner(out, alpha)
    want = exact(rho, alpha, np.inf if bounces == "auto" else int(bounces))
    assert np.allclose(E.mean(axis=0), want, rtol=3e-3), (E.mean(axis=0), want)  # per channel: RGB throughout
    assert np.sqrt(np.mean((E / want - 1) ** 2)) < 0.03  # per vertex: the rays' noise
    direct = inner(out, alpha, "ibl:irradianceDirect")
    indirect = inner(out, alpha, "ibl:irradianceIndirect")
    assert np.allclose(direct + indirect, E, rtol=1e-5, atol=1e-6)
    assert np.allclose(direct.mean(axis=0), exact(rho, alpha, 0), rtol=3e-3)


def test_white_furnace_gives_pi_l_everywhere(tmp_path, run_cli):
    """Every surface of albedo 1 in an open scene under a constant dome: E = πL at every point
    (light is neither made nor lost), which only all bounces together give."""
    scene = cavity_scene(tmp_path, (1.0, 1.0, 1.0), 60.0)
    out = tmp_path / "out.usda"
    code, outp, err = run_cli("run", scene, "-o", out, "--occlusion", "transfer", "--occlusion-rays", "256", "--no-cache")
    assert code == 0, err
    assert "bounce(s) of light" in outp
    E = inner(out, 60.0)
    assert np.allclose(E, np.pi, rtol=5e-3), (E.min(), E.max())


def test_bounces_zero_is_the_shadowed_direct_light_value_for_value(tmp_path, run_cli):
    scene = cavity_scene(tmp_path, (0.5, 0.5, 0.5), 60.0, n_lon=32, n_lat=16)
    runs = {}
    for b in ("0", "auto"):
        out = tmp_path / f"out{b}.usda"
        code, _, err = run_cli("run", scene, "-o", out, "--occlusion", "transfer", "--occlusion-rays", "64",
                               "--bounces", b, "--no-cache")
        assert code == 0, err
        runs[b] = out
    E0, _ = read_primvar(runs["0"], "/World/Cavity")
    direct, _ = read_primvar(runs["auto"], "/World/Cavity", "ibl:irradianceDirect")
    assert np.array_equal(E0, direct)  # closest-hit rays find the same occluders as occlusion rays
    from pxr import Usd, UsdGeom

    s0, s1 = Usd.Stage.Open(str(runs["0"])), Usd.Stage.Open(str(runs["auto"]))
    pv = UsdGeom.PrimvarsAPI(s0.GetPrimAtPath("/World/Cavity"))
    assert not pv.GetPrimvar("ibl:irradianceIndirect")
    info = pv.GetPrimvar("ibl:irradiance").GetAttr().GetCustomData()["ibl"]["occlusion"]
    assert "bounces" not in info
    info = UsdGeom.PrimvarsAPI(s1.GetPrimAtPath("/World/Cavity")).GetPrimvar("ibl:irradiance").GetAttr() \
        .GetCustomData()["ibl"]["occlusion"]
    assert info["bounceRequest"] == "auto" and 1 <= info["bounces"] <= 64 and info["bounceResidual"] < 1e-3


def test_in_a_closed_box_each_row_of_w_sums_to_one_and_constant_light_converges_to_e0_over_1_minus_rho():
    """Inside a closed box every ray hits a front face: a receiver's row of W (the
    barycentrics over K rays) sums to 1, so with albedo ρ it sums to ρ, and a constant E₀
    injected converges to E₀ / (1 − ρ)."""
    from stages.geometry import rays
    from stages.geometry.mesh import time_index
    from stages.lighting import bounce
    from stages.lighting.visibility import trace_mesh
    from stages.usd.scene import MeshData

    # a cube of 6 faces split 4x4, normals inward, one mesh
    pts, counts, idx, nrm = [], [], [], []
    for axis in range(3):
        for s in (-1.0, 1.0):
            u, v = [a for a in range(3) if a != axis]
            g = np.linspace(-1, 1, 5)
            base = len(pts)
            for gu in g:
                for gv in g:
                    p = np.zeros(3)
                    p[axis], p[u], p[v] = s, gu, gv
                    pts.append(p)
                    n = np.zeros(3)
                    n[axis] = -s
                    nrm.append(n)
            for i in range(4):
                for j in range(4):
                    a = base + i * 5 + j
                    counts.append(4)
                    idx += [a, a + 1, a + 6, a + 5]
    P, N = np.array(pts), np.array(nrm)
    mesh = MeshData(path="/Box", geometry_key="box", face_counts=np.array(counts), face_indices=np.array(idx),
                    n_points=len(P), normals_interpolation="vertex", normal_indices=None, normals_source="test",
                    times=[None], local_normals=[N], l2w=[np.eye(4)], local_points=[P])
    topo = bounce.topology([mesh])
    verts, tris = rays.world_triangles([mesh], lambda m: time_index(m.times, None))
    occl = rays.Occluders(verts, tris)
    normals = bounce.world_element_normals([mesh], lambda m: 0)
    tn = bounce.triangle_frames(verts, tris, topo, normals)[0]
    *_, W, back, _ = trace_mesh(occl, mesh, 0, 64, None, (topo, tn, None))
    assert np.allclose(W.row_sums(), 1.0, atol=1e-5) and back.max() == 0
    g = bounce.Gather(bounce.RowBlocks([W], W.shape), back)
    rho = np.full((topo.receivers, 3), 0.5, np.float32)
    E0 = np.full((1, topo.receivers, 3), 2.0)
    res = bounce.interreflect(topo, [g], [E0], rho, 60)
    assert np.allclose(E0[0] + res.indirect[0][0], 2.0 / (1 - 0.5), rtol=1e-4)
    res = bounce.interreflect(topo, [g], [E0], rho, "auto")
    assert np.allclose(E0[0] + res.indirect[0][0], 4.0, rtol=2e-3) and res.bounces < 20


def test_a_nearly_closed_white_scene_stops_at_the_cap_with_a_warning(tmp_path, run_cli):
    scene = cavity_scene(tmp_path, (1.0, 1.0, 1.0), 4.0, n_lon=32, n_lat=16)
    code, out, err = run_cli("run", scene, "-o", tmp_path / "o.usda", "--occlusion", "transfer", "--occlusion-rays",
                             "32", "--no-cache")
    assert code == 0, err
    assert "warning: bounces: stopped at 64" in out


@pytest.mark.parametrize("args,needle", [
    (["--bounces", "2"], "--bounces needs --occlusion transfer"),
    (["--occlusion", "ao", "--bounces", "auto"], "--bounces needs --occlusion transfer"),
    (["--occlusion", "transfer", "--bounces", "-1"], "--bounces"),
    (["--occlusion", "transfer", "--bounces", "1.5"], "--bounces"),
    (["--occlusion", "transfer", "--bounces", "65"], "--bounces"),
])
def test_bad_bounces_are_usage_errors(tmp_path, capsys, args, needle):
    from pipeline.cli import main

    scene = cavity_scene(tmp_path, (0.5, 0.5, 0.5), 60.0, n_lon=8, n_lat=4)
    with pytest.raises(SystemExit) as exc:  # argparse's usage error
        main(["run", str(scene), "-o", str(tmp_path / "o.usda"), *args])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and needle in err.strip().splitlines()[-1], err  # usage, then one error line
    assert not (tmp_path / "o.usda").exists()


def test_relighting_reuses_the_traced_bounce_operator(tmp_path, run_cli):
    """W depends on geometry and rays only: another dome, or another albedo, costs the
    bounces, not the tracing."""
    from scenes import sphere_scene

    scene = cavity_scene(tmp_path, (0.5, 0.5, 0.5), 60.0, n_lon=32, n_lat=16)
    cache = tmp_path / "cache"
    common = ["--occlusion", "transfer", "--occlusion-rays", "64", "--cache-dir", cache]
    code, _, err = run_cli("run", scene, "-o", tmp_path / "a.usda", *common)
    assert code == 0 and "visibility ] ran" in err, err
    sphere_scene(tmp_path, np.full((16, 32, 3), 2.0), name="env")
    code, _, err = run_cli("run", scene, "-o", tmp_path / "b.usda", "--env", tmp_path / "env.exr", *common)
    assert code == 0, err
    line = next(ln for ln in err.splitlines() if ln.startswith("[visibility"))
    assert "cached" in line, line
    code, _, err = run_cli("run", scene, "-o", tmp_path / "c.usda", "--env", tmp_path / "env.exr", *common[:-2],
                           "--no-cache")
    assert code == 0, err
    assert np.array_equal(inner(tmp_path / "b.usda", 60.0), inner(tmp_path / "c.usda", 60.0))  # the cached W
    ratio = inner(tmp_path / "b.usda", 60.0).mean() / inner(tmp_path / "a.usda", 60.0).mean()
    assert abs(ratio - 2.0) < 0.01  # twice the light (a constant texture against an untextured dome)


def test_the_cli_bounce_limit_is_the_library_s():
    from stages import visibility
    from stages.lighting import bounce

    assert visibility.MAX_BOUNCES == bounce.MAX_BOUNCES


def test_a_scene_of_many_large_triangles_gets_at_most_the_source_budget(monkeypatch):
    """Source grids widen their spacing until the scene holds at most MAX_SOURCES points (a
    field of long strips would otherwise get a full grid on every one), and a lone large
    quad still gets its grid at the scene's spacing."""
    from stages.lighting import refine
    from stages.usd.scene import MeshData

    def strips(n):
        x = np.repeat(0.02 * np.arange(n, dtype=float), 2)
        P = np.concatenate([np.stack([x, np.tile([0.0, 10.0], n), np.zeros(2 * n)], 1),
                            np.stack([x + 0.01, np.tile([0.0, 10.0], n), np.zeros(2 * n)], 1)])
        idx = np.concatenate([[2 * i, 2 * n + 2 * i, 2 * n + 2 * i + 1, 2 * i + 1] for i in range(n)])
        return MeshData(path="/Strips", geometry_key=f"strips{n}", face_counts=np.full(n, 4), face_indices=idx,
                        n_points=len(P), normals_interpolation="vertex", normal_indices=None, normals_source="test",
                        times=[None], local_normals=[np.tile([0, 0, 1.0], (len(P), 1))], l2w=[np.eye(4)],
                        local_points=[P])

    monkeypatch.setattr(refine, "MAX_SOURCES", 20_000)
    many = refine.scene_sources([strips(200)])[0]
    assert many is not None and 0.5 * refine.MAX_SOURCES < len(many.bary) <= refine.MAX_SOURCES
    one = refine.scene_sources([strips(1)])[0]
    spacing = np.hypot(10.0, 0.01) / refine.scene_target([strips(1)])  # the diagonal over the target: 48
    assert one.level.max() == min(refine.MAX_LEVEL, round(spacing))


def test_a_ray_beside_a_contact_reads_only_the_corners_its_origin_sees():
    """docs/occlusion.md, "Contacts": a wall standing on a floor, the floor's corners under the
    wall buried: a ray from the wall's foot that lands on the floor within a grid spacing, in a
    triangle with a buried corner, keeps the corner in front of the wall and loses the one
    behind it (the segment to it crosses the wall); a hit in a triangle with no buried corner
    reads every corner."""
    from stages.geometry import rays
    from stages.lighting import bounce

    # floor: triangle 0 (corners 0, 1, 2) under the wall's foot at x = 0; the wall: x = 0, z in [0, 1]
    verts = np.array([[-0.5, -1, 0], [0.5, -1, 0], [0.0, 1, 0],      # floor triangle straddling the wall
                      [2.0, -1, 0], [3.0, -1, 0], [2.5, 1, 0],       # a floor triangle far from it
                      [0, -5, -0.01], [0, 5, -0.01], [0, 5, 1], [0, -5, 1]], np.float32)
    tris = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8], [6, 8, 9]], np.int32)
    occl = rays.Occluders(verts, tris)
    topo = bounce.Topology(tri_corners=np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8], [6, 8, 9]], np.int64),
                           corner_element=np.arange(10, dtype=np.int64), element_offsets=np.array([0, 10]),
                           corner_offsets=np.array([0, 10]), tri_level=np.ones(4, np.int32),
                           tri_sub=np.full(4, -1, np.int64))
    ok = np.ones(10, np.uint8)
    ok[2] = 0  # the floor's corner under the wall's top edge line: buried
    pos = verts.astype(np.float64)
    nrm = np.tile([0.0, 0.0, 1.0], (10, 1))
    tn, spacing = bounce.triangle_frames(verts, tris, topo, nrm)
    contacts = bounce.Contacts(spacing, pos, nrm, occl.epsilon(pos))
    O = np.array([[0.01, -0.3, 0.01], [0.01, -0.3, 0.01], [0.01, -0.3, 0.5]], np.float32)
    target = np.array([[0.2, -0.3, 0.0], [2.5, 0.0, 0.0], [0.2, -0.3, 0.0]])
    D = (target - O) / np.linalg.norm(target - O, axis=1, keepdims=True)
    prim, u, v, t = occl.closest_once(O, D.astype(np.float32), distances=True)
    assert list(prim) == [0, 1, 0]
    mask, near = bounce.contact_mask(occl, O, D, prim, u, v, t, topo, tn, ok, contacts)
    # ray 0: near, in a triangle with a buried corner: corner 0 (x = -0.5, behind the wall) is lost
    assert mask is not None and mask[0] == 0b110
    assert mask[1] == 7  # far from any buried corner
    assert t[2] < contacts.spacing[0] and mask[2] == 0b110  # from higher up the wall: still within a spacing
    # the two contact rays' records, as the gather reads them: where they land, the floor's normal
    # towards them, the corners they read with corner 0 weightless
    assert list(near.receiver) == [0, 2] and np.allclose(near.position, target[[0, 2]], atol=1e-5)
    assert np.allclose(near.normal, [0, 0, 1]) and list(near.corners[0]) == [0, 1, 2]
    assert np.allclose(near.weights.sum(axis=1), 1) and np.all(near.weights[:, 0] == 0)


def test_cornell_box_bounces_against_mitsubas_all_bounce_reference(tmp_path, run_cli):
    """Issue 25: CornellBox under quarry with --occlusion transfer and auto bounces against
    Mitsuba's path tracer (direct by the MIS estimator, indirect by ``path``), 1,024 spp: the
    total error under 2.2% RMS (reference noise 1.5%; 2.09% measured, 2.27% before the rays
    beside the boxes' bases took the sun's shadow at their own hits, 3.7% before they read only
    the corners they see) and the bias under 0.5%."""
    import json

    from conftest import SHARED

    path = SHARED / "usd/CornellBox/usdpreviewsurface/cornell-box.usda"
    if not path.exists():
        pytest.skip("../shared/data is absent")
    code, out, err = run_cli("validate", path, "--env", SHARED / "hdr/quarry_01_1k.hdr", "--occlusion", "transfer",
                             "--spp", "1024", "-o", tmp_path / "rep", "--cache-dir", tmp_path / "c")
    if code == 1 and "libLLVM" in err:
        pytest.skip("Mitsuba's LLVM backend is unavailable")
    assert code == 0, err
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["all_bounce_reference"]["max_depth"] == -1
    assert rep["total_error"]["rms"] < 0.022, rep["total_error"]
    assert abs(rep["all_bounce_reference"]["bias"]) < 0.005


def test_the_gather_stride_keeps_every_ray_within_the_budget_and_a_rank_1_lattice_past_it():
    """Within GATHER_BUDGET the gather reads every ray; past it every s-th, s a power of two,
    never fewer than MIN_GATHER_RAYS; the reordered lattice is the same points, the gather's
    first."""
    from stages.geometry.rays import lattice
    from stages.lighting import bounce

    assert bounce.gather_stride(bounce.GATHER_BUDGET // 128, 128) == 1
    s = bounce.gather_stride(4 * bounce.GATHER_BUDGET // 128, 128)
    assert s == 4
    assert bounce.gather_stride(10**12, 128) == 128 // bounce.MIN_GATHER_RAYS
    u0, v0, G = bounce.ray_order(128, 4)
    U, V = lattice(128)
    assert G == 32 and np.array_equal(u0[:G], U[::4]) and np.array_equal(v0[:G], V[::4])
    assert np.array_equal(np.sort(u0), np.sort(U)) and np.array_equal(np.sort(v0), np.sort(V))


def test_past_the_budget_the_cavity_still_matches_its_closed_form(tmp_path, run_cli, monkeypatch):
    """The spherical cavity with the gather forced to 16 of 256 rays (a scene past the
    budget) and its indirect E averaged over each vertex's ring: the closed form per channel
    to 1%, per vertex within 2.5%, and the direct light as before (only the gather changes:
    the occlusion rays are all 256)."""
    from stages.lighting import bounce

    rho, alpha = (0.6, 0.4, 0.2), 60.0
    scene = cavity_scene(tmp_path, rho, alpha)
    monkeypatch.setattr(bounce, "GATHER_BUDGET", 1)
    out = tmp_path / "out.usda"
    code, _, err = run_cli("run", scene, "-o", out, "--occlusion", "transfer", "--occlusion-rays", "256",
                           "--no-cache")
    assert code == 0, err
    E = inner(out, alpha)
    want = exact(rho, alpha, np.inf)
    assert np.allclose(E.mean(axis=0), want, rtol=1e-2), (E.mean(axis=0), want)
    # per vertex 1.9% (every ray: 1.4%; the 16 rays without the ring's average: 3.2%)
    assert np.sqrt(np.mean((E / want - 1) ** 2)) < 0.025
    direct = inner(out, alpha, "ibl:irradianceDirect")
    assert np.allclose(direct.mean(axis=0), exact(rho, alpha, 0), rtol=3e-3)


def test_ring_and_fill_operators_on_a_creased_grid():
    """docs/occlusion.md, "Bounces": on a 4x4-vertex quad grid folded 90° along its middle
    column, a receiver's ring is itself and its edge neighbours on its side of the crease
    (equal weights); a buried receiver is filled with the mean over its faces of each face's
    unburied receivers' mean, and a receiver whose faces are all buried keeps its value."""
    from stages.lighting import bounce
    from stages.usd.scene import MeshData

    n = 4
    ij = np.array([(i, j) for j in range(n) for i in range(n)], float)
    fold = ij[:, 0] >= 2  # x = 2..3 turned up: points (2, y, x - 2) with the normal along -x
    P = np.stack([np.where(fold, 2.0, ij[:, 0]), ij[:, 1], np.where(fold, ij[:, 0] - 2, 0.0)], 1)
    N = np.where(fold[:, None], [-1.0, 0, 0], [0, 0, 1.0])
    N[ij[:, 0] == 2] = [-0.7071, 0, 0.7071]  # the crease column: between both
    faces = [[j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i] for j in range(n - 1) for i in range(n - 1)]
    mesh = MeshData(path="/Grid", geometry_key="grid", face_counts=np.full(len(faces), 4),
                    face_indices=np.concatenate(faces), n_points=len(P), normals_interpolation="vertex",
                    normal_indices=None, normals_source="test", times=[None], local_normals=[N], l2w=[np.eye(4)],
                    local_points=[P])
    E = np.arange(3 * len(P), dtype=float).reshape(-1, 3) ** 1.5
    ring = bounce.ring_operator(mesh).apply(E)
    v = 1 * n + 1  # interior of the flat half: itself and its four edge neighbours (the crease column's normal is 45° off)
    assert np.allclose(ring[v], E[[v, v - 1, v - n, v + n]].mean(axis=0))  # v + 1 sits on the crease
    assert np.allclose(bounce.ring_operator(mesh).apply(np.ones((len(P), 5))), 1.0)
    buried = np.zeros(len(P), bool)
    buried[[0, 1, 4, 5]] = True  # the flat half's corner face entirely buried
    filled = E.copy()
    fill = bounce.fill_operator(mesh, buried)
    fill.apply(filled)
    assert np.array_equal(filled[0], E[0])  # its only face is all buried: kept
    # receiver 5's faces: (0,1,5,4) all buried, (1,2,6,5) good {2, 6}, (4,5,9,8) good {8, 9}, (5,6,10,9) good {6, 9, 10}
    want = (E[[2, 6]].mean(0) + E[[8, 9]].mean(0) + E[[6, 9, 10]].mean(0)) / 3
    assert np.allclose(filled[5], want) and set(fill.rows) == {1, 4, 5}
    assert bounce.fill_operator(mesh, np.zeros(len(P), bool)) is None


def test_contact_hits_in_a_mixed_cell_take_their_own_sun_shadow():
    """docs/occlusion.md, "Contacts": a wall (x = 0, 1 high) on a floor, the sun low from -x: of
    two contact records in cells whose corners disagree about the sun, the hit behind the wall
    traces itself into shadow and the one in front into the sun; a record whose corners agree
    traces nothing."""
    from stages.geometry import rays
    from stages.lighting import bounce, shadows

    verts = np.array([[-0.5, -1, 0], [0.5, -1, 0], [0.0, 1, 0], [0, -5, -0.01], [0, 5, -0.01], [0, 5, 1],
                      [0, -5, 1]], np.float32)
    tris = np.array([[0, 1, 2], [3, 4, 5], [3, 5, 6]], np.int32)
    occl = rays.Occluders(verts, tris)
    topo = bounce.Topology(tri_corners=np.array([[0, 1, 2], [3, 4, 5], [3, 5, 6]], np.int64),
                           corner_element=np.arange(7, dtype=np.int64), element_offsets=np.array([0, 7]),
                           corner_offsets=np.array([0, 7]), tri_level=np.ones(3, np.int32),
                           tri_sub=np.full(3, -1, np.int64))
    V = np.array([[True], [False], [False], [True], [True], [True], [True]])  # floor corners 0 lit, 1 and 2 not
    hits = bounce.ContactHits(receiver=np.array([0, 0, 0], np.int32),
                              position=np.array([[0.2, -0.3, 0], [-0.2, -0.3, 0], [0.2, -0.3, 0]], np.float32),
                              normal=np.tile(np.float32([0, 0, 1]), (3, 1)),
                              corners=np.array([[0, 1, 2], [0, 1, 2], [3, 4, 5]], np.int64),
                              weights=np.full((3, 3), 1 / 3, np.float32), rays=16)
    sun = np.array([[-1.0, 0.0, 0.5]]) / np.linalg.norm([-1.0, 0.0, 0.5])
    mixed, lit = shadows._contact_shadows(occl, hits, topo, V, sun)
    assert list(mixed) == [0, 1] and list(lit[:, 0]) == [False, True]


def test_a_shadow_edge_across_the_sun_takes_the_share_of_it_that_it_blocks():
    """docs/occlusion.md, "Penumbrae": a sun of 4 x 4 equal texels whose middle row boundary a
    wall's top edge meets, seen from receiver 0: its 16 rays over the sun's texels find the
    upper half (cosine-weighted) lit, where its one ray was all or nothing; a neighbour wholly
    under the edge traces too and keeps 0; one wholly above, agreeing with receiver 0's one ray,
    traces nothing; the samples lie in the sun's texels, one per equal-power texel."""
    from stages.envmap import latlong
    from stages.geometry import rays
    from stages.lighting import shadows

    W, H, j0, i0 = 1024, 512, 200, 700
    jj, ii = np.meshgrid(np.arange(j0 - 2, j0 + 2), np.arange(i0, i0 + 4), indexing="ij")
    j, i = jj.reshape(-1), ii.reshape(-1)
    S = shadows.penumbra_directions(j, i, np.ones((16, 3)), W, H)
    u, v = latlong.direction_to_uv(S)
    assert sorted(zip((v * H).astype(int), (u * W).astype(int))) == sorted(zip(j, i))  # one per texel
    e0 = np.pi * (0.5 - j0 / H)  # the elevation of the sun's middle row boundary
    az = latlong.uv_to_direction(np.array([(i0 + 2) / W]), np.array([j0 / H]))[0]
    h = np.array([az[0], 0.0, az[2]]) / np.linalg.norm([az[0], az[2]])  # towards the sun, horizontal
    side = np.cross(h, [0.0, 1.0, 0.0])
    D, top = 10.0, 10.0 * np.tan(e0)
    c = D * h
    verts = np.array([c - 50 * side + [0, -50, 0], c + 50 * side + [0, -50, 0], c + 50 * side + [0, top, 0],
                      c - 50 * side + [0, top, 0]], np.float32)
    occl = rays.Occluders(verts, np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    O = np.array([[0.0, 0.0, 0.0], [0.0, -5.0, 0.0], [0.0, 5.0, 0.0]])
    N = np.tile([0.0, 1.0, 0.0], (3, 1))
    centre = S.mean(axis=0) / np.linalg.norm(S.mean(axis=0))
    V = ~occl.occluded(O, np.tile(centre, (3, 1)))[:, None]
    assert list(V[1:, 0]) == [False, True]
    edges = [(np.array([0, 0]), np.array([1, 2]))]
    F, refined = shadows.penumbra(occl, O, N, np.ones(3, bool), V, edges, np.array([0, 3]), [S], centre[None])
    lat = np.pi * (0.5 - (v * H).astype(int) / H - 0.5 / H)
    want = np.sin(lat)[lat > e0].sum() / np.sin(lat).sum()  # the upper rows' cosine share
    assert refined == 2 and F.dtype == np.float32
    assert abs(F[0, 0] - want) < 0.02 and abs(want - 0.5) < 0.01
    assert F[1, 0] == 0.0 and F[2, 0] == 1.0
