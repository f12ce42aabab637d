"""Light probes (docs/probes.md): weights by position, their degenerate sets, leaks, the
schema, the stage, and the capture against analytic expectations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import needs_mitsuba
from scenes import define_probe as _probe
from stages.lighting.probes import weights as pw

RNG = np.random.default_rng(7)
A = RNG.normal(size=(3, 3))
B = RNG.normal(size=3)


def _field(p):
    """A radiance field linear in position: what tetrahedral weights must reproduce exactly."""
    return np.asarray(p) @ A + B


def _blend(W, values):
    return (W.weight[..., None].astype(np.float64) * values[W.probe]).sum(axis=1)


GRID = np.stack(np.meshgrid([0, 1, 2.5], [0, 1], [0, 0.5, 1, 2], indexing="ij"), -1).reshape(-1, 3)


@pytest.mark.parametrize("scheme", ["tetrahedral", "trilinear", "tetrahedral-visibility"])
def test_linear_field_is_reproduced_on_a_grid(scheme):
    lay = pw.layout(GRID)
    assert lay.grid is not None and lay.kind == "grid 3x2x4"
    x = RNG.uniform(GRID.min(0), GRID.max(0), size=(4000, 3))
    W = pw.weights(lay, x, scheme)
    assert np.allclose(W.weight.sum(axis=1), 1, atol=1e-6)
    assert (W.weight >= 0).all()
    np.testing.assert_allclose(_blend(W, _field(GRID)), _field(x), atol=2e-6 * np.abs(_field(x)).max())


def test_linear_field_is_reproduced_in_a_delaunay_set():
    P = RNG.uniform(size=(30, 3))
    lay = pw.layout(P)
    assert lay.grid is None and lay.dim == 3
    x = RNG.uniform(size=(3000, 3))
    inside = lay.delaunay.find_simplex((x - lay.origin) @ lay.axes.T) >= 0
    W = pw.weights(lay, x[inside], "tetrahedral")
    np.testing.assert_allclose(_blend(W, _field(P)), _field(x[inside]), atol=2e-6 * np.abs(_field(x)).max())


def test_outside_the_hull_is_the_nearest_hull_point_and_continuous():
    P = RNG.uniform(size=(25, 3))
    lay = pw.layout(P)
    far = np.array([[3.0, 0.5, 0.5], [0.5, -2.0, 0.5]])
    W = pw.weights(lay, far, "tetrahedral")
    x_hull = (W.weight[..., None] * P[W.probe]).sum(axis=1)  # the point the weights describe
    # it is on the hull, and no hull vertex is nearer to the query than it
    assert (np.linalg.norm(far - x_hull, axis=1) <= np.linalg.norm(far[:, None] - P[None], axis=2).min(axis=1) + 1e-9).all()
    # continuity along a path that leaves the hull: no jump bigger than the step allows
    path = np.linspace([0.5, 0.5, 0.5], [2.0, 0.5, 0.5], 400)
    E = _blend(pw.weights(lay, path, "tetrahedral"), _field(P))
    step = np.abs(np.diff(E, axis=0)).max()
    assert step < 50 * np.abs(_field(path[1]) - _field(path[0])).max()


def test_one_probe_and_duplicates_behave_as_one_probe():
    lay = pw.layout(np.ones((4, 3)))
    assert lay.dim == 0
    W = pw.weights(lay, RNG.normal(size=(50, 3)), "tetrahedral-visibility")
    np.testing.assert_allclose(W.weight.sum(axis=1), 1, rtol=1e-6)
    np.testing.assert_allclose(_blend(W, np.arange(4.0)[:, None] * np.ones(3)), 1.5)  # the mean of the four
    # a duplicate inside a grid shares its node's weight
    P = np.concatenate([GRID, GRID[:1]])
    W = pw.weights(pw.layout(P), GRID[:1] + 1e-12, "tetrahedral")
    on_first = W.weight[np.isin(W.probe, [0, len(GRID)])].sum()
    assert on_first == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("points, dim", [
    (np.c_[np.linspace(0, 3, 4), np.zeros(4), np.zeros(4)], 1),  # collinear (an axis grid)
    (np.c_[np.linspace(0, 3, 4), np.linspace(0, 1.5, 4), np.linspace(1, 4, 4)], 1),  # collinear, oblique
    (np.c_[RNG.uniform(size=(12, 2)) @ [[1, 0, 1], [0, 1, 1]]], 2),  # coplanar, oblique plane
    (np.array([[0, 0, 0], [1, 0, 0.0]]), 1),  # two probes
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), 2),  # three
])
def test_degenerate_sets_reproduce_a_linear_field_within_their_span(points, dim):
    lay = pw.layout(points)
    assert lay.dim == dim
    # points inside the span's hull: convex combinations of the probes
    c = RNG.dirichlet(np.ones(len(points)), size=500)
    x = c @ points
    W = pw.weights(lay, x, "tetrahedral")
    np.testing.assert_allclose(_blend(W, _field(points)), _field(x), atol=1e-5 * np.abs(_field(x)).max())


def test_nearest_and_inverse_distance():
    lay = pw.layout(GRID)
    x = GRID[5] + 1e-3
    assert pw.weights(lay, x[None], "nearest").probe[0, 0] == 5
    W = pw.weights(lay, GRID[7][None], "inverse-distance")
    assert W.weight[0][W.probe[0] == 7].sum() > 0.999


def test_trilinear_needs_a_grid():
    from stages.common.errors import IblError

    with pytest.raises(IblError, match="grid"):
        pw.weights(pw.layout(RNG.uniform(size=(10, 3))), np.zeros((1, 3)), "trilinear")


def test_non_finite_positions_are_one_error():
    from stages.common.errors import IblError

    with pytest.raises(IblError, match="not finite"):
        pw.layout(np.array([[0, 0, 0], [np.nan, 1, 0]]))


def test_a_blocked_probe_keeps_under_a_thousandth_of_its_weight():
    """Two probes either side of a wall at x = 0: a point at x = -0.5 sees only the left
    one; the right (bright) one's share is below 0.1% (the floors of docs/probes.md)."""
    lay = pw.layout(np.array([[-1.0, 0, 0], [1.0, 0, 0]]))
    x = np.array([[-0.5, 0, 0], [-0.99, 0, 0]])

    def blocked(rows, targets):
        return (x[rows, 0] < 0) & (targets[:, 0] > 0)

    W = pw.weights(lay, x, "tetrahedral-visibility", blocked)
    bright = np.array([0.0, 1000.0])
    E = _blend(W, bright[:, None] * np.ones(3))[:, 0]
    assert (E <= 1e-3 * 1000 + 1e-9).all()
    assert W.blocked == 2


