"""Scene stage: a USD stage -> plain data (meshes, domes, cameras, stage metadata).

Product ``scene``: a :class:`SceneData`. With ``--env HDR`` every dome's texture is
replaced by the HDR (lat-long), or, in a scene without a dome, a ``DomeLight_1`` is
authored for it; the edits travel in ``SceneData.dome_edits`` to the write stage.

Everything later stages need is read here, once, into dataclasses and numpy arrays; no
later stage touches USD until the write stage authors the output layer.

Conventions (docs/conventions.md, \"USD\"): ``primvars:normals`` beats ``normals``; meshes
with a subdivision scheme (the fallback is catmullClark) get computed smooth normals;
``displayColor`` is found with inheritance; instance proxies are traversed and reported
so the write stage can de-instance them; PointInstancer prototypes are pruned and
listed as skipped, or, with ``expand_instancers``, expanded into ordinary meshes
(:mod:`stages.usd.instancers`) that are lit like any other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import schemas
from stages.common.errors import IblError
from stages.geometry.mesh import element_count, repair_normals, smooth_normals
from stages.usd import read as usd_read
from stages.usd.gprims import GPRIM_TYPES

STAGE_METADATA_KEYS = ("upAxis", "metersPerUnit", "timeCodesPerSecond", "framesPerSecond",
                       "startTimeCode", "endTimeCode", "defaultPrim")


@dataclass(eq=False)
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
    specular: list[float] = field(default_factory=lambda: [1.0])
    authored_by_us: bool = False
    texture_color_space: str | None = None  # colorSpace authored on inputs:texture:file
    color_space: str | None = None  # colorSpace authored on inputs:color
    warnings: list[str] = field(default_factory=list)  # what check_dome_inputs noticed
    visible: bool = True  # an invisible dome lights but is not drawn as a render's background


@dataclass(eq=False)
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
    local_points: list = field(default_factory=list)  # (n_points, 3) per time, for rendering
    double_sided: bool = False
    orientation: str = "rightHanded"  # winding of the faces (UsdGeomMesh orientation)
    instance_roots: list[str] = field(default_factory=list)
    gprim: str | None = None  # the implicit type (Sphere, ...) this mesh tessellates; None for a Mesh
    repaired_normals: int = 0  # zero-length normals given their face's geometric normal
    zero_normals: int = 0  # zero-length normals whose faces have no area either (E = 0; no surface)


def _conform_policy(stage) -> str:
    """The stage's render settings' ``aspectRatioConformPolicy`` (the settings its
    ``renderSettingsPrimPath`` metadata names), else the schema's fallback ``expandAperture``."""
    from pxr import UsdRender

    settings = UsdRender.Settings.GetStageRenderSettings(stage)
    if settings:
        value = settings.GetAspectRatioConformPolicyAttr().Get()
        if value:
            return str(value)
    return "expandAperture"


@dataclass(eq=False)
class CameraData:
    """A USD camera at the default time: local-to-world (row vectors) and its lens (scene units)."""

    path: str
    l2w: np.ndarray
    focal_length: float
    horizontal_aperture: float
    vertical_aperture: float
    clipping: tuple[float, float]
    l2w_at: dict = field(default_factory=dict)  # local-to-world at each requested sample time
    #: How an image of another aspect than the aperture's frames it: the stage's render
    #: settings' ``aspectRatioConformPolicy`` (UsdRender; fallback ``expandAperture``).
    conform: str = "expandAperture"

    def l2w_for(self, time) -> np.ndarray:
        """Local-to-world at ``time`` (None: the default time)."""
        return self.l2w if time is None else self.l2w_at.get(time, self.l2w)


