"""The data contract of ibl-pipeline: every USD name it writes, spelled once.

Stages import these names; none spells a primvar or attribute inline.
"""

from __future__ import annotations

#: Irradiance E(N) = ∫ L(ω) max(0, N·ω) dω (W·m⁻²), color3f[].
PRIMVAR_IRRADIANCE = "ibl:irradiance"
#: The paper's vertex colour Lo = diffuse · (ρ/π) · E (W·sr⁻¹·m⁻²), color3f[].
PRIMVAR_RADIANCE = "ibl:radiance"
#: Overridden with the radiance when ``--display-color`` is given.
PRIMVAR_DISPLAY_COLOR = "displayColor"
#: colorSpace metadata authored on both primvars.
COLOR_SPACE = "lin_rec709_scene"
#: customData dictionary key holding provenance on authored primvars.
CUSTOM_DATA_KEY = "ibl"
#: Where a DomeLight_1 authored for ``--env`` lives in the output layer.
AUTHORED_DOME_PATH = "/IblEnvironment"

__all__ = [
    "AUTHORED_DOME_PATH",
    "COLOR_SPACE",
    "CUSTOM_DATA_KEY",
    "PRIMVAR_DISPLAY_COLOR",
    "PRIMVAR_IRRADIANCE",
    "PRIMVAR_RADIANCE",
]