def test_every_probe_blocked_falls_back_to_the_nearest_visible():
    P = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3).astype(float)
    P = np.concatenate([P, [[5.0, 5.0, 5.0]]])
    lay = pw.layout(P)

    def blocked(rows, targets):
        return ~np.all(targets == 5.0, axis=1)  # only the far probe is visible

    W = pw.weights(lay, np.array([[0.5, 0.5, 0.5]]), "tetrahedral-visibility", blocked)
    assert W.weight[0][W.probe[0] == 8].sum() == pytest.approx(1.0, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 12), st.integers(0, 2**31 - 1), st.sampled_from(["tetrahedral", "nearest", "inverse-distance"]))
def test_weights_are_a_partition_of_unity_for_any_set(n, seed, scheme):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, 3))
    if n > 3 and seed % 3 == 0:
        P[:, 2] = 0.0  # coplanar
    if n > 2 and seed % 5 == 0:
        P[1] = P[0]  # duplicates
    W = pw.weights(pw.layout(P), rng.normal(scale=3, size=(64, 3)), scheme)
    assert np.isfinite(W.weight).all() and (W.weight >= 0).all()
    np.testing.assert_allclose(W.weight.sum(axis=1), 1, atol=1e-5)


# ---- the schema, the stage and the shade -------------------------------------------------