@dataclass(eq=False)
class SceneData:
    """Plain data read from one USD stage."""

    path: str
    metadata: dict
    up_axis: str
    time_range: tuple[float, float] | None
    domes: list[DomeData]
    meshes: list[MeshData]
    skipped: list[tuple[str, str]]
    expanded: list[tuple[str, str]] = field(default_factory=list)
    expansion_layer: str | None = None  # USDA text the write stage copies into the output
    camera_data: list[CameraData] = field(default_factory=list)
    tessellated: list[tuple[str, str]] = field(default_factory=list)  # (path, what) per implicit gprim
    dome_edits: list[DomeEdit] = field(default_factory=list)  # what --env changed, for the output layer
    diagnostics: list[str] = field(default_factory=list)  # what USD said while composing and reading
    inputs: list[str] = field(default_factory=list)  # every file read: layers and dome textures
    usd_stage: object = field(default=None, repr=False)  # the composed stage, for the materials stage
    mtlx_arcs: int = 0  # USD's warnings about .mtlx arcs it cannot compose (the materials stage reads them)
    warnings: list[str] = field(default_factory=list)  # what reading noticed (meshes left out, ...)
    #: ``IblLightProbe`` prims (docs/probes.md): a dome's inputs each, ``schema`` "IblLightProbe",
    #: pole axis Y (identity = a DomeLight's default orientation); positions are ``l2w[k][3, :3]``.
    probes: list[DomeData] = field(default_factory=list)


class SkipPrim(Exception):
    """A prim that cannot be lit: listed as skipped with the reason (and warned about)."""


@dataclass(frozen=True)
class DomeEdit:
    """What the output layer says about a dome: a new DomeLight_1, or a texture override."""

    path: str
    texture: str
    define: bool  # True: author `def DomeLight_1`; False: `over` with a new texture


def read_scene(path: str | Path, expand_instancers: bool = False, sample_times=()) -> SceneData:
    """Read ``path`` into :class:`SceneData` (USD -> plain data).

    USD's own diagnostics (composition warnings, ...) are captured, not streamed, into
    ``SceneData.diagnostics``; a composition cycle, and any error USD raises while a prim
    is read, is an IblError naming the file (and the prim).

    ``sample_times`` (render frames) are added to the output times of everything that
    changes over time, and cameras are evaluated at each of them. Implicit gprims are
    tessellated (:mod:`stages.usd.gprims`) into meshes marked with their type.

    With ``expand_instancers``, PointInstancers are expanded (in the stage's session
    layer, never in the input) into per-instance meshes, which are then read like any
    other mesh; ``SceneData.expansion_layer`` carries that layer for the output.

    Raises
    ------
    IblError
        For an unreadable file or a mesh whose primvars do not match its topology.
    """
    from pxr import Tf

    where = {"prim": None}
    with usd_read.usd_diagnostics() as diagnostics:
        stage = usd_read.open_stage(path)
        usd_read.check_composition(stage, path)
        try:
            scene = _read_stage(stage, path, expand_instancers, sample_times, where)
        except Tf.ErrorException as exc:
            at = f" at {where['prim']}" if where["prim"] else ""
            raise IblError(f"{path}: USD could not read the scene{at}: {usd_read.tf_message(exc)}") from None
        except (TypeError, ValueError, KeyError, IndexError, OverflowError) as exc:
            # An attribute of the wrong type or shape (a fuzzed or hand-edited file): USD
            # returns what it parsed, and it does not convert to what the schema says.
            at = f" at {where['prim']}" if where["prim"] else ""
            raise IblError(f"{path}: a malformed value{at} ({type(exc).__name__}: {str(exc)[:160]})") from None
    scene.diagnostics = list(diagnostics)
    return scene


