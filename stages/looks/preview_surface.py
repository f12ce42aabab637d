"""UsdPreviewSurface networks in USD, read into a :class:`~stages.looks.graph.Surface`.

Every input of the surface (diffuseColor, metallic, roughness, specularColor,
useSpecularWorkflow, ior, clearcoat, clearcoatRoughness, opacity, opacityThreshold,
normal) is a constant — its own value or the material interface's, through
``GetValueProducingAttributes`` — or a ``UsdUVTexture`` output (r, g, b, a or rgb) at the
texture coordinates a ``UsdPrimvarReader_float2`` names (with its fallback), with
``wrapS/T``, ``scale``, ``bias`` and ``sourceColorSpace`` (raw, sRGB, auto: as the file
says, else sRGB for integer images, linear for float ones). The diffuse albedo is
``diffuseColor · (1 − metallic)`` in the metalness workflow and ``diffuseColor`` in the
specular one (docs/conventions.md, "Materials"); an ``opacity`` wired to the albedo
texture's ``a`` with ``opacityThreshold > 0`` is an alpha cut-out.

References
----------
OpenUSD, *UsdPreviewSurface Specification* (``docs/spec_usdpreviewsurface.rst``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.common.errors import IblError
from stages.images import color
from stages.looks.graph import Const, Field, Images, Surface, combine, image_field, scaled
from stages.usd import read as usd_read

DEFAULT_ALBEDO = (0.18, 0.18, 0.18)

#: UsdPreviewSurface input -> (our canonical name, channels).
PREVIEW_INPUTS = {
    "diffuseColor": ("base_color", 3), "metallic": ("metallic", 1), "roughness": ("roughness", 1),
    "specularColor": ("specular_color", 3), "useSpecularWorkflow": ("use_specular_workflow", 1),
    "ior": ("ior", 1), "clearcoat": ("clearcoat", 1), "clearcoatRoughness": ("clearcoat_roughness", 1),
    "opacity": ("opacity", 1),
}
#: The spec's fallbacks where they differ from ours (specularColor is black there).
PREVIEW_DEFAULTS = {"specular_color": (0.0, 0.0, 0.0)}
_OUTPUT_CHANNEL = {"r": 0, "g": 1, "b": 2, "a": 3}


@dataclass(eq=False)
class AlbedoTexture:
    """A decoded texture the diffuse albedo varies with, for per-pixel texturing.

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


def _file_of(tex, where: str) -> str | None:
    from pxr import Sdf

    from stages.images import io as image_io

    asset = usd_read.input_value(tex, "file")
    if not isinstance(asset, Sdf.AssetPath) or not asset.path:
        return None
    file = asset.resolvedPath
    if file and "[" in file:  # inside a USDZ package: copied out once per run
        file = str(image_io.localize(file, usd_read.temp_dir()))
    if not file or not Path(file).is_file():
        raise IblError(f"{where}: albedo texture {asset.path!r} of {tex.GetPath()} not found")
    return file


def _st_name(tex) -> tuple[str, tuple]:
    """The primvar a texture's st reads (through a UsdPrimvarReader_float2) and the fallback."""
    from pxr import UsdShade

    st_inp = tex.GetInput("st")
    src = st_inp.GetValueProducingAttributes() if st_inp else []
    if src and UsdShade.Output.IsOutput(src[0]):
        reader = UsdShade.Shader(src[0].GetPrim())
        return str(usd_read.input_value(reader, "varname", "st")), tuple(usd_read.input_value(reader, "fallback",
                                                                                                 (0.0, 0.0)))
    if src and UsdShade.Input.IsInput(src[0]) and src[0].Get() is not None:
        return "", tuple(src[0].Get())
    return "", (0.0, 0.0)


def _space(tex) -> str:
    source = str(usd_read.input_value(tex, "sourceColorSpace", "auto"))
    return {"raw": "raw", "sRGB": "srgb_rec709_scene"}.get(source, "auto")