def test_schema_is_registered_and_xformable():
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    prim = stage.DefinePrim("/P", "IblLightProbe")
    assert prim.IsA(UsdGeom.Xformable)
    assert prim.GetAttribute("inputs:intensity").Get() == 1.0
    assert prim.GetAttribute("inputs:texture:format").Get() == "automatic"
    allowed = prim.GetAttribute("inputs:texture:format").GetMetadata("allowedTokens")
    assert set(allowed) == {"automatic", "latlong", "mirroredBall", "angular", "cubeMapVerticalCross"}


def test_one_probe_lights_exactly_as_the_dome(tmp_path, run_cli):
    """One probe with the dome's own texture: E equals the dome's everywhere (float32)."""
    from pxr import Usd

    from samples.make_samples import sky_with_sun
    from stages.images.io import write_exr
    from tests.conftest import read_primvar
    from tests.scenes import sphere_scene

    L = sky_with_sun(256, 128, 300.0)
    scene = sphere_scene(tmp_path, L)
    probed = tmp_path / "probed.usda"
    stage = Usd.Stage.CreateNew(str(probed))
    stage.GetRootLayer().subLayerPaths.append("./scene.usda")
    write_exr(tmp_path / "probe.exr", L)
    _probe(stage, "/Probes/P", "./probe.exr", (3.0, 1.0, -2.0))
    stage.GetRootLayer().Save()
    code, out, err = run_cli("run", probed, "-o", tmp_path / "a.usda")
    assert code == 0, err
    assert "lit by 1 light probe(s)" in out + err
    code, _, err = run_cli("run", scene, "-o", tmp_path / "b.usda")
    assert code == 0, err
    a, _ = read_primvar(tmp_path / "a.usda", "/World/Sphere")
    b, _ = read_primvar(tmp_path / "b.usda", "/World/Sphere")
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * b.max())
    code, out, err = run_cli("run", probed, "--probes", "off", "-o", tmp_path / "c.usda")
    assert code == 0 and "lit by" not in out + err
    np.testing.assert_array_equal(read_primvar(tmp_path / "c.usda", "/World/Sphere")[0], b)


def _room_scene(tmp_path, closed: bool):
    """A closed box room (static) around a moving actor, a dim probe inside it and eight
    bright probes outside (constant panoramas L = 1 and L = 100); ``closed=False`` leaves
    the room out (the probes alone)."""
    from pxr import Gf, UsdGeom

    from samples.make_samples import box, define_dome, define_mesh, new_stage, uv_sphere
    from stages.images.io import write_exr

    write_exr(tmp_path / "dim.exr", np.ones((32, 64, 3)))
    write_exr(tmp_path / "bright.exr", np.full((32, 64, 3), 100.0))
    path = tmp_path / "room.usda"
    stage = new_stage(path)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(2)
    if closed:  # walls 0.1 thick, inward faces included (a box inside a box)
        define_mesh(stage, "/World/Room/Outer", box((-2.1, -2.1, -2.1), (2.1, 2.1, 2.1), 2), albedo=(0.5, 0.5, 0.5))
        inner = box((-2, -2, -2), (2, 2, 2), 2)
        define_mesh(stage, "/World/Room/Inner", (inner[0], inner[1], inner[2].reshape(-1, 4)[:, ::-1].reshape(-1),
                                                 -inner[3]), albedo=(0.5, 0.5, 0.5))
    actor = UsdGeom.Xform.Define(stage, "/World/Actor")
    op = actor.AddTranslateOp()
    op.Set(Gf.Vec3d(0.8, 0.0, 0.0), 1)
    op.Set(Gf.Vec3d(1.2, 0.0, 0.0), 2)
    define_mesh(stage, "/World/Actor/Body", uv_sphere(16, 8, 0.3), albedo=(1.0, 1.0, 1.0))
    define_dome(stage, "/World/Sky", "./dim.exr")
    _probe(stage, "/Probes/Inside", "./dim.exr", (0.0, 0.0, 0.0))
    for i, c in enumerate(np.stack(np.meshgrid([-3, 3], [-3, 3], [-3, 3], indexing="ij"), -1).reshape(-1, 3)):
        _probe(stage, f"/Probes/Out{i}", "./bright.exr", tuple(float(x) for x in c))
    stage.GetRootLayer().Save()
    return path


