"""Every dome a studio hands us: layouts, image formats, colour spaces, bad files (issue 3)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SHARED, write_image
from scenes import sphere_scene
from stages.envmap import latlong, layouts
from stages.envmap.bake import bake
from stages.envmap.radiance import load_radiance_map, read_texels

needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="needs ../shared/data")


def _write_exr(path, channels: dict, header=None):
    import OpenEXR

    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **(header or {})}
    OpenEXR.File(hdr, channels).write(str(path))


def _power(L):
    return (L * latlong.row_solid_angles(L.shape[1], L.shape[0])[:, None, None]).sum(axis=(0, 1))


# --- layouts ---------------------------------------------------------------------------

LAYOUT_SIZES = {"angular": (512, 512), "mirroredBall": (512, 512), "cubeMapVerticalCross": (384, 512)}


@needs_shared
@pytest.mark.parametrize("layout", sorted(LAYOUT_SIZES))
@pytest.mark.parametrize("hdr", ["quarry_01_1k", "pisa"])
def test_layout_round_trip_keeps_irradiance(tmp_path, layout, hdr):
    """Lat-long -> layout (written as EXR) -> read back: E within 0.5% (measured <= 0.08%)."""
    from stages.images.io import write_exr

    L = read_texels(SHARED / "hdr" / f"{hdr}.hdr")
    img = layouts.resample(L, "latlong", layout, LAYOUT_SIZES[layout])
    write_exr(tmp_path / "env.exr", img)
    back = load_radiance_map(str(tmp_path / "env.exr"), layout)
    assert back.layout == layout and any("resampled to lat-long" in w for w in back.warnings)
    E0, E1 = bake(L, (64, 32)).E, bake(back.L, (64, 32)).E
    assert np.abs(E1 - E0).max() / E0.max() < 5e-3


@pytest.mark.parametrize("layout", sorted(LAYOUT_SIZES))
def test_layout_directions_round_trip_and_cover_the_sphere(rng, layout):
    W, H = (LAYOUT_SIZES[layout][0] // 4, LAYOUT_SIZES[layout][1] // 4)
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    x, y = layouts.direction_to_pixel(layout, W, H, d)
    back, _, valid = layouts.pixel_to_direction(layout, W, H, x, y)
    assert valid.all() and np.abs(back - d).max() < 1e-9
    # Solid angles of all pixels sum to 4π (quadrature of dω over each pixel).
    assert abs(layouts.pixel_solid_angles(layout, W, H).sum() / (4 * np.pi) - 1) < 2e-3


@pytest.mark.parametrize("layout", sorted(LAYOUT_SIZES))
def test_layout_orientation_matches_design(layout):
    """docs/conventions.md, "Dome orientation": centre = +Z for angular and mirror ball, right = +X; cross centre face +Z."""
    W, H = LAYOUT_SIZES[layout]
    if layout == "cubeMapVerticalCross":
        centre = (1.5 * W / 3, 1.5 * W / 3)
        right = (2 * W / 3 - 1e-6, 1.5 * W / 3)  # right edge of the +Z face: toward -X
        expect_right = np.array([-1.0, 0, 1]) / np.sqrt(2)
    else:
        X = 0.5 if layout == "angular" else np.sqrt(0.5)  # where +X is: θ = πr, or the 45° normal
        centre, right = (W / 2, H / 2), ((1 + X) / 2 * W, H / 2)
        expect_right = np.array([1.0, 0, 0])
    d, _, _ = layouts.pixel_to_direction(layout, W, H, np.array([centre[0], right[0]]), np.array([centre[1], right[1]]))
    assert np.allclose(d[0], [0, 0, 1], atol=1e-6)
    assert np.allclose(d[1], expect_right, atol=2e-3)


def test_constant_stays_constant_in_every_layout():
    for layout, (W, H) in LAYOUT_SIZES.items():
        back = layouts.to_latlong(np.full((H // 4, W // 4, 3), 2.5), layout)
        assert np.allclose(back, 2.5, rtol=1e-12), layout


def test_one_texel_sun_keeps_its_power_through_every_layout():
    L = np.full((64, 128, 3), 0.1)
    L[20, 37] = 1e6
    for layout, (W, H) in LAYOUT_SIZES.items():
        img = layouts.resample(L, "latlong", layout, (W // 2, H // 2))
        back = layouts.to_latlong(img, layout)
        assert abs(_power(back)[0] / _power(L)[0] - 1) < 2e-3, layout


def test_automatic_layout(tmp_path):
    from stages.common.errors import IblError
    from stages.images.io import write_exr

    write_exr(tmp_path / "cross.exr", np.ones((64, 48, 3)))
    assert load_radiance_map(str(tmp_path / "cross.exr")).layout == "cubeMapVerticalCross"
    write_exr(tmp_path / "odd.exr", np.ones((50, 70, 3)))
    with pytest.raises(IblError, match="cannot be inferred; set inputs:texture:format"):
        load_radiance_map(str(tmp_path / "odd.exr"))
    # A layout the file declares wins over the aspect ratio (EXR envmap = latlong).
    _write_exr(tmp_path / "declared.exr", {"RGB": np.ones((50, 70, 3), np.float32)}, {"envmap": 0})
    m = load_radiance_map(str(tmp_path / "declared.exr"))
    assert m.layout == "latlong" and any("stretched" in w for w in m.warnings)
    _write_exr(tmp_path / "cube.exr", {"RGB": np.ones((60, 10, 3), np.float32)}, {"envmap": 1})
    with pytest.raises(IblError, match="OpenEXR cube map"):
        load_radiance_map(str(tmp_path / "cube.exr"))
    with pytest.raises(IblError, match="square image"):
        load_radiance_map(str(tmp_path / "odd.exr"), "angular")


def test_angular_dome_lights_a_scene_like_its_latlong(tmp_path, run_cli):
    """Through USD: the same environment as lat-long and as an angular map, same primvars."""
    from conftest import read_primvar
    from samples.make_samples import sky_with_sun
    from stages.images.io import write_exr

    L = sky_with_sun(256, 128, sun_radiance=2e3)
    ref = sphere_scene(tmp_path, L, name="ll")
    (tmp_path / "ang").mkdir()
    ang = sphere_scene(tmp_path / "ang", None, name="ang", dome_attrs={"inputs:texture:format": "angular"})
    write_exr(tmp_path / "ang" / "ang.exr", layouts.resample(L, "latlong", "angular", (512, 512)))
    from pxr import Sdf, Usd

    st = Usd.Stage.Open(str(ang))
    st.GetPrimAtPath("/World/Dome").GetAttribute("inputs:texture:file").Set(Sdf.AssetPath("./ang.exr"))
    st.Save()
    assert run_cli("run", ref)[0] == 0
    code, out, err = run_cli("run", ang)
    assert code == 0, err
    assert "angular 512x512 resampled to lat-long" in out
    E0, _ = read_primvar(tmp_path / "ll.ibl.usd", "/World/Sphere")
    E1, _ = read_primvar(tmp_path / "ang" / "ang.ibl.usd", "/World/Sphere")
    assert np.abs(E1 - E0).max() / E0.max() < 5e-3


# --- file formats ----------------------------------------------------------------------

def _ref(rng):
    return (rng.random((16, 32, 3)) * 4).astype(np.float32)


@pytest.mark.parametrize("pixel_type", ["half", "float", "uint"])
def test_exr_pixel_types(tmp_path, rng, pixel_type):
    ref = _ref(rng)
    dtype = {"half": np.float16, "float": np.float32, "uint": np.uint32}[pixel_type]
    data = (ref * 100).astype(np.uint32) if pixel_type == "uint" else ref.astype(dtype)
    _write_exr(tmp_path / "a.exr", {"RGB": data})
    got = read_texels(tmp_path / "a.exr")
    assert np.allclose(got, data.astype(np.float64), rtol=1e-3 if pixel_type == "half" else 1e-7)


def test_exr_rgba_y_multipart_and_layers(tmp_path, rng):
    import OpenEXR

    ref = _ref(rng)
    _write_exr(tmp_path / "rgba.exr", {"RGBA": np.concatenate([ref, np.ones_like(ref[..., :1])], -1)})
    assert np.allclose(read_texels(tmp_path / "rgba.exr"), ref)
    c = [np.ascontiguousarray(ref[..., k]) for k in range(3)]  # the binding needs contiguous planes
    _write_exr(tmp_path / "y.exr", {"Y": c[0]})
    assert np.allclose(read_texels(tmp_path / "y.exr"), np.repeat(ref[..., :1], 3, -1))
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    parts = [OpenEXR.Part(dict(hdr, name="depth"), {"Z": c[0]}, name="depth"),
             OpenEXR.Part(dict(hdr, name="beauty"), {"RGB": ref * 2}, name="beauty")]
    OpenEXR.File(parts).write(str(tmp_path / "multi.exr"))
    assert np.allclose(read_texels(tmp_path / "multi.exr"), ref * 2)
    _write_exr(tmp_path / "layer.exr", {"diffuse.R": c[0], "diffuse.G": c[1], "diffuse.B": c[2]})
    assert np.allclose(read_texels(tmp_path / "layer.exr"), ref)


def test_exr_chromaticities_are_honoured(tmp_path, rng):
    """An EXR in ACEScg primaries (chromaticities attribute) arrives in Rec.709, as Gf converts."""
    from pxr import Gf

    ref = _ref(rng)
    ap1 = (0.713, 0.293, 0.165, 0.830, 0.128, 0.044, 0.32168, 0.33767)
    _write_exr(tmp_path / "ap1.exr", {"RGB": ref}, {"chromaticities": ap1})
    got = read_texels(tmp_path / "ap1.exr")
    src, dst = Gf.ColorSpace("lin_ap1_scene"), Gf.ColorSpace("lin_rec709_scene")
    expect = np.array([dst.Convert(src, Gf.Vec3f(*map(float, c))).GetRGB() for c in ref.reshape(-1, 3)[:50]])
    assert np.allclose(got.reshape(-1, 3)[:50], expect, rtol=1e-4, atol=1e-5)


def test_radiance_hdr_rgbe_and_xyze(tmp_path, rng):
    from stages.images import color

    ref = _ref(rng)
    write_image(tmp_path / "a.hdr", ref)
    rgbe = read_texels(tmp_path / "a.hdr")
    # RGBE: 8 mantissa bits under an exponent shared by the pixel's largest channel.
    assert (np.abs(rgbe - ref) <= ref.max(axis=-1, keepdims=True) / 128).all()
    # The same bytes declared XYZE are CIE XYZ: converted to Rec.709.
    data = (tmp_path / "a.hdr").read_bytes().replace(b"FORMAT=32-bit_rle_rgbe", b"FORMAT=32-bit_rle_xyze", 1)
    (tmp_path / "x.hdr").write_bytes(data)
    xyz = read_texels(tmp_path / "x.hdr")
    assert np.allclose(xyz, color.to_working(rgbe, "lin_ciexyzd65_scene", "lin_rec709_scene"), rtol=1e-9)
    assert not np.allclose(xyz, rgbe, rtol=1e-2)


def test_pfm_png_jpeg_tiff(tmp_path, rng):
    from stages.images.color import decode_transfer

    ref = _ref(rng)
    # PFM by its definition: scanlines stored bottom to top, little-endian for a negative scale.
    (tmp_path / "a.pfm").write_bytes(b"PF\n32 16\n-1.0\n" + np.ascontiguousarray(ref[::-1]).tobytes())
    assert np.allclose(read_texels(tmp_path / "a.pfm"), ref)
    code = (rng.random((16, 32, 3)) * 255).astype(np.uint8)
    for ext in ("png", "tif"):
        write_image(tmp_path / f"a.{ext}", code, "uint8")
        assert np.allclose(read_texels(tmp_path / f"a.{ext}"), decode_transfer(code / 255.0, "srgb_rec709_scene"))
    code16 = (rng.random((16, 32, 3)) * 65535).astype(np.uint16)
    for ext in ("png", "tif"):
        write_image(tmp_path / f"b.{ext}", code16, "uint16")
        assert np.allclose(read_texels(tmp_path / f"b.{ext}"), decode_transfer(code16 / 65535.0, "srgb_rec709_scene"))
    smooth = np.clip(np.linspace(0, 255, 32)[None, :, None] * np.array([1.0, 0.6, 0.3]), 0, 255)
    smooth = np.repeat(smooth, 16, axis=0).astype(np.uint8)
    write_image(tmp_path / "a.jpg", smooth, "uint8", {"Compression": "jpeg:100"})
    got = read_texels(tmp_path / "a.jpg")
    assert np.abs(got - decode_transfer(smooth / 255.0, "srgb_rec709_scene")).max() < 0.02  # lossy
    # A PNG that says it is linear (gAMA 1.0) is not sRGB-decoded.
    write_image(tmp_path / "lin.png", code, "uint8", {"oiio:ColorSpace": "linear"})
    assert np.allclose(read_texels(tmp_path / "lin.png"), code / 255.0)


def test_authored_color_space_wins(tmp_path, run_cli, rng):
    """colorSpace = "raw" on inputs:texture:file: an 8-bit PNG is used as stored (not sRGB)."""
    from pxr import Sdf, Usd

    from conftest import read_primvar

    code = np.full((32, 64, 3), 128, np.uint8)
    for name, space in (("srgb", None), ("raw", "raw")):
        d = tmp_path / name
        d.mkdir()
        scene = sphere_scene(d, None)
        write_image(d / "env.png", code, "uint8")
        st = Usd.Stage.Open(str(scene))
        attr = st.GetPrimAtPath("/World/Dome").GetAttribute("inputs:texture:file")
        attr.Set(Sdf.AssetPath("./env.png"))
        if space:
            attr.SetColorSpace(space)
        st.Save()
        assert run_cli("run", scene)[0] == 0
    E_srgb = read_primvar(tmp_path / "srgb/scene.ibl.usd", "/World/Sphere")[0]
    E_raw = read_primvar(tmp_path / "raw/scene.ibl.usd", "/World/Sphere")[0]
    from stages.images.color import decode_transfer

    assert np.allclose(E_raw / E_srgb, (128 / 255) / decode_transfer(128 / 255, "srgb_rec709_scene"), rtol=2e-3)


@pytest.mark.parametrize("ext,fmt", [("png", "uint8"), ("jpg", "uint8"), ("tif", "uint16"), ("hdr", "float"),
                                     ("pfm", "float"), ("exr", None)])
def test_truncated_and_corrupt_files_fail_cleanly(tmp_path, run_cli, rng, ext, fmt):
    from pxr import Sdf, Usd

    scene = sphere_scene(tmp_path, None)
    path = tmp_path / f"env.{ext}"
    big = (rng.random((128, 256, 3)) * (255 if fmt == "uint8" else 1000 if fmt == "uint16" else 4))
    if ext == "exr":
        _write_exr(path, {"RGB": big.astype(np.float32)})
    else:
        write_image(path, big.astype({"uint8": np.uint8, "uint16": np.uint16, "float": np.float32}[fmt]), fmt)
    st = Usd.Stage.Open(str(scene))
    st.GetPrimAtPath("/World/Dome").GetAttribute("inputs:texture:file").Set(Sdf.AssetPath(f"./{path.name}"))
    st.Save()
    data = path.read_bytes()
    for bad in (data[: len(data) // 3], b"\x00garbage" * 10):
        path.write_bytes(bad)
        code, out, err = run_cli("run", scene)
        lines = [ln for ln in err.splitlines() if ln.startswith("ibl-pipeline: error:")]
        assert code == 1 and len(lines) == 1 and path.name in lines[0], (ext, err)
        assert not (tmp_path / "scene.ibl.usd").exists()


# --- colour spaces -----------------------------------------------------------------------

def test_color_conversions_match_gf(rng):
    from pxr import Gf

    from stages.images import color

    for src in color._SPACES:
        for dst in color.WORKING_SPACES:
            rgb = rng.random(3)
            ours = color.to_working(rgb, src, dst)
            ref = np.array(Gf.ColorSpace(dst).Convert(Gf.ColorSpace(src), Gf.Vec3f(*rgb)).GetRGB())
            assert np.abs(ours - ref).max() < 3e-5, (src, dst)


@pytest.mark.parametrize("space", ["lin_ap1_scene", "lin_rec2020_scene"])
def test_working_color_space(tmp_path, run_cli, space):
    """--color-space: E and Lo converted as Gf converts them, and the metadata says so."""
    from pxr import Gf, Sdf

    from conftest import read_primvar
    from samples.make_samples import sky_with_sun

    scene = sphere_scene(tmp_path, sky_with_sun(128, 64, 500.0), albedo=(0.8, 0.3, 0.1))
    assert run_cli("run", scene, "-o", tmp_path / "709.usda")[0] == 0
    assert run_cli("run", scene, "-o", tmp_path / "ws.usda", "--color-space", space)[0] == 0
    E709, _ = read_primvar(tmp_path / "709.usda", "/World/Sphere")
    Ews, _ = read_primvar(tmp_path / "ws.usda", "/World/Sphere")
    Lo709, _ = read_primvar(tmp_path / "709.usda", "/World/Sphere", "ibl:radiance")
    Lows, _ = read_primvar(tmp_path / "ws.usda", "/World/Sphere", "ibl:radiance")
    src, dst = Gf.ColorSpace("lin_rec709_scene"), Gf.ColorSpace(space)
    conv = lambda a: np.array([dst.Convert(src, Gf.Vec3f(*map(float, c))).GetRGB() for c in a])  # noqa: E731
    assert np.allclose(Ews, conv(E709), rtol=1e-4, atol=1e-4 * E709.max())
    # Lo = ρ E / π per channel *in the working space*: ρ converted too, then multiplied.
    rho = conv(np.array([[0.8, 0.3, 0.1]]))[0]
    assert np.allclose(Lows, rho * conv(E709) / np.pi, rtol=1e-4, atol=1e-4 * Lo709.max())
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "ws.usda"))
    assert layer.GetAttributeAtPath("/World/Sphere.primvars:ibl:irradiance").GetInfo("colorSpace") == space


def test_color_temperature_6500_matches_usdlux(tmp_path, run_cli):
    """enableColorTemperature at 6500 K multiplies by UsdLux's B(6500) = (1.043, 0.984, 1.035),
    not white: we match renderers (docs/conventions.md, "Radiance")."""
    from pxr import UsdLux

    from conftest import read_primvar

    scene = sphere_scene(tmp_path, np.ones((32, 64, 3)),
                         dome_attrs={"inputs:enableColorTemperature": True, "inputs:colorTemperature": 6500.0})
    assert run_cli("run", scene)[0] == 0
    E, _ = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")
    B = np.array(UsdLux.BlackbodyTemperatureAsRgb(6500.0))
    assert np.allclose(B, [1.043, 0.984, 1.035], atol=2e-3)
    assert np.allclose(E.mean(axis=0) / np.pi, B, rtol=2e-3)


# --- bad texels and huge maps ------------------------------------------------------------

def test_sanitize_mean_uses_the_neighbours(tmp_path):
    from stages.images.io import write_exr

    L = np.full((16, 32, 3), 2.0)
    L[5, 7] = np.nan
    L[9, 3, 1] = np.inf
    L[2, 2, 0] = -5
    write_exr(tmp_path / "bad.exr", L, finite_only=False)  # the bad input under test
    mean = load_radiance_map(str(tmp_path / "bad.exr"), "latlong", sanitize="mean")
    zero = load_radiance_map(str(tmp_path / "bad.exr"), "latlong", sanitize="zero")
    assert mean.sanitized == zero.sanitized == 3
    assert np.allclose(mean.L[5, 7], 2.0) and np.allclose(mean.L[9, 3], 2.0) and mean.L[2, 2, 0] == 0
    assert np.allclose(zero.L[5, 7], 0.0) and zero.L[9, 3, 1] == 0


def test_wide_latlong_is_reduced_in_strips_keeping_power(tmp_path):
    """A map wider than --max-map-width is read in strips and reduced by an integer factor,
    each block its power over its own solid angle: total power kept to rounding."""
    from stages.images.io import write_exr

    rng = np.random.default_rng(3)
    L = rng.random((256, 512, 3))
    L[40, 100] = 1e5
    write_exr(tmp_path / "wide.exr", L)
    m = load_radiance_map(str(tmp_path / "wide.exr"), max_width=128)
    assert m.L.shape == (64, 128, 3) and any("reduced to 128x64" in w for w in m.warnings)
    full = read_texels(tmp_path / "wide.exr")
    assert np.allclose(_power(m.L), _power(full), rtol=1e-6)
    E_full, E_red = bake(full, (64, 32)).E, bake(m.L, (64, 32)).E
    assert np.abs(E_red - E_full).max() / E_full.max() < 2e-2  # 4x coarser map; sun moves < 1 texel


@pytest.mark.slow
def test_huge_map_runs_in_bounded_memory(tmp_path):
    """16384x8192 float EXR (1.5 GiB of float32 texels): the run reads it in strips and its
    peak RSS stays under 3 GB (measured 1.1 GB); the summary reports the reduction."""
    from conftest import ROOT, read_primvar
    from samples.make_samples import define_dome, define_mesh, new_stage, uv_sphere, write_huge_sky

    write_huge_sky(tmp_path / "huge.exr")
    stage = new_stage(tmp_path / "huge.usda")
    define_mesh(stage, "/S", uv_sphere(32, 16))
    define_dome(stage, "/D", "./huge.exr")
    stage.GetRootLayer().Save()
    from pipeline.measure import run_measuring_peak

    # The child's own high-water mark (VmHWM), not inflated by a fork of this test process.
    proc, peak_kb = run_measuring_peak(["run", tmp_path / "huge.usda", "--no-cache"], ROOT)
    assert proc.returncode == 0, proc.stderr
    assert 0 < peak_kb < 3 * 2**20, peak_kb
    assert "16384x8192 reduced to 4096x2048 while read" in proc.stdout
    E, _ = read_primvar(tmp_path / "huge.ibl.usd", "/S")
    assert np.isfinite(E).all() and E.min() > 0


def test_color_space_api_on_an_ancestor_is_honoured(tmp_path, run_cli):
    """Usd.ColorSpaceAPI on /World (colorSpace:name = raw) applies to the dome's 8-bit
    texture below it, exactly as an attribute's own colorSpace would."""
    from pxr import Sdf, Usd

    from conftest import read_primvar

    code = np.full((32, 64, 3), 128, np.uint8)
    for name, raw in (("srgb", False), ("api", True)):
        d = tmp_path / name
        d.mkdir()
        scene = sphere_scene(d, None)
        write_image(d / "env.png", code, "uint8")
        st = Usd.Stage.Open(str(scene))
        st.GetPrimAtPath("/World/Dome").GetAttribute("inputs:texture:file").Set(Sdf.AssetPath("./env.png"))
        if raw:
            api = Usd.ColorSpaceAPI.Apply(st.GetPrimAtPath("/World"))
            api.CreateColorSpaceNameAttr().Set("raw")
        st.Save()
        assert run_cli("run", scene)[0] == 0
    E_srgb = read_primvar(tmp_path / "srgb/scene.ibl.usd", "/World/Sphere")[0]
    E_api = read_primvar(tmp_path / "api/scene.ibl.usd", "/World/Sphere")[0]
    from stages.images.color import decode_transfer

    assert np.allclose(E_api / E_srgb, (128 / 255) / decode_transfer(128 / 255, "srgb_rec709_scene"), rtol=2e-3)


def test_cli_lists_the_working_spaces_the_colour_stage_converts_to():
    """--color-space's choices come from the one declaration (so --help imports nothing):
    they are the linear spaces the colour module converts to."""
    from pipeline.cli import build_parser
    from stages.images.color import _SPACES

    sub = build_parser("run")._subparsers._group_actions[0].choices["run"]
    action = next(a for a in sub._actions if a.dest == "color_space")
    assert sorted(action.choices) == sorted(k for k, (_, tf) in _SPACES.items() if tf == "linear")
