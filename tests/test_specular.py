"""Specular reflections from the dome: the exact prefilter, the split-sum table, the shading,
and pixel renders that must be right (physics first: a mirror, a furnace, equivariance)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from test_render import _SKIP, _camera

from conftest import HDRS, SHARED, needs_mitsuba, read_exr
from scenes import sphere_scene
from stages.envmap import ladder as sm
from stages.envmap import latlong, zonal

needs_gl = pytest.mark.skipif(_SKIP is not None, reason=_SKIP or "")
QUARRY = SHARED / "hdr/quarry_01_1k.hdr"


# ---- the zonal convolution and the ladder ----------------------------------------------------

@pytest.mark.parametrize("h_in,w_in,h_out,w_out,alpha", [
    (16, 32, 8, 16, 0.3), (16, 32, 16, 32, 0.5), (17, 34, 17, 34, 0.2), (32, 64, 7, 16, 0.1),
    (64, 128, 32, 64, 0.04), (16, 32, 5, 8, 1.0)])
def test_zonal_convolution_equals_the_brute_texel_sum(rng, h_in, w_in, h_out, w_out, alpha):
    """Odd and even heights, output columns on input columns (ratio 1) and between them
    (ratios 2, 4, 8), a 1e4 sun: equal to the literal texel sum to float64 rounding."""
    L = rng.random((h_in, w_in, 3))
    L[h_in // 4, w_in // 3] = 1e4
    sums, weights = zonal.convolve(L, w_out, h_out, sm.ggx_kernel(alpha), zero_below=0.0)
    directions = latlong.texel_directions(w_out, h_out).reshape(-1, 3)
    b_sums, b_weights = zonal.brute(L, directions, sm.ggx_kernel(alpha))
    assert np.abs(sums.reshape(-1, 3) - b_sums).max() <= 1e-12 * np.abs(b_sums).max()
    assert np.abs(np.repeat(weights, w_out) - b_weights).max() <= 1e-12 * b_weights.max()


def test_zonal_convolution_refuses_grids_that_do_not_divide_the_map(rng):
    with pytest.raises(ValueError, match="must divide"):
        zonal.convolve(rng.random((8, 16, 3)), 6, 3, sm.ggx_kernel(0.5))
    with pytest.raises(ValueError, match="must divide"):
        zonal.convolve(rng.random((8, 18, 3)), 6, 3, sm.ggx_kernel(0.5))  # ratio 3: centres off the symmetry


@pytest.mark.skipif(not QUARRY.is_file(), reason="needs ../shared/data")
def test_ladder_levels_equal_brute_force_on_a_real_hdr(rng):
    """Every level of quarry_01_1k's ladder at 40 random texel centres of its grid: the
    exact texel sum over all 1024x512 texels, to 1e-10 of the level's largest value."""
    from stages.envmap.radiance import read_texels

    L = read_texels(QUARRY)
    ladder = sm.build_ladder(L)
    assert ladder.levels[0] is L and ladder.alphas == (0.0, *sm.LADDER_ALPHAS)
    for alpha, level in zip(ladder.alphas[1:], ladder.levels[1:]):
        h, w, _ = level.shape
        assert w == sm.level_widths(1024)[sm.LADDER_ALPHAS.index(alpha)] and h == w // 2
        j, i = rng.integers(0, h, 40), rng.integers(0, w, 40)
        d = latlong.texel_directions(w, h)[j, i]
        s, wt = zonal.brute(L, d, sm.ggx_kernel(alpha))
        assert np.abs(level[j, i] - s / wt[:, None]).max() <= 1e-10 * level.max(), alpha