def test_no_leak_through_a_closed_wall(tmp_path, run_cli):
    """The actor inside a closed room gets <= 1% of the bright probes' light outside (tetrahedral
    weights alone give it most of it), and the same probes without the room do light it."""
    from tests.conftest import read_primvar

    scene = _room_scene(tmp_path, closed=True)
    for scheme, out in (("tetrahedral-visibility", "vis.usda"), ("tetrahedral", "tet.usda")):
        code, _, err = run_cli("run", scene, "--probe-scheme", scheme, "-o", tmp_path / out)
        assert code == 0, err
    E_vis = read_primvar(tmp_path / "vis.usda", "/World/Actor/Body", time=1)[0]
    E_tet = read_primvar(tmp_path / "tet.usda", "/World/Actor/Body", time=1)[0]
    dim, bright = np.pi * 1.0, np.pi * 100.0
    assert E_tet.mean() > 0.2 * bright  # the leak the visibility test removes
    assert ((E_vis - dim) <= 0.01 * bright).all()
    assert E_vis.min() >= 0.99 * dim
    open_scene = _room_scene(tmp_path / "open" if (tmp_path / "open").mkdir() is None else tmp_path, closed=False)
    code, _, err = run_cli("run", open_scene, "-o", tmp_path / "open.usda")
    assert code == 0, err
    assert read_primvar(tmp_path / "open.usda", "/World/Actor/Body", time=1)[0].mean() > 0.2 * bright


@pytest.mark.parametrize("break_it, says", [
    (lambda p: p.unlink(), "light probe /Probes/P: texture './probe.exr' not found"),
    (lambda p: p.write_bytes(b"not an image at all"), "light probe /Probes/P: "),
    ("nan", "light probe /Probes/P: "),
])
def test_bad_probe_texture_is_one_line_naming_the_probe(tmp_path, run_cli, break_it, says):
    from pxr import Usd

    from stages.images.io import write_exr
    from tests.scenes import sphere_scene

    sphere_scene(tmp_path, np.ones((32, 64, 3)))
    probed = tmp_path / "probed.usda"
    stage = Usd.Stage.CreateNew(str(probed))
    stage.GetRootLayer().subLayerPaths.append("./scene.usda")
    tex = np.ones((32, 64, 3))
    if break_it == "nan":
        tex[3, 4] = np.nan
    write_exr(tmp_path / "probe.exr", tex, finite_only=False)
    _probe(stage, "/Probes/P", "./probe.exr", (0.0, 2.0, 0.0))
    stage.GetRootLayer().Save()
    if callable(break_it):
        break_it(tmp_path / "probe.exr")
    out = tmp_path / "out.usda"
    code, _, err = run_cli("run", probed, "-o", out)
    assert code == 1
    lines = [line for line in err.splitlines() if line.startswith("ibl-pipeline: error:")]
    assert len(lines) == 1 and says in lines[0], err
    assert not out.exists()


@pytest.mark.parametrize("args, says", [
    (["--grid", "0,0,0:1,1,1:0,2,2"], "a grid of zero cells"),
    (["--grid", "0,0,0:1,1"], "expected"),
    (["--grid", "0,0,0:0,1,1:3,2,2"], "no extent"),
    (["--at", "1,nan,2"], "finite"),
    ([], "give --grid or --at"),
    (["--grid", "0,0,0:1,1,1:2,2,2", "--at", "0,0,0"], "not both"),
])
def test_capture_usage_errors(tmp_path, run_cli, args, says):
    from tests.scenes import sphere_scene

    scene = sphere_scene(tmp_path, np.ones((32, 64, 3)))
    with pytest.raises(SystemExit) as exc:
        run_cli("probes", scene, *args, "-o", tmp_path / "probes")
    assert exc.value.code == 2
    assert not (tmp_path / "probes").exists()


