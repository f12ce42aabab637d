"""Scene stage: a USD stage -> plain data (meshes, domes, cameras, stage metadata).

Everything later stages need is read here, once, into dataclasses and numpy arrays; no
later stage touches USD until the write stage authors the output layer.

Conventions follow DESIGN.md §2 and §6: ``primvars:normals`` beats ``normals``; meshes
with a subdivision scheme (the fallback is catmullClark) get computed smooth normals;
``displayColor`` is found with inheritance; instance proxies are traversed and reported
so the write stage can de-instance them; PointInstancer prototypes are pruned and
listed as skipped, or, with ``expand_instancers``, expanded into ordinary meshes
(:mod:`stages.instancers`) that are lit like any other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from pipeline.errors import IblError
from stages.gprims import GPRIM_TYPES

DEFAULT_ALBEDO = (0.18, 0.18, 0.18)
STAGE_METADATA_KEYS = ("upAxis", "metersPerUnit", "timeCodesPerSecond", "framesPerSecond",
                       "startTimeCode", "endTimeCode", "defaultPrim")


@dataclass
class DomeData:
    """A dome light's inputs, one entry per time of ``times`` (None = the default time).

    ``times`` starts with None and then lists every time at which any dome or lit mesh
    changes, so the shade stage finds each mesh time here. ``l2w`` holds 4x4
    local-to-world matrices (USD row-vector convention).
    """

    path: str
    schema: str  # "DomeLight" or "DomeLight_1"
    texture: str | None  # resolved absolute path, or None for Tex = 1
    texture_format: str
    pole_axis: str  # "Y" or "Z": the resolved up axis of the dome's pole
    times: list
    l2w: list[np.ndarray]
    intensity: list[float]
    exposure: list[float]
    color: list[np.ndarray]
    enable_color_temperature: list[bool]
    color_temperature: list[float]
    diffuse: list[float]
    authored_by_us: bool = False
    texture_color_space: str | None = None  # colorSpace authored on inputs:texture:file
    color_space: str | None = None  # colorSpace authored on inputs:color


@dataclass
class MeshData:
    """A mesh to light, with everything the shade stage needs.

    ``times`` lists the output times (``[None]``, the default time, when nothing the
    lighting depends on is time-sampled); ``local_normals`` and ``l2w`` have one entry
    per time. ``normal_indices`` indexes the normals when they are authored indexed.
    """

    path: str
    geometry_key: str  # meshes with equal keys share local geometry (instance prototypes)
    face_counts: np.ndarray
    face_indices: np.ndarray
    n_points: int
    normals_interpolation: str
    normal_indices: np.ndarray | None
    normals_source: str
    times: list
    local_normals: list[np.ndarray]
    l2w: list[np.ndarray]
    albedo: np.ndarray  # (3,) or (k, 3) per element of albedo_interpolation
    albedo_interpolation: str
    albedo_source: str
    albedo_color_space: str = "lin_rec709_scene"
    local_points: list = field(default_factory=list)  # (n_points, 3) per time, for rendering
    double_sided: bool = False
    orientation: str = "rightHanded"  # winding of the faces (UsdGeomMesh orientation)
    instance_roots: list[str] = field(default_factory=list)
    gprim: str | None = None  # the implicit type (Sphere, ...) this mesh tessellates; None for a Mesh
    albedo_texture: "AlbedoTexture | None" = None  # the UsdUVTexture ρ was sampled from, for per-pixel use


@dataclass
class AlbedoTexture:
    """A decoded ``UsdUVTexture`` bound to ``diffuseColor``, for per-pixel texturing.

    ``image`` (H, W, 3) float32 is linear in ``color_space``'s primaries; ``st`` holds the
    texture coordinates per element of ``st_interpolation``; ρ = texel · scale + bias.
    """

    image: np.ndarray
    color_space: str
    st: np.ndarray
    st_interpolation: str
    wrap_s: str
    wrap_t: str
    scale: tuple
    bias: tuple
    alpha: np.ndarray | None = None  # (H, W) float32, when opacity cuts out (opacityThreshold > 0)
    opacity_threshold: float = 0.0  # fragments with alpha · scale_a + bias_a below this are discarded


@dataclass
class CameraData:
    """A USD camera at the default time: local-to-world (row vectors) and its lens (scene units)."""

    path: str
    l2w: np.ndarray
    focal_length: float
    horizontal_aperture: float
    vertical_aperture: float
    clipping: tuple[float, float]
    l2w_at: dict = field(default_factory=dict)  # local-to-world at each requested sample time

    def l2w_for(self, time) -> np.ndarray:
        """Local-to-world at ``time`` (None: the default time)."""
        return self.l2w if time is None else self.l2w_at.get(time, self.l2w)


@dataclass
class SceneData:
    """Plain data read from one USD stage."""

    path: str
    metadata: dict
    up_axis: str
    time_range: tuple[float, float] | None
    domes: list[DomeData]
    meshes: list[MeshData]
    cameras: list[str]
    skipped: list[tuple[str, str]]
    expanded: list[tuple[str, str]] = field(default_factory=list)
    expansion_layer: str | None = None  # USDA text the write stage copies into the output
    camera_data: list[CameraData] = field(default_factory=list)
    tessellated: list[tuple[str, str]] = field(default_factory=list)  # (path, what) per implicit gprim


def open_stage(path: str | Path):
    """Open a USD stage with every payload loaded; IblError on a missing or bad file."""
    from pxr import Tf, Usd

    path = Path(path)
    if not path.is_file():
        raise IblError(f"{path}: scene file not found")
    try:
        stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        raise IblError(f"{path}: cannot open USD stage: {_first_line(exc)}") from None
    if stage is None:
        raise IblError(f"{path}: cannot open USD stage")
    return stage


def _first_line(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in lines:
        if ln.startswith("Error") or "Failed" in ln or "error" in ln.lower():
            return ln
    return lines[-1] if lines else type(exc).__name__


def _matrix(m) -> np.ndarray:
    return np.array(m, dtype=np.float64).reshape(4, 4)


def _xform_times(prim, time_range) -> set[float]:
    """Authored xform sample times of ``prim`` and its ancestors."""
    from pxr import UsdGeom

    times: set[float] = set()
    p = prim
    while p and not p.IsPseudoRoot():
        xf = UsdGeom.Xformable(p)
        if xf:
            times.update(xf.GetTimeSamples())
        p = p.GetParent()
    return _in_range(times, time_range)


def _in_range(times, time_range) -> set[float]:
    if time_range is None:
        return set(times)
    lo, hi = time_range
    return {t for t in times if lo <= t <= hi}


def _attr_times(attrs, time_range) -> set[float]:
    times: set[float] = set()
    for a in attrs:
        if a and a.IsValid():
            times.update(a.GetTimeSamples())
    return _in_range(times, time_range)


def _codes(times: list):
    """Time codes for a list of times, where None is the default time."""
    from pxr import Usd

    return [Usd.TimeCode.Default() if t is None else Usd.TimeCode(t) for t in times]


class _XformCaches:
    """One UsdGeom.XformCache per time code, shared by every prim."""

    def __init__(self):
        self._caches = {}

    def l2w(self, prim, code) -> np.ndarray:
        from pxr import UsdGeom

        key = None if code.IsDefault() else code.GetValue()
        cache = self._caches.get(key)
        if cache is None:
            cache = self._caches[key] = UsdGeom.XformCache(code)
        return _matrix(cache.GetLocalToWorldTransform(prim))


def read_scene(path: str | Path, expand_instancers: bool = False, sample_times=()) -> SceneData:
    """Read ``path`` into :class:`SceneData` (USD -> plain data).

    ``sample_times`` (render frames) are added to the output times of everything that
    changes over time, and cameras are evaluated at each of them. Implicit gprims are
    tessellated (:mod:`stages.gprims`) into meshes marked with their type.

    With ``expand_instancers``, PointInstancers are expanded (in the stage's session
    layer, never in the input) into per-instance meshes, which are then read like any
    other mesh; ``SceneData.expansion_layer`` carries that layer for the output.

    Raises
    ------
    IblError
        For an unreadable file or a mesh whose primvars do not match its topology.
    """
    from pxr import Usd, UsdGeom

    stage = open_stage(path)
    md = {}
    for key in STAGE_METADATA_KEYS:
        if stage.HasAuthoredMetadata(key):
            md[key] = stage.GetMetadata(key)
    up_axis = UsdGeom.GetStageUpAxis(stage)
    time_range = (stage.GetStartTimeCode(), stage.GetEndTimeCode()) if stage.HasAuthoredTimeCodeRange() else None

    xcache = _XformCaches()
    domes: list[DomeData] = []
    meshes: list[MeshData] = []
    cameras: list[str] = []
    camera_data: list[CameraData] = []
    skipped: list[tuple[str, str]] = []
    geometry_cache: dict = {}
    textures: dict = {}  # albedo textures, decoded once per run
    expansion = None
    if expand_instancers:
        from stages.instancers import expand_point_instancers

        instancers = [p for p in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate))
                      if p.IsA(UsdGeom.PointInstancer)]
        if instancers:
            expansion = expand_point_instancers(stage, instancers, time_range)
            skipped.extend(expansion.skipped)
            stage.GetSessionLayer().ImportFromString(expansion.layer_text)
    done = {p for p, _ in expansion.expanded} | {p for p, _ in expansion.skipped} if expansion else set()

    dome_prims, mesh_prims = [], []
    it = iter(Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)))
    for prim in it:
        type_name = prim.GetTypeName()
        if prim.IsInFamily("DomeLight", 0, Usd.SchemaRegistry.VersionPolicy.GreaterThanOrEqual):
            if UsdGeom.Imageable(prim).ComputeVisibility() == UsdGeom.Tokens.invisible:
                skipped.append((str(prim.GetPath()), "dome light is invisible (off)"))
            else:
                dome_prims.append(prim)
        elif prim.IsA(UsdGeom.PointInstancer):
            if str(prim.GetPath()) not in done:
                n = len(UsdGeom.PointInstancer(prim).GetProtoIndicesAttr().Get() or [])
                skipped.append((str(prim.GetPath()),
                                f"PointInstancer with {n} instances: not lit (pass --expand-instancers)"))
            it.PruneChildren()
        elif prim.IsA(UsdGeom.Camera):
            cameras.append(str(prim.GetPath()))
            cam = UsdGeom.Camera(prim)
            code = Usd.TimeCode.Default()
            clip = cam.GetClippingRangeAttr().Get(code)
            camera_data.append(CameraData(
                str(prim.GetPath()), xcache.l2w(prim, code), float(cam.GetFocalLengthAttr().Get(code)),
                float(cam.GetHorizontalApertureAttr().Get(code)), float(cam.GetVerticalApertureAttr().Get(code)),
                (float(clip[0]), float(clip[1])),
                {t: xcache.l2w(prim, c) for t, c in zip(sample_times, _codes(list(sample_times)))}))
        elif type_name in GPRIM_TYPES or prim.IsA(UsdGeom.Mesh):
            img = UsdGeom.Imageable(prim)
            purpose = img.ComputePurpose()
            if purpose not in (UsdGeom.Tokens.default_, UsdGeom.Tokens.render):
                skipped.append((str(prim.GetPath()), f"purpose {purpose}"))
            elif img.ComputeVisibility() == UsdGeom.Tokens.invisible:
                skipped.append((str(prim.GetPath()), "invisible"))
            else:
                mesh_prims.append(prim)

    dome_times = set()
    for prim in dome_prims:
        dome_times |= _dome_times(prim, time_range)
    frames = set(sample_times)
    if dome_times and frames:
        dome_times |= frames
    tessellated = []
    for prim in mesh_prims:
        if prim.GetTypeName() in GPRIM_TYPES:
            try:
                mesh = _read_gprim(prim, time_range, dome_times, frames, xcache, textures)
            except ValueError as exc:
                skipped.append((str(prim.GetPath()), str(exc)))
                continue
            tessellated.append((mesh.path, f"implicit {mesh.gprim} tessellated to {len(mesh.face_counts)} face(s): "
                                           "lit and rendered; nothing written (it has no vertices for primvars)"))
        else:
            mesh = _read_mesh(prim, time_range, dome_times, frames, xcache, geometry_cache, textures)
        if mesh is None:
            skipped.append((str(prim.GetPath()), "mesh has no faces"))
        else:
            meshes.append(mesh)
    all_times = set(dome_times)
    for m in meshes:
        all_times.update(t for t in m.times if t is not None)
    dome_eval_times = [None] + sorted(all_times)
    domes = [_read_dome(prim, up_axis, dome_eval_times, xcache) for prim in dome_prims]
    return SceneData(
        path=str(Path(path).resolve()), metadata=md, up_axis=str(up_axis), time_range=time_range,
        domes=domes, meshes=meshes, cameras=cameras, skipped=skipped,
        expanded=expansion.expanded if expansion else [],
        expansion_layer=expansion.layer_text if expansion and expansion.expanded else None,
        camera_data=camera_data, tessellated=tessellated,
    )


def _dome_inputs(prim) -> dict:
    from pxr import UsdLux

    light = UsdLux.LightAPI(prim)
    return {
        "intensity": light.GetIntensityAttr(),
        "exposure": light.GetExposureAttr(),
        "color": light.GetColorAttr(),
        "enable_color_temperature": light.GetEnableColorTemperatureAttr(),
        "color_temperature": light.GetColorTemperatureAttr(),
        "diffuse": light.GetDiffuseAttr(),
    }


def _dome_times(prim, time_range) -> set[float]:
    """Times at which a dome's frame or inputs change."""
    return _xform_times(prim, time_range) | _attr_times(_dome_inputs(prim).values(), time_range)


