"""OpenGL render (moderngl, headless EGL; llvmpipe here): pictures that must be right."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import ROOT, read_exr, write_image
from scenes import sphere_scene, textured_quad_scene


def _egl_available() -> str | None:
    try:
        import moderngl

        ctx = moderngl.create_standalone_context(backend="egl")
        ctx.release()
        return None
    except Exception as exc:  # no Mesa EGL on this machine
        return f"no headless EGL context: {exc}"


_SKIP = _egl_available()
pytestmark = pytest.mark.skipif(_SKIP is not None, reason=_SKIP or "")


def _camera(scene_path, z=4.0, x=0.0, y=0.0):
    """A USD camera at (x, y, z) looking down -Z (USD cameras look down their local -Z);
    field of view 2 atan(12 / 50) both ways."""
    from pxr import Gf, Usd, UsdGeom

    st = Usd.Stage.Open(str(scene_path))
    cam = UsdGeom.Camera.Define(st, "/World/Cam")
    cam.AddTranslateOp().Set(Gf.Vec3d(x, y, z))
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(24.0)
    cam.CreateVerticalApertureAttr(24.0)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 100))
    st.Save()


@pytest.mark.parametrize("shading", ["vertex", "pixel"])
def test_constant_dome_renders_a_uniform_disc_of_albedo(tmp_path, run_cli, shading):
    """White furnace: L = 1 everywhere, so Lo = ρ on the sphere (the paper's diffuse model:
    ``--specular off``) and the background is 1."""
    scene = sphere_scene(tmp_path, np.ones((64, 128, 3)), albedo=(0.5, 0.25, 0.125), n_lon=96, n_lat=48)
    _camera(scene)
    code, out, err = run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "96x96", "--shading", shading,
                             "--specular", "off")
    assert code == 0, err
    img = read_exr(tmp_path / "r.exr")
    centre = img[40:56, 40:56]
    assert np.allclose(centre, [0.5, 0.25, 0.125], rtol=2e-3)
    assert np.allclose(img[2, 2], 1.0, rtol=1e-6)  # background: the dome's radiance, exactly


def test_bright_texel_at_world_plus_x_lights_the_right_side(tmp_path, run_cli):
    """A camera looking down -Z has world +X on the image's right."""
    from stages.envmap import latlong

    L = np.full((32, 64, 3), 0.01)
    u, v = 0.25, 0.5  # +X in the dome frame (docs/conventions.md, "Dome orientation"); identity dome = world
    L[int(v * 32) - 1:int(v * 32) + 1, int(u * 64)] = 100.0
    assert latlong.uv_to_direction(np.array(u), np.array(v))[0] > 0.99
    scene = sphere_scene(tmp_path, L)
    _camera(scene)
    assert run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "96x96")[0] == 0
    img = read_exr(tmp_path / "r.exr").sum(axis=-1)
    assert img[48, 60:66].mean() > 10 * img[48, 30:36].mean()  # measured 18x


def test_vertex_and_pixel_shading_agree_on_a_fine_sphere(tmp_path, run_cli):
    from samples.make_samples import sky_with_sun

    scene = sphere_scene(tmp_path, sky_with_sun(128, 64, 50.0), n_lon=256, n_lat=128)
    _camera(scene)
    for mode in ("vertex", "pixel"):
        assert run_cli("render", scene, "-o", tmp_path / f"{mode}.png", "--size", "128x128",
                       "--shading", mode, "--specular", "off")[0] == 0
    a, b = read_exr(tmp_path / "vertex.exr"), read_exr(tmp_path / "pixel.exr")
    disc = (slice(44, 84), slice(44, 84))  # well inside the sphere's silhouette
    assert np.abs(a[disc] - b[disc]).max() / b[disc].max() < 0.02


def test_png_is_exposed_srgb_of_the_linear_exr(tmp_path, run_cli):
    import OpenImageIO as oiio

    scene = sphere_scene(tmp_path, np.full((32, 64, 3), 0.2))
    _camera(scene)
    assert run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "32x32", "--exposure", "1")[0] == 0
    exr = read_exr(tmp_path / "r.exr")
    inp = oiio.ImageInput.open(str(tmp_path / "r.png"))
    png = inp.read_image(0, 0, 0, 3, "uint8")
    inp.close()
    x = np.clip(exr * 2.0, 0, 1)
    expect = np.round(np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055) * 255)
    assert np.abs(png.astype(int) - expect).max() <= 1
    assert np.allclose(exr[1, 1], 0.2, rtol=1e-6)  # linear: the background is L itself


def test_left_handed_mesh_is_not_culled_from_the_front(tmp_path, run_cli):
    """orientation = leftHanded with reversed winding is the same surface: same picture.

    Lit from +Z (the camera's side), so culling the wrong side would show the dark far
    hemisphere from inside instead of the lit near one."""
    from pxr import Usd, UsdGeom

    L = np.full((32, 64, 3), 0.01)
    L[15:17, 31:33] = 100.0  # around u = v = 0.5: +Z
    scene = sphere_scene(tmp_path, L, albedo=(0.5, 0.5, 0.5))
    _camera(scene)
    assert run_cli("render", scene, "-o", tmp_path / "right.png", "--size", "64x64")[0] == 0
    st = Usd.Stage.Open(str(scene))
    mesh = UsdGeom.Mesh(st.GetPrimAtPath("/World/Sphere"))
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get())
    idx = np.array(mesh.GetFaceVertexIndicesAttr().Get())
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rev = np.concatenate([idx[s:s + c][::-1] for s, c in zip(starts, counts)])
    mesh.GetFaceVertexIndicesAttr().Set(rev.tolist())
    mesh.GetOrientationAttr().Set(UsdGeom.Tokens.leftHanded)
    st.Save()
    assert run_cli("render", scene, "-o", tmp_path / "left.png", "--size", "64x64")[0] == 0
    a, b = read_exr(tmp_path / "right.exr"), read_exr(tmp_path / "left.exr")
    assert a[24:40, 24:40].mean() > 10 * a[2, 2].mean()  # the lit near side, not the sky
    assert np.allclose(b[24:40, 24:40], a[24:40, 24:40], rtol=1e-4)


def _read_png(path) -> np.ndarray:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    px = inp.read_image(0, 0, 0, 3, "uint8")
    inp.close()
    return px