# ---- capture (Mitsuba) ------------------------------------------------------------------




def _floor_scene(tmp_path, rho=0.5, with_box=False, half=1.0):
    """A 200 x 200 floor of albedo ``rho`` at y = 0 under a constant dome L = 1 (and, with
    ``with_box``, a closed box of half-size ``half`` around (0, 5, 0))."""
    from samples.make_samples import box, define_dome, define_mesh, grid_plane, new_stage
    from stages.images.io import write_exr

    write_exr(tmp_path / "white.exr", np.ones((32, 64, 3)))
    path = tmp_path / "floor.usda"
    stage = new_stage(path)
    define_mesh(stage, "/World/Floor", grid_plane((-100, -100), (100, 100), 4), albedo=(rho, rho, rho))
    if with_box:
        define_mesh(stage, "/World/Box", box((-half, 5 - half, -half), (half, 5 + half, half), 1), albedo=(0.5, 0.5, 0.5))
    define_dome(stage, "/World/Sky", "./white.exr")
    stage.GetRootLayer().Save()
    return path


@needs_mitsuba
def test_capture_sees_the_sky_above_and_the_floor_below(tmp_path, run_cli):
    """A probe 1 above a rho = 0.5 floor under L = 1 (DESIGN's verified case): 1 above the
    horizon, the floor's radiance rho L = 0.5 below; the layer places the probe; the
    lit scene's floor then gets E = pi from the probe's upper half."""
    from pxr import Usd

    from tests.conftest import read_exr

    scene = _floor_scene(tmp_path)
    out = tmp_path / "probes"
    code, stdout, err = run_cli("probes", scene, "--at", "0,1,0", "--resolution", "32x16", "--spp", "16", "-o", out)
    assert code == 0, err
    assert "captured 1 probe(s)" in stdout and "noise:" in stdout
    L = read_exr(out / "probe_0000.exr")
    assert L.shape == (16, 32, 3)
    np.testing.assert_allclose(L[:8].mean(axis=(0, 1)), 1.0, rtol=2e-3)  # exact: the control variate
    np.testing.assert_allclose(L[9:].mean(axis=(0, 1)), 0.5, rtol=0.03)
    stage = Usd.Stage.Open(str(out / "probes.usda"))
    prim = stage.GetPrimAtPath("/IblProbes/probe_0000")
    assert prim.GetTypeName() == "IblLightProbe"
    assert tuple(prim.GetAttribute("xformOp:translate").Get()) == (0.0, 1.0, 0.0)
    assert prim.GetCustomDataByKey("ibl")["spp"] == 16


@needs_mitsuba
def test_capture_moves_a_probe_out_of_geometry_or_drops_it(tmp_path, run_cli):
    """A probe inside a box (half-size 1) is moved out (within half the spacing of 5: to
    1.25 from the centre, outside); inside a box of half-size 4 nothing near is outside:
    dropped, and with no other probe nothing is written."""
    from pxr import Usd

    scene = _floor_scene(tmp_path, with_box=True)
    out = tmp_path / "probes"
    code, stdout, err = run_cli("probes", scene, "--at", "0,5,0", "--at", "3,1,0", "--resolution", "16x8",
                                "--spp", "4", "-o", out)
    assert code == 0, err
    assert "inside geometry" in stdout and "moved out to (1.25, 5.0, 0.0)" in stdout and "captured 2 probe(s)" in stdout
    probes_stage = Usd.Stage.Open(str(out / "probes.usda"))
    p0 = probes_stage.GetPrimAtPath("/IblProbes/probe_0000")
    assert tuple(p0.GetAttribute("xformOp:translate").Get()) == (1.25, 5.0, 0.0)
    big = tmp_path / "big"
    big.mkdir()
    scene = _floor_scene(big, with_box=True, half=4.0)
    out2 = big / "none"
    code, _, err = run_cli("probes", scene, "--at", "0,5,0", "--resolution", "16x8", "--spp", "4", "-o", out2)
    assert code == 1 and "inside geometry" in err
    assert not out2.exists()  # nothing written, not even the directory