def authored_color_space(attr) -> str | None:
    """The colour space authored for ``attr``: its own metadata, else the nearest
    ``Usd.ColorSpaceAPI`` on its prim or an ancestor (USD 26.11); None if neither."""
    from pxr import Usd

    if not attr:
        return None
    if attr.HasColorSpace():
        return str(attr.GetColorSpace())
    prim = attr.GetPrim()
    while prim and not prim.IsPseudoRoot():
        if prim.HasAPI(Usd.ColorSpaceAPI):
            name = Usd.ColorSpaceAPI(prim).GetColorSpaceNameAttr().Get()
            if name:
                return str(name)
        prim = prim.GetParent()
    return None


def _read_dome(prim, up_axis, times, xcache) -> DomeData:
    from pxr import Sdf

    schema = str(prim.GetTypeName()) or "DomeLight"
    tex_attr = prim.GetAttribute("inputs:texture:file")
    fmt_attr = prim.GetAttribute("inputs:texture:format")
    pole_attr = prim.GetAttribute("poleAxis")
    pole = pole_attr.Get() if pole_attr and pole_attr.IsValid() and pole_attr.HasValue() else "scene"
    if schema == "DomeLight_1":
        pole_axis = "Z" if (pole == "Z" or (pole == "scene" and str(up_axis) == "Z")) else "Y"
    else:
        pole_axis = "Y"  # the legacy DomeLight never applies an offset (DESIGN.md §2)
    texture = None
    if tex_attr and tex_attr.HasAuthoredValue():
        asset = tex_attr.Get()
        if isinstance(asset, Sdf.AssetPath) and asset.path:
            texture = asset.resolvedPath
            if texture and "[" in texture:
                from stages.image_io import localize

                texture = str(localize(texture, _temp_dir()))
            if not texture or not Path(texture).is_file():
                raise IblError(f"dome {prim.GetPath()}: texture {asset.path!r} not found")
    inputs = _dome_inputs(prim)
    codes = _codes(times)
    values = {k: [a.Get(c) for c in codes] for k, a in inputs.items()}
    return DomeData(
        path=str(prim.GetPath()),
        schema=schema,
        texture=texture,
        texture_format=str(fmt_attr.Get()) if fmt_attr and fmt_attr.HasValue() else "automatic",
        pole_axis=pole_axis,
        times=list(times),
        l2w=[xcache.l2w(prim, c) for c in codes],
        intensity=[float(v) for v in values["intensity"]],
        exposure=[float(v) for v in values["exposure"]],
        color=[np.array(v, dtype=np.float64) for v in values["color"]],
        enable_color_temperature=[bool(v) for v in values["enable_color_temperature"]],
        color_temperature=[float(v) for v in values["color_temperature"]],
        diffuse=[float(v) for v in values["diffuse"]],
        texture_color_space=authored_color_space(tex_attr),
        color_space=authored_color_space(inputs["color"]),
    )


