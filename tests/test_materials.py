"""Materials: MaterialX documents (each surface model, node, colour space), UsdPreviewSurface's
metallic, and OpenChessSet's looks against an independent reading of its .mtlx files.

Every MaterialX scene is a quad under a constant white dome (E = π), so the radiance
primvar Lo = ρ E / π is the diffuse albedo itself; the expected ρ is computed here from the
surface models' formulas, the sRGB curve written out and published matrices, not from the
project's colour module.
"""

from __future__ import annotations

import io
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import SHARED, read_primvar, write_image
from scenes import mtlx_quad_scene

CHESS = SHARED / "usd/OpenChessSet/chess_set.usda"
HEAD = '<?xml version="1.0"?>\n<materialx version="1.39" colorspace="lin_rec709">\n'
MATERIAL = ('<surfacematerial name="M" type="material">'
            '<input name="surfaceshader" type="surfaceshader" nodename="S" /></surfacematerial>\n</materialx>\n')
#: 2x2 texels (rows top first); the quad's four corners sit at their centres.
TEXELS = np.array([[[200, 40, 10], [30, 220, 90]], [[10, 70, 250], [128, 128, 128]]], np.uint8)
CORNER_TEXEL = [(1, 0), (1, 1), (0, 1), (0, 0)]  # (row, col) under corners (¼,¼) (¾,¼) (¾,¾) (¼,¾)


def srgb_decode(v):
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


#: ACEScg (AP1, D60) -> linear Rec.709 (D65), Bradford: the ACES documentation's matrix.
AP1_TO_709 = np.array([[1.70505, -0.62179, -0.08326], [-0.13026, 1.14080, -0.01055], [-0.02400, -0.12897, 1.15297]])


def corners(values):
    """(4, C): ``values`` (2, 2, C) at the quad's four corners."""
    return np.array([values[r, c] for r, c in CORNER_TEXEL])


def lo(run_cli, tmp_path, scene, *extra):
    code, out, err = run_cli("run", scene, "-o", tmp_path / "out.usda", *extra)
    assert code == 0, err
    values, _ = read_primvar(tmp_path / "out.usda", "/World/Quad", "ibl:radiance")
    return values, out + err


def shader(model: str, inputs: str) -> str:
    return f'<{model} name="S" type="surfaceshader">{inputs}</{model}>\n'


def inp(name: str, kind: str, value: str, extra: str = "") -> str:
    return f'<input name="{name}" type="{kind}" value="{value}" {extra}/>'


def graph_input(name: str, kind: str, output: str = "out") -> str:
    return f'<input name="{name}" type="{kind}" nodegraph="NG" output="{output}" />'


# ---- constants: each surface model's diffuse albedo ---------------------------------------

CONSTANT_CASES = {
    # name: (shader xml, expected rho)
    "standard_surface base x colour x (1 - metalness)(1 - transmission)": (
        shader("standard_surface", inp("base", "float", "0.8") + inp("base_color", "color3", "0.5, 0.25, 0.125")
               + inp("metalness", "float", "0.25") + inp("transmission", "float", "0.5")),
        0.8 * np.array([0.5, 0.25, 0.125]) * 0.75 * 0.5),
    "standard_surface subsurface mixes its colour in": (
        shader("standard_surface", inp("base_color", "color3", "0.2, 0.4, 0.6") + inp("subsurface", "float", "0.25")
               + inp("subsurface_color", "color3", "1, 0, 0")),
        0.75 * np.array([0.2, 0.4, 0.6]) + 0.25 * np.array([1.0, 0.0, 0.0])),
    "standard_surface defaults (base 1, base_color 0.8)": (shader("standard_surface", ""), np.full(3, 0.8)),
    "standard_surface sRGB constant": (
        shader("standard_surface", inp("base_color", "color3", "0.5, 0.5, 0.5", 'colorspace="srgb_texture"')),
        srgb_decode(np.full(3, 0.5))),
    "open_pbr_surface base_weight x colour x (1 - base_metalness)": (
        shader("open_pbr_surface", inp("base_weight", "float", "0.5") + inp("base_color", "color3", "0.2, 0.4, 0.6")
               + inp("base_metalness", "float", "0.5")),
        0.5 * np.array([0.2, 0.4, 0.6]) * 0.5),
    "UsdPreviewSurface metallic 1 has no diffuse lobe": (
        shader("UsdPreviewSurface", inp("diffuseColor", "color3", "0.3, 0.3, 0.3") + inp("metallic", "float", "1")),
        np.zeros(3)),
    "UsdPreviewSurface metallic 0.5": (
        shader("UsdPreviewSurface", inp("diffuseColor", "color3", "0.3, 0.6, 0.9") + inp("metallic", "float", "0.5")),
        0.5 * np.array([0.3, 0.6, 0.9])),
    "UsdPreviewSurface specular workflow keeps diffuseColor": (
        shader("UsdPreviewSurface", inp("diffuseColor", "color3", "0.3, 0.6, 0.9") + inp("metallic", "float", "1")
               + inp("useSpecularWorkflow", "integer", "1")),
        np.array([0.3, 0.6, 0.9])),
}


