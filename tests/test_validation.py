"""Mitsuba 3 as the judge (issue 6): analytic checks of the reference, honest error bars,
our bake against it on every shared HDR, scene conversion against pxr, and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import HDRS, ROOT, needs_mitsuba
from scenes import sphere_scene
from validation import mitsuba_env


def test_find_libllvm_takes_the_newest_supported(tmp_path):
    for name in ("libLLVM-14.so", "libLLVM-15.so.1", "libLLVM-17.so", "libLLVM.so.19.1"):
        (tmp_path / name).write_bytes(b"")
    assert mitsuba_env.find_libllvm([str(tmp_path / "libLLVM*")]) == str(tmp_path / "libLLVM.so.19.1")
    for name in ("libLLVM-17.so", "libLLVM.so.19.1"):
        (tmp_path / name).unlink()
    assert mitsuba_env.find_libllvm([str(tmp_path / "libLLVM*")]) is None  # 14 and 15 crash Dr.Jit


def _consistent(E, expect, stderr, slack=0.0) -> bool:
    """Errors agree with the standard errors: with 8 RQMC replicates, z = err/se follows a
    Student t with 7 degrees of freedom (variance 7/5), so mean z² < 2 and |z| < 10."""
    z = np.maximum(np.abs(E - expect) - slack, 0.0) / stderr
    return bool((z**2).mean() < 2.0 and z.max() < 10.0)


def _fibonacci(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


@pytest.fixture(scope="module")
def mit():
    return mitsuba_env.load()


@needs_mitsuba
def test_reference_is_llvm_when_a_libllvm_is_found(mit):
    assert mit.variant == "llvm_ad_rgb" and mit.warning is None


@needs_mitsuba
def test_constant_dome_gives_pi_L(mit):
    from validation import reference

    L = np.ones((32, 64, 3)) * [0.7, 1.0, 2.5]
    N = _fibonacci(300)
    r = reference.irradiance(mit, reference.envmap_scene(mit, L), np.zeros_like(N), N, spp=4096)
    expect = np.pi * np.array([0.7, 1.0, 2.5])
    assert _consistent(r.E, expect, r.stderr)
    rel = r.E / expect - 1
    assert np.sqrt((rel**2).mean()) < 1e-3 and np.abs(rel).max() < 4e-3


@needs_mitsuba
def test_upper_hemisphere_gives_pi_half_one_plus_cos(mit):
    """L = 1 above the horizon only (an even number of rows: the horizon is a cell edge)."""
    from validation import analytic, reference

    L = np.zeros((64, 128, 3))
    L[:32] = 1.0
    N = _fibonacci(300)
    r = reference.irradiance(mit, reference.envmap_scene(mit, reference.aligned_map(L)), np.zeros_like(N), N,
                             spp=4096)
    expect = analytic.upper_hemisphere(N, np.array([0, 1.0, 0]))[:, None]
    # The aligned map ramps across the horizon over 1/(4·64) of v: symmetric, second order.
    assert np.sqrt(np.mean((r.E - expect) ** 2)) / np.pi < 2e-3
    assert _consistent(r.E, expect, r.stderr, slack=5e-3 * np.pi)


@needs_mitsuba
@pytest.mark.parametrize("h", [0.5, 1.0, 2.0])
def test_disk_occluder_gives_pi_h2_over_1_plus_h2(mit, h):
    """A unit disk at height h over a point facing it hides a cone of tan α = 1/h:
    E = πL (1 − sin²α) = πL h²/(1 + h²), through the ray-tested estimator."""
    from validation import reference

    mi = mit.mi
    disk = {"type": "disk", "to_world": mi.ScalarTransform4f().translate([0, 0, h])}
    scene = reference.envmap_scene(mit, np.ones((32, 64, 3)), shapes={"disk": disk})
    N = np.tile([0, 0, 1.0], (8, 1))
    r = reference.irradiance(mit, scene, np.zeros((8, 3)), N, spp=4096, occluded=True)
    expect = np.pi * h * h / (1 + h * h)
    assert _consistent(r.E, expect, r.stderr)
    # Binary visibility defeats the low-discrepancy gain: about 0.3% noise per point here;
    # the mean of the 8 points must sit within 4 of its standard errors.
    assert abs(r.E.mean() - expect) < 4 * np.sqrt((r.stderr[:, 0] ** 2).mean() / 8)
    free = reference.irradiance(mit, scene, np.zeros((8, 3)), N, spp=1024, occluded=False)
    assert np.allclose(free.E, np.pi, rtol=2e-3)  # unoccluded ignores the disk


@needs_mitsuba
@pytest.mark.parametrize("sampler", ["independent", "rqmc"])
def test_standard_errors_match_the_observed_spread(mit, sampler):
    """Two independent estimates differ by z = Δ/√(se₁² + se₂²); over 400 vertices the
    mean of z² is 1 within its sampling spread (χ²/n with n = 400 has σ ≈ 0.07)."""
    from samples.make_samples import sky_with_sun
    from validation import reference

    scene = reference.envmap_scene(mit, reference.aligned_map(sky_with_sun(128, 64, 50.0)))
    N = _fibonacci(400)
    a = reference.irradiance(mit, scene, np.zeros_like(N), N, spp=512, sampler=sampler, seed=1)
    b = reference.irradiance(mit, scene, np.zeros_like(N), N, spp=512, sampler=sampler, seed=2)
    z2 = ((a.E - b.E)[:, 0] ** 2 / (a.stderr[:, 0] ** 2 + b.stderr[:, 0] ** 2))
    assert 0.7 < z2.mean() < 1.35


@needs_mitsuba
def test_in_kernel_replicate_sums_equal_the_host_samples_path(mit):
    """The kernel gathers each lane's point, normal and RQMC sample and sums each replicate
    itself; fed instead with the host's samples (:func:`reference._samples`) and lanes,
    with the means taken in numpy, the same estimator gives the same numbers (one chunk
    and many chunks)."""
    from samples.make_samples import sky_with_sun
    from validation import reference

    mi = mit.mi
    scene = reference.envmap_scene(mit, reference.aligned_map(sky_with_sun(64, 32, 50.0)))
    N = _fibonacci(40)
    P = np.random.default_rng(2).normal(size=(40, 3))
    spp, R = 256, reference.REPLICATES
    u = reference._samples(40, spp, 7, "rqmc", R)
    idx = np.repeat(np.arange(40), spp)
    lanes = reference._lane_values(mit, scene, scene.environment(), mi.Point3f(*(mi.Float(P[idx, c]) for c in range(3))),
                                   mi.Vector3f(*(mi.Float(N[idx, c]) for c in range(3))),
                                   [mi.Float(np.ascontiguousarray(u[:, c])) for c in range(4)], False, 1e-6)
    host = np.stack([np.array(lanes[c], dtype=np.float64) for c in range(3)], axis=1)
    expect = host.reshape(40, R, spp // R, 3).mean(axis=2)
    for chunk in (1 << 22, 8 * spp):
        got = reference._replicate_means(mit, scene, scene.environment(), P, N, spp, 7, R, False, 1e-6, chunk)
        assert np.allclose(got, expect, rtol=1e-12, atol=0)


@needs_mitsuba
@pytest.mark.parametrize("hdr", HDRS, ids=[p.stem for p in HDRS])
def test_our_bake_matches_mitsuba_on_every_shared_hdr(mit, hdr):
    """The pipeline's E (exact fft bake at 256x128, bilinear lookup) within 0.5% relative
    RMS of the texel-aligned Mitsuba reference, whose noise is far below that."""
    from stages.envmap import bake
    from stages.envmap.radiance import load_radiance_map
    from validation import reference
    from validation.validate import compare

    m = load_radiance_map(str(hdr), "latlong", None, "lin_rec709_scene")
    N = _fibonacci(128)
    ours = bake.bake(m.L, (256, 128), "fft").lookup(N)
    r = reference.irradiance(mit, reference.envmap_scene(mit, reference.aligned_map(m.L)), np.zeros_like(N), N,
                             spp=16384)
    err = compare(ours, r.E, r.stderr)
    assert err["reference_noise_rms"] < 2e-3  # measured 0.06-0.18%
    assert err["rms"] < 5e-3, err
    assert err["rms"] < 1.5 * err["reference_noise_rms"] + 1e-3, err  # the difference is the reference's noise


@needs_mitsuba
def test_envmap_to_world_matches_our_dome_transform(mit, tmp_path):
    """For a rotated dome, Mitsuba's envmap radiance in world direction w equals the texel
    our dome frame puts there: the texel at uv(w · world_to_dome)."""
    from pipeline.run import RunOptions, run
    from stages.envmap import latlong
    from validation import convert, reference

    rng = np.random.default_rng(5)
    L = rng.random((16, 32, 3))
    scene = sphere_scene(tmp_path, L, dome_rotate=(30.0, 90.0, 0.0))
    res = run(RunOptions(scene=scene, wants=frozenset({"vertex_values"}), method="fft"), stream=open("/dev/null", "w"))
    d = res["radiance"][0]
    mi, dr = mit.mi, mit.dr
    sc = reference.envmap_scene(mit, convert.dome_texels(d), convert.world_to_dome_to_world(d.world_to_dome[0]))
    j, i = np.meshgrid(np.arange(16), np.arange(32), indexing="ij")
    local = latlong.uv_to_direction((i.ravel() + 0.5) / 32, (j.ravel() + 0.5) / 16)
    world = local @ np.linalg.inv(d.world_to_dome[0])
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.wi = -mi.Vector3f(*(mi.Float(world[:, c]) for c in range(3)))
    got = np.array(sc.environment().eval(si))
    got = got.T if got.shape[0] == 3 else got
    assert np.allclose(got, L.reshape(-1, 3), rtol=1e-5, atol=1e-6)


@needs_mitsuba
def test_mitsuba_camera_matches_pxr_projection(mit, tmp_path):
    """A world point that pxr's own camera frustum projects to film position (x, y) lies on
    the ray Mitsuba's sensor shoots through (x, y)."""
    from pxr import Gf, Usd, UsdGeom

    from stages.gl.camera import camera_from_usd
    from stages.usd.scene import read_scene
    from validation import convert

    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    st = Usd.Stage.Open(str(scene))
    cam = UsdGeom.Camera.Define(st, "/World/Cam")
    cam.AddTranslateOp().Set(Gf.Vec3d(1, 2, 6))
    cam.AddRotateXYZOp().Set(Gf.Vec3f(-15, 10, 5))
    cam.CreateFocalLengthAttr(35.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(24.0)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 1000))
    st.Save()
    frustum = cam.GetCamera(Usd.TimeCode.Default()).frustum
    vp = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
    W, H = 300, 200  # the aperture's aspect: no fit
    ours = camera_from_usd(read_scene(scene).camera_data[0], W / H)
    mi = mit.mi
    sensor = mi.load_dict(convert.sensor(mit, ours, (W, H)))
    for p in ([0.3, 0.2, 0.1], [1.2, 1.5, 0.5], [-0.5, 2.5, -1.0]):
        ndc = vp.Transform(Gf.Vec3d(*p))  # row-vector convention, as USD
        film = ((ndc[0] + 1) / 2, (1 - ndc[1]) / 2)
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(*film), mi.Point2f(0.5, 0.5))
        o, d = np.array(ray.o).ravel(), np.array(ray.d).ravel()
        to_p = np.array(p) - o
        assert np.linalg.norm(np.cross(d, to_p / np.linalg.norm(to_p))) < 1e-4


