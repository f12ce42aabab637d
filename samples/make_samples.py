"""Generate the bundled samples (``python samples/make_samples.py [OUTDIR]``).

Writes, into OUTDIR (default: this folder):

* ``sky_sun.exr`` — a procedural sky (horizon-bright blue gradient over a grey-brown
  ground) with a small sun (0.5° radius disc) about 10⁴ times brighter than the sky,
  512x256 float32, lat-long;
* ``sky_sun.usda`` — a sphere and a torus (non-convex) under that sky, Y-up, DomeLight;
* ``zup_dome1.usda`` — the same sphere on a Z-up stage lit by a ``DomeLight_1``;
* ``gprims.usda`` — implicit Sphere, Cube, Cylinder, Cone, Capsule and Plane (tessellated by the scene stage).
* ``spinning.usda`` — the torus, tilted 60°, spinning once about +Y over frames 1-48 (the paper's Fig. 6).
* ``courtyard.usda`` — a sunlit courtyard beside a roofed arcade, and an actor (a sphere) walking
  from the sun into the arcade's shade over frames 1-24; ``courtyard_probes/`` holds light probes
  captured on a 7x2x4 grid by ``ibl-pipeline probes`` (128x64 EXRs), and ``courtyard_lit.usda``
  is the scene with them sublayered (docs/probes.md). ``--no-probes`` skips the capture.

The builders are importable so tests make their own scenes the same way.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
if str(ROOT.parent) not in sys.path:
    sys.path.insert(0, str(ROOT.parent))

import schemas  # noqa: E402, F401  (the IblLightProbe schema, on USD's plugin path before pxr loads)
from stages.envmap import latlong  # noqa: E402
from stages.images.io import write_exr  # noqa: E402

SUN_DIRECTION = np.array([0.55, 0.6, 0.58]) / np.linalg.norm([0.55, 0.6, 0.58])  # dome frame


def sky_with_sun(width: int = 512, height: int = 256, sun_radiance: float = 2.0e4) -> np.ndarray:
    """Procedural sky radiance (height, width, 3) with a 0.5° sun disc at SUN_DIRECTION."""
    d = latlong.texel_directions(width, height)
    y = d[..., 1]
    t = np.clip(y, 0.0, 1.0)[..., None]
    zenith, horizon = np.array([0.25, 0.45, 0.9]), np.array([0.9, 0.95, 1.0])
    sky = horizon * (1 - t) ** 3 + zenith * (1 - (1 - t) ** 3)
    ground = np.array([0.18, 0.15, 0.12]) * (0.6 + 0.4 * np.clip(-y, 0, 1))[..., None]
    L = np.where((y >= 0)[..., None], sky, ground)
    sun = (d @ SUN_DIRECTION) > np.cos(np.radians(0.5))
    if not sun.any():  # coarse maps: light the nearest texel
        sun.flat[np.argmax(d.reshape(-1, 3) @ SUN_DIRECTION)] = True
    L[sun] = sun_radiance * np.array([1.0, 0.95, 0.85])
    return L


def write_huge_sky(path: Path, width: int = 16384, height: int = 8192, rows: int = 256) -> Path:
    """A float EXR lat-long sky of any size, written in strips (never held whole).

    Radiance 0.2 + 0.8 cos²(θ) plus one texel of 1e6 at (u, v) = (1/3, 1/4): for tests and
    benchmarks of maps too large to hold in memory.
    """
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(width, height, 3, "float")
    spec.attribute("compression", "zip")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise RuntimeError(f"{path}: cannot write: {oiio.geterror()}")
    for j in range(0, height, rows):
        j1 = min(height, j + rows)
        v = (np.arange(j, j1) + 0.5) / height
        strip = np.empty((j1 - j, width, 3), np.float32)
        strip[:] = (0.2 + 0.8 * np.cos(np.pi * v) ** 2)[:, None, None]
        if j <= height // 4 < j1:
            strip[height // 4 - j, width // 3] = 1e6
        out.write_scanlines(j, j1, 0, strip)
    out.close()
    return Path(path)


def uv_sphere(n_lon: int = 64, n_lat: int = 32, radius: float = 1.0):
    """(points, counts, indices, normals) of a UV sphere; vertex normals, poles included."""
    lat = np.linspace(np.pi / 2, -np.pi / 2, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    rings = [np.array([[0.0, 1.0, 0.0]])]
    for la in lat[1:-1]:
        rings.append(np.stack([np.cos(la) * np.sin(lon), np.full_like(lon, np.sin(la)), np.cos(la) * np.cos(lon)], 1))
    rings.append(np.array([[0.0, -1.0, 0.0]]))
    normals = np.concatenate(rings)
    counts, indices = [], []
    ring_start = lambda r: 1 + (r - 1) * n_lon  # noqa: E731
    for i in range(n_lon):  # top cap
        counts.append(3)
        indices += [0, ring_start(1) + i, ring_start(1) + (i + 1) % n_lon]
    for r in range(1, n_lat - 1):
        a, b = ring_start(r), ring_start(r + 1)
        for i in range(n_lon):
            j = (i + 1) % n_lon
            counts.append(4)
            indices += [a + i, b + i, b + j, a + j]
    last, pole = ring_start(n_lat - 1), len(normals) - 1
    for i in range(n_lon):
        counts.append(3)
        indices += [pole, last + (i + 1) % n_lon, last + i]
    return normals * radius, np.array(counts), np.array(indices), normals


def torus(n_major: int = 64, n_minor: int = 24, R: float = 1.0, r: float = 0.35):
    """(points, counts, indices, normals) of a torus around +Y; vertex normals."""
    u = np.linspace(0, 2 * np.pi, n_major, endpoint=False)[:, None]
    v = np.linspace(0, 2 * np.pi, n_minor, endpoint=False)[None, :]
    centre = np.stack(np.broadcast_arrays(np.sin(u), 0 * u, np.cos(u)), -1)
    n = np.stack(np.broadcast_arrays(np.cos(v) * np.sin(u), np.sin(v), np.cos(v) * np.cos(u)), -1)
    pts = (R * centre + r * n).reshape(-1, 3)
    idx = lambda i, j: (i % n_major) * n_minor + (j % n_minor)  # noqa: E731
    quads = [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)]
             for i in range(n_major) for j in range(n_minor)]
    return pts, np.full(len(quads), 4), np.array(quads).reshape(-1), n.reshape(-1, 3)


def define_mesh(stage, path: str, geometry, albedo=None, normals: bool = True, translate=None):
    """Author a Mesh (subdivisionScheme none) with optional UsdPreviewSurface albedo."""
    from pxr import Gf, Sdf, UsdGeom, Vt

    points, counts, indices, n = geometry
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, dtype=np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, dtype=np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    if normals:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray, UsdGeom.Tokens.vertex)
        n32 = np.ascontiguousarray(n, dtype=np.float32)
        uniq, first, inv = np.unique(n32.view(np.dtype((np.void, 12))).reshape(-1), return_index=True,
                                     return_inverse=True)
        if len(uniq) < len(n32):  # repeated normals (a seam, flat faces): indexed, as clients ask
            pv.Set(Vt.Vec3fArray.FromNumpy(n32[first]))
            pv.SetIndices(Vt.IntArray.FromNumpy(inv.reshape(-1).astype(np.int32)))
        else:
            pv.Set(Vt.Vec3fArray.FromNumpy(n32))
    if translate is not None:
        mesh.AddTranslateOp().Set(Gf.Vec3d(*translate))
    if albedo is not None:
        bind_preview_surface(stage, mesh, path + "_mat", albedo, shader="surface")
    return mesh


def bind_preview_surface(stage, prim, material: str, colour, metallic: float | None = None,
                         roughness: float | None = None, shader: str = "Surface"):
    """Bind to ``prim`` a Material at path ``material`` whose UsdPreviewSurface (``shader``
    below it) has the constant diffuseColor ``colour`` and, where given, metallic and roughness."""
    from pxr import Gf, Sdf, UsdShade

    mat = UsdShade.Material.Define(stage, material)
    sh = UsdShade.Shader.Define(stage, f"{material}/{shader}")
    sh.CreateIdAttr("UsdPreviewSurface")
    sh.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*colour))
    for name, value in (("metallic", metallic), ("roughness", roughness)):
        if value is not None:
            sh.CreateInput(name, Sdf.ValueTypeNames.Float).Set(float(value))
    mat.CreateSurfaceOutput().ConnectToSource(sh.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(prim.GetPrim()).Bind(mat)
    return mat


def define_dome(stage, path: str, texture: str | None, schema: str = "DomeLight"):
    """Author a DomeLight (or DomeLight_1) with a lat-long texture."""
    from pxr import Sdf, UsdLux

    cls = UsdLux.DomeLight_1 if schema == "DomeLight_1" else UsdLux.DomeLight
    dome = cls.Define(stage, path)
    if texture is not None:
        dome.CreateTextureFileAttr(Sdf.AssetPath(texture))
        dome.CreateTextureFormatAttr("latlong")
    return dome


def save_sample(stage) -> None:
    """Save a sample as clients expect it (NVIDIA's Asset Validator clean): every boundable
    prim with its extent, its prims in ``NAME.geom.usdc`` beside it (binary crate: arrays
    over 64 elements and many time samples do not belong in text), and ``NAME.usda`` a short
    text layer of the stage metadata that sublayers it."""
    from pxr import Sdf, Usd, UsdGeom

    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Boundable) and not prim.GetAttribute("extent").HasAuthoredValue():
            extent = UsdGeom.Boundable.ComputeExtentFromPlugins(UsdGeom.Boundable(prim), Usd.TimeCode.Default())
            if extent is not None:
                UsdGeom.Boundable(prim).CreateExtentAttr(extent)
    root = stage.GetRootLayer()
    path = Path(root.realPath)
    geo_path = path.with_name(path.stem + ".geom.usdc")
    geo = Sdf.Layer.CreateNew(str(geo_path))
    geo.TransferContent(root)
    geo.Save()
    info = {k: root.pseudoRoot.GetInfo(k) for k in ("upAxis", "metersPerUnit", "defaultPrim", "startTimeCode",
                                                    "endTimeCode", "timeCodesPerSecond", "framesPerSecond")
            if root.pseudoRoot.HasInfo(k)}
    root.Clear()
    for k, v in info.items():
        root.pseudoRoot.SetInfo(k, v)
    root.subLayerPaths.append("./" + geo_path.name)
    root.Save()


def new_stage(path: Path, up_axis: str = "Y"):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, up_axis)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    return stage


def grid_plane(lo, hi, n: int = 24, y: float = 0.0):
    """(points, counts, indices, normals) of an ``n`` x ``n`` quad grid at height ``y`` over
    x, z in ``lo``..``hi`` (2-D corners), facing +Y."""
    xs, zs = np.linspace(lo[0], hi[0], n + 1), np.linspace(lo[1], hi[1], n + 1)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    pts = np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], axis=1)
    idx = lambda i, j: i * (n + 1) + j  # noqa: E731
    quads = [[idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j)] for i in range(n) for j in range(n)]
    return pts, np.full(len(quads), 4), np.array(quads).reshape(-1), np.tile([0.0, 1.0, 0.0], (len(pts), 1))


def box(lo, hi, n: int = 4):
    """(points, counts, indices, normals) of an axis-aligned box, each face an ``n`` x ``n``
    quad grid with its own corners and outward normals (sharp edges)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts, quads, nrm = [], [], []
    t = np.linspace(0.0, 1.0, n + 1)
    for axis in range(3):
        for side in (0, 1):
            a, b = [k for k in range(3) if k != axis]
            if side == 0:
                a, b = b, a  # wind counter-clockwise seen from outside
            U, V = np.meshgrid(t, t, indexing="ij")
            P = np.empty((U.size, 3))
            P[:, axis] = hi[axis] if side else lo[axis]
            P[:, a] = lo[a] + U.ravel() * (hi[a] - lo[a])
            P[:, b] = lo[b] + V.ravel() * (hi[b] - lo[b])
            N = np.zeros(3)
            N[axis] = 1.0 if side else -1.0
            base = sum(len(p) for p in pts)
            g = base + np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
            quads += [[g[i, j], g[i + 1, j], g[i + 1, j + 1], g[i, j + 1]] for i in range(n) for j in range(n)]
            pts.append(P)
            nrm.append(np.tile(N, (len(P), 1)))
    pts, nrm = np.concatenate(pts), np.concatenate(nrm)
    q = np.array(quads)
    # keep the winding counter-clockwise about the outward normal
    e1, e2 = pts[q[:, 1]] - pts[q[:, 0]], pts[q[:, 2]] - pts[q[:, 0]]
    flip = (np.cross(e1, e2) * nrm[q[:, 0]]).sum(axis=1) < 0
    q[flip] = q[flip][:, ::-1]
    return pts, np.full(len(q), 4), q.reshape(-1), nrm


#: The courtyard's actor: a sphere walking from the sun into the arcade's shade.
COURTYARD_FRAMES = (1, 24)
COURTYARD_WALK = ((4.0, 0.6, 0.0), (-3.5, 0.6, 0.0))
#: Where ``make_samples`` captures the courtyard's probes (``ibl-pipeline probes --grid``).
COURTYARD_GRID = "-6,0.5,-4.5:6,2.5,4.5:7,2,4"


def courtyard(path: Path) -> Path:
    """The courtyard sample (module docstring): ground, an arcade (back wall, roof on a
    front beam, open to the courtyard on +X), a side wall, the sky with its sun, the actor."""
    from pxr import Gf, UsdGeom

    stage = new_stage(path)
    stage.SetStartTimeCode(COURTYARD_FRAMES[0])
    stage.SetEndTimeCode(COURTYARD_FRAMES[1])
    stage.SetTimeCodesPerSecond(24)
    UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    UsdGeom.Scope.Define(stage, "/World/Set")
    define_mesh(stage, "/World/Set/Ground", grid_plane((-7, -5), (7, 5), 28), albedo=(0.45, 0.42, 0.38))
    define_mesh(stage, "/World/Set/BackWall", box((-7, 0, -5), (-6.5, 3.4, 5), 6), albedo=(0.7, 0.6, 0.5))
    define_mesh(stage, "/World/Set/Roof", box((-7, 3.0, -5), (-1.0, 3.4, 5), 6), albedo=(0.55, 0.5, 0.45))
    define_mesh(stage, "/World/Set/Beam", box((-1.4, 2.4, -5), (-1.0, 3.0, 5), 4), albedo=(0.55, 0.5, 0.45))
    define_mesh(stage, "/World/Set/SideWall", box((-7, 0, -5.5), (7, 2.5, -5), 6), albedo=(0.6, 0.62, 0.65))
    actor = UsdGeom.Xform.Define(stage, "/World/Actor")
    op = actor.AddTranslateOp()
    (a, b), (f0, f1) = COURTYARD_WALK, COURTYARD_FRAMES
    for f in range(f0, f1 + 1):
        s = (f - f0) / (f1 - f0)
        op.Set(Gf.Vec3d(*(np.asarray(a) * (1 - s) + np.asarray(b) * s)), f)
    define_mesh(stage, "/World/Actor/Body", uv_sphere(32, 16, 0.5), albedo=(0.8, 0.8, 0.8))
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")  # from the courtyard into the arcade
    cam.AddTransformOp().Set(Gf.Matrix4d().SetLookAt(Gf.Vec3d(8.0, 3.0, 10.5), Gf.Vec3d(-1.0, 1.2, -1.0),
                                                     Gf.Vec3d(0, 1, 0)).GetInverse())
    cam.CreateFocalLengthAttr(16.0)
    cam.CreateVerticalApertureAttr(20.955 * 9 / 16)  # the 16:9 of the default render size
    define_dome(stage, "/World/Sky", "./sky_sun.exr")
    save_sample(stage)
    return path


def capture_courtyard_probes(scene: Path, outdir: Path) -> Path:
    """Capture the courtyard's probes with ``ibl-pipeline probes`` (the actor excluded) and
    write ``courtyard_lit.usda``: the scene with the probes sublayered."""
    from pxr import Sdf

    from pipeline.cli import main

    code = main(["probes", str(scene), f"--grid={COURTYARD_GRID}", "--exclude", "/World/Actor",
                 "--resolution", "128x64", "--spp", "64", "-o", str(outdir / "courtyard_probes")])
    if code:
        raise SystemExit(f"capturing the courtyard's probes failed ({code})")
    lit = Sdf.Layer.CreateNew(str(outdir / "courtyard_lit.usda"))
    lit.subLayerPaths.append("./courtyard_probes/probes.usda")
    lit.subLayerPaths.append("./courtyard.usda")
    scene_layer = Sdf.Layer.FindOrOpen(str(scene))
    for key in ("defaultPrim", "upAxis", "metersPerUnit", "startTimeCode", "endTimeCode", "timeCodesPerSecond"):
        if scene_layer.pseudoRoot.HasInfo(key):
            lit.pseudoRoot.SetInfo(key, scene_layer.pseudoRoot.GetInfo(key))
    lit.Save()
    return outdir / "courtyard_lit.usda"


def make_samples(outdir: Path = ROOT, probes: bool = True) -> list[Path]:
    """Write every sample into ``outdir`` and return their paths."""
    from pxr import UsdGeom

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    written = [write_exr(outdir / "sky_sun.exr", sky_with_sun())]

    stage = new_stage(outdir / "sky_sun.usda")
    UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    define_mesh(stage, "/World/Sphere", uv_sphere(), albedo=(0.8, 0.8, 0.8), translate=(-1.6, 0, 0))
    define_mesh(stage, "/World/Torus", torus(), albedo=(0.7, 0.3, 0.2), translate=(1.6, 0, 0))
    define_dome(stage, "/World/Sky", "./sky_sun.exr")
    save_sample(stage)
    written.append(outdir / "sky_sun.usda")

    stage = new_stage(outdir / "zup_dome1.usda", up_axis="Z")
    UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    sphere = uv_sphere()
    zup = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # Y-up sphere rotated to Z-up
    define_mesh(stage, "/World/Sphere", (sphere[0] @ zup, sphere[1], sphere[2], sphere[3] @ zup), albedo=(0.8, 0.8, 0.8))
    define_dome(stage, "/World/Sky", "./sky_sun.exr", schema="DomeLight_1")
    save_sample(stage)
    written.append(outdir / "zup_dome1.usda")

    stage = new_stage(outdir / "spinning.usda")
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(48)
    stage.SetTimeCodesPerSecond(24)
    UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    spin = UsdGeom.Xform.Define(stage, "/World/Spin")
    op = spin.AddRotateYOp()
    for frame in range(1, 49):
        op.Set(360.0 * (frame - 1) / 48.0, frame)
    mesh = define_mesh(stage, "/World/Spin/Torus", torus(), albedo=(0.7, 0.3, 0.2))
    mesh.AddRotateXOp().Set(60.0)  # tilted, so the turn about +Y shows in the pictures
    define_dome(stage, "/World/Sky", "./sky_sun.exr")
    save_sample(stage)
    written.append(outdir / "spinning.usda")

    stage = new_stage(outdir / "gprims.usda")
    UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    for type_name, name, at, attrs, rgb in (
            ("Sphere", "Ball", (-3, 0, 0), {"radius": 0.8}, (0.8, 0.8, 0.8)),
            ("Cube", "Box", (-1, 0, 0), {"size": 1.4}, (0.8, 0.25, 0.2)),
            ("Cylinder", "Can", (1, 0, 0), {"axis": "Y", "radius": 0.6, "height": 1.5}, (0.25, 0.5, 0.8)),
            ("Cone", "Cone", (3, 0, 0), {"axis": "Y", "radius": 0.7}, (0.9, 0.75, 0.3)),
            ("Capsule", "Pill", (0, 1.8, 0), {"axis": "X"}, (0.4, 0.75, 0.4)),
            ("Plane", "Floor", (0, -1, 0), {"axis": "Y", "width": 10.0, "length": 4.0}, (0.5, 0.5, 0.5))):
        prim = getattr(UsdGeom, type_name).Define(stage, f"/World/{name}")
        prim.AddTranslateOp().Set(at)
        for k, v in attrs.items():
            prim.GetPrim().GetAttribute(k).Set(v)
        prim.CreateDisplayColorAttr([rgb])
    define_dome(stage, "/World/Sky", "./sky_sun.exr")
    save_sample(stage)
    written.append(outdir / "gprims.usda")

    written.append(material_spheres(outdir / "spheres.usda"))
    written.append(courtyard(outdir / "courtyard.usda"))
    if probes:
        written.append(capture_courtyard_probes(outdir / "courtyard.usda", outdir))
    return written + sorted(outdir.glob("*.geom.usdc"))


#: The roughness of each column of spheres.usda (Storm's sphereRough / sphereMetallic rows).
SPHERE_ROUGHNESS = (0.0, 0.1, 0.25, 0.4, 0.6, 0.8, 1.0)


def material_spheres(path: Path) -> Path:
    """Two rows of UsdPreviewSurface spheres under the bundled sky: a grey dielectric and a
    gold metal, roughness 0 to 1 left to right, with a camera in front."""
    from pxr import Gf, UsdGeom

    stage = new_stage(path)
    UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    UsdGeom.Scope.Define(stage, "/World/Looks")
    sphere = uv_sphere(96, 48, radius=0.45)
    for row, (name, metallic, colour) in enumerate((("Plastic", 0.0, (0.3, 0.3, 0.35)), ("Gold", 1.0, (1.0, 0.78, 0.34)))):
        for i, rough in enumerate(SPHERE_ROUGHNESS):
            mesh = define_mesh(stage, f"/World/{name}_{i}", sphere, translate=(i - 3.0, 0.55 - 1.1 * row, 0.0))
            bind_preview_surface(stage, mesh, f"/World/Looks/{name}_{i}", colour, metallic, rough)
    cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    cam.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 11.5))
    cam.CreateFocalLengthAttr(50.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(12.0)
    define_dome(stage, "/World/Sky", "./sky_sun.exr")
    save_sample(stage)
    return path


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--no-probes"]
    for p in make_samples(Path(args[0]) if args else ROOT, probes="--no-probes" not in sys.argv):
        print(p)