@pytest.mark.parametrize("case", list(CONSTANT_CASES))
def test_constant_surfaces_give_the_model_albedo(tmp_path, run_cli, case):
    xml, rho = CONSTANT_CASES[case]
    values, err = lo(run_cli, tmp_path, mtlx_quad_scene(tmp_path, HEAD + xml + MATERIAL))
    assert np.allclose(values, rho, rtol=2e-3, atol=1e-6), (values[0], rho)
    assert "read 1 MaterialX document(s)" in err and "Cannot determine file format" not in err


@pytest.mark.parametrize("arc", ["prepend references", "append references", "add references", "payload",
                                 "prepend payload"])
def test_every_list_op_form_of_a_mtlx_arc_is_found(tmp_path, run_cli, arc):
    """The .mtlx arc read from the list op's prepended, appended, explicit or legacy added
    items, reference or payload: the same look as ``references =``."""
    xml, rho = CONSTANT_CASES["standard_surface base x colour x (1 - metalness)(1 - transmission)"]
    values, err = lo(run_cli, tmp_path, mtlx_quad_scene(tmp_path, HEAD + xml + MATERIAL, arc=arc))
    assert np.allclose(values, rho, rtol=2e-3, atol=1e-6), (arc, values[0], rho)
    assert "read 1 MaterialX document(s)" in err


def test_usd_preview_surface_metallic_turns_the_diffuse_lobe_off(tmp_path, run_cli):
    """The same in USD's own UsdPreviewSurface: metallic = 1 is black in a diffuse bake."""
    from pxr import Sdf, Usd, UsdShade

    from scenes import sphere_scene

    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)), n_lon=8, n_lat=4)
    stage = Usd.Stage.Open(str(scene))
    mat = UsdShade.Material.Define(stage, "/World/Looks/Gold")
    surf = UsdShade.Shader.Define(stage, "/World/Looks/Gold/S")
    surf.CreateIdAttr("UsdPreviewSurface")
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set((1.0, 0.8, 0.3))
    surf.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(1.0)
    mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath("/World/Sphere")).Bind(mat)
    stage.Save()
    code, _, err = run_cli("run", scene, "-o", tmp_path / "out.usda")
    assert code == 0, err
    values, _ = read_primvar(tmp_path / "out.usda", "/World/Sphere", "ibl:radiance")
    irradiance, _ = read_primvar(tmp_path / "out.usda", "/World/Sphere")
    assert np.all(values == 0) and irradiance.min() > 3.0  # lit (E ~ π), yet no diffuse light


# ---- textures and their colour spaces ------------------------------------------------------

def _image_graph(file: str, colorspace: str | None, kind: str = "color3", node: str = "image", extra: str = "") -> str:
    cs = f' colorspace="{colorspace}"' if colorspace is not None else ""
    return (f'<nodegraph name="NG"><{node} name="img" type="{kind}">'
            f'<input name="file" type="filename" value="{file}"{cs} />{extra}</{node}>'
            f'<output name="out" type="{kind}" nodename="img" /></nodegraph>\n')


SPACES = {
    "srgb_texture": lambda t: srgb_decode(t / 255.0),
    "lin_rec709": lambda t: t / 255.0,
    "g22_rec709": lambda t: (t / 255.0) ** 2.2,
    "acescg": lambda t: (t / 255.0) @ AP1_TO_709.T,
}