def _linear_map(c0: float, c: np.ndarray, w: int = 512) -> np.ndarray:
    d = latlong.texel_directions(w, w // 2)
    return np.repeat((c0 + d @ c)[..., None], 3, axis=-1)


def _lobe_ratio(alpha: float) -> float:
    """∫K μ dμ / ∫K dμ over μ = R·l in [0, 1], by adaptive quadrature: the zonal filter's
    gain on the first spherical harmonic band."""
    from scipy.integrate import quad

    k = sm.ggx_kernel(alpha)

    def K(mu):
        return float(k(np.array([mu]), np.empty(1))[0])

    pts = [1 - 10 * alpha ** 2, 1 - alpha ** 2] if alpha < 0.3 else None
    num = quad(lambda m: K(m) * m, 0, 1, points=pts, limit=200)[0]
    return num / quad(K, 0, 1, points=pts, limit=200)[0]


@pytest.mark.parametrize("alpha", [0.08, 0.32, 1.0])
def test_prefilter_is_rotation_equivariant_on_a_linear_dome(alpha):
    """L(ω) = c0 + c·ω, with c pointing anywhere (a rotated dome): the filter keeps c0 and
    scales the linear band by its gain g, so P(R) = c0 + g c·R whichever way c points, to
    the texel sum's quadrature error."""
    g = _lobe_ratio(alpha)
    w = sm.level_widths(512)[sm.LADDER_ALPHAS.index(alpha)]
    d = latlong.texel_directions(w, w // 2)
    for c in (np.array([0.0, 0.8, 0.0]), np.array([0.5, -0.3, 0.6]), np.array([-0.7, 0.1, -0.2])):
        P = sm.prefilter(_linear_map(1.0, c), alpha, w)[..., 0]
        expect = 1.0 + g * (d @ c)
        assert np.abs(P - expect).max() < 2e-3, (alpha, c, np.abs(P - expect).max())


def test_prefilter_turns_with_the_dome_about_its_pole(rng):
    """Turning the map by whole output columns about the pole turns the levels by the same
    columns, exactly."""
    L = rng.random((32, 64, 3))
    for alpha, w in ((0.16, 16), (0.64, 32)):
        r = 64 // w
        a = sm.prefilter(L, alpha, w)
        b = sm.prefilter(np.roll(L, 3 * r, axis=1), alpha, w)
        assert np.abs(np.roll(a, 3, axis=1) - b).max() < 1e-12


def test_the_roughest_level_is_the_cosine_weighted_mean(rng):
    """α = 1: GGX at N = V = R is D = 1/π, so P(R) is the cosine-weighted mean: the
    diffuse map E over the diffuse map of a constant dome (≈ E/π; the texel sums' own
    normalisation), from an independent method (the brute bake)."""
    from stages.envmap.bake import bake

    L = _linear_map(1.0, np.array([0.2, 0.5, -0.1]), 256) + 0.1 * rng.random((128, 256, 3))
    L = latlong.block_mean(L, 256)
    E = bake(L, (32, 16), "brute").E
    E1 = bake(np.ones_like(L), (32, 16), "brute").E
    P1 = sm.prefilter(L, 1.0, 32)
    assert np.abs(P1 - E / E1).max() < 1e-10 * P1.max()
    assert np.abs(E1 / np.pi - 1).max() < 1e-3


def test_the_lobe_gain_tends_to_one_as_the_lobe_narrows():
    """The linear band's gain g(α) (1 for a mirror, 2/3 for the α = 1 cosine lobe)."""
    gains = [_lobe_ratio(a) for a in (0.01, 0.04, 0.16, 0.64, 1.0)]
    assert all(a > b for a, b in zip(gains, gains[1:]))
    assert gains[0] > 0.99 and abs(gains[-1] - 2 / 3) < 1e-6


# ---- the split-sum table ---------------------------------------------------------------------

def test_table_quadrature_has_converged():
    table = sm.brdf_table()
    c = (np.arange(sm.LUT_SIZE) + 0.5) / sm.LUT_SIZE
    nv, r = np.meshgrid(c[::4], c[::4], indexing="ij")
    A, B = sm.directional_albedo(nv, r * r, n_u=512, n_phi=256)
    err = np.abs(table[::4, ::4, 0] - A)
    assert err.mean() < 3e-4 and err.max() < 6e-3
    assert np.abs(table[::4, ::4, 1] - B).max() < 1e-3


def test_table_against_an_independent_monte_carlo_estimate():
    """Uniform hemisphere sampling of the full BRDF (no importance sampling, F = 1): the
    same directional albedo A + B within 4 standard errors."""
    rng = np.random.default_rng(5)
    for nv, r in ((0.5, 0.5), (0.9, 0.7), (0.2, 0.8)):
        a = r * r
        n = 2_000_000
        z, phi = rng.random(n), 2 * np.pi * rng.random(n)
        ls = np.sqrt(1 - z * z)
        l = np.stack([ls * np.cos(phi), ls * np.sin(phi), z], axis=1)
        v = np.array([np.sqrt(1 - nv * nv), 0.0, nv])
        h = l + v
        h /= np.linalg.norm(h, axis=1)[:, None]
        D = a * a / (np.pi * (h[:, 2] ** 2 * (a * a - 1) + 1) ** 2)
        f = D * sm.smith_g1(np.array(nv), a) * sm.smith_g1(z, a) / (4 * z * nv) * z * 2 * np.pi
        A, B = sm.directional_albedo(nv, a)
        assert abs((A + B) - f.mean()) < 4 * f.std() / np.sqrt(n) + 1e-4, (nv, r)


def test_table_limits():
    A, B = sm.directional_albedo(np.array([0.999, 0.5]), np.array([1e-4, 1e-4]))
    assert np.allclose(A + B, 1.0, atol=1e-6)  # a smooth lobe reflects everything (F0 = 1)
    assert abs(B[1] - 0.5 ** 5) < 1e-4  # ... with Schlick's (1 − v·h)^5 at v·h = n·v
    A, B = sm.directional_albedo(np.array([0.5, 0.5]), np.array([0.3, 1.0]))
    assert (A + B)[1] < (A + B)[0] < 1.0  # a single-scattering lobe loses energy as it roughens


# ---- the shading ----------------------------------------------------------------------------

def test_f0_from_ior():
    assert sm.f0_from_ior(1.5) == pytest.approx(0.04)
    assert sm.f0_from_ior(1.0) == 0.0
    assert sm.f0_from_ior(2.0) == pytest.approx(1 / 9)


@pytest.mark.parametrize("roughness", [0.05, 0.3, 0.6, 1.0])
def test_white_furnace_within_the_compensation_bound(roughness):
    """L ≡ 1 (P = 1, E/π = 1): Fdez-Agüera's compensation returns exactly 1 for a white
    metal (F0 = 1) and for a white dielectric (ρ = 1, F0 = 0.04) at every n·v and
    roughness; a coloured metal stays between its single-scattering FssEss and 1."""
    nv = np.linspace(0.02, 1.0, 25)
    A, B = sm.table_lookup(sm.brdf_table(), nv, np.full_like(nv, roughness))
    one = np.ones((len(nv), 3))
    assert np.allclose(sm.split_sum(np.ones(3), np.zeros(3), A, B, one, one), 1.0, atol=1e-12)
    assert np.allclose(sm.split_sum(np.full(3, 0.04), np.ones(3), A, B, one, one), 1.0, atol=1e-12)
    gold = np.array([1.0, 0.78, 0.34])
    out = sm.split_sum(gold, np.zeros(3), A, B, one, one)
    single = gold * A[:, None] + B[:, None]
    assert np.all(out <= 1.0 + 1e-12) and np.all(out >= single - 1e-12)
    if roughness >= 0.6:
        assert (out - single).max() > 0.05  # the energy a rough lobe loses comes back


def test_metal_has_no_diffuse_lobe_and_f0_by_model():
    """UsdPreviewSurface: metallic 1 makes F0 the diffuse colour and ρ 0; metallic 0 gives
    the ior's dielectric F0; the specular workflow takes specularColor."""
    from stages.looks.graph import Const, Surface

    def preview(**kw):
        params = {k: Const(np.atleast_1d(np.asarray(v, float))) for k, v in kw.items()}
        return Surface("UsdPreviewSurface", "test", params, Const(np.zeros(3)))

    gold = (1.0, 0.8, 0.3)
    assert np.allclose(preview(base_color=gold, metallic=1.0).f0().value, gold)
    assert np.allclose(preview(base_color=gold, metallic=0.0, ior=2.0).f0().value, 1 / 9)
    assert np.allclose(preview(base_color=gold, metallic=0.5).f0().value, 0.5 * (0.04 + np.array(gold)))
    assert np.allclose(preview(use_specular_workflow=1.0, specular_color=(0.2, 0.3, 0.4)).f0().value,
                       (0.2, 0.3, 0.4))
    std = Surface("standard_surface", "test", {"base_color": Const(np.array(gold)), "metallic": Const(np.zeros(1)),
                                               "specular": Const(np.array([0.5]))}, Const(np.zeros(3)))
    assert np.allclose(std.f0().value, 0.02)  # specular weight 0.5 halves the dielectric's 0.04


# ---- pixel renders --------------------------------------------------------------------------

def _material(scene, **inputs):
    """Set UsdPreviewSurface inputs of the sphere's material."""
    from pxr import Sdf, Usd, UsdShade

    stage = Usd.Stage.Open(str(scene))
    shader = UsdShade.Shader(stage.GetPrimAtPath("/World/Sphere_mat/surface"))
    types = {"diffuseColor": Sdf.ValueTypeNames.Color3f, "specularColor": Sdf.ValueTypeNames.Color3f,
             "useSpecularWorkflow": Sdf.ValueTypeNames.Int}
    for k, v in inputs.items():
        shader.CreateInput(k, types.get(k, Sdf.ValueTypeNames.Float)).Set(v)
    stage.Save()


def _sphere_pixels(W: int, z: float = 4.0, half_tan: float = 12 / 50):
    """For the test camera (at (0, 0, z) looking down -Z) and the unit sphere: per pixel,
    whether the ray hits, the hit's normal and the direction towards the eye."""
    j, i = np.mgrid[0:W, 0:W]
    x = ((i + 0.5) / W * 2 - 1) * half_tan
    y = (1 - (j + 0.5) / W * 2) * half_tan
    d = np.stack([x, y, -np.ones_like(x)], axis=-1)
    d /= np.linalg.norm(d, axis=-1)[..., None]
    o = np.array([0.0, 0.0, z])
    b = d @ o
    disc = b * b - (o @ o - 1.0)
    hit = disc > 0
    t = -b - np.sqrt(np.maximum(disc, 0))
    p = o + t[..., None] * d
    return hit, p, -d


@needs_gl
@pytest.mark.parametrize("roughness", [0.0, 0.4, 1.0])
def test_white_furnace_render_is_one(tmp_path, run_cli, roughness):
    """A white metal (F0 = 1) and a white dielectric under L ≡ 1 render as 1 across the
    disc: the ladder is normalised and the compensation exact there."""
    for metallic, name in ((1.0, "metal"), (0.0, "plastic")):
        d = tmp_path / name
        d.mkdir()
        scene = sphere_scene(d, np.ones((64, 128, 3)), albedo=(1.0, 1.0, 1.0), n_lon=96, n_lat=48)
        _material(scene, metallic=metallic, roughness=roughness)
        _camera(scene)
        code, _, err = run_cli("render", scene, "-o", d / "r.png", "--size", "64x64", "--shading", "pixel")
        assert code == 0, err
        img = read_exr(d / "r.exr")
        hit, _, _ = _sphere_pixels(64)
        inner = hit & ~np.roll(hit, 2, 0) | hit & ~np.roll(hit, -2, 0)  # the rim
        core = hit & ~inner
        assert np.abs(img[core] - 1.0).max() < 2e-3, (name, roughness, np.abs(img[core] - 1.0).max())


@needs_gl
def test_mirror_shows_a_bright_texel_where_the_normal_bisects_it_and_the_eye(tmp_path, run_cli):
    """Roughness 0, F0 = 1: a small bright patch at world +X in an otherwise dim dome
    appears on the sphere where the normal bisects +X and the direction to the eye."""
    L = np.full((256, 512, 3), 0.01)
    u, v = 0.25, 0.5  # +X (docs/conventions.md, "Dome orientation")
    L[int(v * 256) - 2:int(v * 256) + 2, int(u * 512) - 2:int(u * 512) + 2] = 1000.0
    scene = sphere_scene(tmp_path, L, albedo=(1.0, 1.0, 1.0), n_lon=256, n_lat=128)
    _material(scene, metallic=1.0, roughness=0.0)
    _camera(scene)
    assert run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "128x128", "--shading", "pixel")[0] == 0
    img = read_exr(tmp_path / "r.exr")[..., 0]
    hit, p, to_eye = _sphere_pixels(128)
    n = p  # unit sphere at the origin
    R = 2 * np.sum(n * to_eye, axis=-1)[..., None] * n - to_eye
    score = np.where(hit, R[..., 0], -2)  # where the reflection points most nearly along +X
    expect = np.unravel_index(np.argmax(score), score.shape)
    got = np.unravel_index(np.argmax(np.where(hit, img, 0)), img.shape)
    assert np.hypot(*(np.subtract(got, expect))) <= 2.0, (got, expect)
    assert img[got] > 100 * np.median(img[hit])


@needs_gl
@pytest.mark.skipif(not QUARRY.is_file(), reason="needs ../shared/data")
@pytest.mark.parametrize("metallic,roughness", [(0.0, 0.3), (1.0, 0.5), (1.0, 0.15)])
def test_pixel_render_equals_the_cpu_split_sum(tmp_path, run_cli, metallic, roughness):
    """The GL shader against specular_maps on the CPU, pixel by pixel on the disc: the
    ladder lookups, the table, the compensation and the diffuse term, with analytic
    normals (the tessellation and float32 account for the tolerance)."""
    import io as _io

    from pipeline.run import RunOptions, run

    scene = sphere_scene(tmp_path, None, albedo=(0.8, 0.5, 0.3), n_lon=256, n_lat=128)
    _material(scene, metallic=metallic, roughness=roughness)
    _camera(scene)
    args = ["--env", QUARRY, "--size", "96x96", "--shading", "pixel"]
    code, _, err = run_cli("render", scene, "-o", tmp_path / "r.png", *args)
    assert code == 0, err
    img = read_exr(tmp_path / "r.exr").astype(np.float64)
    res = run(RunOptions(scene=scene, env=QUARRY, shading="pixel", render=tmp_path / "x.png",
                         wants=frozenset({"specular_maps", "diffuse_maps"})), stream=_io.StringIO())
    dome, dmap = res["radiance"][0], res["diffuse_maps"].by_dome[0]
    spec, mat = res["specular_maps"], res["materials"]["/World/Sphere"]
    hit, p, to_eye = _sphere_pixels(96)
    core = hit & (np.sum(p * to_eye, axis=-1) > 0.3)
    n, v = p[core], to_eye[core]
    R = sm.mirror_directions(n, v)
    w2d = dome.world_to_dome[0]
    params = mat.specular
    A, B = sm.table_lookup(spec.table, np.sum(n * v, axis=1), np.full(len(n), params.roughness))
    P = spec.by_dome[0].lookup(R @ w2d, params.roughness ** 2) * dome.scale[0]
    E = dmap.lookup(n @ w2d) * dome.scale[0]
    rho = np.asarray(mat.albedo)
    cpu = sm.split_sum(params.f0, rho, A, B, P, E / np.pi)
    rel = np.abs(img[core] - cpu) / np.maximum(cpu, 1e-3)
    assert np.median(rel) < 0.01 and np.percentile(rel, 95) < 0.05, (np.median(rel), np.percentile(rel, 95))


# ---- the stage ------------------------------------------------------------------------------

def test_specular_stage_runs_only_when_needed(tmp_path, run_cli):
    """Vertex renders and layers never prefilter; a pixel render of diffuse-only surfaces
    (displayColor) declines; a pixel render with a lobe builds the ladder once, then hits
    the cache."""
    from pipeline.run import RunOptions, run

    scene = sphere_scene(tmp_path, np.ones((32, 64, 3)), n_lon=16, n_lat=8)
    lines = lambda err: {ln[1:12].strip(): ln for ln in err.getvalue().splitlines()}  # noqa: E731
    for shading, expect in (("vertex", "no requested output needs specular_maps"), ("pixel", "ran")):
        err = io.StringIO()
        run(RunOptions(scene=scene, shading=shading, render=tmp_path / "r.png", wants=frozenset({"images"}),
                       cache_dir=tmp_path / "cache"), stream=err)
        assert expect in lines(err)["specular"], lines(err)["specular"]
    err = io.StringIO()
    run(RunOptions(scene=scene, shading="pixel", render=tmp_path / "r.png", wants=frozenset({"images"}),
                   cache_dir=tmp_path / "cache"), stream=err)
    assert "cached" in lines(err)["specular"]
    bare = sphere_scene(tmp_path, np.ones((32, 64, 3)), n_lon=16, n_lat=8, albedo=None, name="bare")
    err = io.StringIO()
    run(RunOptions(scene=bare, shading="pixel", render=tmp_path / "b.png", wants=frozenset({"images"})), stream=err)
    assert "skipped" in lines(err)["specular"] and "no lit surface has a specular lobe" in lines(err)["specular"]


def test_write_maps_writes_the_ladder_its_index_and_the_table(tmp_path, run_cli):
    import OpenImageIO as oiio

    scene = sphere_scene(tmp_path, np.ones((64, 128, 3)) * [1.0, 0.5, 0.25], n_lon=16, n_lat=8)
    code, out, err = run_cli("run", scene, "--write-maps", tmp_path / "maps")
    assert code == 0, err
    index = json.loads(next((tmp_path / "maps").glob("*.specular.json")).read_text())
    assert [lv["alpha"] for lv in index["levels"]] == [0.0, *sm.LADDER_ALPHAS]
    assert index["levels"][0]["file"] == "scene.exr"
    for lv in index["levels"][1:]:
        img = oiio.ImageBuf(str(tmp_path / "maps" / lv["file"]))
        px = img.get_pixels(oiio.FLOAT)
        assert px.shape == (lv["height"], lv["width"], 3)
        assert np.allclose(px, [1.0, 0.5, 0.25], rtol=1e-5)  # a constant dome filters to itself
        assert lv["roughness"] == pytest.approx(lv["alpha"] ** 0.5)
    lut = oiio.ImageBuf(str(tmp_path / "maps" / f"brdf_lut.{sm.LUT_SIZE}x{sm.LUT_SIZE}.exr")).get_pixels(oiio.FLOAT)
    assert np.allclose(lut[::-1, :, :2], sm.brdf_table(), atol=1e-6)  # row 0 of the file: n·v near 1
    assert np.allclose(lut[..., 2], lut[..., 0] + lut[..., 1], atol=1e-6)


@pytest.mark.skipif(not HDRS, reason="needs ../shared/data")
def test_ladder_of_a_real_hdr_is_finite_and_non_negative():
    """Every level of a real HDR's ladder (its cost is the bench's business, bench/specular.py)."""
    from stages.envmap.radiance import read_texels

    ladder = sm.build_ladder(read_texels(HDRS[0]))
    for lv in ladder.levels:
        assert np.all(np.isfinite(lv)) and lv.min() >= 0


# ---- against Mitsuba ------------------------------------------------------------------------

def _validate_sphere(tmp_path, run_cli, metallic, roughness, colour):
    from test_validation import _run_validate

    scene = sphere_scene(tmp_path, None, albedo=colour, n_lon=192, n_lat=96)
    _material(scene, metallic=metallic, roughness=roughness)
    _camera(scene)
    out = tmp_path / "val"
    code, _, err = _run_validate(run_cli, scene, "--env", QUARRY, "-o", out, "--image", "--image-size", "96x96",
                                 "--image-spp", "256", "--shading", "pixel", "--max-points", "50", "--spp", "64",
                                 "--no-occlusion")
    assert code == 0, err
    return json.loads((out / "report.json").read_text())["image"]


@pytest.mark.slow
@needs_gl
@pytest.mark.skipif(not QUARRY.is_file(), reason="needs ../shared/data")
@pytest.mark.parametrize("metallic,roughness,colour,target", [
    (0.0, 0.5, (0.8, 0.5, 0.3), 0.05),    # a rough dielectric: <= 5% RMS (the target)
    (1.0, 0.15, (0.95, 0.8, 0.4), 0.10),  # a smooth metal: <= 10%
])
def test_pixel_render_against_mitsuba_with_the_same_brdf(tmp_path, run_cli, metallic, roughness, colour, target):
    """validate --image --shading pixel renders Mitsuba with our BRDF (validation.mitsuba_bsdf)
    under the same dome: the image error stays within the target beyond Mitsuba's noise, the
    split-sum and prefilter errors are reported apart, and Mitsuba's own principled BSDF
    (another model) is further off than our BRDF."""
    im = _validate_sphere(tmp_path, run_cli, metallic, roughness, colour)
    noise = im["reference_noise_rms"]
    assert np.sqrt(max(im["rms"] ** 2 - noise ** 2, 0.0)) <= target, im
    spec = im["specular"]
    assert spec["points"] > 10 and spec["roughness"] == [roughness]
    assert spec["split_sum_rms"] < 0.05 and spec["prefilter_rms"] < 0.02, spec
    assert spec["principled_rms"] > im["rms"]


@needs_mitsuba
def test_the_mitsuba_reference_reads_a_textured_lobe_texel_by_texel():
    """validation.mitsuba_bsdf with a look's F0/roughness texture (image order, st (0, 0) at its
    lower left): on a unit quad with st = (x, y), the BSDF at the centre of each texel of a
    2 x 2 texture equals the constant BSDF of that texel's F0 and roughness, for the top row
    (t > 1/2) and the bottom one alike: the same texel the renderer's texel_at reads there."""
    from validation import convert, mitsuba_bsdf, mitsuba_env

    mit = mitsuba_env.load()
    mi = mit.mi
    mitsuba_bsdf.register(mit)
    table = sm.brdf_table(32)
    tex = np.zeros((2, 2, 4), np.float32)
    tex[0, :] = (0.9, 0.8, 0.7, 0.3)   # row 0: the top of the image, t in (1/2, 1)
    tex[1, :] = (0.04, 0.04, 0.04, 0.8)
    P = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    N = np.tile([0.0, 0.0, 1.0], (6, 1))
    rho = np.full((6, 3), 0.2)
    uv = np.stack([P[:, 0], 1.0 - P[:, 1]], axis=1)

    def value(bsdf, x, y):
        mesh = convert.mitsuba_mesh(mit, "quad", P, N, rho, False, bsdf, uv)
        scene = mi.load_dict({"type": "scene", "quad": mesh}, optimize=False)
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(x, y, 1.0), mi.Vector3f(0.0, 0.0, -1.0)))
        wo = mi.Vector3f(0.3, 0.2, float(np.sqrt(1 - 0.13)))
        si.wi = mi.Vector3f(-0.25, 0.1, float(np.sqrt(1 - 0.0725)))
        return np.array(si.bsdf().eval(mi.BSDFContext(), si, wo), float).reshape(-1)

    textured = mitsuba_bsdf.bsdf_dict(mit, tex[..., :3].mean(axis=(0, 1)), 0.5, table, tex)
    for (x, y), row in (((0.25, 0.75), 0), ((0.75, 0.25), 1)):
        const = mitsuba_bsdf.bsdf_dict(mit, tex[row, 0, :3], float(tex[row, 0, 3]), table)
        want, got = value(const, x, y), value(textured, x, y)
        assert np.allclose(got, want, rtol=1e-4), (x, y, got, want)
    other = value(mitsuba_bsdf.bsdf_dict(mit, tex[1, 0, :3], float(tex[1, 0, 3]), table), 0.25, 0.75)
    assert not np.allclose(value(textured, 0.25, 0.75), other, rtol=0.05)  # the rows differ


