"""Export stage: diffuse maps and the specular ladder -> float32 lat-long OpenEXR files
(``--write-maps DIR``), for engines.

Product ``map_files``: the paths written. Per distinct dome texture:

* ``<stem>.<hash8>.diffuse.<W>x<H>.exr`` — the irradiance E (W·m⁻²);
* ``<stem>.<hash8>.specular.<k>.<W>x<H>.exr`` for levels k = 1..7 — the GGX prefiltered
  radiance P(R, α) (W·sr⁻¹·m⁻², the dome's texels before its intensity; level 0 is the
  dome's own texture);
* ``<stem>.<hash8>.specular.json`` — the index: each level's file, GGX α and perceptual
  roughness √α, size, the orientation and units, the lookup rule;

and once, ``brdf_lut.<n>x<n>.exr``: the split-sum table (R = A, G = B, B = A + B; x = perceptual
roughness, y = n·v, cell centres, row 0 at n·v = 1/(2n)).
"""

from __future__ import annotations

from pathlib import Path

from stages.common.atomic import make_directory
from stages.images.io import write_exr


def map_filename(source: str, content_hash: str, size: tuple[int, int]) -> str:
    """``<texture stem>.<hash8>.diffuse.<W>x<H>.exr``."""
    stem = Path(source).stem if source else "untextured"
    return f"{stem}.{content_hash[:8]}.diffuse.{size[0]}x{size[1]}.exr"


def export_maps(directory: str | Path, maps: dict, tx=None, specular=None) -> list[Path]:
    """Write every ``{(source, hash): DiffuseMap}`` into ``directory`` (created if needed),
    and with ``specular`` (the specular stage's product) each dome's ladder, its index and
    the split-sum table."""
    directory = make_directory(directory, tx, "map directory")
    out = []
    for (source, content_hash), dmap in maps.items():
        out.append(write_exr(directory / map_filename(source, content_hash, dmap.size), dmap.E, tx))
    if specular is not None:
        for content_hash, (source, ladder) in specular.sources.items():
            out += _write_ladder(directory, source, content_hash, ladder, tx)
        import numpy as np

        t = np.asarray(specular.table)
        n = t.shape[0]
        out.append(write_exr(directory / f"brdf_lut.{n}x{n}.exr",
                             np.dstack([t[..., 0], t[..., 1], t.sum(axis=-1)])[::-1], tx))
    return out


def _write_ladder(directory: Path, source: str, content_hash: str, ladder, tx) -> list[Path]:
    import json

    from stages.common.atomic import output_path

    stem = Path(source).stem if source else "untextured"
    base = f"{stem}.{content_hash[:8]}.specular"
    files, levels = [], []
    for k, (alpha, lvl) in enumerate(zip(ladder.alphas, ladder.levels)):
        h, w = lvl.shape[:2]
        entry = {"level": k, "alpha": alpha, "roughness": alpha ** 0.5, "width": w, "height": h}
        if k == 0:
            entry["file"] = Path(source).name if source else None
            entry["note"] = "the mirror: the dome's own texture"
        else:
            name = f"{base}.{k}.{w}x{h}.exr"
            files.append(write_exr(directory / name, lvl, tx))
            entry["file"] = name
        levels.append(entry)
    index = {
        "format": "ibl-pipeline specular ladder", "version": 1, "dome_texture": source, "texels_sha256": content_hash,
        "layout": "latlong: row 0 at the +Y pole, u = 0.25 at +X, the image centre at +Z (docs/conventions.md)",
        "units": "radiance, W sr^-1 m^-2, before the dome's intensity, exposure and colour",
        "filter": "GGX D(h) (n.l) with N = V = R, normalised; exact texel sums over the dome",
        "lookup": "level by alpha = roughness^2: linear in alpha from level 0 to 1, in log alpha above; "
                  "bilinear within a level, longitude repeating",
        "levels": levels,
    }
    with output_path(directory / f"{base}.json", tx) as tmp:
        tmp.write_text(json.dumps(index, indent=2) + "\n")
    return files + [directory / f"{base}.json"]