@pytest.mark.parametrize("space", list(SPACES))
def test_image_colour_spaces(tmp_path, run_cli, space):
    write_image(tmp_path / "tex.png", TEXELS, "uint8")
    doc = HEAD + _image_graph("tex.png", space) + shader("standard_surface", graph_input("base_color", "color3")) \
        + MATERIAL
    values, said = lo(run_cli, tmp_path, mtlx_quad_scene(tmp_path, doc))
    expect = corners(SPACES[space](TEXELS.astype(np.float64)))
    assert np.allclose(values, np.maximum(expect, 0), rtol=2e-3, atol=2e-4), (values, expect)
    if expect.min() < 0:  # ACEScg colours outside Rec.709: clamped, and said so
        assert re.search(r"note: .*look.mtlx:M.* outside lin_rec709_scene.*--color-space", said)


def test_document_colour_space_is_inherited_and_float_images_are_linear(tmp_path, run_cli):
    write_image(tmp_path / "tex.png", TEXELS, "uint8")
    doc = HEAD.replace('colorspace="lin_rec709"', 'colorspace="srgb_texture"') + _image_graph("tex.png", None) \
        + shader("standard_surface", graph_input("base_color", "color3")) + MATERIAL
    values, _ = lo(run_cli, tmp_path, mtlx_quad_scene(tmp_path, doc))
    assert np.allclose(values, corners(srgb_decode(TEXELS / 255.0)), rtol=2e-3, atol=2e-4)
    hdr = np.array([[[2.0, 0.5, 0.25], [0.1, 0.2, 0.3]], [[1.5, 1.0, 0.5], [0.05, 0.05, 0.05]]], np.float32)
    write_image(tmp_path / "tex.exr", hdr, "half")
    doc = HEAD + _image_graph("tex.exr", None) + shader("standard_surface", graph_input("base_color", "color3")) \
        + MATERIAL
    values, _ = lo(run_cli, tmp_path, mtlx_quad_scene(tmp_path, doc))
    assert np.allclose(values, corners(hdr), rtol=2e-3)


def test_float_image_drives_metalness_raw(tmp_path, run_cli):
    """A float image (metalness) is raw data: ρ = colour · (1 − texel/255)."""
    grey = TEXELS[..., :1].copy()
    write_image(tmp_path / "m.png", grey, "uint8")
    doc = HEAD + _image_graph("m.png", None, "float") + shader(
        "standard_surface", inp("base_color", "color3", "0.5, 0.5, 0.5") + graph_input("metalness", "float")) \
        + MATERIAL
    values, _ = lo(run_cli, tmp_path, mtlx_quad_scene(tmp_path, doc))
    assert np.allclose(values, 0.5 * (1 - corners(grey / 255.0)), rtol=2e-3, atol=1e-5)


# ---- node graph math -------------------------------------------------------------------------

def _math_doc(body: str, output_node: str, version: str = "1.39") -> str:
    return (HEAD.replace('version="1.39"', f'version="{version}"')
            + '<nodegraph name="NG"><image name="img" type="color3">'
            '<input name="file" type="filename" value="tex.png" /></image>'
            f'{body}<output name="out" type="color3" nodename="{output_node}" /></nodegraph>\n'
            + shader("standard_surface", graph_input("base_color", "color3")) + MATERIAL)


T = corners(TEXELS / 255.0)  # the linear texel under each corner (lin_rec709 document)
MATH_CASES = {
    "multiply by a constant": ('<multiply name="n" type="color3"><input name="in1" type="color3" nodename="img" />'
                               '<input name="in2" type="float" value="0.5" /></multiply>', "n", "1.39", T * 0.5),
    "add": ('<add name="n" type="color3"><input name="in1" type="color3" nodename="img" />'
            '<input name="in2" type="color3" value="0.1, 0.2, 0.3" /></add>', "n", "1.39", T + [0.1, 0.2, 0.3]),
    "subtract": ('<subtract name="n" type="color3"><input name="in1" type="color3" value="1, 1, 1" />'
                 '<input name="in2" type="color3" nodename="img" /></subtract>', "n", "1.39", 1 - T),
    "divide": ('<divide name="n" type="color3"><input name="in1" type="color3" nodename="img" />'
               '<input name="in2" type="float" value="4" /></divide>', "n", "1.39", T / 4),
    "mix constant over the image": (
        '<constant name="red" type="color3"><input name="value" type="color3" value="1, 0, 0" /></constant>'
        '<mix name="n" type="color3"><input name="fg" type="color3" nodename="red" />'
        '<input name="bg" type="color3" nodename="img" /><input name="mix" type="float" value="0.25" /></mix>',
        "n", "1.39", T + ([1.0, 0.0, 0.0] - T) * 0.25),
    "extract then convert to a colour": (
        '<extract name="g" type="float"><input name="in" type="color3" nodename="img" />'
        '<input name="index" type="integer" value="1" /></extract>'
        '<convert name="n" type="color3"><input name="in" type="float" nodename="g" /></convert>',
        "n", "1.39", np.repeat(T[:, 1:2], 3, axis=1)),
    "a 1.38 swizzle (upgraded to separate3 + combine3)": (
        '<swizzle name="n" type="color3"><input name="in" type="color3" nodename="img" />'
        '<input name="channels" type="string" value="bgr" /></swizzle>', "n", "1.38", T[:, ::-1]),
}


