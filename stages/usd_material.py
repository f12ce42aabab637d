"""Reading a mesh's diffuse albedo from its bound material (UsdPreviewSurface) or displayColor.

ρ is the bound UsdPreviewSurface's ``diffuseColor`` (a constant, or a ``UsdUVTexture``
sampled at the mesh's st), else ``displayColor`` (with inheritance), else 0.18
(docs/conventions.md, "Materials").
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages import usd_read
from stages.common.errors import IblError
from stages.geometry import element_count

DEFAULT_ALBEDO = (0.18, 0.18, 0.18)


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


def cutout_threshold(surface, tex) -> float:
    """``opacityThreshold`` when ``surface``'s opacity comes from ``tex.outputs:a`` (an alpha
    cut-out, as on foliage cards); 0 otherwise (opacity is not a cut-out we render)."""
    from pxr import UsdShade

    threshold = float(usd_read.input_value(surface, "opacityThreshold", 0.0))
    inp = surface.GetInput("opacity")
    src = inp.GetValueProducingAttributes() if inp else []
    if threshold > 0 and src and UsdShade.Output.IsOutput(src[0]) and src[0].GetName() == "outputs:a" \
            and src[0].GetPrim().GetPath() == tex.GetPath():
        return threshold
    return 0.0


def textured_albedo(tex, prim, path, n_points, counts, textures, cutout: float = 0.0):
    """ρ from a UsdUVTexture at the mesh's st primvar (interpolation of that primvar).

    ``sourceColorSpace``: ``raw`` as stored, ``sRGB`` decoded, ``auto`` (the fallback) as
    the file says, else sRGB for integer images and linear for float ones.
    """
    from pxr import Sdf, UsdGeom, UsdShade

    from stages import color, image_io, uv_texture

    asset = usd_read.input_value(tex, "file")
    if not isinstance(asset, Sdf.AssetPath) or not asset.path:
        return np.array(DEFAULT_ALBEDO), "constant", f"{tex.GetPath()} has no file (default 0.18)", None, None
    file = asset.resolvedPath
    if file and "[" in file:  # inside a USDZ package: copied out once per run
        file = str(image_io.localize(file, usd_read.temp_dir()))
    if not file or not Path(file).is_file():
        raise IblError(f"mesh {path}: albedo texture {asset.path!r} of {tex.GetPath()} not found")
    source_space = str(usd_read.input_value(tex, "sourceColorSpace", "auto"))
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
        varname = str(usd_read.input_value(reader, "varname", "st"))
        fallback = tuple(usd_read.input_value(reader, "fallback", (0.0, 0.0)))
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
        st_interpolation=interp, wrap_s=str(usd_read.input_value(tex, "wrapS", "repeat")),
        wrap_t=str(usd_read.input_value(tex, "wrapT", "repeat")), scale=tuple(usd_read.input_value(tex, "scale", (1, 1, 1, 1))),
        bias=tuple(usd_read.input_value(tex, "bias", (0, 0, 0, 0))),
        alpha=None if alpha is None else alpha.astype(np.float32), opacity_threshold=cutout if alpha is not None else 0.0)
    rho = uv_texture.sample(image, st_values, texture.wrap_s, texture.wrap_t, texture.scale, texture.bias)
    if interp == "constant" or len(rho) == 1:
        return rho[0], "constant", f"{tex.GetPath()} at st", space, None
    return rho, interp, f"{tex.GetPath()} ({Path(file).name}) at {interp} st", space, texture


def read_albedo(prim, path, n_points, counts, textures=None):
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
                        f"{shader.GetPath()}.diffuseColor", usd_read.authored_color_space(src), None)
            if UsdShade.Output.IsOutput(src):
                tex = UsdShade.Shader(src.GetPrim())
                if tex and tex.GetShaderId() == "UsdUVTexture" and src.GetName() == "outputs:rgb":
                    return textured_albedo(tex, prim, path, n_points, counts, textures,
                                            cutout_threshold(shader, tex))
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
        space = usd_read.authored_color_space(pv.GetAttr())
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
