"""The data contract of ibl-pipeline: every USD name it writes, spelled once.

Stages import these names; none spells a primvar or attribute inline.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

#: The codeless USD schema the project ships (``IblLightProbe``, docs/probes.md):
#: ``schemas/usd/plugInfo.json`` and ``generatedSchema.usda``, made from ``schema.usda``
#: by usdGenSchema.
USD_PLUGIN_DIR = Path(__file__).resolve().parent / "usd"
#: The typed prim of a light probe, and its texture and factor inputs (a DomeLight's names).
PROBE_TYPE = "IblLightProbe"


def _add_plugin_path() -> None:
    """Put :data:`USD_PLUGIN_DIR` on ``PXR_PLUGINPATH_NAME``: USD reads it when its plugin
    registry starts, so a process that imports this package before ``pxr`` knows the
    schema without importing ``pxr`` here (``--help`` stays instant)."""
    key = "PXR_PLUGINPATH_NAME"
    parts = [p for p in os.environ.get(key, "").split(os.pathsep) if p]
    if str(USD_PLUGIN_DIR) not in parts:
        os.environ[key] = os.pathsep.join([*parts, str(USD_PLUGIN_DIR)])


def register_usd() -> None:
    """Register the schema with USD now, for a process that loaded ``pxr`` before this
    package (idempotent; it must run before USD's schema registry is first used)."""
    from pxr import Plug

    Plug.Registry().RegisterPlugins(str(USD_PLUGIN_DIR))


_add_plugin_path()

#: Irradiance E(N) = ∫ L(ω) max(0, N·ω) dω (W·m⁻²), color3f[].
PRIMVAR_IRRADIANCE = "ibl:irradiance"
#: The paper's vertex colour Lo = diffuse · (ρ/π) · E (W·sr⁻¹·m⁻²), color3f[].
PRIMVAR_RADIANCE = "ibl:radiance"
#: With ``--occlusion``: the cosine-weighted visible fraction of the hemisphere, float[].
PRIMVAR_OCCLUSION = "ibl:occlusion"
#: With ``--occlusion``: the unit mean visible direction per vertex, in the mesh's own (object)
#: space as its normals are, normal3f[]; with ``ibl:occlusion`` the cone of visible
#: directions a consumer's specular occlusion can use (docs/specular.md).
PRIMVAR_BENT_NORMAL = "ibl:bentNormal"
#: With ``--write-transfer``: the shadowed diffuse transfer vector per vertex, float[] of
#: elementSize (order+1)², in :data:`TRANSFER_BASIS`; E = Σ_j T_j L_j for a dome's SH
#: radiance coefficients L_j in the same basis.
PRIMVAR_TRANSFER = "ibl:transfer"
#: With bounces (``--occlusion transfer``): the irradiance straight from the dome (shadowed)
#: and the irradiance the bounces between surfaces add; ``ibl:irradiance`` is their sum.
PRIMVAR_IRRADIANCE_DIRECT = "ibl:irradianceDirect"
PRIMVAR_IRRADIANCE_INDIRECT = "ibl:irradianceIndirect"
#: Overridden with the radiance when ``--display-color`` is given.
PRIMVAR_DISPLAY_COLOR = "displayColor"
#: colorSpace metadata authored on both primvars.
COLOR_SPACE = "lin_rec709_scene"
#: customData dictionary key holding provenance on authored primvars.
CUSTOM_DATA_KEY = "ibl"
#: Where a DomeLight_1 authored for ``--env`` lives in the output layer.
AUTHORED_DOME_PATH = "/IblEnvironment"

#: On a dome in the output layer: SH coefficients of its texels (before the dome's own
#: colour, intensity and exposure) and of their irradiance, float3[], ordered l, m = -l..l.
ATTR_SH_RADIANCE = "ibl:sh:radiance"
ATTR_SH_IRRADIANCE = "ibl:sh:irradiance"
#: int: the SH order; token: the window.
ATTR_SH_ORDER = "ibl:sh:order"
ATTR_SH_WINDOW = "ibl:sh:window"
#: The basis of the transfer primvar: the SH basis below, in *world* axes.
TRANSFER_BASIS = ("real orthonormal spherical harmonics in world axes, polar axis +Y (cos theta = w.y), "
                  "azimuth phi = atan2(w.x, w.z); Y_l0 = P_l0, Y_lm = sqrt2 P_lm cos(m phi) for m > 0 and "
                  "sqrt2 P_l|m| sin(|m| phi) for m < 0 (orthonormal P, no Condon-Shortley phase); index l*l + l + m; "
                  "T_j = integral of V(w) max(0, N.w) Y_j(w) dw, so that E = sum_j T_j L_j")
#: The SH basis, stated in the JSON and in the attributes' documentation.
SH_BASIS = ("real orthonormal spherical harmonics in the dome frame, polar axis +Y "
            "(cos theta = d.y), azimuth phi = atan2(d.x, d.z); Y_l0 = P_l0, Y_lm = sqrt2 P_lm cos(m phi) "
            "for m > 0 and sqrt2 P_l|m| sin(|m| phi) for m < 0 (orthonormal P, no Condon-Shortley phase); "
            "index l*l + l + m")



@dataclass(frozen=True)
class PrimvarSpec:
    """An output primvar: its USD value type (``Sdf.ValueTypeNames`` spelling), the units of
    its values and what it means."""

    type: str
    units: str
    doc: str
    element_size: int = 1
    nonnegative: bool = True  # a physical quantity: a negative value would be a bug


#: Every primvar the write stage may author, by name: the write stage authors what the
#: stages put in a mesh's ``primvars`` under these names, nothing else.
PRIMVARS = {
    PRIMVAR_IRRADIANCE: PrimvarSpec("color3f[]", "W·m⁻²", "irradiance E(N) = ∫ L(ω) max(0, N·ω) dω"),
    PRIMVAR_RADIANCE: PrimvarSpec("color3f[]", "W·sr⁻¹·m⁻²", "vertex colour Lo = diffuse · (ρ/π) · E"),
    PRIMVAR_DISPLAY_COLOR: PrimvarSpec("color3f[]", "W·sr⁻¹·m⁻²", "the radiance, with --display-color"),
    PRIMVAR_OCCLUSION: PrimvarSpec("float[]", "1", "cosine-weighted visible fraction of the hemisphere"),
    PRIMVAR_BENT_NORMAL: PrimvarSpec("normal3f[]", "1", "unit mean visible direction (object space)", nonnegative=False),
    PRIMVAR_TRANSFER: PrimvarSpec("float[]", "sr", "shadowed diffuse transfer vector (elementSize (order+1)²)",
                                  nonnegative=False),
    PRIMVAR_IRRADIANCE_DIRECT: PrimvarSpec("color3f[]", "W·m⁻²", "the dome's own (shadowed) part of the irradiance"),
    PRIMVAR_IRRADIANCE_INDIRECT: PrimvarSpec("color3f[]", "W·m⁻²", "the part the bounces between surfaces add"),
}

__all__ = [
    "PRIMVAR_BENT_NORMAL",
    "PROBE_TYPE",
    "USD_PLUGIN_DIR",
    "register_usd",
    "PRIMVARS",
    "PRIMVAR_OCCLUSION",
    "PRIMVAR_TRANSFER",
    "TRANSFER_BASIS",
    "PrimvarSpec",
    "ATTR_SH_IRRADIANCE",
    "ATTR_SH_ORDER",
    "ATTR_SH_RADIANCE",
    "ATTR_SH_WINDOW",
    "SH_BASIS",
    "AUTHORED_DOME_PATH",
    "COLOR_SPACE",
    "CUSTOM_DATA_KEY",
    "PRIMVAR_DISPLAY_COLOR",
    "PRIMVAR_IRRADIANCE",
    "PRIMVAR_IRRADIANCE_DIRECT",
    "PRIMVAR_IRRADIANCE_INDIRECT",
    "PRIMVAR_RADIANCE",
]