def _read_stage(stage, path, expand_instancers: bool, sample_times, where: dict) -> SceneData:
    from pxr import Usd, UsdGeom

    md = {}
    for key in STAGE_METADATA_KEYS:
        if stage.HasAuthoredMetadata(key):
            md[key] = stage.GetMetadata(key)
    up_axis = UsdGeom.GetStageUpAxis(stage)
    time_range = (stage.GetStartTimeCode(), stage.GetEndTimeCode()) if stage.HasAuthoredTimeCodeRange() else None

    xcache = usd_read.XformCaches()
    domes: list[DomeData] = []
    meshes: list[MeshData] = []
    camera_data: list[CameraData] = []
    skipped: list[tuple[str, str]] = []
    geometry_cache: dict = {}
    expansion = None
    if expand_instancers:
        from stages.usd.instancers import expand_point_instancers

        instancers = [p for p in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate))
                      if p.IsA(UsdGeom.PointInstancer)]
        if instancers:
            expansion = expand_point_instancers(stage, instancers, time_range)
            skipped.extend(expansion.skipped)
            stage.GetSessionLayer().ImportFromString(expansion.layer_text)
    done = {p for p, _ in expansion.expanded} | {p for p, _ in expansion.skipped} if expansion else set()

    dome_prims, mesh_prims, probe_prims = [], [], []
    it = iter(Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)))
    for prim in it:
        where["prim"] = prim.GetPath()
        type_name = prim.GetTypeName()
        if prim.IsInFamily("DomeLight", 0, Usd.SchemaRegistry.VersionPolicy.GreaterThanOrEqual):
            # An invisible dome still lights, as Storm renders it (OpenUSD #1131): it is only
            # not drawn as the background (docs/conventions.md, "Invisible domes").
            dome_prims.append(prim)
        elif type_name == schemas.PROBE_TYPE:
            if UsdGeom.Imageable(prim).ComputeVisibility() == UsdGeom.Tokens.invisible:
                skipped.append((str(prim.GetPath()), "light probe is invisible (off)"))
            else:
                probe_prims.append(prim)
        elif prim.IsA(UsdGeom.PointInstancer):
            if str(prim.GetPath()) not in done:
                n = len(UsdGeom.PointInstancer(prim).GetProtoIndicesAttr().Get() or [])
                skipped.append((str(prim.GetPath()),
                                f"PointInstancer with {n} instances: not lit (pass --expand-instancers)"))
            it.PruneChildren()
        elif prim.IsA(UsdGeom.Camera):
            cam = UsdGeom.Camera(prim)
            code = Usd.TimeCode.Default()
            clip = cam.GetClippingRangeAttr().Get(code)
            camera_data.append(CameraData(
                str(prim.GetPath()), xcache.l2w(prim, code), float(cam.GetFocalLengthAttr().Get(code)),
                float(cam.GetHorizontalApertureAttr().Get(code)), float(cam.GetVerticalApertureAttr().Get(code)),
                (float(clip[0]), float(clip[1])),
                {t: xcache.l2w(prim, c) for t, c in zip(sample_times, usd_read.codes(list(sample_times)))}))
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
    for prim in dome_prims + probe_prims:
        dome_times |= _dome_times(prim, time_range)
    frames = set(sample_times)
    if dome_times and frames:
        dome_times |= frames
    tessellated, warnings = [], []
    for prim in mesh_prims:
        where["prim"] = prim.GetPath()
        if prim.GetTypeName() in GPRIM_TYPES:
            try:
                mesh = _read_gprim(prim, time_range, dome_times, frames, xcache)
            except ValueError as exc:
                skipped.append((str(prim.GetPath()), str(exc)))
                continue
            tessellated.append((mesh.path, f"implicit {mesh.gprim} tessellated to {len(mesh.face_counts)} face(s): "
                                           "lit and rendered; nothing written (it has no vertices for primvars)"))
        else:
            try:
                mesh = _read_mesh(prim, time_range, dome_times, frames, xcache, geometry_cache)
            except SkipPrim as exc:
                skipped.append((str(prim.GetPath()), str(exc)))
                warnings.append(f"mesh {prim.GetPath()}: {exc}")
                continue
        if mesh is None:
            skipped.append((str(prim.GetPath()), "mesh has no faces"))
        else:
            meshes.append(mesh)
    all_times = set(dome_times)
    for m in meshes:
        all_times.update(t for t in m.times if t is not None)
    dome_eval_times = [None] + sorted(all_times)
    domes = []
    for prim in dome_prims:
        where["prim"] = prim.GetPath()
        domes.append(_read_dome(prim, up_axis, dome_eval_times, xcache))
    probes = []
    for prim in probe_prims:
        where["prim"] = prim.GetPath()
        probes.append(_read_dome(prim, up_axis, dome_eval_times, xcache))
    where["prim"] = None
    policy = _conform_policy(stage)
    for c in camera_data:
        c.conform = policy
    return SceneData(
        path=str(Path(path).resolve()), metadata=md, up_axis=str(up_axis), time_range=time_range,
        domes=domes, meshes=meshes, skipped=skipped,
        expanded=expansion.expanded if expansion else [],
        expansion_layer=expansion.layer_text if expansion and expansion.expanded else None,
        camera_data=camera_data, tessellated=tessellated, warnings=warnings,
        inputs=sorted({lyr.realPath for lyr in stage.GetUsedLayers() if lyr.realPath}
                      | {d.texture for d in domes + probes if d.texture}),
        usd_stage=stage, probes=probes,
    )


