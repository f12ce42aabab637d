"""Every bad input and every fault, table-driven: the right exit code, exactly one error
line (never a traceback), no new file anywhere the command could write, inputs
byte-identical.

Each case builds its inputs in a fresh directory and returns the command line; cases
that need a fresh process (signals, a full disk simulated with RLIMIT_FSIZE) run one.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SHARED, read_primvar
from scenes import sphere_scene, textured_quad_scene


@dataclass(frozen=True)
class Case:
    id: str
    build: Callable[[Path], list]  # tmp -> argv (the inputs are written into tmp)
    code: int = 1
    needle: str = ""  # in the error line (or, for code 0, in stdout)
    fresh_process: bool = False
    fsize: int | None = None  # RLIMIT_FSIZE bytes: a file written past it fails (EFBIG)
    disk: int | None = None  # bytes of a tmpfs mounted at work/out, where the outputs go (ENOSPC)
    send: int | None = None  # signal sent once the radiance stage has run (the bake is under way)


def _sphere(tmp, **kw):
    kw.setdefault("n_lon", 16)
    kw.setdefault("n_lat", 8)
    return sphere_scene(tmp, kw.pop("L", np.ones((8, 16, 3))), **kw)


def _dome(**attrs):
    def build(tmp):
        from pxr import Sdf, Usd

        scene = _sphere(tmp)
        stage = Usd.Stage.Open(str(scene))
        prim = stage.GetPrimAtPath("/World/Dome")
        for name, value in attrs.items():
            attr = prim.GetAttribute(name)
            if not attr:
                attr = prim.CreateAttribute(name, Sdf.ValueTypeNames.Float)
            if isinstance(value, dict):
                for t, v in value.items():
                    attr.Set(v, t)
            else:
                attr.Set(value)
        stage.GetRootLayer().Save()
        return ["run", scene, "--no-cache"]
    return build


def _with(cmd_build, *extra):
    return lambda tmp: [*cmd_build(tmp), *extra]


def _run(*extra):
    return lambda tmp: ["run", _sphere(tmp), "--no-cache", *extra]


def _render(*extra):
    return lambda tmp: ["render", _sphere(tmp), "-o", tmp / "r.png", "--cache-dir", tmp.parent / "cache", *extra]


def _validate(*extra):
    return lambda tmp: ["validate", _sphere(tmp), "-o", tmp / "rep", "--cache-dir", tmp.parent / "cache", *extra]


def _bake(*extra):
    def build(tmp):
        from stages.images.io import write_exr

        write_exr(tmp / "sky.exr", np.ones((8, 16, 3)))
        return ["bake", tmp / "sky.exr", "-o", tmp / "d.exr", *extra]
    return build


def _two_scenes(*extra):
    def build(tmp):
        a = _sphere(tmp, name="a")
        b = _sphere(tmp, name="b")
        return ["run", a, b, "--no-cache", *extra]
    return build


def _symlink_output(tmp):
    scene = _sphere(tmp)
    (tmp / "alias.usda").symlink_to(scene)
    return ["run", scene, "-o", tmp / "alias.usda", "--no-cache"]


def _bake_over_input(tmp):
    from stages.images.io import write_exr

    write_exr(tmp / "sky.exr", np.ones((8, 16, 3)))
    return ["bake", tmp / "sky.exr", "-o", tmp / "sky.exr"]


def _bake_over_link(tmp):
    _bake_over_input(tmp)
    (tmp / "link.exr").symlink_to(tmp / "sky.exr")
    return ["bake", tmp / "sky.exr", "-o", tmp / "link.exr"]


def _render_over_texture(tmp):
    from conftest import write_image

    png = write_image(tmp / "albedo.png", np.full((4, 4, 3), 128, np.uint8), "uint8")
    scene = textured_quad_scene(tmp, png)
    return ["render", scene, "-o", png, "--cache-dir", tmp.parent / "cache"]


def _render_over_roughness(tmp):
    """A roughness texture (not the albedo) is an input: no output may replace it (issue 28,
    class 1)."""
    from pxr import Sdf, Usd, UsdShade

    from conftest import write_image

    png = write_image(tmp / "albedo.png", np.full((4, 4, 3), 128, np.uint8), "uint8")
    rough = write_image(tmp / "rough.png", np.full((4, 4, 3), 90, np.uint8), "uint8")
    scene = textured_quad_scene(tmp, png)
    stage = Usd.Stage.Open(str(scene))
    tex = UsdShade.Shader.Define(stage, "/World/Looks/M/Rough")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(f"./{rough.name}")
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        UsdShade.Shader.Get(stage, "/World/Looks/M/St").ConnectableAPI(), "result")
    r = tex.CreateOutput("r", Sdf.ValueTypeNames.Float)
    UsdShade.Shader.Get(stage, "/World/Looks/M/Surface").CreateInput(
        "roughness", Sdf.ValueTypeNames.Float).ConnectToSource(r)
    stage.GetRootLayer().Save()
    return ["render", scene, "-o", rough, "--cache-dir", tmp.parent / "cache"]


def _over_sublayer(tmp):
    from pxr import Sdf

    scene = _sphere(tmp)
    sub = Sdf.Layer.CreateNew(str(tmp / "sub.usda"))
    sub.Save()
    root = Sdf.Layer.FindOrOpen(str(scene))
    root.subLayerPaths.append("./sub.usda")
    root.Save()
    return ["run", scene, "-o", tmp / "sub.usda", "--no-cache"]


def _env_over_itself(tmp):
    from stages.images.io import write_exr

    scene = _sphere(tmp, with_dome=False)
    write_exr(tmp / "env.exr", np.ones((8, 16, 3)))
    return ["run", scene, "--env", tmp / "env.exr", "-o", tmp / "env.exr", "--no-cache"]


def _report_dir_is_a_file(tmp):
    scene = _sphere(tmp)
    (tmp / "rep").write_text("a file")
    return ["validate", scene, "-o", tmp / "rep", "--cache-dir", tmp.parent / "cache"]


def _maps_dir_is_a_file(tmp):
    scene = _sphere(tmp)
    (tmp / "maps").write_text("a file")
    return ["run", scene, "--write-maps", tmp / "maps", "--no-cache"]


def _forged_usdc(tmp):
    import struct

    from pxr import Usd, UsdGeom

    path = tmp / "m.usdc"
    stage = Usd.Stage.CreateNew(str(path))
    m = UsdGeom.Mesh.Define(stage, "/M")
    m.CreatePointsAttr([(0.123, 0.456, 0.789), (1.5, 2.5, 3.5), (4.25, 5.25, 6.25), (7.75, 8.75, 9.75)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    stage.GetRootLayer().Save()
    data = bytearray(path.read_bytes())
    at = data.find(struct.pack("<f", 0.123))
    count = data.rfind(struct.pack("<Q", 4), 0, at)
    data[count:count + 8] = struct.pack("<Q", 1 << 40)  # a trillion points, in an 800-byte file
    path.write_bytes(bytes(data))
    from stages.images.io import write_exr

    write_exr(tmp / "env.exr", np.ones((8, 16, 3)))
    return ["run", path, "--env", tmp / "env.exr", "--no-cache"]


def _instancer(tmp, lengths_agree=True, proto_index=0):
    from pxr import Gf, Sdf, Usd, UsdGeom

    scene = _sphere(tmp)
    stage = Usd.Stage.Open(str(scene))
    pi = UsdGeom.PointInstancer.Define(stage, "/World/Rocks")
    UsdGeom.Cube.Define(stage, "/World/Rocks/Protos/Box")
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Rocks/Protos/Box")])
    pi.CreateProtoIndicesAttr([proto_index] * 3)
    pi.CreatePositionsAttr([Gf.Vec3f(i, 0, 0) for i in range(3 if lengths_agree else 2)])
    stage.GetRootLayer().Save()
    return ["run", scene, "--expand-instancers", "--no-cache"]


def _hdr_header(tmp):
    scene = _sphere(tmp, with_dome=False)
    (tmp / "bomb.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 100000 +X 200000\n" + b"\x02\x02" * 16)
    return ["run", scene, "--env", tmp / "bomb.hdr", "--no-cache"]


def _exr_data_window(tmp):
    import OpenEXR

    scene = _sphere(tmp, with_dome=False)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": np.ones((4, 8, 3), np.float32)}).write(str(tmp / "big.exr"))
    data = bytearray((tmp / "big.exr").read_bytes())
    import struct

    key = b"dataWindow\x00box2i\x00"
    at = data.find(key) + len(key) + 4
    data[at:at + 16] = struct.pack("<iiii", 0, 0, 2_000_000, 1_000_000)
    (tmp / "big.exr").write_bytes(bytes(data))
    return ["run", scene, "--env", tmp / "big.exr", "--no-cache"]


def _truncated_exr(tmp):
    scene = _sphere(tmp, L=np.random.default_rng(0).random((64, 128, 3)))
    data = (tmp / "scene.exr").read_bytes()
    (tmp / "scene.exr").write_bytes(data[: len(data) // 2])
    return ["run", scene, "--no-cache"]


def _cycle(tmp):
    (tmp / "a.usda").write_text('#usda 1.0\ndef Xform "A" (references = @./b.usda@</B>) {}\n')
    (tmp / "b.usda").write_text('#usda 1.0\ndef Xform "B" (references = @./a.usda@</A>) {}\n')
    return ["run", tmp / "a.usda", "--no-cache"]


def _bad_points(value):
    def build(tmp):
        from pxr import Usd, UsdGeom

        scene = _sphere(tmp)
        stage = Usd.Stage.Open(str(scene))
        from samples.make_samples import define_mesh, uv_sphere

        define_mesh(stage, "/World/Bad", uv_sphere(8, 4))
        attr = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Bad")).GetPointsAttr()
        pts = np.array(attr.Get())
        pts[3] = value
        attr.Set(pts.tolist())
        stage.GetRootLayer().Save()
        return ["run", scene, "--no-cache"]
    return build


def _corrupt_albedo(tmp):
    (tmp / "albedo.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    return ["run", textured_quad_scene(tmp, tmp / "albedo.png"), "--no-cache"]


def _missing_albedo(tmp):
    scene = textured_quad_scene(tmp, tmp / "gone.png")
    return ["run", scene, "--no-cache"]


_MTLX_SURFACE = ('<standard_surface name="S" type="surfaceshader"><input name="base_color" type="color3" '
                 'nodegraph="NG" output="out" /></standard_surface><surfacematerial name="M" type="material">'
                 '<input name="surfaceshader" type="surfaceshader" nodename="S" /></surfacematerial>')


def _mtlx(document: str | None, reference: str = "look.mtlx"):
    """A quad bound to a MaterialX look: ``document`` written as look.mtlx (None: not
    written), referenced as ``reference``."""
    def build(tmp):
        from scenes import mtlx_quad_scene

        scene = mtlx_quad_scene(tmp, document or "", name="look.mtlx")
        if document is None:
            (tmp / "look.mtlx").unlink()
        if reference != "look.mtlx":
            scene.write_text(scene.read_text().replace("@./look.mtlx@", f"@./{reference}@"))
        return ["run", scene, "--no-cache"]
    return build


_IMAGE_GRAPH = ('<nodegraph name="NG"><image name="img" type="color3"><input name="file" type="filename" '
                'value="tex/gone.png" /></image><output name="out" type="color3" nodename="img" /></nodegraph>')


def _chain_graph(n: int, cycle: bool = False) -> str:
    """A node graph of ``n`` multiply nodes in a chain (``cycle``: the last feeds the first)."""
    nodes = []
    for i in range(n):
        src = (f'nodename="m{i - 1}"' if i else (f'nodename="m{n - 1}"' if cycle else 'value="0.5, 0.5, 0.5"'))
        nodes.append(f'<multiply name="m{i}" type="color3"><input name="in1" type="color3" {src} />'
                     f'<input name="in2" type="float" value="1.0" /></multiply>')
    graph = f'<nodegraph name="NG">{"".join(nodes)}<output name="out" type="color3" nodename="m{n - 1}" /></nodegraph>'
    return f'<?xml version="1.0"?>\n<materialx version="1.39">{graph}{_MTLX_SURFACE}</materialx>'


def _text_scene(content: bytes, name="bad.usda"):
    def build(tmp):
        (tmp / name).write_bytes(content)
        return ["run", tmp / name, "--no-cache"]
    return build


def _dir_scene(tmp):
    (tmp / "dir.usda").mkdir()
    return ["run", tmp / "dir.usda", "--no-cache"]


def _dir_texture(tmp):
    scene = _sphere(tmp, with_dome=False)
    (tmp / "env.exr").mkdir()
    return ["run", scene, "--env", tmp / "env.exr", "--no-cache"]


def _small_face(tmp):
    from pxr import Usd, UsdGeom

    scene = _sphere(tmp)
    stage = Usd.Stage.Open(str(scene))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Sphere"))
    counts = list(mesh.GetFaceVertexCountsAttr().Get())
    idx = list(mesh.GetFaceVertexIndicesAttr().Get())
    mesh.GetFaceVertexCountsAttr().Set([2, 1] + counts[1:])
    mesh.GetFaceVertexIndicesAttr().Set(idx)
    stage.GetRootLayer().Save()
    return ["run", scene, "--no-cache"]


def _missing_sublayer(tmp):
    from pxr import Sdf

    scene = _sphere(tmp)
    root = Sdf.Layer.FindOrOpen(str(scene))
    root.subLayerPaths.append("./not_there.usda")
    root.Save()
    return ["run", scene, "--no-cache"]


def _zero_normals(tmp):
    from pxr import Usd, UsdGeom

    scene = _sphere(tmp)
    stage = Usd.Stage.Open(str(scene))
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Sphere")).GetPrimvar("normals")
    n = np.array(pv.Get())
    n[[5, 20, 40]] = 0.0
    pv.Set(n.tolist())
    stage.GetRootLayer().Save()
    return ["run", scene, "--no-cache"]


def _cache_is_a_file(tmp):
    scene = _sphere(tmp)
    (tmp.parent / "cachefile").write_text("not a directory")
    return ["run", scene, "--cache-dir", tmp.parent / "cachefile"]


def _stale_temporary(tmp):
    scene = _sphere(tmp)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    from stages.common.atomic import TEMP_MARK, _host

    (tmp / f".scene.ibl.usd{TEMP_MARK}{_host()}.{int(dead.stdout)}.xyz.usda").write_text("left by a SIGKILL")
    return ["run", scene, "--no-cache"]


def _slow_run(tmp):
    """A run that takes seconds in its bake (brute force), long enough to be interrupted."""
    scene = _sphere(tmp, L=np.random.default_rng(1).random((128, 256, 3)), n_lon=32, n_lat=16)
    return ["run", scene, "--method", "brute", "--resolution", "256x128", "--no-cache"]


def _frames_scene(tmp):
    scene = _sphere(tmp, L=np.random.default_rng(2).random((64, 128, 3)))
    return ["render", scene, "-o", tmp / "out" / "f.png", "--frames", "1:6", "--size", "256x256",
            "--cache-dir", tmp.parent / "cache"]


def _maps_on_full_disk(tmp):
    scene = _sphere(tmp, L=np.random.default_rng(3).random((64, 128, 3)))
    return ["run", scene, "-o", tmp / "out" / "s.usda", "--write-maps", tmp / "out" / "maps",
            "--resolution", "512x256", "--no-cache"]


def _fifo_scene(tmp):
    os.mkfifo(tmp / "scene.usda")
    return ["run", tmp / "scene.usda", "-o", tmp / "o.usda", "--no-cache"]


def _fifo_sublayer(tmp):
    scene = _sphere(tmp)
    os.mkfifo(tmp / "pipe.usda")
    main = tmp / "main.usda"
    main.write_text('#usda 1.0\n(\n    subLayers = [@./pipe.usda@, @./' + Path(scene).name + '@]\n)\n')
    return ["run", main, "-o", tmp / "o.usda", "--no-cache"]


def _non_utf8_output(tmp):
    return ["run", _sphere(tmp), "-o", tmp / os.fsdecode(b"out\xff.usda"), "--no-cache"]


def _png_bomb(tmp, as_dome: bool):
    """A PNG of a few KB that declares 40000x20000 pixels (a decompression bomb): refused
    from its header, as a dome texture and as a look's texture (issue 28, class 3)."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    w, h = 40000, 20000
    raw = zlib.compress(b"\0" * (3 * w + 1) * 8)  # a few rows only: the rest is missing
    pad = chunk(b"zzZz", bytes(3 << 20))  # an ancillary chunk: 3 MB of file, as the issue's bomb had
    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + pad
           + chunk(b"IDAT", raw) + chunk(b"IEND", b""))
    (tmp / "bomb.png").write_bytes(png)
    if as_dome:
        return ["run", _sphere(tmp, dome_attrs={"inputs:texture:file": "./bomb.png"}), "--no-cache"]
    from scenes import textured_quad_scene

    return ["run", textured_quad_scene(tmp, tmp / "bomb.png"), "--no-cache"]