def test_filmic_tone_curve_compresses_instead_of_clipping(tmp_path, run_cli):
    from stages.images.display import filmic

    scene = sphere_scene(tmp_path, np.full((32, 64, 3), 2.0))
    _camera(scene)
    assert run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "16x16", "--tone", "filmic")[0] == 0
    px = _read_png(tmp_path / "r.png")[1, 1]  # background: L = 2, clipped to 255 without a tone curve
    x = filmic(np.array(2.0))
    assert abs(int(px[0]) - round(float(1.055 * x ** (1 / 2.4) - 0.055) * 255)) <= 1
    assert px[0] < 250


def _pixel_st(W, H, z, half_fov_tan):
    """World (x, y) on the plane z = 0 at each pixel centre, for a camera at (0.5, 0.5, z)."""
    i, j = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x = (i / W * 2 - 1) * z * half_fov_tan * (W / H)
    y = (1 - j / H * 2) * z * half_fov_tan
    return x + 0.5, y + 0.5


@pytest.mark.parametrize("wrap", ["repeat", "mirror", "clamp", "black"])
def test_pixel_mode_samples_the_albedo_texture_per_pixel_like_the_cpu(tmp_path, run_cli, wrap):
    """Each pixel shows ρ(st) · E/π with ρ bilinear in the texture as stages.looks.uv samples
    it, st (0, 0) at the lower left, for every wrap mode (st spans [-0.5, 1.5])."""
    from stages.images.color import decode_transfer
    from stages.looks.uv import sample

    rng = np.random.default_rng(3)
    texels = rng.integers(0, 256, (3, 4, 3)).astype(np.uint8)
    png = write_image(tmp_path / "albedo.png", texels, "uint8")
    st = [(-0.5, -0.5), (1.5, -0.5), (1.5, 1.5), (-0.5, 1.5)]
    scene = textured_quad_scene(tmp_path, png, wrap=wrap, st=st)
    _camera(scene, z=2.0, x=0.5, y=0.5)
    assert run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "96x96", "--shading", "pixel",
                   "--specular", "off")[0] == 0
    img = read_exr(tmp_path / "r.exr")
    x, y = _pixel_st(96, 96, 2.0, 12 / 50)
    inside = (x > 0.02) & (x < 0.98) & (y > 0.02) & (y < 0.98)  # on the quad, off its edges
    s_t = np.stack([x[inside] * 2 - 0.5, y[inside] * 2 - 0.5], axis=1)
    expect = sample(decode_transfer(texels / 255.0, "srgb_rec709_scene"), s_t, wrap, wrap)
    assert np.abs(img[inside] - expect).max() < 2e-3  # E = π under the white dome: Lo = ρ
    assert img[inside].std() > 0.1  # the texture shows


def test_opacity_threshold_cuts_out_by_the_texture_alpha(tmp_path, run_cli):
    """opacity = the texture's a with opacityThreshold 0.5: where alpha < 0.5 the dome shows."""
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[..., :3] = 64
    rgba[:, 1, 3] = 255  # right column opaque, left column transparent
    png = write_image(tmp_path / "albedo.png", rgba, "uint8")
    st = [(0, 0), (1, 0), (1, 1), (0, 1)]
    scene = textured_quad_scene(tmp_path, png, st=st, opacity_threshold=0.5)
    _camera(scene, z=2.0, x=0.5, y=0.5)
    assert run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "96x96", "--shading", "pixel",
                   "--specular", "off")[0] == 0
    img = read_exr(tmp_path / "r.exr")
    x, y = _pixel_st(96, 96, 2.0, 12 / 50)
    rows = (y > 0.1) & (y < 0.9)
    assert np.allclose(img[rows & (x > 0.1) & (x < 0.4)], 1.0, rtol=1e-5)  # the dome, L = 1
    rho = ((64 / 255 + 0.055) / 1.055) ** 2.4
    assert np.allclose(img[rows & (x > 0.8) & (x < 0.9)], rho, rtol=1e-3)


def test_face_varying_normals_render_faceted(tmp_path, run_cli):
    """A cube with one normal per face corner (faceVarying) shows flat faces of distinct
    values; the same cube with shared smooth normals shows gradients across each face."""
    from pxr import UsdGeom

    from samples.make_samples import define_dome, new_stage, write_exr

    L = np.full((32, 64, 3), 0.05)
    L[4:8, 20:24] = 30.0  # a patch up and to one side
    write_exr(tmp_path / "env.exr", L)
    pts = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.5
    faces = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    normals = {}
    for flat in (True, False):
        path = tmp_path / f"cube_{flat}.usda"
        st = new_stage(path)
        define_dome(st, "/World/Dome", "./env.exr")
        m = UsdGeom.Mesh.Define(st, "/World/Cube")
        m.CreatePointsAttr(pts.tolist())
        m.CreateFaceVertexCountsAttr([4] * 6)
        m.CreateFaceVertexIndicesAttr(sum(faces, []))
        m.CreateSubdivisionSchemeAttr("none")
        if flat:
            fn = [np.cross(pts[f[1]] - pts[f[0]], pts[f[2]] - pts[f[0]]) for f in faces]
            m.CreateNormalsAttr([tuple(n / np.linalg.norm(n)) for n in fn for _ in range(4)])
            m.SetNormalsInterpolation("faceVarying")
        else:
            m.CreateNormalsAttr([tuple(p / np.linalg.norm(p)) for p in pts])
            m.SetNormalsInterpolation("vertex")
        m.AddRotateXYZOp().Set((30.0, 40.0, 0.0))
        st.Save()
        _camera(path, z=4.0)
        assert run_cli("render", path, "-o", tmp_path / f"{flat}.png", "--size", "128x128")[0] == 0
        normals[flat] = read_exr(tmp_path / f"{flat}.exr").sum(axis=-1)
    flat, smooth = normals[True], normals[False]
    cube = flat != flat[0, 0]
    values = np.unique(np.round(flat[cube], 5))
    big = [v for v in values if (np.round(flat[cube], 5) == v).sum() > 200]
    assert 2 <= len(big) <= 3  # two or three visible faces, each one flat value
    assert sum((np.round(flat[cube], 5) == v).sum() for v in big) > 0.97 * cube.sum()
    assert len(np.unique(np.round(smooth[cube], 5))) > 200  # smooth: a gradient