def element_count(interpolation: str, n_points: int, face_counts: np.ndarray) -> int:
    """Number of primvar elements a mesh needs for ``interpolation``."""
    return {
        "constant": 1,
        "uniform": len(face_counts),
        "vertex": n_points,
        "varying": n_points,
        "faceVarying": int(face_counts.sum()),
    }[interpolation]


def _output_times(own_times: set, extra_times: set, frames: set) -> list:
    """A mesh's output times: its own samples and the domes', plus the render frames when
    anything it depends on changes over time; ``[None]`` (the default time) otherwise."""
    times = set(own_times) | set(extra_times)
    if times:
        times |= frames
    return sorted(times) or [None]


def _read_gprim(prim, time_range, extra_times, frames, xcache, textures) -> MeshData:
    """An implicit gprim, tessellated at each output time (:mod:`stages.gprims`)."""
    from pxr import UsdGeom

    from stages import gprims

    type_name = prim.GetTypeName()
    path = str(prim.GetPath())
    attrs = [prim.GetAttribute(a) for a in gprims.SHAPE_ATTRS[type_name]]
    geo_times = _attr_times(attrs, time_range)
    times = _output_times(geo_times | _xform_times(prim, time_range), extra_times, frames)
    codes = _codes(times)
    shapes = []
    for code in (codes if geo_times else codes[:1]):
        values = {a.GetName(): a.Get(code) for a in attrs if a.IsValid() and a.Get(code) is not None}
        shapes.append(gprims.tessellate(type_name, values))
    if not geo_times:
        shapes = shapes * len(codes)
    t0 = shapes[0]
    try:
        albedo, interp, source, space, _ = _read_albedo(prim, path, len(t0.points), t0.face_counts, textures)
    except IblError as exc:  # a per-vertex colour sized for some other tessellation than ours
        albedo, interp, source, space = np.array(DEFAULT_ALBEDO), "constant", f"default 0.18 ({exc})", None
    if interp != "constant":  # an authored per-vertex colour has no tessellated vertices to go with
        albedo, interp, source = np.asarray(albedo).reshape(-1, 3).mean(axis=0), "constant", source + " (mean)"
    gprim = UsdGeom.Gprim(prim)
    return MeshData(
        path=path, geometry_key=path, face_counts=t0.face_counts, face_indices=t0.face_indices,
        n_points=len(t0.points), normals_interpolation="vertex", normal_indices=None,
        normals_source=f"analytic ({type_name})", times=times, local_normals=[t.normals for t in shapes],
        local_points=[t.points for t in shapes], double_sided=bool(gprim.GetDoubleSidedAttr().Get()),
        orientation=str(gprim.GetOrientationAttr().Get()), l2w=[xcache.l2w(prim, c) for c in codes],
        albedo=albedo, albedo_interpolation=interp, albedo_source=source,
        albedo_color_space=space or "lin_rec709_scene", gprim=type_name,
    )