@needs_mitsuba
def test_capture_exclude_names_a_lit_mesh(tmp_path, run_cli):
    scene = _floor_scene(tmp_path)
    code, _, err = run_cli("probes", scene, "--at", "0,1,0", "--exclude", "/World/Nothing", "-o", tmp_path / "p")
    assert code == 1 and "--exclude /World/Nothing" in err
    assert not (tmp_path / "p").exists()


@pytest.mark.parametrize("rotated, K, dtype", [(False, 4, np.float64), (True, 4, np.float64), (False, 3, np.float64),
                                               (False, 4, np.float32), (True, 6, np.float32)])
def test_probe_kernel_equals_the_float64_lookup(rotated, K, dtype):
    """The compiled probe pass (shared orientation, and one rotation per probe; four slots, the
    tetrahedra's unrolled loop, or another count; float64 or float32 normals) against
    Σ w scale E_p(N @ w2d_p) by DiffuseMap.lookup in float64."""
    from scipy.spatial.transform import Rotation

    from stages.envmap.bake import bake
    from stages.kernels.shade import shade_probes

    rng = np.random.default_rng(3)
    maps = [bake(rng.uniform(0.1, 2.0, size=(16, 32, 3)), (32, 16), "brute") for _ in range(5)]
    w2d = [Rotation.random(random_state=i).as_matrix() if rotated else np.eye(3) for i in range(5)]
    scale = rng.uniform(0.5, 2, size=(5, 3))
    n = 5000
    N = rng.normal(size=(n, 3)).astype(dtype)
    N[7] = 0.0  # a zero-length normal: E = 0, flagged
    probe = rng.integers(-1, 5, size=(n, K)).astype(np.int32)
    weight = rng.uniform(size=(n, K)).astype(np.float32)
    E, Ed, bad = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, bool)
    shade_probes(N, np.eye(4), w2d, maps, scale, 2 * scale, probe, weight, E, Ed, bad)
    ref = np.zeros((n, 3))
    safe = N.astype(np.float64)
    safe[7] = (0.0, 1.0, 0.0)  # looked up, then zeroed: the float64 lookup has no direction for 0
    for k in range(K):
        for p in range(5):
            sel = probe[:, k] == p
            ref[sel] += weight[sel, k, None] * scale[p] * maps[p].lookup(safe[sel] @ w2d[p])
    ref[7] = 0.0
    assert bad[7] and bad.sum() == 1
    np.testing.assert_allclose(E, ref, atol=2e-5 * np.abs(ref).max())
    np.testing.assert_allclose(Ed, 2 * ref, atol=4e-5 * np.abs(ref).max())


@needs_mitsuba
def test_validate_on_the_courtyard_judges_the_probes_against_path_tracing(tmp_path, run_cli):
    """The bundled courtyard (its committed probes): tetrahedral + visibility beats the single
    dome and the nearest probe against Mitsuba's path tracing of the whole scene; the sweep
    and the popping measure are reported."""
    import json

    from tests.conftest import ROOT

    out = tmp_path / "val"
    code, _, err = run_cli("validate", ROOT / "samples/courtyard_lit.usda", "-o", out, "--spp", "128",
                           "--max-points", "300", "--sweep", "--cache-dir", tmp_path / "cache")
    assert code == 0, err
    rep = json.loads((out / "report.json").read_text())["probes"]
    assert rep["probes"] == 56 and rep["scheme"] == "tetrahedral-visibility"
    ours, dome = rep["total_error"]["rms"], rep["single_dome_error"]["rms"]
    assert ours < 0.6 * dome, (ours, dome)
    assert ours < rep["schemes"]["nearest"]["total_error"]
    assert rep["interpolation_error"]["rms"] <= ours + 0.02
    assert {r["scheme"] for r in rep["sweep"]} == {"tetrahedral-visibility", "tetrahedral", "trilinear",
                                                    "inverse-distance", "nearest"}
    pop = rep["popping"]["/World/Actor/Body"]
    assert len(pop["frames"]) == 12 and pop["largest_jump"] <= 1.5 * pop["largest_jump_reference"]
    assert (out / "probes_sweep.png").stat().st_size > 10_000