def test_frames_render_time_samples_as_a_numbered_sequence(tmp_path, run_cli):
    """The spinning sample (the paper's Fig. 6): a frame per time code, named by frame."""
    import shutil

    for name in ("spinning.usda", "spinning.geom.usdc", "sky_sun.exr"):
        shutil.copy(ROOT / "samples" / name, tmp_path / name)
    scene = tmp_path / "spinning.usda"
    _camera(scene, z=6.0)
    code, out, err = run_cli("render", scene, "-o", tmp_path / "spin.png", "--frames", "1:25:12", "--size", "64x36")
    assert code == 0, err
    for n in (1, 13, 25):
        assert (tmp_path / f"spin.{n:04d}.png").is_file() and (tmp_path / f"spin.{n:04d}.exr").is_file()
    assert not (tmp_path / "spin.png").exists()
    assert run_cli("render", scene, "-o", tmp_path / "one.png", "--size", "64x36")[0] == 0
    f1, f13 = read_exr(tmp_path / "spin.0001.exr"), read_exr(tmp_path / "spin.0013.exr")
    assert np.array_equal(f1, read_exr(tmp_path / "one.exr"))  # no --frames: the first time code
    assert np.abs(f13 - f1).max() > 0.1  # a quarter turn later the torus looks different


def test_turntable_turns_the_camera_counter_clockwise_about_up(tmp_path, run_cli):
    """A bright texel at world +X: frame 1 (camera on +Z) has it on the right; after a
    quarter turn the camera is on +X and faces it (centre lit); after half a turn it is
    on the left. The first frame is the plain render."""
    L = np.full((32, 64, 3), 0.01)
    L[15:17, 16] = 100.0  # +X
    scene = sphere_scene(tmp_path, L)
    _camera(scene)
    assert run_cli("render", scene, "-o", tmp_path / "t.png", "--size", "64x64", "--turntable", "4")[0] == 0
    assert run_cli("render", scene, "-o", tmp_path / "one.png", "--size", "64x64")[0] == 0
    f = [read_exr(tmp_path / f"t.{n:04d}.exr").sum(axis=-1) for n in range(1, 5)]
    assert np.array_equal(f[0], read_exr(tmp_path / "one.exr").sum(axis=-1))
    left, centre, right = (f[2][32, c - 3:c + 3].mean() for c in (22, 32, 42))
    assert left > 10 * right  # half a turn: +X is on the image's left
    assert f[1][32, 29:35].mean() > 5 * f[3][32, 29:35].mean()  # quarter turn: facing the texel


def test_render_says_why_no_layer_is_written(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, np.ones((16, 32, 3)))
    code, out, err = run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "16x16")
    assert code == 0
    assert "ibl-pipeline render writes no layer" in err


@pytest.mark.parametrize("sample", ["sky_sun.usda", "zup_dome1.usda"])
def test_framed_camera_is_upright_on_y_and_z_up_stages(tmp_path, run_cli, sample):
    """The bundled sky is bright above the horizon and dark below: framed from the front on
    a Y-up stage and on a Z-up one (DomeLight_1, poleAxis from the stage), the sky is on top."""
    assert run_cli("render", ROOT / "samples" / sample, "-o", tmp_path / "r.png", "--size", "64x36",
                   "--cache-dir", tmp_path / "cache")[0] == 0
    img = read_exr(tmp_path / "r.exr").mean(axis=-1)
    assert img[:3].mean() > 2 * img[-3:].mean()


def test_no_image_output_holds_a_non_finite_pixel(tmp_path):
    """write_exr refuses NaN and infinity with one line naming the file, and writes nothing
    (issue 28, class 2: no command writes a non-finite value into any output)."""
    from stages.common.errors import IblError
    from stages.images.io import write_exr

    img = np.ones((4, 4, 3))
    img[1, 2, 0] = np.nan
    img[3, 3, 2] = np.inf
    with pytest.raises(IblError, match="2 pixel"):
        write_exr(tmp_path / "x.exr", img)
    assert not list(tmp_path.iterdir())


def test_an_invisible_dome_lights_the_scene_over_a_black_background(tmp_path, run_cli):
    """Issue 27: as Storm renders it, an invisible dome still lights (it was refused as 'off'):
    the white furnace's sphere is ρ, the background black; run lights it and says so."""
    from pxr import Usd, UsdGeom

    scene = sphere_scene(tmp_path, np.ones((64, 128, 3)), albedo=(0.5, 0.25, 0.125), n_lon=96, n_lat=48)
    _camera(scene)
    stage = Usd.Stage.Open(str(scene))
    UsdGeom.Imageable(stage.GetPrimAtPath("/World/Dome")).MakeInvisible()
    stage.Save()
    code, out, err = run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "96x96", "--shading", "pixel",
                             "--specular", "off")
    assert code == 0, err
    img = read_exr(tmp_path / "r.exr")
    assert np.allclose(img[40:56, 40:56], [0.5, 0.25, 0.125], rtol=2e-3)
    assert np.allclose(img[2, 2], 0.0)
    code, out, err = run_cli("run", scene, "-o", tmp_path / "lit.usda")
    assert code == 0 and "is invisible: it lights the scene" in out + err


def test_specular_occlusion_leaves_an_unoccluded_surface_alone(tmp_path, run_cli):
    """Specular occlusion (Lagarde & de Rousiers 2014) from the vertices' visible fraction: a
    convex sphere (visible fraction 1 everywhere) renders the same with --occlusion ao as
    without, its reflection included (so = 1 at ao = 1 for every roughness and angle)."""
    scene = sphere_scene(tmp_path, np.ones((64, 128, 3)), albedo=(0.2, 0.2, 0.2), n_lon=96, n_lat=48)
    _camera(scene)
    imgs = {}
    for model in ("none", "ao"):
        code, _, err = run_cli("render", scene, "-o", tmp_path / f"{model}.png", "--size", "64x64", "--shading",
                               "pixel", "--occlusion", model)
        assert code == 0, err
        imgs[model] = read_exr(tmp_path / f"{model}.exr")
    np.testing.assert_allclose(imgs["ao"], imgs["none"], rtol=2e-3, atol=1e-4)


