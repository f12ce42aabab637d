"""SH export stage: SH coefficients of dome textures for shaders (JSON and dome attributes).

Product ``dome_sh``: a :class:`DomeSH` per dome, made when ``--sh-json FILE`` asks for
the file or the bake method is ``sh`` (the write stage then authors them on the domes);
otherwise the stage declines.

The coefficients are of the texels in the run's working colour space, before the dome's
own colour, intensity and exposure (``scale`` is stored beside them); the irradiance
coefficients include the cosine lobe and the window. Basis: :data:`schemas.SH_BASIS`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import schemas
from stages.common.atomic import output_path
from stages.common.errors import IblError


@dataclass(frozen=True, eq=False)
class DomeSH:
    """One dome's SH coefficients."""

    path: str
    texture: str
    order: int
    window: str
    radiance: np.ndarray  # ((order+1)², 3)
    irradiance: np.ndarray  # ((order+1)², 3)
    scale: np.ndarray  # (3,) the dome's colour · intensity · 2^exposure at the default time


def dome_sh(path: str, radiance_map, scale, order: int, window: str) -> DomeSH:
    """Project a dome's map to SH of ``order`` with ``window`` (``auto`` as in bake_sh)."""
    from stages.envmap.sh import sh_irradiance

    L = radiance_map.L
    _, _, _, info = sh_irradiance(L, 64, 32, order, window)  # the coefficients (auto window checked on 64x32)
    return DomeSH(path, radiance_map.source, order, info["window"], info["L_lm"], info["E_lm"],
                  np.asarray(scale, dtype=np.float64))


def write_sh_json(out: str | Path, entries: list[DomeSH], color_space: str, tx=None) -> Path:
    """Write ``{"basis", "order", "colorSpace", "domes": [...]}`` atomically (in the run's
    transaction ``tx`` when given)."""
    out = Path(out)
    if not out.parent.is_dir():
        raise IblError(f"{out}: directory does not exist")
    doc = {
        "basis": schemas.SH_BASIS,
        "order": entries[0].order if entries else None,
        "colorSpace": color_space,
        "domes": [{"path": e.path, "texture": e.texture, "windowUsed": e.window, "scale": e.scale.tolist(),
                   "radiance": e.radiance.tolist(), "irradiance": e.irradiance.tolist()} for e in entries],
    }
    try:
        with output_path(out, tx) as tmp:
            tmp.write_text(json.dumps(doc, indent=1))
    except OSError as exc:
        raise IblError(f"{out}: cannot write: {exc.strerror}") from None
    return out


