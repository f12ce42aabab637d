"""Export stage: diffuse maps -> float32 lat-long OpenEXR files (``--write-maps DIR``).

Product ``map_files``: the paths written, ``<texture stem>.<hash8>.diffuse.<W>x<H>.exr``,
one per distinct dome texture.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from stages.common.contract import Stage
from stages.common.errors import IblError
from stages.image_io import write_exr


def map_filename(source: str, content_hash: str, size: tuple[int, int]) -> str:
    """``<texture stem>.<hash8>.diffuse.<W>x<H>.exr``."""
    stem = Path(source).stem if source else "untextured"
    return f"{stem}.{content_hash[:8]}.diffuse.{size[0]}x{size[1]}.exr"


def export_maps(directory: str | Path, maps: dict, tx=None) -> list[Path]:
    """Write every ``{(source, hash): DiffuseMap}`` into ``directory`` (created if needed)."""
    directory = Path(directory)
    try:
        if tx is not None:
            tx.mkdir(directory)
        else:
            directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IblError(f"{directory}: cannot create map directory: {exc.strerror}") from None
    out = []
    for (source, content_hash), dmap in maps.items():
        out.append(write_exr(directory / map_filename(source, content_hash, dmap.size), dmap.E, tx))
    return out


@dataclass(frozen=True)
class Options:
    """What the export stage reads of a run's options."""

    write_maps: Path | None = None


def _run(inputs: dict, opts: Options, ctx) -> dict:
    maps = inputs["diffuse_maps"]
    files = export_maps(opts.write_maps, {(src, h): m for h, (src, m) in maps.sources.items()}, ctx.tx)
    return {"map_files": files}


STAGE = Stage(
    name="export_maps", needs=("diffuse_maps",), makes=("map_files",), options=Options, run=_run,
    describe=lambda made, o: f"{len(made['map_files'])} EXR", absent="--write-maps DIR not given",
    summary="diffuse maps -> EXR files",
)
