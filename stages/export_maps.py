"""Export stage: diffuse maps -> float32 lat-long OpenEXR files (``--write-maps DIR``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_path
from pipeline.errors import IblError


def write_exr(path: str | Path, rgb: np.ndarray) -> Path:
    """Write (H, W, 3) linear RGB as a float32, ZIP-compressed scanline EXR, atomically."""
    import OpenEXR

    path = Path(path)
    if not path.parent.is_dir():
        raise IblError(f"{path}: directory does not exist")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    with atomic_path(path) as tmp:
        OpenEXR.File(header, {"RGB": rgb}).write(str(tmp))
    return path


def map_filename(source: str, content_hash: str, size: tuple[int, int]) -> str:
    """``<texture stem>.<hash8>.diffuse.<W>x<H>.exr``."""
    stem = Path(source).stem if source else "untextured"
    return f"{stem}.{content_hash[:8]}.diffuse.{size[0]}x{size[1]}.exr"


def export_maps(directory: str | Path, maps: dict) -> list[Path]:
    """Write every ``{(source, hash): DiffuseMap}`` into ``directory`` (created if needed)."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IblError(f"{directory}: cannot create map directory: {exc.strerror}") from None
    out = []
    for (source, content_hash), dmap in maps.items():
        out.append(write_exr(directory / map_filename(source, content_hash, dmap.size), dmap.E))
    return out