#: A probe's inputs where its prim does not author them and USD knows no fallback (the
#: schema unregistered): the schema's own fallbacks (schemas/usd/schema.usda).
PROBE_FALLBACKS = {"intensity": 1.0, "exposure": 0.0, "color": (1.0, 1.0, 1.0), "enable_color_temperature": False,
                   "color_temperature": 6500.0, "diffuse": 1.0, "specular": 1.0}


def _dome_inputs(prim) -> dict:
    from pxr import UsdLux

    if prim.GetTypeName() == schemas.PROBE_TYPE:  # the dome's names, without LightAPI's diffuse and specular
        names = {"intensity": "inputs:intensity", "exposure": "inputs:exposure", "color": "inputs:color",
                 "enable_color_temperature": "inputs:enableColorTemperature",
                 "color_temperature": "inputs:colorTemperature"}
        return {k: prim.GetAttribute(a) for k, a in names.items()}
    light = UsdLux.LightAPI(prim)
    return {
        "intensity": light.GetIntensityAttr(),
        "exposure": light.GetExposureAttr(),
        "color": light.GetColorAttr(),
        "enable_color_temperature": light.GetEnableColorTemperatureAttr(),
        "color_temperature": light.GetColorTemperatureAttr(),
        "diffuse": light.GetDiffuseAttr(),
        "specular": light.GetSpecularAttr(),
    }


def _dome_times(prim, time_range) -> set[float]:
    """Times at which a dome's frame or inputs change."""
    return usd_read.xform_times(prim, time_range) | usd_read.attr_times(_dome_inputs(prim).values(), time_range)

def _read_dome(prim, up_axis, times, xcache) -> DomeData:
    from pxr import Sdf

    schema = str(prim.GetTypeName()) or "DomeLight"
    what = "light probe" if schema == schemas.PROBE_TYPE else "dome"
    tex_attr = prim.GetAttribute("inputs:texture:file")
    fmt_attr = prim.GetAttribute("inputs:texture:format")
    pole_attr = prim.GetAttribute("poleAxis")
    pole = pole_attr.Get() if pole_attr and pole_attr.IsValid() and pole_attr.HasValue() else "scene"
    if schema == "DomeLight_1":
        pole_axis = "Z" if (pole == "Z" or (pole == "scene" and str(up_axis) == "Z")) else "Y"
    else:
        pole_axis = "Y"  # the legacy DomeLight never applies an offset (docs/conventions.md, "Dome orientation")
    texture = None
    if tex_attr and tex_attr.HasAuthoredValue():
        asset = tex_attr.Get()
        if isinstance(asset, Sdf.AssetPath) and asset.path:
            texture = asset.resolvedPath
            if texture and "[" in texture:
                from stages.images.io import localize

                texture = str(localize(texture, usd_read.temp_dir()))
            if not texture or not Path(texture).is_file():
                raise IblError(f"{what} {prim.GetPath()}: texture {asset.path!r} not found")
    inputs = _dome_inputs(prim)
    codes = usd_read.codes(times)
    values = {k: [a.Get(c) if a else None for c in codes] for k, a in inputs.items()}
    for k in PROBE_FALLBACKS:
        values[k] = [PROBE_FALLBACKS[k] if v is None else v for v in values.get(k, [None] * len(codes))]
    warnings = check_dome_inputs(str(prim.GetPath()), values, times, what)
    from pxr import UsdGeom

    visible = UsdGeom.Imageable(prim).ComputeVisibility() != UsdGeom.Tokens.invisible
    l2w = [xcache.l2w(prim, c) for c in codes]
    for k, m in enumerate(l2w):
        if not np.isfinite(np.asarray(m, dtype=np.float64)).all():
            at = "" if times[k] is None else f" at time {times[k]:g}"
            raise IblError(f"{what} {prim.GetPath()}: its transform{at} is not finite (NaN or infinite); "
                           f"it orients{' and places' if what != 'dome' else ''} the panorama")
    return DomeData(
        path=str(prim.GetPath()),
        schema=schema,
        texture=texture,
        texture_format=str(fmt_attr.Get()) if fmt_attr and fmt_attr.HasValue() else "automatic",
        pole_axis=pole_axis,
        times=list(times),
        l2w=l2w,
        intensity=[float(v) for v in values["intensity"]],
        exposure=[float(v) for v in values["exposure"]],
        color=[np.array(v, dtype=np.float64) for v in values["color"]],
        enable_color_temperature=[bool(v) for v in values["enable_color_temperature"]],
        color_temperature=[float(v) for v in values["color_temperature"]],
        diffuse=[float(v) for v in values["diffuse"]],
        specular=[float(v) for v in values["specular"]],
        texture_color_space=usd_read.authored_color_space(tex_attr),
        color_space=usd_read.authored_color_space(inputs["color"]),
        warnings=warnings, visible=visible,
    )