def _preview_input(name: str, value: float):
    """A sphere whose UsdPreviewSurface has ``name`` = ``value`` (issue 28, class 2)."""
    def build(tmp):
        from pxr import Sdf, Usd, UsdShade

        scene = _sphere(tmp)
        stage = Usd.Stage.Open(str(scene))
        UsdShade.Shader.Get(stage, "/World/Sphere_mat/surface").CreateInput(name, Sdf.ValueTypeNames.Float).Set(value)
        stage.GetRootLayer().Save()
        return ["render", scene, "-o", tmp / "r.png", "--shading", "pixel", "--size", "16x16",
                "--cache-dir", tmp.parent / "cache"]
    return build


def _mtlx_ior(value: str, name: str = "specular_IOR", kind: str = "float"):
    doc = ('<?xml version="1.0"?>\n<materialx version="1.39"><standard_surface name="S" type="surfaceshader">'
           f'<input name="{name}" type="{kind}" value="{value}" /></standard_surface><surfacematerial '
           'name="M" type="material"><input name="surfaceshader" type="surfaceshader" nodename="S" />'
           '</surfacematerial></materialx>')
    return _mtlx(doc)


_NORMAL_MAP_MISSING = ('<?xml version="1.0"?>\n<materialx version="1.39"><nodegraph name="NG"><image name="img" '
                       'type="vector3"><input name="file" type="filename" value="missing_normal.png" /></image>'
                       '<normalmap name="nm" type="vector3"><input name="in" type="vector3" nodename="img" />'
                       '</normalmap><output name="n_out" type="vector3" nodename="nm" /></nodegraph>'
                       '<standard_surface name="S" type="surfaceshader"><input name="normal" type="vector3" '
                       'nodegraph="NG" output="n_out" /></standard_surface><surfacematerial name="M" type="material">'
                       '<input name="surfaceshader" type="surfaceshader" nodename="S" /></surfacematerial></materialx>')