@pytest.mark.parametrize("case", list(MATH_CASES))
def test_node_graph_math(tmp_path, run_cli, case):
    body, out, version, expect = MATH_CASES[case]
    write_image(tmp_path / "tex.png", TEXELS, "uint8")
    values, _ = lo(run_cli, tmp_path, mtlx_quad_scene(tmp_path, _math_doc(body, out, version)))
    assert np.allclose(values, expect, rtol=2e-3, atol=2e-4), (values, expect)


def test_tiledimage_texcoord_sets_and_fileprefix(tmp_path, run_cli):
    """tiledimage's uvtiling maps st first; a texcoord index 1 reads primvars:st1; a
    fileprefix on the node graph prefixes the file name."""
    (tmp_path / "maps").mkdir()
    write_image(tmp_path / "maps/tex.png", TEXELS, "uint8")
    st1 = [(0.375, 0.375), (0.125, 0.375), (0.125, 0.125), (0.375, 0.125)]  # x 2: corners 2, 3, 0, 1's texels
    doc = (HEAD + '<nodegraph name="NG" fileprefix="maps/">'
           '<texcoord name="uv1" type="vector2"><input name="index" type="integer" value="1" /></texcoord>'
           '<tiledimage name="img" type="color3"><input name="file" type="filename" value="tex.png" />'
           '<input name="texcoord" type="vector2" nodename="uv1" />'
           '<input name="uvtiling" type="vector2" value="2, 2" /></tiledimage>'
           '<output name="out" type="color3" nodename="img" /></nodegraph>\n'
           + shader("standard_surface", graph_input("base_color", "color3")) + MATERIAL)
    values, _ = lo(run_cli, tmp_path, mtlx_quad_scene(tmp_path, doc, primvars={"st1": st1}))
    assert np.allclose(values, T[[2, 3, 0, 1]], rtol=2e-3, atol=2e-4)


def test_an_unsupported_node_takes_the_default_with_one_note(tmp_path, run_cli):
    doc = (HEAD + '<nodegraph name="NG"><noise2d name="noisy" type="float" />'
           '<output name="out" type="float" nodename="noisy" /></nodegraph>\n'
           + shader("standard_surface", inp("base_color", "color3", "0.5, 0.25, 0.125")
                    + graph_input("base", "float")) + MATERIAL)
    values, err = lo(run_cli, tmp_path, mtlx_quad_scene(tmp_path, doc))
    assert np.allclose(values, [0.5, 0.25, 0.125], rtol=2e-3)  # base from its default, 1
    notes = [ln for ln in err.splitlines() if "noisy (noise2d)" in ln]
    assert len(notes) == 1 and "look.mtlx:M" in notes[0] and notes[0].startswith("note:")


def test_a_material_target_maps_the_referencing_prim(tmp_path, run_cli):
    """A reference to one material (</MaterialX/Materials/M>) makes the referencing prim
    that material (UsdMtlx's mapping)."""
    doc = HEAD + shader("standard_surface", inp("base_color", "color3", "0.25, 0.5, 0.75")) + MATERIAL
    scene = mtlx_quad_scene(tmp_path, doc, target="/MaterialX/Materials/M", binding="/World/Looks")
    values, _ = lo(run_cli, tmp_path, scene)
    assert np.allclose(values, [0.25, 0.5, 0.75], rtol=2e-3)