def test_pixel_render_casts_a_suns_shadow_where_geometry_puts_it(tmp_path):
    """A sphere over a ground of one quad under a sky with a 0.5° sun, seen from straight
    above, ``--occlusion transfer``: per vertex the quad's four corners are all sunlit, so its
    shadow is nowhere; per pixel the shadow map puts it where the ray from the sphere's centre
    along the sun meets the ground (its darkest pixels within 2 px of that point, sunlight
    gone there, the sunlit ground beside it as the vertex render's)."""
    import io

    from pipeline.run import RunOptions, run
    from samples.make_samples import SUN_DIRECTION, define_dome, define_mesh, new_stage, sky_with_sun, uv_sphere

    sky = tmp_path / "sky.exr"
    write_image(sky, sky_with_sun(512, 256).astype(np.float32))
    path = tmp_path / "s.usda"
    stage = new_stage(path, "Z")
    ground = (np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]], float), np.array([4]), np.array([0, 1, 2, 3]),
              np.tile([0, 0, 1.0], (4, 1)))
    define_mesh(stage, "/World/Ground", ground, albedo=(0.5, 0.5, 0.5))
    centre = np.array([0.0, 0.0, 0.8])
    pts, counts, idx, nrm = uv_sphere(48, 24, 0.3)
    define_mesh(stage, "/World/Ball", (pts + centre, counts, idx, nrm), albedo=(0.5, 0.5, 0.5))
    define_dome(stage, "/World/Dome", str(sky))
    stage.GetRootLayer().Save()
    _camera(path, z=8.0)
    images = {}
    for shading in ("vertex", "pixel"):
        png = tmp_path / f"{shading}.png"
        res = run(RunOptions(scene=path, out=tmp_path / f"{shading}.usda", cache_dir=None, occlusion="transfer",
                             bounces=0, shading=shading, render=png, render_size=(256, 256)), stream=io.StringIO())
        images[shading] = read_exr(png.with_suffix(".exr"))
    w2d = res.products["radiance"][0].world_to_dome[0]
    sun = SUN_DIRECTION @ np.asarray(w2d).T  # the dome frame -> world
    assert sun[2] > 0.2
    hit = centre - sun * centre[2] / sun[2]  # on the ground
    half = 8.0 * 12 / 50  # the camera sees ±half at z = 0
    col, row = (hit[0] / half + 1) / 2 * 256 - 0.5, (1 - (hit[1] / half + 1) / 2) * 256 - 0.5
    pix = images["pixel"].mean(axis=2)
    # the ground only: away from the ball's own disc as seen from above
    yy, xx = np.mgrid[0:256, 0:256]
    wx, wy = ((xx + 0.5) / 256 * 2 - 1) * half, (1 - (yy + 0.5) / 256 * 2) * half
    ground_px = np.hypot(wx - centre[0], wy - centre[1]) > 0.35
    dark = (pix < 0.5 * np.median(pix[ground_px])) & ground_px
    assert dark.sum() > 50
    assert np.hypot(xx[dark].mean() - col, yy[dark].mean() - row) < 2.0
    assert np.median(images["vertex"].mean(axis=2)[dark]) > 2 * np.median(pix[dark])  # per vertex: no shadow there
    far = ground_px & (np.hypot(wx - hit[0], wy - hit[1]) > 1.0) & (np.hypot(wx, wy) < 2.0)
    np.testing.assert_allclose(np.median(pix[far]), np.median(images["vertex"].mean(axis=2)[far]), rtol=0.05)


def test_supersampling_is_the_box_filter_of_the_finer_render(tmp_path):
    """``supersample`` k (validate --image's, as Mitsuba's box-filtered pixels) returns the
    k x k block means of the same view rendered k times larger, and a silhouette pixel is
    then a blend of sphere and sky."""
    import io

    from pipeline.run import RunOptions, run
    from samples.make_samples import sky_with_sun
    from stages.gl.render import render, scene_camera

    scene = sphere_scene(tmp_path, sky_with_sun(128, 64, 50.0), n_lon=64, n_lat=32)
    res = run(RunOptions(scene=scene, out=tmp_path / "o.usda", cache_dir=None), stream=io.StringIO())
    sc = res.products["scene"]
    cam = scene_camera(sc, None, 1.0, (None,))[0](None)
    args = (sc.meshes, res.products["vertex_values"], res.products["radiance"], res.products["diffuse_maps"].by_dome,
            cam)
    fine = render(*args, (96, 96), res.products["materials"], "pixel")
    coarse = render(*args, (32, 32), res.products["materials"], "pixel", supersample=3)
    np.testing.assert_allclose(coarse, fine.reshape(32, 3, 32, 3, 3).mean(axis=(1, 3)), rtol=1e-5, atol=1e-6)
    one = render(*args, (32, 32), res.products["materials"], "pixel")
    assert np.abs(coarse - one).max() > 0.05 * one.max()  # the edges differ: blended, not point-sampled


def test_a_thin_glass_wall_shows_the_dome_behind_it_tinted(tmp_path):
    """Transmission 1, thin-walled, IOR 1 (no reflection: F0 = 0) and smooth: every pixel of
    the sphere is the dome straight behind it times the tint (the background render of the
    same camera without the sphere, where the sphere's silhouette is); a solid ball lens of
    IOR 1.5 inverts what is behind it (a dome bright on +X shows it on the ball's left)."""
    import dataclasses
    import io

    from pipeline.run import RunOptions, run
    from stages.gl.render import render, scene_camera

    L = np.ones((64, 128, 3)) * 0.2
    L[:, :32] = 2.0  # the dome's u < 1/4: the +X side (docs/conventions.md)
    scene = sphere_scene(tmp_path, L, n_lon=128, n_lat=64)
    _camera(scene)
    res = run(RunOptions(scene=scene, out=tmp_path / "o.usda", cache_dir=None, shading="pixel",
                         render=tmp_path / "r.png", render_size=(64, 64)), stream=io.StringIO())
    p = res.products
    sc, mats = p["scene"], dict(p["materials"])
    cam = scene_camera(sc, "/World/Cam", 1.0, (None,))[0](None)
    path = sc.meshes[0].path
    spec = mats[path].specular
    tint = (0.9, 0.5, 0.25)

    def glass(**kw):
        lobe = dataclasses.replace(spec, f0=np.zeros(3), roughness=0.0, texture=None, transmission=1.0,
                                   transmission_color=tint, **kw)
        mats[path] = dataclasses.replace(mats[path], specular_fn=lambda: lobe, _specular=None)
        return render(sc.meshes, p["vertex_values"], p["radiance"], p["diffuse_maps"].by_dome, cam, (64, 64), mats,
                      "pixel", specular_maps=p["specular_maps"])

    thin = glass(thin_walled=True, ior=1.0)
    bg = render([], [], p["radiance"], p["diffuse_maps"].by_dome, cam, (64, 64), mats, "pixel")
    inside = (slice(22, 42), slice(22, 42))  # well inside the sphere's silhouette
    np.testing.assert_allclose(thin[inside], bg[inside] * np.array(tint), rtol=0.03)
    solid = glass(thin_walled=False, ior=1.5)
    row = solid[32, 20:44].mean(axis=1)
    behind = bg[32, 20:44].mean(axis=1)
    assert np.argmax(behind) != np.argmax(row) and (row[:8].mean() > row[-8:].mean()) != \
        (behind[:8].mean() > behind[-8:].mean())  # the ball inverts left and right