def _refs_twice(tmp):
    return ["validate", _sphere(tmp), "--update-refs", tmp / "refs", "--against", tmp / "refs"]


def _chess(tmp):
    return ["run", SHARED / "usd/OpenChessSet/chess_set.usda", "--env", SHARED / "hdr/quarry_01_1k.hdr",
            "-o", tmp / "chess.ibl.usda", "--no-cache"]


CASES = [
    # round 3 (issue 28): a FIFO scene or layer is refused before USD opens it; a conflict of flags is usage
    Case("fifo-scene", _fifo_scene, 1, "is a FIFO", fresh_process=True),
    Case("fifo-sublayer", _fifo_sublayer, 1, "is a FIFO", fresh_process=True),
    Case("update-refs-is-against", _refs_twice, 2, "name the same directory"),
    Case("output-name-not-utf8", _non_utf8_output, 2, "not valid UTF-8"),
    Case("preview-metallic-nan", _preview_input("metallic", float("nan")), 1, "input metallic = nan is not finite"),
    Case("preview-roughness-above-1", _preview_input("roughness", 2.0), 1, "input roughness = 2 is not within [0.0, 1.0]"),
    Case("mtlx-ior-negative", _mtlx_ior("-1"), 1, "input ior = -1 is not a positive number"),
    Case("mtlx-normal-map-missing", _mtlx(_NORMAL_MAP_MISSING), 1, "missing_normal.png: texture of MaterialX image img"),
    Case("mtlx-transmission-above-1", _mtlx_ior("1.5", "transmission"), 1,
         "input transmission = 1.5 is not within [0.0, 1.0]"),
    Case("mtlx-transmission-color-above-1", _mtlx_ior("1, 2, 1", "transmission_color", "color3"), 1,
         "input transmission_color = 1, 2, 1 is not within [0.0, 1.0]"),
    Case("png-bomb-dome", lambda t: _png_bomb(t, True), 1, "declares 40000x20000"),
    Case("png-bomb-look", lambda t: _png_bomb(t, False), 1, "declares 40000x20000"),
    # options checked at parse time: exit 2 before any file is read
    Case("resolution-huge", _run("--resolution", "100000x50000"), 2, "at most 4096x2048"),
    Case("resolution-zero", _run("--resolution", "0x5"), 2, "positive"),
    Case("resolution-text", _run("--resolution", "abc"), 2, "WIDTHxHEIGHT"),
    Case("sh-order-negative", _run("--sh-order", "-1"), 2, "outside 0..64"),
    Case("sh-order-huge", _run("--sh-order", "1000"), 2, "outside 0..64"),
    Case("tolerance-negative", _run("--tolerance", "-1"), 2, "(0.0, 1.0)"),
    Case("tolerance-nan", _run("--tolerance", "nan"), 2, "not a finite number"),
    Case("tolerance-above-1", _run("--tolerance", "1.5"), 2, "(0.0, 1.0)"),
    Case("max-map-width-zero", _run("--max-map-width", "0"), 2, "outside 64..65536"),
    Case("jobs-zero", _two_scenes("--jobs", "0"), 2, "outside 1..1024"),
    Case("dask-not-an-address", _two_scenes("--dask", "notaurl"), 2, "SCHEME://HOST[:PORT]"),
    Case("render-size-huge", _render("--size", "100000x100000"), 2, "at most 16384 pixels a side"),
    Case("render-size-zero", _render("--size", "0x10"), 2, "positive"),
    Case("method-bogus", _run("--method", "bogus"), 2, "invalid choice: 'bogus'"),
    Case("sh-window-bogus", _run("--sh-window", "bogus"), 2, "invalid choice"),
    Case("layout-bogus", _bake("--layout", "bogus"), 2, "invalid choice"),
    Case("frames-backwards", _render("--frames", "5:1"), 2, "A <= B"),
    Case("frames-and-turntable", _render("--frames", "1:3", "--turntable", "4"), 2, "give one of them"),
    Case("turntable-negative", _render("--turntable", "-1"), 2, "outside 0..100000"),
    Case("color-space-bogus", _run("--color-space", "bogus"), 2, "invalid choice"),
    Case("validate-spp-zero", _validate("--spp", "0"), 2, "outside 1..1048576"),
    Case("validate-points-zero", _validate("--max-points", "0"), 2, "outside 1.."),
    Case("render-not-png", lambda t: ["render", _sphere(t), "-o", t / "x.jpg"], 2, "must be a .png"),
    Case("bake-not-exr", lambda t: _bake()(t)[:2] + ["-o", t / "x.png"], 2, "must be an .exr"),
    Case("display-exposure-nan", _render("--exposure", "nan"), 2, "not a finite number"),
    Case("maps-only-alone", _run("--maps-only"), 2, "--maps-only needs --write-maps"),
    Case("batch-with-one-output", _two_scenes("-o", "x.usda"), 2, "names one output"),
    Case("image-size-huge", _validate("--image-size", "99999x99999"), 2, "at most 16384"),
    Case("image-spp-zero", _validate("--image-spp", "0"), 2, "outside 1.."),
    Case("rms-tolerance-negative", _validate("--rms-tolerance", "-1"), 2, "(0.0, 1.0)"),
    Case("dask-timeout-zero", _two_scenes("--dask-timeout", "0"), 2, "(0.0, 86400.0)"),
    Case("sh-json-not-json", _bake("--sh-json", "x.txt"), 2, "must name a .json"),
    Case("occlusion-rays-zero", _run("--occlusion", "transfer", "--occlusion-rays", "0"), 2, "outside 1..16384"),
    Case("occlusion-order-huge", _run("--occlusion", "transfer", "--occlusion-order", "40"), 2, "outside 0..12"),
    Case("occlusion-bogus", _run("--occlusion", "shadows"), 2, "invalid choice"),
    Case("write-transfer-without-transfer", _run("--write-transfer"), 2, "--write-transfer needs --occlusion transfer"),
    Case("no-command", lambda t: [], 2, "required: COMMAND"),
    Case("run-without-scene", lambda t: ["run"], 2, "required: SCENE"),
    # dome inputs: checked before any library sees them
    Case("temperature-nan", _dome(**{"inputs:enableColorTemperature": True, "inputs:colorTemperature": float("nan")}),
         1, "inputs:colorTemperature = nan is not finite"),
    Case("temperature-inf", _dome(**{"inputs:enableColorTemperature": True, "inputs:colorTemperature": float("inf")}),
         1, "is not finite"),
    Case("temperature-negative", _dome(**{"inputs:enableColorTemperature": True, "inputs:colorTemperature": -5.0}),
         1, "K is not a temperature"),
    Case("intensity-nan", _dome(**{"inputs:intensity": float("nan")}), 1, "inputs:intensity = nan is not finite"),
    Case("intensity-negative", _dome(**{"inputs:intensity": -1.0}), 1, "inputs:intensity = -1.0 is negative"),
    Case("exposure-overflow", _dome(**{"inputs:exposure": 1000.0}), 1, "past what float32 primvars hold"),
    Case("exposure-nan", _dome(**{"inputs:exposure": float("nan")}), 1, "inputs:exposure = nan is not finite"),
    Case("color-negative", _dome(**{"inputs:color": (-1.0, 0.0, 0.0)}), 1, "inputs:color"),
    Case("color-nan", _dome(**{"inputs:color": (float("nan"), 1.0, 1.0)}), 1, "inputs:color"),
    Case("diffuse-negative", _dome(**{"inputs:diffuse": -1.0}), 1, "inputs:diffuse = -1.0 is negative"),
    Case("diffuse-nan", _dome(**{"inputs:diffuse": float("nan")}), 1, "inputs:diffuse = nan"),
    Case("intensity-negative-at-a-time", _dome(**{"inputs:intensity": {1.0: 1.0, 5.0: -2.0}}), 1,
         "is negative"),
    Case("temperature-nan-render",
         lambda t: ["render", _dome(**{"inputs:enableColorTemperature": True,
                                       "inputs:colorTemperature": float("nan")})(t)[1], "-o", t / "r.png"],
         1, "is not finite"),
    Case("temperature-nan-validate",
         lambda t: ["validate", _dome(**{"inputs:enableColorTemperature": True,
                                         "inputs:colorTemperature": float("nan")})(t)[1], "-o", t / "rep"],
         1, "is not finite"),
    # outputs never replace inputs (symlinks and aliases resolved)
    Case("bake-over-its-input", _bake_over_input, 1, "overwrite the input"),
    Case("bake-over-a-link-to-its-input", _bake_over_link, 1, "overwrite the input"),
    Case("run-over-a-link-to-the-scene", _symlink_output, 1, "overwrite the input"),
    Case("render-over-an-albedo-texture", _render_over_texture, 1, "overwrite the input"),
    Case("render-over-a-roughness-texture", _render_over_roughness, 1, "overwrite the input"),
    Case("sh-json-over-the-scene", lambda t: ["run", _sphere(t), "--sh-json", t / "scene.usda", "--no-cache"], 1,
         "overwrite the input"),
    Case("run-over-a-sublayer", _over_sublayer, 1, "overwrite the input"),
    Case("two-outputs-one-file", _run("--render", "x.png", "--sh-json", "x.exr"), 1, "same file"),
    Case("layer-over-the-env-hdr", _env_over_itself, 1, "overwrite the input"),
    Case("report-dir-is-a-file", _report_dir_is_a_file, 1, "is a file"),
    Case("maps-dir-is-a-file", _maps_dir_is_a_file, 1, "maps"),
    # outputs are one transaction
    Case("render-into-a-missing-directory", _run("--render", "nodir/x.png"), 1, "directory does not exist"),
    Case("sh-json-into-a-missing-directory", _bake("--sh-json", "nodir/x.json"), 1, "directory does not exist"),
    Case("full-disk-layer", _chess, 1, "cannot write output", fresh_process=True, fsize=1_000_000),
    Case("full-disk-frames", _frames_scene, 1, "No space left on device", disk=1_500_000),
    Case("full-disk-maps", _maps_on_full_disk, 1, "No space left on device", disk=600_000),
    # library failures become one line naming the file
    Case("forged-usdc-array-count", _forged_usdc, 1, "m.usdc"),
    Case("instancer-arrays-disagree", lambda t: _instancer(t, lengths_agree=False), 0, "arrays disagree in length"),
    Case("instancer-missing-prototype", lambda t: _instancer(t, proto_index=5), 0, "reference prototype 5"),
    Case("scene-is-a-directory", _dir_scene, 1, "dir.usda"),
    Case("corrupt-usdz", _text_scene(b"PK\x03\x04 not a zip at all", "pkg.usdz"), 1, "pkg.usdz"),
    Case("texture-is-a-directory", _dir_texture, 1, "env.exr"),
    Case("hdr-memory-bomb-header", _hdr_header, 1, "bomb.hdr"),
    Case("exr-memory-bomb-data-window", _exr_data_window, 1, "big.exr"),
    Case("truncated-exr", _truncated_exr, 1, "truncated or corrupt"),
    Case("cyclic-reference", _cycle, 1, "cyclic composition"),
    Case("nan-points", _bad_points(np.nan), 0, "NaN or infinite"),
    Case("inf-points", _bad_points(np.inf), 0, "NaN or infinite"),
    Case("corrupt-albedo-texture", _corrupt_albedo, 1, "albedo.png"),
    Case("missing-albedo-texture", _missing_albedo, 1, "gone.png"),
    Case("mtlx-missing", _mtlx(None), 1, "look.mtlx: MaterialX document not found"),
    Case("mtlx-malformed", _mtlx('<?xml version="1.0"?>\n<materialx version="1.39"><nodegraph name="NG">'), 1,
         "look.mtlx: cannot read MaterialX document"),
    Case("mtlx-not-xml", _mtlx("\x00\x01 binary junk"), 1, "look.mtlx: cannot read MaterialX document"),
    Case("mtlx-texture-missing", _mtlx(f'<?xml version="1.0"?>\n<materialx version="1.39">{_IMAGE_GRAPH}'
                                       f'{_MTLX_SURFACE}</materialx>'), 1, "tex/gone.png: texture of MaterialX image"),
    # MaterialX graphs (issue 28, class 7): a cycle is named; a deep chain is evaluated
    Case("mtlx-two-node-cycle", _mtlx(_chain_graph(2, cycle=True)), 1, "has a cycle: "),
    Case("mtlx-self-loop", _mtlx(_chain_graph(1, cycle=True)), 1, "has a cycle: "),
    Case("mtlx-chain-300", _mtlx(_chain_graph(300)), 0, "wrote"),
    Case("mtlx-chain-5000", _mtlx(_chain_graph(5000)), 0, "wrote"),
    Case("garbage-usda", _text_scene(b"#usda 1.0\n def Mesh \"A\" { int[] x = [1,, }\n"), 1, "bad.usda"),
    Case("binary-garbage", _text_scene(bytes(range(256)) * 4), 1, "bad.usda"),
    Case("empty-scene-file", _text_scene(b""), 1, "bad.usda"),
    Case("env-missing", _run("--env", "nope.hdr"), 1, "nope.hdr"),
    Case("face-with-two-vertices", _small_face, 1, "fewer than 3 vertices"),
    Case("unreachable-scheduler", _two_scenes("--dask", "tcp://127.0.0.1:1", "--dask-timeout", "2"), 1,
         "cannot reach the scheduler"),
    Case("missing-sublayer", _missing_sublayer, 0, "USD reported 1 problem(s)"),
    Case("cache-is-a-file", _cache_is_a_file, 0, "not written"),
    # signals and what a killed process leaves
    Case("sigterm", _slow_run, 143, "terminated (SIGTERM)", fresh_process=True, send=signal.SIGTERM),
    Case("sigint", _slow_run, 130, "interrupted", fresh_process=True, send=signal.SIGINT),
    Case("stale-temporary-swept", _stale_temporary, 0, "wrote"),
    # misleading messages, now clear
    Case("zero-length-normals", _zero_normals, 0, "3 zero-length normal(s): 3 replaced by their face's geometric"),
]


