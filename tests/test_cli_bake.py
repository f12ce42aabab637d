"""``ibl-pipeline bake``: the standalone HDRShop-style bake, and SH coefficient export."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import read_exr
from scenes import sphere_scene
from stages.envmap.bake import bake
from stages.envmap.radiance import read_texels
from stages.images.io import write_exr


@pytest.mark.parametrize("method", ["auto", "fft", "sh", "hybrid"])
def test_bake_writes_the_diffuse_map_and_says_what_it_did(tmp_path, run_cli, method):
    from samples.make_samples import sky_with_sun

    L = sky_with_sun(128, 64, 800.0)
    write_exr(tmp_path / "env.exr", L)
    code, out, err = run_cli("bake", tmp_path / "env.exr", "-o", tmp_path / "d.exr", "--method", method,
                             "--resolution", "32x16")
    assert code == 0, err
    got = read_exr(tmp_path / "d.exr")
    expect = bake(read_texels(tmp_path / "env.exr"), (32, 16), method).E
    assert np.allclose(got, expect, rtol=1e-6)
    assert out.splitlines()[0].startswith("method: ") and "bake " in out.splitlines()[-1]
    if method in ("sh", "hybrid"):
        assert "estimated error" in out
    if method == "auto":  # a 128x64 map: the exact bake is the cheapest path, and the line says why
        assert "auto -> fft (exact): the cheapest path (predicted" in out


def test_bake_sh_json_has_the_coefficients(tmp_path, run_cli):
    from stages.envmap.bake import sh

    L = np.random.default_rng(2).random((32, 64, 3))
    write_exr(tmp_path / "env.exr", L)
    code, out, err = run_cli("bake", tmp_path / "env.exr", "-o", tmp_path / "d.exr", "--method", "sh",
                             "--sh-order", "2", "--sh-json", tmp_path / "sh.json")
    assert code == 0, err
    doc = json.loads((tmp_path / "sh.json").read_text())
    coeffs = np.array(doc["domes"][0]["radiance"])
    assert coeffs.shape == (9, 3) and "polar axis +Y" in doc["basis"]
    assert np.allclose(coeffs, sh.project(read_texels(tmp_path / "env.exr"), 2), rtol=1e-9)
    assert np.allclose(doc["domes"][0]["irradiance"][0], coeffs[0] * np.pi)


def test_run_with_sh_authors_coefficients_on_the_dome(tmp_path, run_cli):
    from pxr import Sdf

    scene = sphere_scene(tmp_path, np.random.default_rng(4).random((32, 64, 3)))
    code, out, err = run_cli("run", scene, "--method", "sh", "--sh-order", "4")
    assert code == 0, err
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "scene.ibl.usd"))
    spec = layer.GetPrimAtPath("/World/Dome")
    assert spec.specifier == Sdf.SpecifierOver
    assert len(spec.attributes["ibl:sh:irradiance"].default) == 25
    assert spec.attributes["ibl:sh:order"].default == 4


@pytest.mark.parametrize("args,needle", [
    (["missing.exr", "-o", "d.exr"], "missing.exr: texture file not found"),
    (["env.exr", "-o", "nodir/d.exr"], "directory does not exist"),
])
def test_bake_bad_input(tmp_path, run_cli, monkeypatch, args, needle):
    monkeypatch.chdir(tmp_path)
    write_exr(tmp_path / "env.exr", np.ones((8, 16, 3)))
    code, out, err = run_cli("bake", *args)
    assert code == 1 and needle in err and not (tmp_path / "d.exr").exists()


@pytest.mark.parametrize("argv", [
    ["run", "a.usda"], ["run", "a.usda", "b.usda", "--jobs", "2", "--method", "sh", "--sh-order", "4"],
    ["render", "a.usda", "-o", "x.png", "--shading", "pixel"], ["validate", "a.usda", "--spp", "64"],
    ["bake", "x.hdr", "-o", "y.exr", "--resolution", "64x32"]])
def test_the_parser_built_for_one_command_reads_it_as_the_whole_parser_does(argv):
    """main builds only the named subcommand's options; every command's arguments parse to
    the same values as with the parser of every command."""
    from pipeline.cli import _command_of, build_parser

    assert _command_of(argv) == argv[0]
    assert vars(build_parser(argv[0]).parse_args(argv)) == vars(build_parser().parse_args(argv))