def test_per_pixel_render_of_a_graph_matches_the_image_scaled(tmp_path, run_cli):
    """Pixel mode bakes a two-image graph (image · a 50 % grey image) onto a texel grid and
    samples it as the GPU samples the image alone: the render is half the single-image one."""
    from test_render import _camera, read_exr

    renders = {}
    for name, body, out in (("single", "", "img"),
                            ("graph", '<image name="g" type="color3"><input name="file" type="filename" '
                                      'value="grey.exr" /></image><multiply name="n" type="color3">'
                                      '<input name="in1" type="color3" nodename="img" />'
                                      '<input name="in2" type="color3" nodename="g" /></multiply>', "n")):
        d = tmp_path / name  # a scene file of its own: USD keeps an opened layer registered
        d.mkdir()
        write_image(d / "tex.png", TEXELS, "uint8")
        write_image(d / "grey.exr", np.full((2, 2, 3), 0.5, np.float32), "float")
        scene = mtlx_quad_scene(d, _math_doc(body, out))
        _camera(scene, z=2.0, x=0.5, y=0.5)
        code, _, err = run_cli("render", scene, "-o", d / "r.png", "--size", "64x64", "--shading", "pixel",
                               "--specular", "off")
        assert code == 0, err
        renders[name] = read_exr(d / "r.exr")
    quad = renders["single"].std(axis=-1) > 1e-3  # the textured pixels (the dome is white)
    assert quad.sum() > 500
    assert np.abs(renders["graph"][quad] - 0.5 * renders["single"][quad]).max() < 2e-3


def test_field_bake_from_texels_equals_sampling(rng):
    """The grid fast path (texels at each block's centre) equals bilinear sampling at the
    grid's texel centres, for blocks of 1, 2, 3 and 4 texels."""
    from stages.looks.graph import Images, image_field

    for k in (1, 2, 3, 4):
        img = rng.integers(0, 256, (4 * k, 6 * k, 3)).astype(np.uint8)
        path = write_image(_tmp_png(k), img, "uint8")
        f = image_field(Images(), str(path), "srgb_rec709_scene", 3)
        W, H = 6, 4
        s, t = (np.arange(W) + 0.5) / W, 1.0 - (np.arange(H) + 0.5) / H
        st = np.stack(np.meshgrid(s, t), axis=-1).reshape(-1, 2)
        assert np.abs(f.grid(W, H) - f.sample(st)).max() < 1e-6


def _tmp_png(k):
    import tempfile
    from pathlib import Path

    return Path(tempfile.mkdtemp()) / f"g{k}.png"


# ---- OpenChessSet ----------------------------------------------------------------------------

needs_chess = pytest.mark.skipif(not CHESS.is_file(), reason="needs ../shared/data")


@pytest.fixture(scope="module")
def chess():
    from pipeline.run import RunOptions, run

    err = io.StringIO()
    res = run(RunOptions(scene=CHESS, env=SHARED / "hdr/quarry_01_1k.hdr", wants=frozenset({"materials"}),
                         cache_dir=None), stream=err)
    return res, err.getvalue()


def _luminance(rgb):
    return np.asarray(rgb) @ [0.2126, 0.7152, 0.0722]


@needs_chess
def test_chess_black_pieces_are_darker_than_the_white(chess):
    res, _ = chess
    m = res["materials"]
    for piece in ("King", "Queen", "BishopL", "KnightL", "RookR"):
        black = _luminance(m[f"/ChessSet/Black/{piece}/Geom/Render"].albedo).mean()
        white = _luminance(m[f"/ChessSet/White/{piece}/Geom/Render"].albedo).mean()
        assert black < 0.6 * white, (piece, black, white)
        assert white > 0.12  # lacquered light wood, not the 0.18 grey nor black


@needs_chess
def test_chess_gold_trim_is_gold_metal(chess):
    """Where the King's metalness map is ~1 its base colour is gold (red > green > blue,
    blue well below red) and, being metal, it has no diffuse albedo; elsewhere it has."""
    from pxr import UsdGeom

    res, _ = chess
    mat = res["materials"]["/ChessSet/White/King/Geom/Render"]
    prim = res["scene"].usd_stage.GetPrimAtPath("/ChessSet/White/King/Geom/Render")
    st = np.asarray(UsdGeom.PrimvarsAPI(prim).GetPrimvar("st").Get(), dtype=np.float64)
    metal = mat.surface.param("metallic").sample(st)[:, 0]
    colour = mat.surface.param("base_color").sample(st)
    gold = metal > 0.95
    assert 0.2 < gold.mean() < 0.8  # the crown, the collar and the base rings
    r, g, b = colour[gold].mean(axis=0)
    assert r > g > b and b < 0.5 * r
    assert mat.albedo[gold].max() < 0.05 and _luminance(mat.albedo[~gold]).mean() > 0.2