_MOUNTED: list[Path] = []


def _mount_tmpfs(where: Path, size: int) -> Path:
    """A small tmpfs at ``where`` (a full disk that fails with ENOSPC); skip where mounting is
    not allowed (not root, or a container without CAP_SYS_ADMIN)."""
    where.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.decode().strip() or 'mount failed'}")
    _MOUNTED.append(where)
    return where


@pytest.fixture(autouse=True)
def _unmount():
    yield
    while _MOUNTED:
        subprocess.run(["umount", str(_MOUNTED.pop())], capture_output=True)


def _snapshot(root: Path) -> dict:
    """Every path below ``root``: a file's bytes, None for a directory or link."""
    return {p: (p.read_bytes() if p.is_file() and not p.is_symlink() else None) for p in sorted(root.rglob("*"))}


def _in_process(argv, capfd):
    """Run in this process; stdout and stderr captured at the file-descriptor level, so what a
    C library prints (USD, OpenEXR) is seen as a user would see it."""
    from pipeline.cli import main

    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    out, err = capfd.readouterr()
    return code, out, err


_CHILD = ("import resource, signal, sys\n"
          "lim = int(sys.argv[1])\n"
          "if lim: signal.signal(signal.SIGXFSZ, signal.SIG_IGN); resource.setrlimit(resource.RLIMIT_FSIZE, (lim, lim))\n"
          "from pipeline.cli import main\n"
          "sys.exit(main(sys.argv[2:]))\n")