#: UsdLux's blackbody table spans this range (K); BlackbodyTemperatureAsRgb clamps to it.
BLACKBODY_RANGE = (1000.0, 10000.0)
_ATTR = {"intensity": "inputs:intensity", "exposure": "inputs:exposure", "color": "inputs:color",
         "color_temperature": "inputs:colorTemperature", "diffuse": "inputs:diffuse", "specular": "inputs:specular"}


def check_dome_inputs(path: str, values: dict, times: list, what: str = "dome") -> list[str]:
    """Refuse dome inputs no renderer can mean, before any library sees them: NaN or
    infinite values anywhere, a negative intensity, colour or diffuse, a colour
    temperature <= 0 where it is enabled (UsdLux would crash on NaN and silently map
    nonsense). Returns warnings: temperatures outside :data:`BLACKBODY_RANGE`, which are
    clamped to it as UsdLux does."""
    warnings = []

    def at(k):
        return "" if times[k] is None else f" at time {times[k]:g}"

    for name in ("intensity", "exposure", "color", "diffuse", "specular", "color_temperature"):
        for k, v in enumerate(values[name]):
            if name == "color_temperature" and not values["enable_color_temperature"][k]:
                continue
            a = np.asarray(v if v is not None else np.nan, dtype=np.float64)
            if not np.isfinite(a).all():
                raise IblError(f"{what} {path}: {_ATTR[name]} = {v}{at(k)} is not finite")
            if name in ("intensity", "color", "diffuse", "specular") and (a < 0).any():
                raise IblError(f"{what} {path}: {_ATTR[name]} = {v}{at(k)} is negative; a dome cannot emit "
                               "negative light")
            if name == "color_temperature":
                if a <= 0:
                    raise IblError(f"{what} {path}: {_ATTR[name]} = {v}{at(k)} K is not a temperature")
                lo, hi = BLACKBODY_RANGE
                if not lo <= a <= hi:
                    w = (f"{what} {path}: {_ATTR[name]} = {float(a):g} K is outside UsdLux's {lo:g}-{hi:g} K; "
                         f"clamped as renderers do")
                    if w not in warnings:
                        warnings.append(w)
    return warnings

def _output_times(own_times: set, extra_times: set, frames: set) -> list:
    """A mesh's output times: its own samples and the domes', plus the render frames when
    anything it depends on changes over time; ``[None]`` (the default time) otherwise."""
    times = set(own_times) | set(extra_times)
    if times:
        times |= frames
    return sorted(times) or [None]


def _read_gprim(prim, time_range, extra_times, frames, xcache) -> MeshData:
    """An implicit gprim, tessellated at each output time (:mod:`stages.usd.gprims`)."""
    from pxr import UsdGeom

    from stages.usd import gprims

    type_name = prim.GetTypeName()
    path = str(prim.GetPath())
    attrs = [prim.GetAttribute(a) for a in gprims.SHAPE_ATTRS[type_name]]
    geo_times = usd_read.attr_times(attrs, time_range)
    times = _output_times(geo_times | usd_read.xform_times(prim, time_range), extra_times, frames)
    codes = usd_read.codes(times)
    shapes = []
    for code in (codes if geo_times else codes[:1]):
        values = {a.GetName(): a.Get(code) for a in attrs if a.IsValid() and a.Get(code) is not None}
        shapes.append(gprims.tessellate(type_name, values))
    if not geo_times:
        shapes = shapes * len(codes)
    t0 = shapes[0]
    gprim = UsdGeom.Gprim(prim)
    return MeshData(
        path=path, geometry_key=path, face_counts=t0.face_counts, face_indices=t0.face_indices,
        n_points=len(t0.points), normals_interpolation="vertex", normal_indices=None,
        normals_source=f"analytic ({type_name})", times=times, local_normals=[t.normals for t in shapes],
        local_points=[t.points for t in shapes], double_sided=bool(gprim.GetDoubleSidedAttr().Get()),
        orientation=str(gprim.GetOrientationAttr().Get()), l2w=[xcache.l2w(prim, c) for c in codes],
        gprim=type_name,
    )


