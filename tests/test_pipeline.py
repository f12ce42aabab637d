"""Planner, cache, map export, and the samples generator."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import HDRS, ROOT, read_primvar
from pipeline.cache import encode_entry, read_entry
from pipeline.plan import plan
from scenes import sphere_scene


def stage_lines(err):
    return {ln[1:ln.index("]")].strip(): ln for ln in err.splitlines() if ln.startswith("[")}


def test_plan_runs_only_what_outputs_need():
    runs = {d.stage.name: d for d in plan({"layer"})}
    assert [n for n, d in runs.items() if d.run] == ["scene", "materials", "radiance", "bake", "shade", "write"]
    assert "--write-maps" in runs["export_maps"].reason
    maps_only = {d.stage.name: d for d in plan({"map_files"})}
    assert not maps_only["shade"].run and "--maps-only" in maps_only["write"].reason


def test_second_run_hits_the_cache_and_dry_run_writes_nothing(tmp_path, run_cli):
    scene = sphere_scene(tmp_path, np.ones((16, 32, 3)))
    code, _, err = run_cli("run", scene, "--dry-run")
    assert code == 0 and "would run" in stage_lines(err)["bake"] and not (tmp_path / "scene.ibl.usd").exists()
    _, _, err1 = run_cli("run", scene)
    assert "ran" in stage_lines(err1)["bake"] and "no cached map" in stage_lines(err1)["bake"]
    first = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")[0]
    _, _, err2 = run_cli("run", scene)
    assert "cached" in stage_lines(err2)["bake"]
    assert np.array_equal(first, read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")[0])
    _, _, err3 = run_cli("run", scene, "--resolution", "64x32")  # a parameter changed: rebake
    assert "no cached map" in stage_lines(err3)["bake"]
    # Nothing textured, so nothing for the materials stage to cache: its line says only why it ran.
    assert "] ran " in stage_lines(err1)["materials"] and "cached" not in stage_lines(err1)["materials"]


def test_maps_are_row_major_fresh_and_cached(tmp_path):
    """The reader hands maps over row-major, as the cache stores them (they came
    channel-planar from the strips: every pass over rows was 2-3x slower), so a cached map
    and a fresh one are the same array, layout included."""
    from conftest import HDRS
    from stages.envmap.radiance import _decode_map, _encode_map, load_radiance_map
    from stages.images import io as image_io

    for hdr in HDRS[:3]:
        assert image_io.read_pixels(hdr).flags.c_contiguous
        m = load_radiance_map(str(hdr), "latlong", None, "lin_rec709_scene")
        arrays, meta = _encode_map(m)
        (tmp_path / "m.ibc").write_bytes(encode_entry("k", meta, arrays))
        again = _decode_map(read_entry(tmp_path / "m.ibc")[2], meta)
        assert again.shape == m.shape and "L" not in vars(again)  # read when first used
        assert m.L.flags.c_contiguous and again.L.flags.c_contiguous and np.array_equal(m.L, again.L)
        assert again.bound == m.bound and again.content_hash == m.content_hash


def test_repeated_domes_bake_once(tmp_path, run_cli):
    from pxr import Usd

    from samples.make_samples import define_dome

    scene = sphere_scene(tmp_path, np.ones((16, 32, 3)))
    stage = Usd.Stage.Open(str(scene))
    define_dome(stage, "/World/Dome2", "./scene.exr")
    stage.GetRootLayer().Save()
    code, _, err = run_cli("run", scene)
    assert code == 0 and "1 baked" in stage_lines(err)["bake"]
    E, _ = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")
    assert np.abs(E / (2 * np.pi) - 1).max() < 1.3 / 16**2  # two unit domes add up (16-row quadrature)


def test_write_maps_and_maps_only(tmp_path, run_cli):
    from conftest import read_exr
    from stages.envmap.bake import bake

    L = np.random.default_rng(3).random((16, 32, 3))
    scene = sphere_scene(tmp_path, L)
    code, out, err = run_cli("run", scene, "--write-maps", tmp_path / "maps", "--maps-only", "--resolution", "32x16",
                             "--method", "fft")
    assert code == 0, err
    assert "skipped" in stage_lines(err)["shade"] and not (tmp_path / "scene.ibl.usd").exists()
    (exr,) = (tmp_path / "maps").glob("*.diffuse.*.exr")
    rgb = read_exr(exr)
    assert np.allclose(rgb, bake(L.astype(np.float32).astype(np.float64), (32, 16)).E, rtol=1e-6)


def test_samples_generator_reproduces_committed_samples(tmp_path):
    """Every generated sample equals the committed one (the courtyard's probe capture, a
    minute of path tracing, is left out here: tests/test_probes.py checks the capture)."""
    from pxr import Sdf

    from samples.make_samples import make_samples
    from stages.envmap.radiance import read_texels

    for p in make_samples(tmp_path, probes=False):
        committed = ROOT / "samples" / p.name
        if p.suffix == ".exr":
            assert np.array_equal(read_texels(p), read_texels(committed))
        elif p.suffix == ".usdc":  # binary: the same content, as text
            assert Sdf.Layer.OpenAsAnonymous(str(p)).ExportToString() == \
                Sdf.Layer.OpenAsAnonymous(str(committed)).ExportToString(), p.name
        else:
            assert p.read_text() == committed.read_text(), p.name


@pytest.mark.parametrize("hdr", [h for h in HDRS if h.stem in ("quarry_01_1k", "spot1Lux", "grace", "ennis")],
                         ids=lambda p: p.stem)
@pytest.mark.parametrize("up_axis,schema,rotate", [("Y", "DomeLight", (0, 0, 0)),
                                                    ("Z", "DomeLight_1", (10, 37, -20))])
def test_accuracy_floor_against_exact_texel_sum(tmp_path, run_cli, hdr, up_axis, schema, rotate):
    """Per-vertex E within 0.5% of the exact texel sum for its normal (max |ΔE| / max E)."""
    from pxr import Gf, Usd, UsdGeom

    from samples.make_samples import define_dome, define_mesh, new_stage, uv_sphere
    from stages.envmap.bake.brute import irradiance_at
    from stages.envmap.radiance import read_texels, world_to_dome

    path = tmp_path / "s.usda"
    stage = new_stage(path, up_axis)
    define_mesh(stage, "/S", uv_sphere(48, 24))
    dome = define_dome(stage, "/D", str(hdr), schema=schema)
    dome.AddRotateXYZOp().Set(Gf.Vec3f(*rotate))
    stage.GetRootLayer().Save()
    assert run_cli("run", path)[0] == 0
    E, _ = read_primvar(tmp_path / "s.ibl.usd", "/S")
    st = Usd.Stage.Open(str(path))
    n = np.array(UsdGeom.PrimvarsAPI(st.GetPrimAtPath("/S")).GetPrimvar("normals").Get(), dtype=np.float64)
    l2w = np.array(UsdGeom.Xformable(st.GetPrimAtPath("/D")).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    N = n @ world_to_dome(l2w, "Z" if schema == "DomeLight_1" and up_axis == "Z" else "Y")
    exact = irradiance_at(read_texels(hdr), N / np.linalg.norm(N, axis=1, keepdims=True))
    assert np.abs(E - exact).max() / exact.max() < 5e-3


def test_two_runs_at_once_share_the_cache_safely(tmp_path):
    """Two processes baking the same map into one cache: both succeed, one whole entry per
    cached result (the read map and its bake)."""
    import subprocess
    import sys

    scene = sphere_scene(tmp_path, np.random.default_rng(5).random((64, 128, 3)))
    cache = tmp_path / "cache"
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(scene), "--cache-dir", str(cache)]
    procs = [subprocess.Popen(cmd + ["-o", str(tmp_path / f"out{k}.usda")], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for k in range(2)]
    assert all(p.wait(timeout=120) == 0 for p in procs)
    stages = []
    for entry in cache.rglob("*.ibc"):
        stages.append(json.loads(read_entry(entry)[0])["stage"])
    assert sorted(stages) == ["bake", "radiance"] and not list(cache.rglob(".*"))
    a = read_primvar(tmp_path / "out0.usda", "/World/Sphere")[0]
    b = read_primvar(tmp_path / "out1.usda", "/World/Sphere")[0]
    assert np.array_equal(a, b)


def test_quick_exit_flushes_and_runs_exit_handlers(tmp_path):
    """The console script leaves by os._exit, skipping the interpreter's teardown: what was
    printed (unflushed, to a pipe) still arrives, the status is kept, every atexit handler
    runs (the USDZ temporary directory is one), and a live thread takes the normal exit."""
    import subprocess
    import sys

    marker = tmp_path / "handler-ran"
    code = ("import atexit, sys, pathlib\n"
            f"atexit.register(pathlib.Path({str(marker)!r}).write_text, 'yes')\n"
            "sys.stdout.write('unflushed'); sys.stderr.write('err')\n"
            "from pipeline.cli import quick_exit\n"
            "quick_exit(3)\n"
            "print('not reached')\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert (p.returncode, p.stdout, p.stderr) == (3, "unflushed", "err")
    assert marker.read_text() == "yes"
    # a non-daemon thread still running: sys.exit, which waits for it (its output arrives)
    code = ("import threading, time, sys\n"
            "t = threading.Thread(target=lambda: (time.sleep(0.2), print('thread done', flush=True)))\n"
            "t.start()\n"
            "from pipeline.cli import quick_exit\n"
            "quick_exit(4)\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert (p.returncode, p.stdout) == (4, "thread done\n")


def test_console_script_is_the_quick_exit_entry():
    import tomllib

    from pipeline import cli

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["ibl-pipeline"] == "pipeline.cli:entry" and callable(cli.entry)