def _fresh(argv, case: Case, cwd: Path):
    cmd = [sys.executable, "-c", _CHILD, str(case.fsize or 0), *map(str, argv)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    if case.send is None:
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env, timeout=300)
        return p.returncode, p.stdout, p.stderr
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd, env=env)
    err_lines = []
    deadline = time.time() + 120
    while time.time() < deadline:  # wait until the stage lines show the slow stage has started
        line = p.stderr.readline()
        err_lines.append(line)
        if line.startswith("[radiance"):
            break
    time.sleep(0.3)
    p.send_signal(case.send)
    out, err = p.communicate(timeout=120)
    return p.returncode, out, "".join(err_lines) + err


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, tmp_path, capfd, monkeypatch):
    if "chess" in case.build.__name__ and not SHARED.is_dir():
        pytest.skip("../shared/data is absent")
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    if case.disk is not None:
        _mount_tmpfs(work / "out", case.disk)
    argv = case.build(work)
    before = _snapshot(work)
    if case.fresh_process:
        code, out, err = _fresh(argv, case, work)
    else:
        code, out, err = _in_process(argv, capfd)
    assert "Traceback" not in err + out, err
    assert code == case.code, (out, err)
    after = _snapshot(work)
    for p, data in before.items():  # inputs byte-identical (and still there); a stale temporary is swept
        assert after.get(p) == data or ".ibl-tmp." in p.name, f"{p} changed"
    if case.code == 0:
        assert case.needle in out, out
        assert not [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("[")], err
        new = [p for p in after if p not in before and ".ibl-tmp." not in p.name]
        assert new, "a successful run writes its output"
        if case.id == "stale-temporary-swept":
            assert not [p for p in work.iterdir() if ".ibl-tmp." in p.name]
        return
    errors = [ln for ln in err.splitlines() if "error:" in ln or ln.startswith("ibl-pipeline: ")]
    assert len(errors) == 1 and case.needle in errors[0], err
    if case.code != 2:  # nothing else but stage lines (argparse's usage block precedes its one error line)
        assert [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("[")] == errors, err

    assert set(after) == set(before), f"left behind: {sorted(set(after) - set(before))}"