def test_a_normal_map_turns_the_shading_normal_along_the_texture_frame(tmp_path, run_cli):
    """A quad facing +Z whose s runs along +X, with a UsdPreviewSurface normal map of one
    signed value m = (sin 30°, 0, cos 30°) (a float texture, raw, no scale or bias), under a
    dome brighter towards +X: per pixel it renders as the same quad without the map whose
    authored normals are turned 30° towards +X (T m.x + B m.y + N m.z with T = +X, B = +Y)."""
    from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt

    from stages.envmap import latlong

    white = tmp_path / "white.png"
    write_image(white, np.full((4, 4, 3), 255, np.uint8), "uint8")
    d = latlong.texel_directions(128, 64)
    write_image(tmp_path / "grad.exr", (1.0 + 0.9 * d[..., :1] * np.array([1.0, 0.8, 0.6])).astype(np.float32))
    m = np.array([np.sin(np.radians(30)), 0.0, np.cos(np.radians(30))])
    write_image(tmp_path / "nmap.exr", np.tile(m.astype(np.float32), (4, 4, 1)))
    scenes = {}
    for name in ("mapped", "turned"):
        d_ = tmp_path / name
        d_.mkdir()
        write_image(d_ / "white.png", np.full((4, 4, 3), 255, np.uint8), "uint8")
        path = textured_quad_scene(d_, d_ / "white.png")
        stage = Usd.Stage.Open(str(path))
        stage.GetPrimAtPath("/World/Dome").GetAttribute("inputs:texture:file").Set(str(tmp_path / "grad.exr"))
        if name == "mapped":
            tex = UsdShade.Shader.Define(stage, "/World/Looks/M/Normal")
            tex.CreateIdAttr("UsdUVTexture")
            tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(str(tmp_path / "nmap.exr"))
            tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
            reader = UsdShade.Shader.Get(stage, "/World/Looks/M/St")
            tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
            surf = UsdShade.Shader.Get(stage, "/World/Looks/M/Surface")
            surf.CreateInput("normal", Sdf.ValueTypeNames.Normal3f).ConnectToSource(
                tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
        else:
            UsdGeom.Mesh.Get(stage, "/World/Quad").CreateNormalsAttr(Vt.Vec3fArray([tuple(m[[0, 1, 2]])] * 4))
        stage.GetRootLayer().Save()
        _camera(path, z=3.0, x=0.5, y=0.5)
        scenes[name] = path
    imgs = {}
    for name, path in scenes.items():
        code, _, err = run_cli("render", path, "-o", tmp_path / f"{name}.png", "--size", "32x32", "--shading", "pixel",
                               "--specular", "off")
        assert code == 0, err
        imgs[name] = read_exr(tmp_path / f"{name}.exr")
    inside = (slice(10, 22), slice(10, 22))
    flat = imgs["turned"][inside]
    assert flat.reshape(-1, 3).std(axis=0).max() < 0.01 * flat.mean()  # one normal: one value
    np.testing.assert_allclose(imgs["mapped"][inside], flat, rtol=0.01)


@pytest.mark.parametrize("shading", ["vertex", "pixel"])
def test_partial_opacity_blends_the_surface_over_what_lies_behind(tmp_path, run_cli, shading):
    """UsdPreviewSurface opacity 0.25 (no threshold): every pixel of the sphere is a quarter
    of the opaque sphere's and three quarters of the dome behind it."""
    from pxr import Sdf, Usd, UsdShade

    from samples.make_samples import sky_with_sun

    imgs = {}
    for name, alpha in (("opaque", None), ("glassy", 0.25)):
        d = tmp_path / name
        d.mkdir()
        scene = sphere_scene(d, sky_with_sun(128, 64, 50.0), n_lon=96, n_lat=48)
        if alpha is not None:
            stage = Usd.Stage.Open(str(scene))
            UsdShade.Shader.Get(stage, "/World/Sphere_mat/surface").CreateInput(
                "opacity", Sdf.ValueTypeNames.Float).Set(alpha)
            stage.GetRootLayer().Save()
        _camera(scene)
        code, _, err = run_cli("render", scene, "-o", d / "r.png", "--size", "64x64", "--shading", shading,
                               "--specular", "off")
        assert code == 0, err
        imgs[name] = read_exr(d / "r.exr")
    import io

    from pipeline.run import RunOptions, run
    from stages.gl.render import render, scene_camera

    res = run(RunOptions(scene=tmp_path / "opaque" / "scene.usda", out=tmp_path / "o.usda", cache_dir=None),
              stream=io.StringIO())
    cam = scene_camera(res.products["scene"], "/World/Cam", 1.0, (None,))[0](None)
    bg = render([], [], res.products["radiance"], res.products["diffuse_maps"].by_dome, cam, (64, 64), {}, shading)
    inside = (slice(24, 40), slice(24, 40))
    np.testing.assert_allclose(imgs["glassy"][inside], 0.25 * imgs["opaque"][inside] + 0.75 * bg[inside], rtol=0.01,
                               atol=1e-4)


@pytest.mark.parametrize("policy, expect", [(None, 24.0), ("expandAperture", 24.0), ("cropAperture", 36 / (16 / 9)),
                                            ("adjustApertureWidth", 24.0), ("adjustApertureHeight", 36 / (16 / 9)),
                                            ("adjustPixelAspectRatio", 24.0)])
def test_a_camera_frames_a_wider_image_by_the_render_settings_conform_policy(tmp_path, policy, expect):
    """A 36x24 mm aperture (3:2) framed for a 16:9 image: the vertical field of view is
    2 atan(v / 2f) with v the aperture height the stage's render settings' policy leaves
    (UsdRender aspectRatioConformPolicy; expandAperture by default); adjustPixelAspectRatio
    keeps the whole aperture width on the image too."""
    from pxr import Gf, Usd, UsdGeom, UsdRender

    from stages.gl.camera import camera_from_usd
    from stages.usd.scene import read_scene

    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    st = Usd.Stage.Open(str(scene))
    cam = UsdGeom.Camera.Define(st, "/World/Cam")
    cam.AddTranslateOp().Set(Gf.Vec3d(0, 0, 4))
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(24.0)
    if policy is not None:
        settings = UsdRender.Settings.Define(st, "/Render/Settings")
        settings.CreateAspectRatioConformPolicyAttr(policy)
        st.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    st.Save()
    data = read_scene(scene).camera_data[0]
    c = camera_from_usd(data, 16 / 9)
    fov = 2 * np.arctan(1 / c.proj[1, 1])
    assert np.isclose(fov, 2 * np.arctan(expect / 100.0), rtol=1e-6)
    if policy == "adjustPixelAspectRatio":
        assert np.isclose(c.proj[0, 0], 100.0 / 36.0)
    else:
        assert np.isclose(c.proj[0, 0], c.proj[1, 1] / (16 / 9))


def _probe_lit(tmp_path, name, dome_L, probes, n_lon=12, n_lat=6):
    """A coarse sphere (``n_lon`` x ``n_lat``) under an invisible dome of ``dome_L`` and the
    light probes ``probes`` = [(panorama, position, rotation about Y)], with a camera."""
    from pxr import Usd, UsdGeom

    from scenes import define_probe
    from stages.images.io import write_exr

    d = tmp_path / name
    d.mkdir()
    scene = sphere_scene(d, dome_L, n_lon=n_lon, n_lat=n_lat, albedo=(0.6, 0.6, 0.6))
    _camera(scene)
    stage = Usd.Stage.Open(str(scene))
    UsdGeom.Imageable(stage.GetPrimAtPath("/World/Dome")).MakeInvisible()
    for i, (L, at, rot) in enumerate(probes):
        write_exr(d / f"probe{i}.exr", L)
        define_probe(stage, f"/Probes/P{i}", f"./probe{i}.exr", at, rotate_y=rot)
    stage.Save()
    return scene


def _two_panoramas():
    """Two directional panoramas unlike each other: a warm one bright towards +x and a
    sky with a sun."""
    from samples.make_samples import sky_with_sun
    from stages.envmap.latlong import texel_directions

    d = texel_directions(128, 64)
    warm = 0.2 + 3.0 * np.maximum(d[..., :1], 0.0) ** 2 * np.array([1.0, 0.6, 0.3])
    return warm, np.asarray(sky_with_sun(128, 64, 300.0))


def test_pixel_render_under_a_probe_looks_up_the_probe_s_own_map_per_fragment(tmp_path, run_cli):
    """Issue 26: a coarse sphere under one probe (turned 90° about Y) whose panorama is not the
    dome's renders per fragment exactly as under a dome with the probe's panorama and turn: the
    probe's own map at each fragment's normal, not the dome's map times the vertices' probe /
    dome ratio (on 12 x 6 faces the vertex colours differ from it by several per cent)."""
    warm, sky = _two_panoramas()
    a = _probe_lit(tmp_path, "a", sky, [(warm, (0.3, 0.2, -0.4), 90.0)])
    b = sphere_scene(tmp_path, warm, n_lon=12, n_lat=6, albedo=(0.6, 0.6, 0.6), dome_rotate=(0, 90, 0), name="b")
    _camera(b)
    from pxr import Usd, UsdGeom

    st = Usd.Stage.Open(str(b))
    UsdGeom.Imageable(st.GetPrimAtPath("/World/Dome")).MakeInvisible()
    st.Save()
    imgs = {}
    for key, scene, shading in (("a", a, "pixel"), ("b", b, "pixel"), ("av", a, "vertex")):
        code, out, err = run_cli("render", scene, "-o", tmp_path / f"r_{key}.png", "--size", "96x96", "--shading",
                                 shading, "--specular", "off")
        assert code == 0, err
        imgs[key] = read_exr(tmp_path / f"r_{key}.exr")
    assert "lit by 1 light probe" in out + err
    top = imgs["b"].max()
    np.testing.assert_allclose(imgs["a"], imgs["b"], rtol=2e-3, atol=2e-4 * top)
    assert np.abs(imgs["av"] - imgs["b"]).max() > 0.03 * top  # the faces are coarse enough to tell


def test_pixel_render_blends_two_probes_per_fragment_by_their_weights(tmp_path, run_cli):
    """Two probes 40 apart, the sphere between them (weights 0.475 to 0.525 across it): the
    render with panoramas (A, B) plus the one with (B, A) is the render with (A, A) plus the one
    with (B, B) to float precision (the weights of a fragment sum to 1 however they vary), and
    (A, B) is within the weights' spread of the mean of (A, A) and (B, B)."""
    warm, sky = _two_panoramas()
    at = ((-20.0, 0.0, 0.0), (20.0, 0.0, 0.0))
    imgs = {}
    for key, pair in (("ab", (warm, sky)), ("ba", (sky, warm)), ("aa", (warm, warm)), ("bb", (sky, sky))):
        scene = _probe_lit(tmp_path, key, sky, [(pair[0], at[0], None), (pair[1], at[1], None)], n_lon=24, n_lat=12)
        code, _, err = run_cli("render", scene, "-o", tmp_path / f"{key}.png", "--size", "96x96", "--shading", "pixel",
                               "--specular", "off", "--probe-scheme", "tetrahedral")
        assert code == 0, err
        imgs[key] = read_exr(tmp_path / f"{key}.exr").astype(np.float64)
    top = imgs["bb"].max()
    np.testing.assert_allclose(imgs["ab"] + imgs["ba"], imgs["aa"] + imgs["bb"], atol=1e-4 * top)
    spread = np.abs(imgs["aa"] - imgs["bb"])
    assert spread.max() > 0.1 * top
    assert np.all(np.abs(imgs["ab"] - 0.5 * (imgs["aa"] + imgs["bb"])) <= 0.026 * spread + 1e-4 * top)
    assert np.abs(imgs["ab"] - imgs["ba"]).max() > 1e-3 * top  # the weights do vary across the sphere


_BALL = (np.array([0.0, 0.45, 0.0]), 0.4)
_EYE = np.array([0.0, 0.6, 4.0])


def _mirror_scene(tmp_path, grid: int = 0):
    """A perfect mirror floor (UsdPreviewSurface metallic 1, roughness 0, white) in y = 0,
    a diffuse ball (displayColor 0.25) of radius 0.4 just above it, a constant dome of
    radiance 1, and a camera at (0, 0.6, 4) looking down -Z."""
    from samples.make_samples import bind_preview_surface, define_dome, define_mesh, new_stage, uv_sphere

    path = tmp_path / "mirror.usda"
    stage = new_stage(path)
    if grid:  # a tessellated floor, so that its vertices' visible fraction varies about the ball
        from samples.make_samples import grid_plane

        floor = define_mesh(stage, "/World/Mirror", grid_plane((-6.0, -6.0), (6.0, 6.0), grid))
    else:
        P = np.array([[-6.0, 0, -6], [-6, 0, 6], [6, 0, 6], [6, 0, -6]])
        floor = define_mesh(stage, "/World/Mirror", (P, np.array([4]), np.array([0, 1, 2, 3]),
                                                     np.tile([0.0, 1, 0], (4, 1))))
    bind_preview_surface(stage, floor, "/World/Looks/Mirror", (1, 1, 1), metallic=1.0, roughness=0.0)
    define_mesh(stage, "/World/Ball", uv_sphere(128, 64, radius=_BALL[1]), albedo=(0.25, 0.25, 0.25),
                translate=tuple(_BALL[0]))
    define_dome(stage, "/World/Dome", None)
    stage.GetRootLayer().Save()
    _camera(path, z=_EYE[2], y=_EYE[1])
    return path


def _mirror_classes(W: int, H: int):
    """Per pixel of the mirror scene's camera (pixel centres, the geometry's answer): whether
    the camera ray meets the ball; whether the camera ray meets the mirror and its reflection
    meets the ball where the camera sees the ball too, not at a grazing angle (a screen-space
    reflection can find only what is on screen); and whether the reflection misses it."""
    c, r = _BALL
    t = 12 / 50  # _camera's half field of view, both ways
    j, i = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([((j + 0.5) / W * 2 - 1) * t, (1 - (i + 0.5) / H * 2) * t, -np.ones((H, W))], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)

    def first(o, d):  # distance to the ball along unit d from o (inf: a miss)
        oc = o - c
        b = (d * oc).sum(-1)
        disc = b * b - ((oc * oc).sum(-1) - r * r)
        tt = -b - np.sqrt(np.maximum(disc, 0))
        return np.where((disc > 0) & (tt > 0), tt, np.inf)

    direct = np.isfinite(first(_EYE, d))
    down = d[..., 1] < 0
    at = _EYE + d * np.where(down, -_EYE[1] / np.where(down, d[..., 1], -1), 0)[..., None]
    rd = d * np.array([1, -1, 1])
    th = first(at, rd)
    p = at + rd * np.where(np.isfinite(th), th, 0)[..., None]
    to_eye = _EYE - p
    seen = (to_eye * (p - c)).sum(-1) > 0.3 * r * np.linalg.norm(to_eye, axis=-1)  # not at a grazing angle
    reflected = down & np.isfinite(th) & seen & ~direct
    dome = ~direct & ~(down & np.isfinite(th))  # the reflection misses the ball
    return direct, reflected, dome


def test_screen_space_reflections_show_the_sphere_in_a_mirror_where_geometry_says(tmp_path, run_cli):
    """docs/rendering.md, "Reflections of the scene": a perfect mirror behind a diffuse ball
    under a constant dome (L = 1; the ball's radiance about 0.3: albedo 0.25 and the default
    lobe): where the reflected ray meets the ball (the geometry's answer per pixel) the mirror
    shows the ball's radiance, elsewhere the dome's 1; with --reflections dome it shows 1
    everywhere."""
    from scipy.ndimage import binary_erosion

    scene = _mirror_scene(tmp_path)
    imgs = {}
    for mode in ("scene", "dome"):
        code, _, err = run_cli("render", scene, "-o", tmp_path / f"{mode}.png", "--size", "128x128", "--shading",
                               "pixel", "--reflections", mode)
        assert code == 0, err
        imgs[mode] = read_exr(tmp_path / f"{mode}.exr").mean(axis=-1)
    direct, reflected, dome = _mirror_classes(128, 128)
    inner = binary_erosion(reflected, iterations=2)
    mirror = binary_erosion(dome, iterations=3)
    ball = np.median(imgs["scene"][binary_erosion(direct, iterations=2)])  # its radiance (its default lobe in)
    assert inner.sum() > 30 and 0.25 <= ball < 0.35
    np.testing.assert_allclose(np.median(imgs["scene"][inner]), ball, rtol=0.06)
    assert np.mean(np.abs(imgs["scene"][inner] - ball) < 0.1 * ball) > 0.9
    np.testing.assert_allclose(imgs["scene"][mirror], 1.0, rtol=0.03)
    np.testing.assert_allclose(imgs["dome"][inner | mirror], 1.0, rtol=0.03)


def _passes_behind_the_ball(W: int, H: int, reach: float = 20.0):
    """Per pixel of the mirror scene's camera whose ray meets the mirror and whose reflection
    misses the ball: whether the reflected ray, on its way, passes behind the ball on screen
    (the camera sees the ball in front of some point of it), by sampling it densely."""
    c, r = _BALL
    t = 12 / 50
    j, i = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([((j + 0.5) / W * 2 - 1) * t, (1 - (i + 0.5) / H * 2) * t, -np.ones((H, W))], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    down = d[..., 1] < 0
    at = _EYE + d * np.where(down, -_EYE[1] / np.where(down, d[..., 1], -1), 0)[..., None]
    rd = d * np.array([1, -1, 1])
    behind = np.zeros((H, W), bool)
    for s in np.geomspace(1e-3, reach, 400):
        Q = at + rd * s
        v = Q - _EYE
        dist = np.linalg.norm(v, axis=-1)
        u = v / dist[..., None]
        on = (np.abs(u[..., 0] / -u[..., 2]) < t) & (np.abs(u[..., 1] / -u[..., 2]) < t) & (u[..., 2] < 0)
        oc = _EYE - c
        b = (u * oc).sum(-1)
        disc = b * b - ((oc * oc).sum(-1) - r * r)
        tb = -b - np.sqrt(np.maximum(disc, 0))
        behind |= on & (disc > 0) & (tb > 0) & (tb < dist - 0.05)
    return behind


def test_a_reflected_ray_passing_behind_an_object_takes_the_mean_of_free_and_occluded(tmp_path, run_cli):
    """docs/rendering.md, "Reflections of the scene": the mirror floor (tessellated) under the
    ball with --occlusion ao, so its vertices see less of the sky about the ball. A mirror
    pixel whose reflected ray misses the ball and never passes behind anything on screen shows
    the dome's 1 undimmed; one whose ray passes behind the ball on screen without meeting it
    (the geometry's answer) shows the mean of the free 1 and the visible fraction's dimmed
    reflection (the same render with --reflections dome)."""
    from scipy.ndimage import binary_erosion

    scene = _mirror_scene(tmp_path, grid=48)
    imgs = {}
    for mode in ("scene", "dome"):
        code, _, err = run_cli("render", scene, "-o", tmp_path / f"{mode}.png", "--size", "128x128", "--shading",
                               "pixel", "--occlusion", "ao", "--reflections", mode)
        assert code == 0, err
        imgs[mode] = read_exr(tmp_path / f"{mode}.exr").mean(axis=-1)
    direct, reflected, dome = _mirror_classes(128, 128)
    behind = _passes_behind_the_ball(128, 128)
    dimmed = imgs["dome"]
    near = dimmed < 0.97  # where the visible fraction dims the dome's reflection: the test can tell
    passing = binary_erosion(dome & behind, iterations=2) & near
    free = binary_erosion(dome & ~behind, iterations=3) & near
    assert passing.sum() > 20 and free.sum() > 20 and np.median(dimmed[passing]) < 0.8
    np.testing.assert_allclose(imgs["scene"][passing], 0.5 * (1.0 + dimmed[passing]), rtol=0.04)
    # (a few free rays leave the frame at its sides, over the floor: there the guess stays)
    assert abs(np.median(imgs["scene"][free]) - 1.0) < 0.02 and np.mean(np.abs(imgs["scene"][free] - 1) < 0.03) > 0.8


def test_the_suns_share_of_a_glossy_reflection_is_shadowed_where_the_sun_is(tmp_path):
    """docs/specular.md, "The sun's reflection": a rough metal plane tilted to mirror the sun
    into a camera straight above, a ball between the plane and the sun. Where the ball's
    shadow falls (the image centre, whose mirror direction is the sun's), the reflection loses
    the sun's own share of the prefiltered ladder (the sun's texels above the split's threshold,
    prefiltered alike) against the same render without the ball; away from the shadow it
    keeps it (the ball's visible fraction alone would have dimmed neither)."""
    import io

    from pipeline.run import RunOptions, run
    from samples.make_samples import (
        SUN_DIRECTION,
        bind_preview_surface,
        define_dome,
        define_mesh,
        new_stage,
        sky_with_sun,
        uv_sphere,
    )
    from stages.envmap.ladder import build_ladder

    sky = tmp_path / "sky.exr"
    write_image(sky, sky_with_sun(512, 256).astype(np.float32))

    def scene(name, sun, ball):
        path = tmp_path / f"{name}.usda"
        stage = new_stage(path, "Z")
        n = sun + np.array([0.0, 0, 1])
        n /= np.linalg.norm(n)
        a = np.cross(n, [1.0, 0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        P = np.array([4 * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        if np.dot(np.cross(P[1] - P[0], P[2] - P[0]), n) < 0:
            P = P[::-1]
        plane = define_mesh(stage, "/World/Plane", (P, np.array([4]), np.array([0, 1, 2, 3]), np.tile(n, (4, 1))))
        bind_preview_surface(stage, plane, "/World/Looks/Metal", (1, 1, 1), metallic=1.0, roughness=0.3)
        if ball:
            pts, counts, idx, nrm = uv_sphere(48, 24, 0.3)
            define_mesh(stage, "/World/Ball", (pts + 1.2 * sun, counts, idx, nrm), albedo=(0.5, 0.5, 0.5))
        define_dome(stage, "/World/Dome", str(sky))
        stage.GetRootLayer().Save()
        _camera(path, z=8.0)
        png = tmp_path / f"{name}.png"
        res = run(RunOptions(scene=path, out=tmp_path / f"{name}.out.usda", cache_dir=None, occlusion="transfer",
                             bounces=0, shading="pixel", render=png, render_size=(128, 128), reflections="dome"),
                  stream=io.StringIO())
        return res, read_exr(png.with_suffix(".exr")).mean(axis=2)

    probe, _ = scene("probe", np.array([0.0, 0, 1]), False)  # the dome's orientation, for the sun in world axes
    w2d = np.asarray(probe.products["radiance"][0].world_to_dome[0])
    sun = SUN_DIRECTION @ w2d.T
    res, with_ball = scene("ball", sun, True)
    _, without = scene("bare", sun, False)
    src = res.products["shadows"].domes[0]
    assert src.sun_texels is not None
    lad = res.products["specular_maps"].by_dome[0]
    sun_map = np.zeros(np.asarray(lad.levels[0]).shape, np.float32)
    sun_map[src.sun_texels[0], src.sun_texels[1]] = src.sun_texels[2]
    sun_lad = build_ladder(sun_map)
    d = SUN_DIRECTION[None]  # the mirror direction at the image centre, in the dome frame
    share = float(sun_lad.lookup(d, 0.09).mean() / lad.lookup(d, 0.09).mean())
    assert share > 0.5  # the sun dominates the glint
    centre = with_ball[62:66, 62:66].mean() / without[62:66, 62:66].mean()
    np.testing.assert_allclose(centre, 1 - share, atol=0.08)
    away = with_ball[100:108, 100:108].mean() / without[100:108, 100:108].mean()  # far from the shadow and the ball
    np.testing.assert_allclose(away, 1.0, atol=0.03)