def _texture_value(tex, output: str, channels: int, images: Images, working: str, where: str) -> Const | Field:
    """A UsdUVTexture's output (``rgb``, ``r``, ``g``, ``b`` or ``a``) as a Field, or its
    ``fallback`` as a Const when it names no file."""
    from stages.looks import uv as uv_texture

    file = _file_of(tex, where)
    scale = tuple(usd_read.input_value(tex, "scale", (1, 1, 1, 1)))
    bias = tuple(usd_read.input_value(tex, "bias", (0, 0, 0, 0)))
    pick = None if output == "rgb" else _OUTPUT_CHANNEL.get(output, 0)
    if file is None:
        v = np.asarray(usd_read.input_value(tex, "fallback", (0.0, 0.0, 0.0, 1.0)), float)
        return Const(v[:3] if pick is None else v[pick:pick + 1])
    st_name, fallback = _st_name(tex)
    wrap_s = str(usd_read.input_value(tex, "wrapS", "repeat"))
    wrap_t = str(usd_read.input_value(tex, "wrapT", "repeat"))
    space = _space(tex)
    if pick == 3:  # alpha: the file's alpha channel (1 without one), times scale.a, plus bias.a

        def fn(st):
            a = images.get(file, space, True).alpha
            if a is None:
                return np.full((len(st), 1), float(scale[3]) + float(bias[3]))
            return uv_texture.sample(a[..., None], st, wrap_s, wrap_t, scale[3:], bias[3:])

        return Field(fn, 1, lambda: images.get(file, space, True).size, st_name, None, ((file, space, True),),
                     tuple(fallback))
    return image_field(images, file, space, channels, wrap_s, wrap_t, scale, bias, st_name, pick, working=working,
                       st_fallback=fallback)


def preview_surface(shader, images: Images, working: str, where: str) -> Surface:
    """The :class:`Surface` of a UsdPreviewSurface shader (module docstring)."""
    from pxr import UsdShade

    params, notes = {}, []
    cut_source = None
    for usd_name, (name, channels) in PREVIEW_INPUTS.items():
        inp = shader.GetInput(usd_name)
        attrs = inp.GetValueProducingAttributes() if inp else []
        if not attrs:
            continue
        src = attrs[0]
        if UsdShade.Input.IsInput(src):
            v = src.Get()
            if v is None:
                continue
            value = np.atleast_1d(np.asarray(v, dtype=np.float64))
            if channels == 3:
                value = color.to_working(value, usd_read.authored_color_space(src) or "lin_rec709_scene", working)
            params[name] = Const(value)
        elif UsdShade.Output.IsOutput(src):
            tex = UsdShade.Shader(src.GetPrim())
            out = src.GetName().split(":")[-1]
            if tex and tex.GetShaderId() == "UsdUVTexture" and (out == "rgb" or out in _OUTPUT_CHANNEL):
                params[name] = _texture_value(tex, out, channels, images, working, where)
                if usd_name == "opacity" and out == "a":
                    cut_source = tex.GetPath()
            else:
                notes.append(f"{usd_name} of {shader.GetPath()} comes from {src.GetPath()}, which is not read")
    threshold = float(usd_read.input_value(shader, "opacityThreshold", 0.0) or 0.0)
    cutout = None
    if threshold > 0 and cut_source is not None and cut_source == _base_texture_path(shader):
        cutout = (params["opacity"], threshold)  # an alpha cut-out of the albedo texture (foliage cards)
    for name, default in PREVIEW_DEFAULTS.items():
        params.setdefault(name, Const(np.asarray(default, float)))
    surface = Surface("UsdPreviewSurface", str(shader.GetPath()), params, Const(np.zeros(3)), _normal_input(
        shader, images, working, where), cutout, notes)
    base, metallic = surface.param("base_color"), surface.param("metallic")
    workflow = surface.param("use_specular_workflow")
    if isinstance(workflow, Const) and workflow.value[0] >= 0.5:
        surface.diffuse_albedo = base
    elif isinstance(metallic, Const):
        surface.diffuse_albedo = scaled(base, Const(1.0 - metallic.value))
    else:
        surface.diffuse_albedo = combine(lambda b, m: b * (1.0 - m[..., :1]), base, metallic, channels=3)
    return surface


def _normal_input(shader, images: Images, working: str, where: str) -> Field | None:
    """The ``normal`` input when a UsdUVTexture's rgb drives it: the tangent-space normal
    after the texture's scale and bias (the spec's (2, 2, 2, 1) / (−1, −1, −1, 0) for an
    8-bit map), read raw; None for a constant (the geometric normal)."""
    from pxr import UsdShade

    inp = shader.GetInput("normal")
    attrs = inp.GetValueProducingAttributes() if inp else []
    if not attrs or not UsdShade.Output.IsOutput(attrs[0]):
        return None
    tex = UsdShade.Shader(attrs[0].GetPrim())
    if not tex or tex.GetShaderId() != "UsdUVTexture" or attrs[0].GetName().split(":")[-1] != "rgb":
        return None
    v = _texture_value(tex, "rgb", 3, images, working, where)
    return v if isinstance(v, Field) else None


def _base_texture_path(shader):
    from pxr import UsdShade

    inp = shader.GetInput("diffuseColor")
    attrs = inp.GetValueProducingAttributes() if inp else []
    if attrs and UsdShade.Output.IsOutput(attrs[0]):
        return attrs[0].GetPrim().GetPath()
    return None