def _bilinear(img, st):
    h, w = img.shape[:2]
    x, y = st[:, 0] * w - 0.5, (1 - st[:, 1]) * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    px = lambda dx, dy: img[(y0 + dy) % h, (x0 + dx) % w].reshape(len(st), -1)  # noqa: E731
    return (px(0, 0) * (1 - fx) * (1 - fy) + px(1, 0) * fx * (1 - fy) + px(0, 1) * (1 - fx) * fy
            + px(1, 1) * fx * fy)


def _mtlx_albedo(document, material, st):
    """ρ of ``material`` in ``document`` read with ElementTree and Pillow (neither MaterialX
    nor OpenImageIO): (1 − metalness) · base · base_color, the images sampled bilinearly
    with repeat, sRGB decoded where the file input says srgb_texture."""
    from PIL import Image

    root = ET.parse(document).getroot()
    graphs = {g.get("name"): g for g in root.iter("nodegraph")}
    mat = next(m for m in root.iter("surfacematerial") if m.get("name") == material)
    sname = mat.find("input").get("nodename")
    surf = next(s for s in root if s.get("name") == sname)
    inputs = {i.get("name"): i for i in surf.findall("input")}
    assert surf.tag == "standard_surface"
    sss = inputs.get("subsurface_color")
    assert sss is None or sss.get("output") == inputs["base_color"].get("output")  # ρ = (1 − m)·base·bc then

    def value(name, default):
        i = inputs.get(name)
        if i is None:
            return np.full((len(st), 1), default)
        if i.get("value") is not None:
            return np.array([float(x) for x in i.get("value").split(",")])[None, :]
        g = graphs[i.get("nodegraph")]
        out = next(o for o in g.iter("output") if o.get("name") == i.get("output"))
        image = next(n for n in g if n.get("name") == out.get("nodename"))
        f = image.find("input[@name='file']")
        px = np.asarray(Image.open(document.parent / f.get("value")), dtype=np.float64) / 255.0
        px = px if px.ndim == 3 else px[..., None]
        if f.get("colorspace") == "srgb_texture":
            px = srgb_decode(px)
        return _bilinear(px, st)

    base = value("base", 1.0)
    return (1 - value("metalness", 0.0)[:, :1]) * base[:, :1] * value("base_color", 0.8)


@needs_chess
@pytest.mark.parametrize("piece,material", [("White/King", "M_King_W"), ("Black/KnightL", "M_Knight_B"),
                                            ("Black/RookR", "M_Rook_B"), ("", "M_Chessboard")])
def test_chess_albedo_equals_its_mtlx_sampled_independently(chess, piece, material):
    from pxr import UsdGeom

    res, _ = chess
    path = f"/ChessSet/{piece}/Geom/Render" if piece else "/ChessSet/Chessboard/Geom/Render"
    mat = res["materials"][path]
    prim = res["scene"].usd_stage.GetPrimAtPath(path)
    st = np.asarray(UsdGeom.PrimvarsAPI(prim).GetPrimvar("st").Get(), dtype=np.float64)
    name = (piece.split("/")[1].rstrip("LR") if piece else "Chessboard")
    document = next(CHESS.parent.glob(f"assets/{name}/{name}_mat.mtlx"))
    expect = _mtlx_albedo(document, material, st)
    assert mat.albedo.shape == expect.shape and mat.albedo_interpolation == "faceVarying"
    assert np.abs(mat.albedo - expect).max() < 2e-5
    assert mat.surface.material == f"{document.name}:{material}"