@needs_mitsuba
def test_the_mitsuba_reference_reads_a_textured_albedo_as_the_renderer_does():
    """validation.convert.albedo_bitmap: a 2 x 2 albedo texture with a scale and bias, in
    ACEScg, read by Mitsuba at each texel's centre on a quad with st = (x, y) gives that
    texel's texel · scale + bias in the working space (Rec.709), top row (t > 1/2) and bottom
    alike."""
    from stages.images import color
    from stages.looks.preview_surface import AlbedoTexture
    from validation import convert, mitsuba_env

    mit = mitsuba_env.load()
    mi = mit.mi
    img = np.array([[[0.8, 0.1, 0.1], [0.1, 0.8, 0.1]], [[0.1, 0.1, 0.8], [0.5, 0.5, 0.5]]], np.float32)
    tex = AlbedoTexture(img, "lin_ap1_scene", np.zeros((4, 2)), "vertex", "repeat", "repeat",
                        (0.5, 0.5, 0.5, 1.0), (0.1, 0.0, 0.0, 0.0))
    bitmap = mi.load_dict(convert.albedo_bitmap(mit, tex, "lin_rec709_scene"))
    M = color.primaries_matrix("lin_ap1_scene", "lin_rec709_scene")
    for (s, t), (row, col) in (((0.25, 0.75), (0, 0)), ((0.75, 0.75), (0, 1)), ((0.25, 0.25), (1, 0))):
        si = mit.dr.zeros(mi.SurfaceInteraction3f, 1)
        si.uv = mi.Point2f(s, 1.0 - t)  # scene_shapes' UVs: t flipped
        got = np.array(bitmap.eval(si), float).reshape(-1)
        want = M @ (img[row, col] * 0.5 + np.array([0.1, 0.0, 0.0]))
        assert np.allclose(got, want, atol=1e-5), (s, t, got, want)