def _read_mesh(prim, time_range, extra_times, frames, xcache, geometry_cache, textures) -> MeshData | None:
    from pxr import UsdGeom

    path = str(prim.GetPath())
    mesh = UsdGeom.Mesh(prim)
    pv_api = UsdGeom.PrimvarsAPI(prim)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get() or [], dtype=np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get() or [], dtype=np.int64)
    if counts.size == 0:
        return None
    points_attr = mesh.GetPointsAttr()
    scheme = mesh.GetSubdivisionSchemeAttr().Get()
    orientation = mesh.GetOrientationAttr().Get()

    normals_pv = pv_api.GetPrimvar("normals")
    if scheme != UsdGeom.Tokens.none:
        normals_attr, source = None, f"computed (subdivisionScheme {scheme})"
    elif normals_pv and normals_pv.HasAuthoredValue():
        normals_attr, source = normals_pv, "primvars:normals"
    elif mesh.GetNormalsAttr().HasAuthoredValue():
        normals_attr, source = mesh.GetNormalsAttr(), "normals"
    else:
        normals_attr, source = None, "computed (no normals authored)"

    geo_attrs = [points_attr, mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr()]
    if normals_attr is not None:
        geo_attrs.append(normals_attr if source == "normals" else normals_attr.GetAttr())
        if source == "primvars:normals" and normals_pv.IsIndexed():
            geo_attrs.append(normals_pv.GetIndicesAttr())
    geo_times = sorted(_attr_times(geo_attrs, time_range))
    times = _output_times(set(geo_times) | _xform_times(prim, time_range), extra_times, frames)
    codes = _codes(times)

    proto_key = str(prim.GetPrimInPrototype().GetPath()) if prim.IsInstanceProxy() else path
    geometry_key = proto_key if not geo_times else path

    def check_topology(n_points):
        if counts.sum() != indices.size:
            raise IblError(f"mesh {path}: faceVertexCounts sum to {counts.sum()} "
                           f"but faceVertexIndices has {indices.size} entries")
        if indices.size and (indices.min() < 0 or indices.max() >= n_points):
            raise IblError(f"mesh {path}: faceVertexIndices reference point {indices.max()} "
                           f"but the mesh has {n_points} points")
        if (counts < 3).any():
            raise IblError(f"mesh {path}: a face has fewer than 3 vertices")

    normal_indices = None
    interpolation = "vertex"
    n_points = 0
    # Time-varying geometry is evaluated at every output time; static geometry once.
    geo_codes = codes if geo_times else _codes([None])
    cached = geometry_cache.get(geometry_key)
    if cached is not None:
        n_points, interpolation, normal_indices, per_geo, per_pts = cached
    else:
        per_geo, per_pts = [], []
        for code in geo_codes:
            pts = np.asarray(points_attr.Get(code) or [], dtype=np.float64).reshape(-1, 3)
            n_points = len(pts)
            check_topology(n_points)
            if normals_attr is None:
                interpolation = "vertex"
                n = smooth_normals(pts, counts, indices)
                if orientation == UsdGeom.Tokens.leftHanded:
                    n = -n
            else:
                idx = None
                if source == "normals":
                    interpolation = str(mesh.GetNormalsInterpolation())
                else:
                    interpolation = str(normals_attr.GetInterpolation())
                    idx = normals_attr.GetIndices(code) if normals_attr.IsIndexed() else None
                raw = normals_attr.Get(code)
                n = np.asarray(raw if raw is not None else [], dtype=np.float64).reshape(-1, 3)
                need = element_count(interpolation, n_points, counts)
                if idx is not None:
                    normal_indices = np.asarray(idx, dtype=np.int64)
                    if normal_indices.size != need:
                        raise IblError(f"mesh {path}: {source} indices have {normal_indices.size} entries "
                                       f"but {interpolation} needs {need}")
                    if normal_indices.size and (normal_indices.min() < 0 or normal_indices.max() >= len(n)):
                        raise IblError(f"mesh {path}: {source} indices out of range (values: {len(n)})")
                elif len(n) != need:
                    raise IblError(f"mesh {path}: {source} has {len(n)} values "
                                   f"but {interpolation} interpolation needs {need}")
            per_geo.append(n)
            per_pts.append(pts)
        geometry_cache[geometry_key] = (n_points, interpolation, normal_indices, per_geo, per_pts)
    local_normals = per_geo if geo_times else per_geo * len(codes)
    local_points = per_pts if geo_times else per_pts * len(codes)

    albedo, albedo_interp, albedo_source, albedo_space, texture = _read_albedo(
        prim, path, n_points, counts, textures)
    roots = []
    p = prim
    while p and not p.IsPseudoRoot():
        if p.IsInstance():
            roots.append(str(p.GetPath()))
        p = p.GetParent()
    return MeshData(
        path=path, geometry_key=geometry_key, face_counts=counts, face_indices=indices,
        n_points=n_points, normals_interpolation=interpolation, normal_indices=normal_indices,
        normals_source=source, times=times, local_normals=local_normals, local_points=local_points,
        double_sided=bool(mesh.GetDoubleSidedAttr().Get()), orientation=str(orientation),
        l2w=[xcache.l2w(prim, c) for c in codes], albedo=albedo,
        albedo_interpolation=albedo_interp, albedo_source=albedo_source,
        albedo_color_space=albedo_space or "lin_rec709_scene",
        instance_roots=roots[::-1], albedo_texture=texture,
    )


