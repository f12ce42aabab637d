"""Bad input: one clear stderr line, exit 1, no output file left behind, input untouched."""

from __future__ import annotations

import os

import numpy as np
import pytest

from scenes import sphere_scene


def assert_clean_failure(tmp_path, run_cli, args, needle):
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    code, out, err = run_cli(*args)
    assert code == 1, (out, err)
    lines = [ln for ln in err.splitlines() if ln.startswith("ibl-pipeline: error:")]
    assert len(lines) == 1 and needle in lines[0], err
    assert not list(tmp_path.glob("*.ibl.usd")) and not list(tmp_path.glob(".*.usda"))
    for p, data in before.items():  # inputs byte-identical
        assert p.read_bytes() == data, p
    return lines[0]


def test_missing_hdr(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    (tmp_path / "scene.exr").unlink()
    assert_clean_failure(tmp_path, run_cli, ["run", scene], "not found")


@pytest.mark.parametrize("content", [b"", b"not an exr at all", b"\x76\x2f\x31\x01" + b"\0" * 40],
                         ids=["empty-file", "garbage", "truncated-header"])
def test_corrupt_hdr(tmp_path, run_cli, content):
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    (tmp_path / "scene.exr").write_bytes(content)
    assert_clean_failure(tmp_path, run_cli, ["run", scene], "scene.exr")


def test_truncated_exr(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, np.random.default_rng(0).random((64, 128, 3)))
    data = (tmp_path / "scene.exr").read_bytes()
    (tmp_path / "scene.exr").write_bytes(data[: len(data) // 2])
    assert_clean_failure(tmp_path, run_cli, ["run", scene], "scene.exr")


def test_zero_pixel_image(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, None, with_dome=False)
    (tmp_path / "empty.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 0 +X 0\n")
    assert_clean_failure(tmp_path, run_cli, ["run", scene, "--env", tmp_path / "empty.hdr"], "empty.hdr")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -1.0], ids=["nan", "inf", "negative"])
def test_bad_texels_error_unless_sanitized(tmp_path, run_cli, bad):
    L = np.ones((16, 32, 3))
    L[3, 5, 1] = bad
    L[9, 2, 0] = bad
    scene = sphere_scene(tmp_path, L)
    line = assert_clean_failure(tmp_path, run_cli, ["run", scene], "2 bad texel(s)")
    assert "column 5, row 3" in line and "--sanitize" in line
    code, out, err = run_cli("run", scene, "--sanitize")
    assert code == 0, err
    assert "replaced 2 bad texel(s)" in out
    from conftest import read_primvar

    E, _ = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")
    assert np.isfinite(E).all() and (E >= 0).all()


def test_no_meshes(tmp_path, run_cli):
    from samples.make_samples import define_dome, new_stage
    from stages.images.io import write_exr

    write_exr(tmp_path / "sky.exr", np.ones((8, 16, 3)))
    stage = new_stage(tmp_path / "empty.usda")
    define_dome(stage, "/Dome", "./sky.exr")
    stage.GetRootLayer().Save()
    assert_clean_failure(tmp_path, run_cli, ["run", tmp_path / "empty.usda"], "no meshes")


def test_no_dome_and_no_env(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, None, with_dome=False)
    assert_clean_failure(tmp_path, run_cli, ["run", scene], "--env")


def test_primvar_sizes_not_matching_topology(tmp_path, run_cli):
    from pxr import Usd, UsdGeom, Vt

    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    stage = Usd.Stage.Open(str(scene))
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Sphere")).GetPrimvar("normals")
    pv.Set(Vt.Vec3fArray([(0, 1, 0)] * 7))
    stage.GetRootLayer().Save()
    line = assert_clean_failure(tmp_path, run_cli, ["run", scene], "/World/Sphere")
    assert "7 values" in line


def test_face_indices_out_of_range(tmp_path, run_cli):
    from pxr import Usd, UsdGeom

    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    stage = Usd.Stage.Open(str(scene))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Sphere"))
    idx = list(mesh.GetFaceVertexIndicesAttr().Get())
    idx[0] = 10**6
    mesh.GetFaceVertexIndicesAttr().Set(idx)
    stage.GetRootLayer().Save()
    assert_clean_failure(tmp_path, run_cli, ["run", scene], "faceVertexIndices")


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere; covered by the missing-directory case")
def test_unwritable_output(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    assert_clean_failure(tmp_path, run_cli, ["run", scene, "-o", locked / "out.usda"], "not writable")


def test_output_directory_missing(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    assert_clean_failure(tmp_path, run_cli, ["run", scene, "-o", tmp_path / "nope" / "out.usda"], "does not exist")


def test_output_would_overwrite_input(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    assert_clean_failure(tmp_path, run_cli, ["run", scene, "-o", scene], "overwrite the input")


def test_unwritable_output_file_even_as_root(tmp_path, run_cli):
    """An output path that is a directory cannot be replaced: clean error, nothing left."""
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    (tmp_path / "out.usda").mkdir()
    code, _, err = run_cli("run", scene, "-o", tmp_path / "out.usda")
    assert code == 1 and err.count("ibl-pipeline: error:") == 1
    assert (tmp_path / "out.usda").is_dir() and not list(tmp_path.glob(".out.*"))


def test_missing_scene_and_usage_errors(tmp_path, run_cli):
    code, _, err = run_cli("run", tmp_path / "nope.usda")
    assert code == 1 and "scene file not found" in err
    with pytest.raises(SystemExit) as exc:
        run_cli("run", tmp_path / "x.usda", "--resolution", "12")
    assert exc.value.code == 2


def test_corrupt_usd(tmp_path, run_cli):
    (tmp_path / "bad.usda").write_text("#usda 1.0\ndef Mesh \"A\" {\n  int[] faceVertexCounts = [3,\n")
    assert_clean_failure(tmp_path, run_cli, ["run", tmp_path / "bad.usda"], "bad.usda")