@needs_mitsuba
def test_mesh_conversion_uses_pxr_world_transforms(mit, tmp_path):
    from pxr import Gf, Usd, UsdGeom

    from pipeline.run import RunOptions, run
    from validation import convert

    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)), mesh_rotate=(20.0, 40.0, 60.0), n_lon=8, n_lat=4)
    res = run(RunOptions(scene=scene, wants=frozenset({"vertex_values"}), method="fft"), stream=open("/dev/null", "w"))
    mesh0 = res["scene"].meshes[0]
    P, N, R = convert.mesh_triangles(mesh0, res["vertex_values"][0], res["materials"][mesh0.path], 0,
                                     "lin_rec709_scene")
    st = Usd.Stage.Open(str(scene))
    mesh = UsdGeom.Mesh(st.GetPrimAtPath("/World/Sphere"))
    l2w = mesh.ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    pxr_pts = np.array([l2w.Transform(Gf.Vec3d(*map(float, q))) for q in mesh.GetPointsAttr().Get()])
    d = np.linalg.norm(P[:, None, :] - pxr_pts[None], axis=-1).min(axis=1)
    assert d.max() < 1e-5  # every corner is one of pxr's world points
    tri = P.reshape(-1, 3, 3)
    geo = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    big = np.linalg.norm(geo, axis=1) > 1e-9
    assert (np.einsum("ij,ij->i", geo[big], N.reshape(-1, 3, 3).sum(axis=1)[big]) > 0).all()
    assert np.allclose(R, 0.5)