def _spec_key(attrs, path: str) -> str:
    """A key shared by meshes whose static geometry comes from the same authored opinions:
    the layer and path of the strongest spec of each geometry attribute (a referenced
    asset's mesh, used many times: OpenChessSet's pawns, expanded instancers). Value
    resolution takes the strongest opinion, so equal keys mean equal values; an attribute
    without one falls back to the prim's own path (no sharing)."""
    parts = []
    for attr in attrs:
        stack = attr.GetPropertyStack()
        if not stack:
            return path
        parts.append(f"{stack[0].layer.identifier}<{stack[0].path}>")
    return "|".join(parts)


def _read_mesh(prim, time_range, extra_times, frames, xcache, geometry_cache) -> MeshData | None:
    from pxr import UsdGeom

    path = str(prim.GetPath())
    mesh = UsdGeom.Mesh(prim)
    pv_api = UsdGeom.PrimvarsAPI(prim)
    counts = usd_read.array(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
    indices = usd_read.array(mesh.GetFaceVertexIndicesAttr().Get(), np.int64)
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
    geo_times = sorted(usd_read.attr_times(geo_attrs, time_range))
    times = _output_times(set(geo_times) | usd_read.xform_times(prim, time_range), extra_times, frames)
    codes = usd_read.codes(times)

    proto_key = str(prim.GetPrimInPrototype().GetPath()) if prim.IsInstanceProxy() else \
        _spec_key(geo_attrs, path) + f"|{orientation}|{scheme}"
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
    repaired = unfixable = 0
    # Time-varying geometry is evaluated at every output time; static geometry once.
    geo_codes = codes if geo_times else usd_read.codes([None])
    cached = geometry_cache.get(geometry_key)
    if cached is not None:
        n_points, interpolation, normal_indices, per_geo, per_pts, repaired, unfixable = cached
    else:
        per_geo, per_pts = [], []
        for code in geo_codes:
            pts = usd_read.array(points_attr.Get(code), np.float64).reshape(-1, 3)
            n_points = len(pts)
            check_topology(n_points)
            nonfinite = ~np.isfinite(pts).all(axis=1)
            if nonfinite.any():
                raise SkipPrim(f"{int(nonfinite.sum())} of its {n_points} points are NaN or infinite (the first "
                               f"is point {int(np.argmax(nonfinite))}): not lit")
            if normals_attr is None:
                interpolation = "vertex"
                n = smooth_normals(pts, counts, indices)
                if orientation == UsdGeom.Tokens.leftHanded:
                    n = -n
                n, _, fixed, zero = repair_normals(n, None, "vertex", pts, counts, indices,
                                                   orientation == UsdGeom.Tokens.leftHanded)
                repaired = max(repaired, fixed)
                unfixable = max(unfixable, zero)
            else:
                idx = None
                if source == "normals":
                    interpolation = str(mesh.GetNormalsInterpolation())
                else:
                    interpolation = str(normals_attr.GetInterpolation())
                    idx = normals_attr.GetIndices(code) if normals_attr.IsIndexed() else None
                raw = normals_attr.Get(code)
                n = usd_read.array(raw, np.float64).reshape(-1, 3)
                need = element_count(interpolation, n_points, counts)
                if idx is not None:
                    normal_indices = usd_read.array(idx, np.int64)
                    if normal_indices.size != need:
                        raise IblError(f"mesh {path}: {source} indices have {normal_indices.size} entries "
                                       f"but {interpolation} needs {need}")
                    if normal_indices.size and (normal_indices.min() < 0 or normal_indices.max() >= len(n)):
                        raise IblError(f"mesh {path}: {source} indices out of range (values: {len(n)})")
                elif len(n) != need:
                    raise IblError(f"mesh {path}: {source} has {len(n)} values "
                                   f"but {interpolation} interpolation needs {need}")
                n, normal_indices, fixed, zero = repair_normals(n, normal_indices, interpolation, pts, counts,
                                                                indices, orientation == UsdGeom.Tokens.leftHanded)
                repaired = max(repaired, fixed)
                unfixable = max(unfixable, zero)
            per_geo.append(n)
            per_pts.append(pts)
        geometry_cache[geometry_key] = (n_points, interpolation, normal_indices, per_geo, per_pts, repaired, unfixable)
    local_normals = per_geo if geo_times else per_geo * len(codes)
    local_points = per_pts if geo_times else per_pts * len(codes)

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
        l2w=[xcache.l2w(prim, c) for c in codes],
        instance_roots=roots[::-1], repaired_normals=repaired,
        zero_normals=unfixable,
    )