def test_there_are_at_least_sixty_cases():
    assert len(CASES) >= 60 and len({c.id for c in CASES}) == len(CASES)


def test_zero_length_normals_are_lit_by_their_face(tmp_path, run_cli):
    argv = _zero_normals(tmp_path)
    assert run_cli(*argv)[0] == 0
    E, _ = read_primvar(tmp_path / "scene.ibl.usd", "/World/Sphere")
    assert np.isfinite(E).all() and (E[[5, 20, 40]] > 0.1).all()


# --- The first round's cases, one test each (folded in from test_bad_input.py): one clear
# stderr line, exit 1, no output file left behind, input untouched.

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


def test_a_newline_in_a_name_cannot_split_a_status_line(tmp_path, run_cli):
    """Names are printed escaped (issue 28, class 10: log-line injection)."""
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)))
    out = tmp_path / "a\nwarning: forged.usda"
    code, stdout, err = run_cli("run", scene, "-o", out, "--no-cache")
    assert code == 0, err
    assert out.exists()
    assert not any(line.startswith("warning: forged") for line in stdout.splitlines() + err.splitlines())
    assert any(line.startswith("wrote ") and "a\\nwarning: forged.usda" in line for line in stdout.splitlines())


@pytest.mark.parametrize("command, limit_gib", [(["run"], 1.5), (["run", "--occlusion", "ao"], 2.5),
                                                (["validate"], 2.5)])