@needs_chess
def test_chess_bindings_follow_the_shading_variant(tmp_path):
    """The black King switched to the White shadingVariant binds M_King_W; the pieces keep
    their own otherwise (bindings resolved by UsdShade through the variant's opinions)."""
    from pipeline.run import RunOptions, run

    over = tmp_path / "switched.usda"
    over.write_text(f'''#usda 1.0
(
    subLayers = [@{CHESS}@]
)
over "ChessSet"
{{
    over "Black"
    {{
        over "King" (
            variants = {{
                string shadingVariant = "White"
            }}
        )
        {{
        }}
    }}
}}
''')
    res = run(RunOptions(scene=over, env=SHARED / "hdr/quarry_01_1k.hdr", wants=frozenset({"materials"}),
                         cache_dir=None), stream=io.StringIO())
    m = res["materials"]
    assert m["/ChessSet/Black/King/Geom/Render"].surface.material == "King_mat.mtlx:M_King_W"
    assert m["/ChessSet/White/King/Geom/Render"].surface.material == "King_mat.mtlx:M_King_W"
    assert m["/ChessSet/Black/Queen/Geom/Render"].surface.material == "Queen_mat.mtlx:M_Queen_B"
    assert np.allclose(m["/ChessSet/Black/King/Geom/Render"].albedo, m["/ChessSet/White/King/Geom/Render"].albedo)


@needs_chess
def test_chess_composition_is_quiet_but_other_warnings_are_not(chess, tmp_path):
    """The .mtlx arcs' "Cannot determine file format" warnings become one note; a broken
    reference of another kind is still reported."""
    from pipeline.cli import main

    _, err = chess
    assert "Cannot determine file format" not in err
    broken = tmp_path / "broken.usda"
    broken.write_text(f'''#usda 1.0
(
    subLayers = [@{CHESS}@]
)
over "ChessSet" (
    prepend references = @./missing_asset.usda@
)
{{
}}
''')
    import contextlib

    cerr = io.StringIO()
    with contextlib.redirect_stderr(cerr), contextlib.redirect_stdout(cerr):
        code = main(["run", str(broken), "--env", str(SHARED / "hdr/quarry_01_1k.hdr"), "-o", str(tmp_path / "o.usdc"),
                     "--no-cache"])
    text = cerr.getvalue()
    assert code == 0, text
    assert re.search(r"note: read 7 MaterialX document\(s\), 15 material\(s\)", text)
    missing = [ln for ln in text.splitlines() if "missing_asset.usda" in ln]
    assert len(missing) == 1 and missing[0].startswith("warning:") and "Cannot determine file format" not in text


def test_binding_purpose_and_strength_as_usdshade_computes_them(tmp_path):
    """A full-purpose binding beats the all-purpose one, a preview binding is ignored, and
    a parent's strongerThanDescendants binding beats the mesh's own."""
    from pxr import Sdf, Usd, UsdShade

    from pipeline.run import RunOptions, run
    from scenes import sphere_scene

    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)), n_lon=8, n_lat=4)
    stage = Usd.Stage.Open(str(scene))

    def material(name, rgb):
        mat = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
        surf = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/S")
        surf.CreateIdAttr("UsdPreviewSurface")
        surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(rgb)
        mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
        return mat

    a, full, preview, parent = (material(n, c) for n, c in (("A", (0.1, 0.1, 0.1)), ("Full", (0.2, 0.3, 0.4)),
                                                           ("Preview", (0.9, 0.0, 0.0)), ("Parent", (0.5, 0.5, 0.5))))
    sphere = UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath("/World/Sphere"))
    sphere.Bind(a)
    sphere.Bind(full, materialPurpose=UsdShade.Tokens.full)
    sphere.Bind(preview, materialPurpose=UsdShade.Tokens.preview)
    stage.Save()

    def rho():
        res = run(RunOptions(scene=scene, wants=frozenset({"materials"})), stream=io.StringIO())
        return res["materials"]["/World/Sphere"].albedo

    assert np.allclose(rho(), (0.2, 0.3, 0.4))
    world = UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath("/World"))
    world.Bind(parent, bindingStrength=UsdShade.Tokens.strongerThanDescendants,
               materialPurpose=UsdShade.Tokens.full)
    stage.Save()
    assert np.allclose(rho(), (0.5, 0.5, 0.5))


