"""Render the pictures under docs/ (``python docs/make_pictures.py [--only occlusion|materials|specular|probes|look]``;
needs ../shared/data).

Each picture is an ``ibl-pipeline render`` of a bundled sample or a shared scene; the
sequences (the spinning sample, a turntable) are tiled into one contact sheet; the
validation plots are those of ``ibl-pipeline validate samples/sky_sun.usda --image --sweep``.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DOCS = ROOT / "docs"
SHARED = ROOT.parent / "shared" / "data"


def render(*args) -> None:
    from pipeline.cli import main

    code = main(["render", *[str(a) for a in args]])
    if code != 0:
        raise SystemExit(f"render {' '.join(map(str, args))} failed ({code})")


def contact_sheet(frames: list[Path], out: Path, columns: int = 4) -> None:
    """Tile PNG frames (all one size) row by row into ``out``."""
    import OpenImageIO as oiio

    from stages.images.io import write_png

    images = []
    for f in frames:
        inp = oiio.ImageInput.open(str(f))
        images.append(inp.read_image(0, 0, 0, 3, "uint8"))
        inp.close()
    h, w = images[0].shape[:2]
    rows = -(-len(images) // columns)
    sheet = np.zeros((rows * h, columns * w, 3), np.uint8)
    for k, img in enumerate(images):
        r, c = divmod(k, columns)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = img
    write_png(out, sheet)


def occlusion_pictures() -> None:
    """The paper's unoccluded model beside ``--occlusion transfer``, pixel shading: the
    CornellBox under quarry, McUsd under its own dome, OpenChessSet under quarry."""
    usd, quarry = SHARED / "usd", SHARED / "hdr/quarry_01_1k.hdr"
    cases = [
        ("cornellbox_occlusion.png", usd / "CornellBox/usdpreviewsurface/cornell-box.usda", ["--env", quarry], "360x360"),
        ("mcusd_occlusion.png", usd / "McUsd/McUsd.usda", [], "480x270"),
        ("chess_occlusion.png", usd / "OpenChessSet/chess_set.usda", ["--env", quarry, "--expand-instancers"], "480x270"),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases[2] = (cases[2][0], chess_camera_layer(tmp), *cases[2][2:])  # the board seen from its side
        for name, scene, extra, size in cases:
            frames = []
            for model in ("none", "transfer"):
                frames.append(tmp / f"{model}.png")
                render(scene, *extra, "-o", frames[-1], "--size", size, "--shading", "pixel", "--occlusion", model)
            contact_sheet(frames, DOCS / name, columns=2)


def chess_camera_layer(tmp: Path) -> Path:
    """OpenChessSet seen from the side of the board, a little above it: a layer with a
    Camera that sublayers the asset (the asset has no camera of its own)."""
    from pxr import Gf

    view = Gf.Matrix4d().SetLookAt(Gf.Vec3d(0.62, 0.30, 0.22), Gf.Vec3d(0.0, 0.04, 0.0), Gf.Vec3d(0, 1, 0))
    m = view.GetInverse()
    rows = ", ".join("(" + ", ".join(f"{m[i][j]:.9g}" for j in range(4)) + ")" for i in range(4))
    layer = tmp / "chess_camera.usda"
    layer.write_text(f"""#usda 1.0
(
    subLayers = [@{SHARED / 'usd/OpenChessSet/chess_set.usda'}@]
    upAxis = "Y"
)