def smooth_normals(points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unit; zero where a vertex touches no area).

    Each polygon is fanned from its first vertex; the unnormalised cross products
    (twice the triangle areas) are summed onto the vertices, right-handed winding.

    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.]])
    >>> smooth_normals(pts, np.array([3]), np.array([0, 1, 2])).tolist()[0]
    [0.0, 0.0, 1.0]
    """
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    face_of_tri = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    s = starts[face_of_tri]
    i0, i1, i2 = indices[s], indices[s + k], indices[s + k + 1]
    fn = np.cross(points[i1] - points[i0], points[i2] - points[i0])
    out = np.zeros_like(points)
    for corner in (i0, i1, i2):
        for c in range(3):
            out[:, c] += np.bincount(corner, weights=fn[:, c], minlength=len(points))
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)


def _input_value(shader, name, default=None):
    """Value of a shader input, following connections to material interface inputs."""
    from pxr import UsdShade

    inp = shader.GetInput(name)
    if not inp:
        return default
    attrs = inp.GetValueProducingAttributes()
    if attrs and UsdShade.Input.IsInput(attrs[0]):
        v = attrs[0].Get()
        return default if v is None else v
    return default


@lru_cache(maxsize=1)
def _temp_dir() -> Path:
    """The one directory (per process, removed at exit) for assets copied out of USDZ packages."""
    import atexit
    import shutil
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="ibl-usdz-"))
    atexit.register(shutil.rmtree, d, True)
    return d


def _cutout_threshold(surface, tex) -> float:
    """``opacityThreshold`` when ``surface``'s opacity comes from ``tex.outputs:a`` (an alpha
    cut-out, as on foliage cards); 0 otherwise (opacity is not a cut-out we render)."""
    from pxr import UsdShade

    threshold = float(_input_value(surface, "opacityThreshold", 0.0))
    inp = surface.GetInput("opacity")
    src = inp.GetValueProducingAttributes() if inp else []
    if threshold > 0 and src and UsdShade.Output.IsOutput(src[0]) and src[0].GetName() == "outputs:a" \
            and src[0].GetPrim().GetPath() == tex.GetPath():
        return threshold
    return 0.0


def _textured_albedo(tex, prim, path, n_points, counts, textures, cutout: float = 0.0):
    """ρ from a UsdUVTexture at the mesh's st primvar (interpolation of that primvar).

    ``sourceColorSpace``: ``raw`` as stored, ``sRGB`` decoded, ``auto`` (the fallback) as
    the file says, else sRGB for integer images and linear for float ones.
    """
    from pxr import Sdf, UsdGeom, UsdShade

    from stages import color, image_io, uv_texture

    asset = _input_value(tex, "file")
    if not isinstance(asset, Sdf.AssetPath) or not asset.path:
        return np.array(DEFAULT_ALBEDO), "constant", f"{tex.GetPath()} has no file (default 0.18)", None, None
    file = asset.resolvedPath
    if file and "[" in file:  # inside a USDZ package: copied out once per run
        file = str(image_io.localize(file, _temp_dir()))
    if not file or not Path(file).is_file():
        raise IblError(f"mesh {path}: albedo texture {asset.path!r} of {tex.GetPath()} not found")
    source_space = str(_input_value(tex, "sourceColorSpace", "auto"))
    key = (file, source_space, cutout > 0)
    if key not in textures:
        info = image_io.probe(file)
        pixels = image_io.read_pixels(file)
        if source_space == "raw":
            space = "raw"
        elif source_space == "sRGB":
            space = "srgb_rec709_scene"
        else:
            space = color.canonical(info.color_space) if info.color_space else (
                "srgb_rec709_scene" if info.integer else "lin_rec709_scene")
        rgb = color.decode_levels(pixels, space) if info.integer else color.decode_transfer(pixels, space)
        alpha = image_io.read_alpha(file) if cutout > 0 else None
        textures[key] = (rgb, color.linear_of(space), alpha)  # decoded: linear, same primaries
    image, space, alpha = textures[key]
    # st: the primvar a UsdPrimvarReader_float2 names, or the reader's fallback.
    st_inp = tex.GetInput("st")
    st_values, interp = None, "constant"
    src = st_inp.GetValueProducingAttributes() if st_inp else []
    fallback = (0.0, 0.0)
    if src and UsdShade.Output.IsOutput(src[0]):
        reader = UsdShade.Shader(src[0].GetPrim())
        varname = str(_input_value(reader, "varname", "st"))
        fallback = tuple(_input_value(reader, "fallback", (0.0, 0.0)))
        pv = UsdGeom.PrimvarsAPI(prim).FindPrimvarWithInheritance(varname)
        if pv and pv.HasValue():
            st_values = np.asarray(pv.ComputeFlattened(), dtype=np.float64).reshape(-1, 2)
            interp = str(pv.GetInterpolation())
            need = element_count(interp, n_points, counts)
            if interp != "constant" and len(st_values) != need:
                raise IblError(f"mesh {path}: primvars:{varname} has {len(st_values)} values "
                               f"but {interp} interpolation needs {need}")
    elif src and UsdShade.Input.IsInput(src[0]) and src[0].Get() is not None:
        fallback = tuple(src[0].Get())
    if st_values is None:
        st_values, interp = np.array([fallback], dtype=np.float64), "constant"
    texture = AlbedoTexture(
        image=np.ascontiguousarray(image[..., :3], dtype=np.float32), color_space=space, st=st_values,
        st_interpolation=interp, wrap_s=str(_input_value(tex, "wrapS", "repeat")),
        wrap_t=str(_input_value(tex, "wrapT", "repeat")), scale=tuple(_input_value(tex, "scale", (1, 1, 1, 1))),
        bias=tuple(_input_value(tex, "bias", (0, 0, 0, 0))),
        alpha=None if alpha is None else alpha.astype(np.float32), opacity_threshold=cutout if alpha is not None else 0.0)
    rho = uv_texture.sample(image, st_values, texture.wrap_s, texture.wrap_t, texture.scale, texture.bias)
    if interp == "constant" or len(rho) == 1:
        return rho[0], "constant", f"{tex.GetPath()} at st", space, None
    return rho, interp, f"{tex.GetPath()} ({Path(file).name}) at {interp} st", space, texture


def _read_albedo(prim, path, n_points, counts, textures=None):
    """ρ: bound UsdPreviewSurface diffuseColor (constant or a UsdUVTexture at st), else
    displayColor, else 0.18. Returns (ρ, interpolation, source, colour space, the
    :class:`AlbedoTexture` when ρ varies with a texture, else None)."""
    textures = {} if textures is None else textures
    from pxr import UsdGeom, UsdShade

    reason = None
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if material:
        shader, _, _ = material.ComputeSurfaceSource()
        if shader and shader.GetShaderId() == "UsdPreviewSurface":
            inp = shader.GetInput("diffuseColor")
            attrs = inp.GetValueProducingAttributes() if inp else []
            if not attrs:
                return np.array(DEFAULT_ALBEDO), "constant", f"{shader.GetPath()} diffuseColor fallback", None, None
            src = attrs[0]
            if UsdShade.Input.IsInput(src):
                return (np.array(src.Get(), dtype=np.float64), "constant",
                        f"{shader.GetPath()}.diffuseColor", authored_color_space(src), None)
            if UsdShade.Output.IsOutput(src):
                tex = UsdShade.Shader(src.GetPrim())
                if tex and tex.GetShaderId() == "UsdUVTexture" and src.GetName() == "outputs:rgb":
                    return _textured_albedo(tex, prim, path, n_points, counts, textures,
                                            _cutout_threshold(shader, tex))
                reason = f"diffuseColor of {shader.GetPath()} comes from {src.GetPath()}, which is not read"
            else:
                reason = f"diffuseColor of {shader.GetPath()} comes from {src.GetPath()}, which is not read"
        elif shader:
            reason = f"material {material.GetPath()} is not UsdPreviewSurface"
        else:
            reason = f"material {material.GetPath()} has no surface readable by usd-core"
    pv = UsdGeom.PrimvarsAPI(prim).FindPrimvarWithInheritance("displayColor")
    if pv and pv.HasValue():
        values = np.asarray(pv.ComputeFlattened() or [], dtype=np.float64).reshape(-1, 3)
        interp = str(pv.GetInterpolation())
        space = authored_color_space(pv.GetAttr())
        if interp == "constant" or len(values) == 1:
            if len(values) >= 1:
                return values[0], "constant", "displayColor" + (f" ({reason})" if reason else ""), space, None
        else:
            need = element_count(interp, n_points, counts)
            if len(values) != need:
                raise IblError(f"mesh {path}: primvars:displayColor has {len(values)} values "
                               f"but {interp} interpolation needs {need}")
            return values, interp, "displayColor" + (f" ({reason})" if reason else ""), space, None
    return np.array(DEFAULT_ALBEDO), "constant", "default 0.18" + (f" ({reason})" if reason else ""), None, None