def test_textured_albedo_is_cached_on_the_content_of_every_input(tmp_path, run_cli):
    """The materials stage's sampled albedo comes from the cache on a second run (same
    values, bit for bit), and a texture rewritten in place (same path, other texels) or a
    document edited is a miss that samples again."""
    def stage_lines(err):
        return {m.group(1): m.group(2) for m in re.finditer(r"^\[(\w+)\s*\]\s+(.*)$", err, re.M)}

    write_image(tmp_path / "tex.png", TEXELS, "uint8")
    doc = HEAD + _image_graph("tex.png", "lin_rec709") + shader("standard_surface", graph_input("base_color", "color3")) \
        + MATERIAL
    scene = mtlx_quad_scene(tmp_path, doc)
    first, _ = lo(run_cli, tmp_path, scene)
    code, _, err = run_cli("run", scene, "-o", tmp_path / "again.usda")
    assert code == 0 and stage_lines(err)["materials"].startswith("cached")
    again, _ = read_primvar(tmp_path / "again.usda", "/World/Quad", "ibl:radiance")
    assert np.array_equal(again, first)
    write_image(tmp_path / "tex.png", 255 - TEXELS, "uint8")
    code, _, err = run_cli("run", scene, "-o", tmp_path / "other.usda")
    assert code == 0 and stage_lines(err)["materials"].startswith("ran")
    other, _ = read_primvar(tmp_path / "other.usda", "/World/Quad", "ibl:radiance")
    assert np.allclose(other, corners((255 - TEXELS) / 255.0), rtol=2e-3, atol=2e-4)
    (tmp_path / "look.mtlx").write_text(doc + "<!-- edited -->")
    code, _, err = run_cli("run", scene, "-o", tmp_path / "edited.usda")
    assert code == 0 and stage_lines(err)["materials"].startswith("ran")


_TYPES = ("string", "matrix33", "float", "color3", "color4", "vector2", "vector3", "filename", "integer", "boolean")
_VALUES = ("", "nan", "nan, nan", "inf, 1, 1", "0.5", "0.5, 0.25, 0.125", "1, 2", "abc", "1e400, 0, 0", "-3",
           "1,0,0, 0,1,0, 0,0,1", "true")


@given(base_type=st.sampled_from(_TYPES), base=st.sampled_from(_VALUES), tiling_type=st.sampled_from(_TYPES),
       tiling=st.sampled_from(_VALUES), index=st.sampled_from(("0", "1", "-1", "99", "abc", "0.5", "nan")))
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_any_materialx_value_type_is_read_or_refused_in_one_line(tmp_path_factory, base_type, base, tiling_type,
                                                                  tiling, index):
    """Issue 28, class 8: a MaterialX input of any type and value (a string or a matrix for
    a colour, NaN tiling, a texcoord index that is text or out of range) is read or refused
    with one line naming the document; never an internal error."""
    import io
    from contextlib import redirect_stderr, redirect_stdout

    from conftest import write_image
    from pipeline.cli import main
    from scenes import mtlx_quad_scene

    tmp = tmp_path_factory.mktemp("mtlx")
    write_image(tmp / "tex.png", np.full((2, 2, 3), 128, np.uint8), "uint8")
    graph = (f'<nodegraph name="NG"><texcoord name="tc" type="vector2"><input name="index" type="integer" '
             f'value="{index}" /></texcoord><tiledimage name="img" type="color3"><input name="file" type="filename" '
             f'value="tex.png" /><input name="texcoord" type="vector2" nodename="tc" /><input name="uvtiling" '
             f'type="{tiling_type}" value="{tiling}" /></tiledimage><output name="out" type="color3" nodename="img" />'
             f'</nodegraph>')
    doc = (f'<?xml version="1.0"?>\n<materialx version="1.39">{graph}<standard_surface name="S" type="surfaceshader">'
           f'<input name="base_color" type="{base_type}" value="{base}" /><input name="specular_color" type="color3" '
           f'nodegraph="NG" output="out" /></standard_surface><surfacematerial name="M" type="material"><input '
           f'name="surfaceshader" type="surfaceshader" nodename="S" /></surfacematerial></materialx>')
    scene = mtlx_quad_scene(tmp, doc)
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(["run", str(scene), "-o", str(tmp / "o.usda"), "--no-cache", "--render", str(tmp / "r.png"),
                     "--shading", "pixel", "--size", "16x16"])
    lines = [ln for ln in err.getvalue().splitlines() if ln.startswith("ibl-pipeline: error:")]
    assert code in (0, 1), err.getvalue()
    if code == 1:
        assert len(lines) == 1 and "internal error" not in lines[0] and "look.mtlx" in lines[0], lines