def Camera "Camera"
{{
    float focalLength = 30
    float horizontalAperture = 36
    float verticalAperture = 20.25
    float2 clippingRange = (0.01, 100)
    matrix4d xformOp:transform = ({rows})
    uniform token[] xformOpOrder = ["xformOp:transform"]
}}
""")
    return layer


def chess_side_by_side(out: Path, variants: list[list[str]], beside: Path | None = None) -> None:
    """OpenChessSet under quarry_01_1k from the side of the board, pawns expanded, one
    640x360 pixel render per list of extra render options, side by side in ``out`` (and the
    image ``beside``, 16:9, resized to 640x360, after them)."""
    import OpenImageIO as oiio

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        layer = chess_camera_layer(tmp)
        frames = []
        for k, extra in enumerate(variants):
            frames.append(tmp / f"{k}.png")
            render(layer, "--env", SHARED / "hdr/quarry_01_1k.hdr", "--expand-instancers", "-o", frames[-1],
                   "--size", "640x360", *extra)
        if beside is not None:
            small = oiio.ImageBufAlgo.resize(oiio.ImageBuf(str(beside)), roi=oiio.ROI(0, 640, 0, 360, 0, 1, 0, 3))
            frames.append(tmp / "beside.png")
            small.write(str(frames[-1]))
        contact_sheet(frames, out, columns=len(frames))


def material_pictures() -> None:
    """OpenChessSet's MaterialX looks: per-vertex albedo (the paper's model) beside
    per-pixel albedo (diffuse only, the materials issue's picture)."""
    chess_side_by_side(DOCS / "chess_materials.png", [["--shading", "vertex"],
                                                      ["--shading", "pixel", "--specular", "off"]])


def specular_pictures() -> None:
    """Specular reflections (pixel shading) under quarry_01_1k: the sphere sample (a grey
    dielectric and a gold metal, roughness 0 to 1: Storm's sphereRough / sphereMetallic),
    and OpenChessSet diffuse only beside the same with its materials' lobes."""
    render(ROOT / "samples/spheres.usda", "--env", SHARED / "hdr/quarry_01_1k.hdr", "-o", DOCS / "spheres_specular.png",
           "--size", "960x320", "--shading", "pixel")
    chess_side_by_side(DOCS / "chess_specular.png", [["--shading", "pixel", "--specular", "off"],
                                                     ["--shading", "pixel", "--specular", "on"]])


def look_pictures() -> None:
    """OpenChessSet's pixel look under quarry_01_1k: the previous default (no occlusion: no
    shadows, nothing occluding the reflections) beside ``--occlusion transfer`` (sun shadows
    per pixel from shadow maps, specular occlusion, bounces), its glass pawn tops refracting,
    and the asset's own Karma render (its refs/: another camera and lighting) for the look;
    CornellBox under quarry with bounces, the sun's patches now per pixel."""
    chess_side_by_side(DOCS / "chess_look.png", [["--shading", "pixel", "--occlusion", "none"],
                                                 ["--shading", "pixel", "--occlusion", "transfer"]],
                       beside=SHARED / "usd/OpenChessSet/refs/OpenChessSet_Karma_01.png")
    render(SHARED / "usd/CornellBox/usdpreviewsurface/cornell-box.usda", "--env", SHARED / "hdr/quarry_01_1k.hdr",
           "-o", DOCS / "cornellbox_sun_pixel.png", "--size", "360x360", "--shading", "pixel", "--occlusion",
           "transfer")


def probe_walk() -> None:
    """The courtyard's walk (frames 1, 12, 23): lit by the single dome (top row), by its
    light probes (middle row), and by them per pixel with transfer (bottom row: the probes'
    maps blended per fragment, the actor's shadow): the paper's Fig. 6 for many light
    situations."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows = (("a_dome", "courtyard.usda", ()), ("b_probes", "courtyard_lit.usda", ()),
                ("c_pixel", "courtyard_lit.usda", ("--shading", "pixel", "--occlusion", "transfer")))
        for name, scene, extra in rows:
            render(ROOT / "samples" / scene, "-o", tmp / f"{name}.png", "--frames", "1:23:11", "--size", "320x180",
                   *extra)
        contact_sheet([p for name, _, _ in rows for p in sorted(tmp.glob(f"{name}.*.png"))],
                      DOCS / "courtyard_probes.png", columns=3)


def probe_pictures() -> None:
    """The walk (:func:`probe_walk`) and ``validate --sweep``'s error against probe count
    and scheme."""
    probe_walk()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        import shutil

        from pipeline.cli import main as cli

        if cli(["validate", str(ROOT / "samples/courtyard_lit.usda"), "-o", str(tmp / "val"), "--spp", "1024",
                "--sweep"]) != 0:
            raise SystemExit("validate failed")
        shutil.copy(tmp / "val" / "probes_sweep.png", DOCS / "courtyard_probes_sweep.png")


def main() -> None:
    only = sys.argv[sys.argv.index("--only") + 1] if "--only" in sys.argv else None
    pictures = {"occlusion": occlusion_pictures, "materials": material_pictures, "specular": specular_pictures,
                "probes": probe_pictures, "look": look_pictures}
    if only in pictures:
        pictures[only]()
        for p in DOCS.glob("*.exr"):
            p.unlink()
        return
    usd = SHARED / "usd"
    render(ROOT / "samples/sky_sun.usda", "-o", DOCS / "sky_sun_vertex.png", "--size", "640x360")
    render(ROOT / "samples/gprims.usda", "-o", DOCS / "gprims_pixel.png", "--size", "640x360", "--shading", "pixel")
    render(usd / "McUsd/McUsd.usda", "-o", DOCS / "mcusd_vertex.png", "--size", "640x360")
    render(usd / "McUsd/McUsd.usda", "-o", DOCS / "mcusd_pixel.png", "--size", "640x360", "--shading", "pixel")
    render(usd / "CornellBox/usdpreviewsurface/cornell-box.usda", "--env", SHARED / "hdr/pisa.hdr",
           "-o", DOCS / "cornellbox_pisa.png", "--size", "360x360")
    render(usd / "SmallObjectTest/test.usda", "-o", DOCS / "smallobject_pixel.png", "--size", "480x270",
           "--shading", "pixel")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        render(ROOT / "samples/spinning.usda", "-o", tmp / "spin.png", "--frames", "1:43:6", "--size", "240x135")
        contact_sheet(sorted(tmp.glob("spin.*.png")), DOCS / "spinning_frames.png")
        render(ROOT / "samples/gprims.usda", "-o", tmp / "turn.png", "--turntable", "4", "--size", "320x180",
               "--tone", "filmic")
        contact_sheet(sorted(tmp.glob("turn.*.png")), DOCS / "gprims_turntable.png")
    with tempfile.TemporaryDirectory() as tmp:
        import shutil

        from pipeline.cli import main as cli

        out = Path(tmp) / "val"
        if cli(["validate", str(ROOT / "samples/sky_sun.usda"), "-o", str(out), "--image", "--sweep"]) != 0:
            raise SystemExit("validate failed")
        for name in ("validate.png", "image_compare.png", "error_vs_time.png"):
            shutil.copy(out / name, DOCS / f"sky_sun_{name}")
    occlusion_pictures()
    material_pictures()
    specular_pictures()
    probe_pictures()
    look_pictures()
    for p in DOCS.glob("*.exr"):  # the renders' linear EXRs: not shown here
        p.unlink()
    for p in sorted(DOCS.glob("*.png")):
        print(p)


if __name__ == "__main__":
    main()
