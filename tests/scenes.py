"""Builders for small test scenes (USD + EXR written into a temp dir)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from samples.make_samples import define_dome, define_mesh, new_stage, uv_sphere
from stages.images.io import write_exr


def sphere_scene(tmp: Path, L: np.ndarray | None, *, up_axis="Y", schema="DomeLight", dome_rotate=None,
                 mesh_rotate=None, n_lon=64, n_lat=32, albedo=(0.5, 0.5, 0.5), name="scene",
                 dome_attrs=None, with_dome=True, normals=True):
    """A unit sphere lit by a dome whose texture is ``L`` (None: untextured)."""
    from pxr import Gf

    tex = None
    if L is not None:
        write_exr(tmp / f"{name}.exr", L, finite_only=False)  # bad texels on purpose in some tests
        tex = f"./{name}.exr"
    path = tmp / f"{name}.usda"
    stage = new_stage(path, up_axis)
    mesh = define_mesh(stage, "/World/Sphere", uv_sphere(n_lon, n_lat), albedo=albedo, normals=normals)
    if mesh_rotate is not None:
        mesh.AddRotateXYZOp().Set(Gf.Vec3f(*mesh_rotate))
    if with_dome:
        dome = define_dome(stage, "/World/Dome", tex, schema=schema)
        if dome_rotate is not None:
            dome.AddRotateXYZOp().Set(Gf.Vec3f(*dome_rotate))
        for k, v in (dome_attrs or {}).items():
            dome.GetPrim().GetAttribute(k).Set(v)
    stage.GetRootLayer().Save()
    return path


def textured_quad_scene(tmp, png, *, source_space="sRGB", wrap="repeat", scale=None, bias=None, st=None,
                        opacity_threshold=None):
    """A unit quad [0, 1]² facing +Z with faceVarying st and a UsdUVTexture diffuseColor,
    under a constant white dome; ``opacity_threshold`` cuts out by the texture's alpha."""
    from pxr import Gf, Sdf, UsdGeom, UsdShade, Vt

    from samples.make_samples import define_dome, new_stage

    path = tmp / "quad.usda"
    stage = new_stage(path)
    mesh = UsdGeom.Mesh.Define(stage, "/World/Quad")
    mesh.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    mesh.CreateSubdivisionSchemeAttr("none")
    mesh.CreateNormalsAttr([(0, 0, 1)] * 4)
    mesh.SetNormalsInterpolation("vertex")
    st_pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, "faceVarying")
    st_pv.Set(Vt.Vec2fArray(st if st is not None else [(0.25, 0.25), (0.75, 0.25), (0.75, 0.75), (0.25, 0.75)]))
    mat = UsdShade.Material.Define(stage, "/World/Looks/M")
    surf = UsdShade.Shader.Define(stage, "/World/Looks/M/Surface")
    surf.CreateIdAttr("UsdPreviewSurface")
    reader = UsdShade.Shader.Define(stage, "/World/Looks/M/St")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
    tex = UsdShade.Shader.Define(stage, "/World/Looks/M/Tex")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(f"./{png.name}")
    tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(source_space)
    tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set(wrap)
    tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set(wrap)
    if scale is not None:
        tex.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*scale))
    if bias is not None:
        tex.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*bias))
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
    rgb = tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    if opacity_threshold is not None:
        a = tex.CreateOutput("a", Sdf.ValueTypeNames.Float)
        surf.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(a)
        surf.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(opacity_threshold)
    mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(mat)
    define_dome(stage, "/World/Dome", None)
    stage.GetRootLayer().Save()
    return path


def mtlx_quad_scene(tmp, document: str, material: str = "M", *, st=None, primvars: dict | None = None,
                    name: str = "look.mtlx", target: str = "/MaterialX/Materials", binding: str | None = None,
                    arc: str = "references") -> Path:
    """A unit quad facing +Z (faceVarying st at the texel centres of a 2x2 image unless
    ``st`` is given) under a constant white dome (E = π, so Lo = ρ), bound to ``material``
    of the MaterialX ``document`` written beside it and referenced as OpenChessSet does:
    ``def Scope "Looks" (references = @./look.mtlx@</MaterialX/Materials>)`` (``arc``: another
    list-op form, e.g. ``add references`` or ``prepend payload``)."""
    st = st if st is not None else [(0.25, 0.25), (0.75, 0.25), (0.75, 0.75), (0.25, 0.75)]
    (tmp / name).write_text(document)
    extra = "".join(
        f'        texCoord2f[] primvars:{k} = [{", ".join(f"({u}, {v})" for u, v in vals)}] (interpolation = "faceVarying")\n'
        for k, vals in (primvars or {}).items())
    path = tmp / "mtlx_quad.usda"
    path.write_text(f'''#usda 1.0
(
    upAxis = "Y"
)

def Xform "World"
{{
    def Mesh "Quad" (
        prepend apiSchemas = ["MaterialBindingAPI"]
    )
    {{
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
        normal3f[] normals = [(0, 0, 1), (0, 0, 1), (0, 0, 1), (0, 0, 1)] (interpolation = "vertex")
        uniform token subdivisionScheme = "none"
        texCoord2f[] primvars:st = [{", ".join(f"({u}, {v})" for u, v in st)}] (interpolation = "faceVarying")
{extra}        rel material:binding = <{binding or f"/World/Looks/{material}"}>
    }}

    def Scope "Looks" (
        {arc} = @./{name}@<{target}>
    )
    {{
    }}

    def DomeLight "Dome"
    {{
    }}
}}
''')
    return path


def define_probe(stage, path, texture, at, intensity=None, rotate_y=None):
    """An ``IblLightProbe`` at world position ``at`` with panorama ``texture`` (its world
    rotation about Y by ``rotate_y`` degrees orients it as a DomeLight's would)."""
    from pxr import Gf, Sdf, UsdGeom

    import schemas

    prim = stage.DefinePrim(path, schemas.PROBE_TYPE)
    prim.CreateAttribute("inputs:texture:file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(texture))
    UsdGeom.Xformable(prim).AddTranslateOp().Set(Gf.Vec3d(*at))
    if rotate_y is not None:
        UsdGeom.Xformable(prim).AddRotateYOp().Set(float(rotate_y))
    if intensity is not None:
        prim.CreateAttribute("inputs:intensity", Sdf.ValueTypeNames.Float).Set(intensity)
    return prim