def _run_validate(run_cli, *args):
    code, out, err = run_cli("validate", *map(str, args))
    return code, out, err


@needs_mitsuba
def test_validate_sample_reports_method_model_and_convention(tmp_path, run_cli):
    out = tmp_path / "val"
    code, stdout, err = _run_validate(run_cli, ROOT / "samples/sky_sun.usda", "-o", out, "--max-points", "300",
                                      "--spp", "2048", "--cache-dir", tmp_path / "cache")
    assert code == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["points"] == 300 and rep["lit_elements"] > 300
    assert rep["method_error"]["rms"] < 5e-3  # auto's tolerance holds against Mitsuba
    assert rep["model_error"]["rms"] > 5 * rep["method_error"]["rms"]  # the torus shadows itself
    assert 0 < rep["convention_gap"]["rms"] < 0.02
    assert (out / "validate.png").is_file() and "method error" in stdout
    torus = next(r for r in rep["per_mesh"] if r["mesh"].endswith("Torus"))
    sphere = next(r for r in rep["per_mesh"] if r["mesh"].endswith("Sphere"))
    assert torus["model_rms"] > 3 * sphere["model_rms"]  # a convex sphere has no self-occlusion


@needs_mitsuba
def test_image_reference_of_a_convex_sphere(tmp_path, run_cli):
    """No self-occlusion on a sphere: OpenGL per pixel and Mitsuba's direct lighting agree
    up to Mitsuba's noise and the tessellation."""
    from samples.make_samples import sky_with_sun

    scene = sphere_scene(tmp_path, sky_with_sun(256, 128, 50.0), n_lon=128, n_lat=64)
    out = tmp_path / "val"
    code, _, err = _run_validate(run_cli, scene, "-o", out, "--image", "--image-size", "96x96", "--image-spp", "512",
                                 "--shading", "pixel", "--max-points", "100", "--spp", "256", "--no-occlusion")
    assert code == 0, err
    im = json.loads((out / "report.json").read_text())["image"]
    assert im["pixels"] > 500
    assert im["rms"] < 0.02 + 3 * im["reference_noise_rms"], im
    assert (out / "image_compare.png").is_file() and (out / "image_mitsuba.exr").is_file()