def test_an_address_space_limit_below_the_need_is_one_line(tmp_path, command, limit_gib):
    """Issue 28, class 5: under ``ulimit -v`` below what the libraries reserve as they load,
    every command died of SIGSEGV inside usd-core with no message; now one line, exit 1,
    nothing written."""
    import resource
    import subprocess

    from tests.conftest import ROOT

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (int(limit_gib * 2**30), resource.RLIM_INFINITY))

    out = tmp_path / ("out.usda" if command[0] == "run" else "report")
    args = [*command[:1], str(ROOT / "samples/sky_sun.usda"), *command[1:], "-o", str(out)]
    p = subprocess.run([sys.executable, "-c", "from pipeline.cli import entry; entry()", *args], cwd=ROOT,
                       capture_output=True, text=True, preexec_fn=limit, timeout=120)
    assert p.returncode == 1, (p.returncode, p.stderr[-500:])
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "address-space limit (ulimit -v)" in lines[0] and "GiB" in lines[0]
    assert not out.exists()


def test_a_corrupt_png_look_texture_is_one_clean_line(tmp_path, run_cli):
    """Issue 28, class 11: libpng's own second line ("PNG library error") came through as an
    escaped newline inside our line; a library's multi-line message is now joined."""
    import numpy as np
    from PIL import Image

    from scenes import textured_quad_scene

    Image.fromarray((np.random.default_rng(0).random((32, 32, 3)) * 255).astype("uint8")).save(tmp_path / "t.png")
    b = (tmp_path / "t.png").read_bytes()
    (tmp_path / "bad.png").write_bytes(b[:len(b) // 2] + b"\0" * 50 + b[len(b) // 2 + 50:])
    scene = textured_quad_scene(tmp_path, tmp_path / "bad.png")
    code, _, err = run_cli("run", scene, "-o", tmp_path / "out.usda")
    lines = [x for x in err.splitlines() if x.startswith("ibl-pipeline: error:")]
    assert code == 1 and len(lines) == 1 and "bad.png" in lines[0], err
    assert "\\n" not in lines[0] and "PNG" in lines[0]