@pytest.mark.parametrize("args, says", [
    (["--probe-set", "/World/Nothing"], "--probe-set /World/Nothing: no lit mesh at or under that path"),
])
def test_probe_run_refusals_are_one_line(tmp_path, run_cli, args, says):
    scene = _room_scene(tmp_path, closed=True)
    out = tmp_path / "out.usda"
    code, _, err = run_cli("run", scene, *args, "-o", out)
    assert code == 1
    lines = [line for line in err.splitlines() if line.startswith("ibl-pipeline: error:")]
    assert len(lines) == 1 and says in lines[0], err
    assert not out.exists()


def test_ao_under_probes_darkens_by_the_visible_fraction(tmp_path, run_cli):
    """--occlusion ao under probes: V̄ · Σ w E(bent) <= the unoccluded probe E, element by element."""
    from tests.conftest import read_primvar

    scene = _room_scene(tmp_path, closed=True)
    for model in ("none", "ao"):
        code, _, err = run_cli("run", scene, "--occlusion", model, "-o", tmp_path / f"{model}.usda")
        assert code == 0, err
    E_none = read_primvar(tmp_path / "none.usda", "/World/Room/Inner", time=1)[0]
    E_ao = read_primvar(tmp_path / "ao.usda", "/World/Room/Inner", time=1)[0]
    assert E_ao.shape == E_none.shape
    assert (E_ao <= E_none * (1 + 1e-4) + 1e-6).all() and E_ao.mean() < E_none.mean()


def test_a_probe_at_a_nan_position_is_one_line_naming_it(tmp_path, run_cli):
    from pxr import Gf, Usd, UsdGeom

    from tests.scenes import sphere_scene

    sphere_scene(tmp_path, np.ones((32, 64, 3)))
    probed = tmp_path / "probed.usda"
    stage = Usd.Stage.CreateNew(str(probed))
    stage.GetRootLayer().subLayerPaths.append("./scene.usda")
    from stages.images.io import write_exr

    write_exr(tmp_path / "probe.exr", np.ones((32, 64, 3)))
    _probe(stage, "/Probes/A", "./probe.exr", (0.0, 2.0, 0.0))
    prim = _probe(stage, "/Probes/B", "./probe.exr", (1.0, 2.0, 0.0))
    UsdGeom.Xformable(prim).GetOrderedXformOps()[0].Set(Gf.Vec3d(float("nan"), 2.0, 0.0))
    stage.GetRootLayer().Save()
    code, _, err = run_cli("run", probed, "-o", tmp_path / "out.usda")
    assert code == 1 and "light probe /Probes/B: its transform is not finite" in err, err
    assert not (tmp_path / "out.usda").exists()