@needs_mitsuba
def test_regression_mode_passes_then_catches_a_worse_bake(tmp_path, run_cli):
    refdir = tmp_path / "refs"
    scene = ROOT / "samples/sky_sun.usda"
    common = ["--max-points", "200", "--spp", "2048", "--no-occlusion", "--cache-dir", tmp_path / "cache"]
    assert _run_validate(run_cli, scene, "-o", tmp_path / "a", "--update-refs", refdir, *common)[0] == 0
    assert (refdir / "refs.npz").is_file() and (refdir / "refs.json").is_file()
    code, out, _ = _run_validate(run_cli, scene, "-o", tmp_path / "b", "--against", refdir, *common)
    assert code == 0 and "regression: passed" in out
    code, out, _ = _run_validate(run_cli, scene, "-o", tmp_path / "c", "--against", refdir, *common,
                                 "--method", "sh", "--sh-order", "2")
    assert code == 3 and "regression: FAILED" in out  # SH 2 misses the sun by several percent
    code, _, err = _run_validate(run_cli, scene, "-o", tmp_path / "d", "--against", tmp_path / "none", *common)
    assert code == 1 and "no stored reference" in err


@needs_mitsuba
def test_sweep_plots_error_against_time_with_a_pareto_front(tmp_path, run_cli):
    out = tmp_path / "val"
    code, _, err = _run_validate(run_cli, ROOT / "samples/sky_sun.usda", "-o", out, "--sweep", "--max-points", "64",
                                 "--spp", "256", "--no-occlusion", "--cache-dir", tmp_path / "cache")
    assert code == 0, err
    rows = {r["label"]: r for r in json.loads((out / "report.json").read_text())["sweep"]["points"]}
    assert abs(rows["fft 32x16"]["rms"] - rows["brute 32x16"]["rms"]) < 1e-6  # two exact methods, one answer
    assert rows["fft 256x128"]["rms"] < rows["sh 2"]["rms"] / 10
    assert rows["mitsuba 4096 spp"]["rms"] < rows["mitsuba 16 spp"]["rms"] / 10  # ~1/√spp
    assert sum(r["pareto"] for r in rows.values()) >= 3
    assert (out / "error_vs_time.png").is_file()


