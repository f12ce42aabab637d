"""OpenGL render (moderngl, headless EGL; llvmpipe here): pictures that must be right."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import read_exr
from scenes import sphere_scene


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


def _camera(scene_path, z=4.0):
    """A USD camera at (0, 0, z) looking down -Z (USD cameras look down their local -Z)."""
    from pxr import Gf, Usd, UsdGeom

    st = Usd.Stage.Open(str(scene_path))
    cam = UsdGeom.Camera.Define(st, "/World/Cam")
    cam.AddTranslateOp().Set(Gf.Vec3d(0, 0, z))
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(24.0)
    cam.CreateVerticalApertureAttr(24.0)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 100))
    st.Save()


@pytest.mark.parametrize("shading", ["vertex", "pixel"])
def test_constant_dome_renders_a_uniform_disc_of_albedo(tmp_path, run_cli, shading):
    """White furnace: L = 1 everywhere, so Lo = ρ on the sphere and the background is 1."""
    scene = sphere_scene(tmp_path, np.ones((64, 128, 3)), albedo=(0.5, 0.25, 0.125), n_lon=96, n_lat=48)
    _camera(scene)
    code, out, err = run_cli("render", scene, "-o", tmp_path / "r.png", "--size", "96x96", "--shading", shading)
    assert code == 0, err
    img = read_exr(tmp_path / "r.exr")
    centre = img[40:56, 40:56]
    assert np.allclose(centre, [0.5, 0.25, 0.125], rtol=2e-3)
    assert np.allclose(img[2, 2], 1.0, rtol=1e-6)  # background: the dome's radiance, exactly


def test_bright_texel_at_world_plus_x_lights_the_right_side(tmp_path, run_cli):
    """A camera looking down -Z has world +X on the image's right."""
    from stages import latlong

    L = np.full((32, 64, 3), 0.01)
    u, v = 0.25, 0.5  # +X in the dome frame (DESIGN.md §2); identity dome = world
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
                       "--shading", mode)[0] == 0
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