def authored_dome(scene: SceneData, env: Path) -> DomeData:
    """The DomeLight_1 that ``--env`` authors in a scene without a dome, at every output time."""
    import schemas

    times = [None] + sorted({t for m in scene.meshes for t in m.times if t is not None})
    n = len(times)
    return DomeData(
        path=schemas.AUTHORED_DOME_PATH, schema="DomeLight_1", texture=str(Path(env).resolve()),
        texture_format="latlong", pole_axis="Z" if scene.up_axis == "Z" else "Y", times=times,
        l2w=[np.eye(4)] * n, intensity=[1.0] * n, exposure=[0.0] * n, color=[np.ones(3)] * n,
        enable_color_temperature=[False] * n, color_temperature=[6500.0] * n, diffuse=[1.0] * n, specular=[1.0] * n,
        authored_by_us=True,
    )


def apply_env(scene: SceneData, env: Path | None) -> SceneData:
    """``--env``: override every dome's texture with ``env``, or author a dome for it."""
    if env is None:
        return scene
    if scene.domes:
        for d in scene.domes:
            d.texture = str(Path(env).resolve())
            d.texture_format = "latlong"
            scene.dome_edits.append(DomeEdit(d.path, d.texture, define=False))
    else:
        scene.domes.append(authored_dome(scene, env))
        scene.dome_edits.append(DomeEdit(scene.domes[0].path, scene.domes[0].texture, define=True))
    return scene


def load_scene(path, env, expand_instancers: bool, frames, ctx) -> SceneData:
    """The scene stage's product: the scene read (:func:`read_scene`), its diagnostics and
    warnings told to ``ctx``, ``--env`` applied; an IblError when nothing lights it."""
    if env is not None and not Path(env).is_file():
        raise IblError(f"{env}: --env " + ("is a directory, not an image" if Path(env).is_dir()
                                            else "file not found"))
    scene = read_scene(path, expand_instancers, frames)
    ctx.reads(*scene.inputs)
    # usd-core cannot compose .mtlx arcs: the materials stage reads them and says so.
    mtlx = [d for d in scene.diagnostics if ".mtlx" in d and ("Cannot determine file format" in d
                                                              or "Could not open asset" in d)]
    scene.mtlx_arcs = len(mtlx)
    summary = usd_read.summarise([d for d in scene.diagnostics if d not in mtlx], f"composing {path}")
    if summary:
        ctx.warn(summary)
    for w in scene.warnings + [w for d in scene.domes for w in d.warnings]:
        ctx.warn(w)
    for d in scene.domes:
        if not d.visible:
            ctx.note(f"dome {d.path} is invisible: it lights the scene (as Storm renders it) but a render draws no "
                     "background for it")
    for m in scene.meshes:
        if m.repaired_normals or m.zero_normals:
            parts = [f"{m.repaired_normals} replaced by their face's geometric normal"] if m.repaired_normals else []
            if m.zero_normals:
                parts.append(f"{m.zero_normals} only on faces of zero area (E = 0; they cover no surface)")
            ctx.warn(f"mesh {m.path}: {m.repaired_normals + m.zero_normals} zero-length normal(s): "
                     + ", ".join(parts))
    scene = apply_env(scene, env)
    if not scene.domes:
        raise IblError(f"{path}: scene has no DomeLight or DomeLight_1; pass --env HDR to light it")
    return scene
