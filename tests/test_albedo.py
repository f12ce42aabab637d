"""Textured albedo: UsdUVTexture sampled at each vertex's st (issue 3)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SHARED, read_primvar, write_image
from scenes import textured_quad_scene as _quad_scene
from stages.images.color import decode_transfer

# 2x2 texture, rows top to bottom: the bottom-left texel is st (0.25, 0.25).
TEXELS = np.array([[[200, 0, 0], [0, 200, 0]],      # top-left red, top-right green
                   [[0, 0, 200], [255, 255, 255]]],  # bottom-left blue, bottom-right white
                  np.uint8)


def test_uv_texture_is_sampled_at_st_lower_left_origin(tmp_path, run_cli):
    """Under a constant dome of 1, Lo = ρ: each corner gets its texel, sRGB-decoded."""
    scene = _quad_scene(tmp_path, write_image(tmp_path / "albedo.png", TEXELS, "uint8"))
    code, out, err = run_cli("run", scene)
    assert code == 0, err
    Lo, interp = read_primvar(tmp_path / "quad.ibl.usd", "/World/Quad", "ibl:radiance")
    assert interp == "faceVarying"
    lin = decode_transfer(TEXELS / 255.0, "srgb_rec709_scene")
    expect = np.stack([lin[1, 0], lin[1, 1], lin[0, 1], lin[0, 0]])  # st (.25,.25) (.75,.25) (.75,.75) (.25,.75)
    E, _ = read_primvar(tmp_path / "quad.ibl.usd", "/World/Quad")  # uniform dome: E = π (texel sum)
    assert np.allclose(Lo, expect * E.mean(axis=0) / np.pi, rtol=1e-5)


def test_raw_source_color_space_scale_and_bias(tmp_path, run_cli):
    scene = _quad_scene(tmp_path, write_image(tmp_path / "albedo.png", TEXELS, "uint8"), source_space="raw",
                        scale=(0.5, 0.5, 0.5, 1), bias=(0.1, 0.0, 0.0, 0))
    assert run_cli("run", scene)[0] == 0
    Lo, _ = read_primvar(tmp_path / "quad.ibl.usd", "/World/Quad", "ibl:radiance")
    E, _ = read_primvar(tmp_path / "quad.ibl.usd", "/World/Quad")
    raw = TEXELS / 255.0
    expect = np.stack([raw[1, 0], raw[1, 1], raw[0, 1], raw[0, 0]]) * 0.5 + [0.1, 0, 0]
    assert np.allclose(Lo, expect * E / np.pi, rtol=1e-5)


@pytest.mark.parametrize("wrap,expect_texel", [("repeat", (1, 0)), ("clamp", (1, 1)), ("mirror", (1, 1)),
                                               ("black", None)])
def test_wrap_modes(tmp_path, run_cli, wrap, expect_texel):
    """st = (1.25, 0.25): repeat lands on the bottom-left texel, clamp and mirror on the
    bottom-right one, black gives 0."""
    st = [(1.25, 0.25)] * 4
    scene = _quad_scene(tmp_path, write_image(tmp_path / "albedo.png", TEXELS, "uint8"), source_space="raw", wrap=wrap, st=st)
    assert run_cli("run", scene)[0] == 0
    Lo, _ = read_primvar(tmp_path / "quad.ibl.usd", "/World/Quad", "ibl:radiance")
    E, _ = read_primvar(tmp_path / "quad.ibl.usd", "/World/Quad")
    rho = Lo / (E / np.pi)
    want = np.zeros(3) if expect_texel is None else TEXELS[expect_texel] / 255.0
    assert np.allclose(rho, want, atol=1e-5), rho


def test_missing_albedo_texture_is_a_clear_error(tmp_path, run_cli):
    scene = _quad_scene(tmp_path, write_image(tmp_path / "albedo.png", TEXELS, "uint8"))
    (tmp_path / "albedo.png").unlink()
    code, out, err = run_cli("run", scene)
    assert code == 1 and "albedo texture './albedo.png'" in err and "/World/Quad" in err
    assert not (tmp_path / "quad.ibl.usd").exists()


@pytest.mark.skipif(not SHARED.is_dir(), reason="needs ../shared/data")
def test_mcusd_blocks_take_their_texture(tmp_path, run_cli):
    """McUsd's iron block: ρ at every face-vertex is diffuseColor · (1 − metallic)
    (the metalness workflow), each the texel of its own PNG at st, sRGB-decoded for the
    colour and raw for the metallic map (read here with OpenImageIO and indexed by hand)."""
    import OpenImageIO as oiio
    from pxr import Usd, UsdGeom

    code, out, err = run_cli("run", SHARED / "usd/McUsd/McUsd.usda", "-o", tmp_path / "m.usda")
    assert code == 0, err
    prim = "/McUsd/Geom/iron_block"
    Lo, interp = read_primvar(tmp_path / "m.usda", prim, "ibl:radiance")
    E, e_interp = read_primvar(tmp_path / "m.usda", prim)
    assert interp == "faceVarying"
    stage = Usd.Stage.Open(str(SHARED / "usd/McUsd/McUsd.usda"))
    mesh = stage.GetPrimAtPath(prim)
    st = np.array(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").ComputeFlattened(), dtype=np.float64)

    def texel(name, channels):
        img = oiio.ImageInput.open(str(SHARED / f"usd/McUsd/McUsd_materials/tex/{name}.png"))
        px = img.read_image(0, 0, 0, channels, "uint8").astype(np.float64) / 255
        img.close()
        h, w = px.shape[:2]
        # Bilinear at st with the lower-left origin and repeat (st at texel corners: average of 4).
        x, y = st[:, 0] * w - 0.5, (1 - st[:, 1]) * h - 0.5
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        return sum(((1 - fx) if dx == 0 else fx)[:, None] * ((1 - fy) if dy == 0 else fy)[:, None]
                   * px[(y0 + dy) % h, (x0 + dx) % w] for dx in (0, 1) for dy in (0, 1))

    colour = decode_transfer(texel("iron_block", 3), "srgb_rec709_scene")
    metallic = texel("iron_block_m", 1)
    rho = colour * (1 - metallic)
    if e_interp != "faceVarying":
        idx = np.array(mesh.GetAttribute("faceVertexIndices").Get())
        E = E[idx]
    assert np.allclose(Lo, rho * E / np.pi, rtol=1e-4, atol=1e-7)
    assert 0.5 < metallic.min() and metallic.max() < 1  # ρ is neither the colour texel nor black
    assert not np.allclose(rho, 0.18)  # a real texture, not the 0.18 fallback