def test_transfer_under_one_probe_equals_the_dome_s_for_a_moving_mesh(tmp_path, run_cli):
    """A moving torus (its own occluder: no static set) under one probe with the dome's
    texture: --occlusion transfer under the probe equals the dome's transfer, without bounces
    (the probe's sun cluster and rest are the dome's) and with them (the torus lights its own
    inside: under probes the actors' bounces are taken; their big triangles read corners, not
    source grids, hence 3%)."""
    from pxr import Usd, UsdGeom

    from samples.make_samples import define_dome, define_mesh, new_stage, sky_with_sun, torus
    from stages.images.io import write_exr
    from tests.conftest import read_primvar

    write_exr(tmp_path / "sky.exr", sky_with_sun(256, 128, 300.0))
    scene = tmp_path / "torus.usda"
    stage = new_stage(scene)
    xf = UsdGeom.Xform.Define(stage, "/World/Spin")
    op = xf.AddRotateYOp()
    op.Set(0.0, 1)
    op.Set(30.0, 2)
    mesh = define_mesh(stage, "/World/Spin/Torus", torus(48, 16), albedo=(0.6, 0.6, 0.6))
    mesh.AddRotateXOp().Set(60.0)
    define_dome(stage, "/World/Sky", "./sky.exr")
    stage.GetRootLayer().Save()
    probed = tmp_path / "probed.usda"
    p_stage = Usd.Stage.CreateNew(str(probed))
    p_stage.GetRootLayer().subLayerPaths.append("./torus.usda")
    _probe(p_stage, "/Probes/P", "./sky.exr", (0.0, 0.0, 0.0))
    p_stage.GetRootLayer().Save()
    for src, bounces, out in ((probed, "0", "a"), (scene, "0", "b"), (probed, "auto", "c"), (scene, "auto", "d")):
        code, _, err = run_cli("run", src, "--occlusion", "transfer", "--bounces", bounces, "-o", tmp_path / f"{out}.usda")
        assert code == 0, err
    for t in (1, 2):
        a = read_primvar(tmp_path / "a.usda", "/World/Spin/Torus", time=t)[0]
        b = read_primvar(tmp_path / "b.usda", "/World/Spin/Torus", time=t)[0]
        np.testing.assert_allclose(a, b, atol=0.01 * b.max())
    E_none = read_primvar(tmp_path / "b.usda", "/World/Spin/Torus", time=1)[0]
    assert np.abs(a - E_none).max() > 0.0  # (a real difference from frame to frame, not one frame twice)
    c = read_primvar(tmp_path / "c.usda", "/World/Spin/Torus", time=1)[0]
    d = read_primvar(tmp_path / "d.usda", "/World/Spin/Torus", time=1)[0]
    direct = read_primvar(tmp_path / "a.usda", "/World/Spin/Torus", time=1)[0]
    assert (c - direct).max() > 0.02 * direct.max()  # the inside of the ring lit by the ring
    np.testing.assert_allclose(c, d, atol=0.03 * d.max())


def test_an_actor_shadows_the_set_under_probes_with_transfer(tmp_path, run_cli):
    """The courtyard: under probes with --occlusion transfer the ground under the sunlit actor
    (frame 1) is darker than without transfer; far from it they agree."""
    from tests.conftest import ROOT, read_primvar

    lit = ROOT / "samples/courtyard_lit.usda"
    for model in ("none", "transfer"):
        code, _, err = run_cli("run", lit, "--occlusion", model, "-o", tmp_path / f"{model}.usda")
        assert code == 0, err
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(lit))
    pts = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Set/Ground")).GetPointsAttr().Get())
    none = read_primvar(tmp_path / "none.usda", "/World/Set/Ground", time=1)[0]
    tr = read_primvar(tmp_path / "transfer.usda", "/World/Set/Ground", time=1)[0]
    y = np.array([0.2126, 0.7152, 0.0722])
    # the vertex nearest the actor's shadow: the actor at (4, 0.6, 0), the sun along (0.55, 0.6, 0.58)
    shadow = np.array([4.0, 0.0, 0.0]) - 0.6 / 0.6 * np.array([0.55, 0.0, 0.58])
    near = int(np.argmin(np.linalg.norm(pts - shadow, axis=1)))
    far = int(np.argmin(np.linalg.norm(pts - np.array([5.0, 0.0, 4.0]), axis=1)))
    assert tr[near] @ y < 0.7 * (none[near] @ y)
    assert abs(tr[far] @ y - none[far] @ y) < 0.02 * (none[far] @ y)