@needs_mitsuba
def test_scalar_fallback_without_libllvm_warns_and_still_estimates(tmp_path):
    """With no libLLVM >= 16 to be found, validation runs on scalar_rgb, says so, and the
    same estimator (one lane at a time) still gives πL under a constant dome."""
    import subprocess
    import sys

    code = (
        f"import os, sys, numpy as np; sys.path.insert(0, {str(ROOT)!r})\n"
        "os.environ.pop('DRJIT_LIBLLVM_PATH', None)\n"
        "from validation import mitsuba_env, reference\n"
        "mitsuba_env._SEARCH = ()\n"
        "mit = mitsuba_env.load()\n"
        "print(mit.variant, '|', mit.warning)\n"
        "r = reference.irradiance(mit, reference.envmap_scene(mit, np.full((8, 16, 3), 2.0)),\n"
        "                         np.zeros((2, 3)), np.array([[0, 1.0, 0], [0.6, 0, 0.8]]), spp=64)\n"
        "print(np.abs(r.E / (2 * np.pi) - 1).max())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    head, err = out.stdout.strip().splitlines()[-2:]
    assert head.startswith("scalar_rgb | no libLLVM >= 16 found (apt-get install libllvm19)")
    assert float(err) < 0.02


@needs_mitsuba
def test_validate_end_to_end_on_the_scalar_variant(tmp_path):
    """The whole ``validate`` command (meshes converted, occluded and unoccluded references,
    report) on scalar_rgb, as on a machine without libLLVM >= 16: the mesh buffers are
    filled with the variant's own array types (mi.Float is a plain float there)."""
    import json
    import subprocess
    import sys

    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)), n_lon=8, n_lat=4)
    code = (
        f"import os, sys; sys.path.insert(0, {str(ROOT)!r})\n"
        "os.environ.pop('DRJIT_LIBLLVM_PATH', None)\n"
        "from validation import mitsuba_env\n"
        "mitsuba_env._SEARCH = ()\n"
        "from pipeline.cli import main\n"
        f"sys.exit(main(['validate', {str(scene)!r}, '-o', {str(tmp_path / 'rep')!r}, '--spp', '256',\n"
        f"               '--max-points', '20', '--cache-dir', {str(tmp_path / 'cache')!r}]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr and "scalar_rgb" in out.stdout
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["mitsuba"]["variant"] == "scalar_rgb" and rep["points"] == 20
    m = rep["method_error"]  # a constant dome: ours is exact, the reference is noise alone
    assert m["rms"] < 3 * m["reference_noise_rms"] + 2e-3


def test_validate_unwritable_report_directory_is_one_line(tmp_path, run_cli):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    code, out, err = run_cli("validate", scene, "-o", blocker / "report")
    assert code == 1
    assert err.count("\n") == 1 and "cannot create the report directory" in err


@needs_mitsuba
def test_validate_a_turning_dome_at_the_time_it_was_shaded(tmp_path, run_cli):
    """With a time-sampled dome rotation, the references take the dome at the time our
    values were shaded at (the first time sample), not at the default time."""
    from pxr import Usd, UsdGeom

    from samples.make_samples import sky_with_sun

    scene = sphere_scene(tmp_path, sky_with_sun(128, 64, 50.0))
    st = Usd.Stage.Open(str(scene))
    op = UsdGeom.Xformable(st.GetPrimAtPath("/World/Dome")).AddRotateZOp()
    op.Set(70.0, 1.0)
    op.Set(160.0, 2.0)
    st.Save()
    code, out, err = run_cli("validate", scene, "-o", tmp_path / "val", "--max-points", "200", "--spp", "2048",
                             "--no-occlusion", "--cache-dir", tmp_path / "cache")
    assert code == 0, err
    rep = json.loads((tmp_path / "val" / "report.json").read_text())
    assert rep["method_error"]["rms"] < 5e-3, rep["method_error"]


def test_image_supersampling_keeps_the_frame_within_its_side():
    """validation.image.supersample: 12 x 12 samples a pixel for a small image, fewer where the
    supersampled frame would pass 4,096 pixels a side, never none."""
    from validation.image import SUPERSAMPLE, SUPERSAMPLED_SIDE, supersample

    assert supersample((320, 180)) == SUPERSAMPLE == 12
    assert supersample((1280, 720)) == 3 and 1280 * 3 <= SUPERSAMPLED_SIDE
    assert supersample((8000, 10)) == 1


def test_the_robust_image_rms_leaves_out_the_farthest_pixels():
    """validation.image.robust_rms: 1,000 pixels off by 0.1 in every channel and 5 fireflies
    off by 100: the plain RMS is the fireflies', the robust one (the farthest 1% left out) 0.1."""
    from validation.image import robust_rms

    ref = np.zeros((1005, 3))
    ours = np.full((1005, 3), 0.1)
    ours[:5] = 100.0
    assert np.sqrt(np.mean((ours - ref) ** 2)) > 5.0
    assert abs(robust_rms(ours, ref) - 0.1) < 1e-12
