"""Radiance stage: a dome light and its file -> linear lat-long radiance in the dome frame.

The texture is read once (OpenEXR for .exr, OpenImageIO for everything else), decoded to
linear values (8- and 16-bit integer images are sRGB-encoded), checked for bad texels, and
returned with the per-time factors of DESIGN.md §3:

    L(ω) = Tex(uv(d_local)) ⊙ color ⊙ [B(T) if enableColorTemperature] × intensity × 2^exposure

B(T) is ``UsdLux.BlackbodyTemperatureAsRgb`` as renderers use it (6500 K is
(1.043, 0.984, 1.035), not white): we match renderers rather than divide by B(6500).

World -> dome frame (DESIGN.md §2): ``d_local = w · inverse(domeOffset · L2W)`` (row
vectors) with only the orthonormal part of the matrix kept; ``domeOffset`` is +90° about X
for a DomeLight_1 whose pole axis resolves to Z.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import IblError

#: Layouts the reader maps today; the others in DESIGN.md §2 are refused with a clear error.
SUPPORTED_LAYOUTS = ("latlong", "automatic")


@dataclass(frozen=True)
class RadianceMap:
    """Linear radiance texels of one dome texture (before the dome's own factors).

    Attributes
    ----------
    L
        Radiance (W·sr⁻¹·m⁻²), (H, W, 3) float64, lat-long, row 0 = +Y of the dome frame.
    source
        The file it came from ("" for an untextured dome, Tex = 1).
    content_hash
        sha256 of the float32 texels and shape: the cache's identity for the map.
    warnings, sanitized
        What the reader noticed, and how many bad texels ``sanitize`` replaced.
    """

    L: np.ndarray
    source: str
    content_hash: str
    layout: str = "latlong"
    warnings: tuple[str, ...] = ()
    sanitized: int = 0


@dataclass(frozen=True)
class DomeRadiance:
    """A dome's radiance, ready for shading: its map plus per-time frame and factors."""

    path: str
    map: RadianceMap
    times: list[float]
    world_to_dome: np.ndarray  # (T, 3, 3): d_local = w @ world_to_dome[t]
    scale: np.ndarray  # (T, 3): color ⊙ B(T) × intensity × 2^exposure
    diffuse: np.ndarray  # (T,)
    notes: tuple[str, ...] = field(default=())


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding of values in [0, 1].

    >>> float(srgb_to_linear(np.array(1.0)))
    1.0
    """
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = {name: np.asarray(ch.pixels) for name, ch in f.channels().items()}
    except Exception as exc:  # OpenEXR raises RuntimeError/ValueError with no path context
        raise IblError(f"{path}: cannot read EXR: {exc}") from None
    for names in (("R", "G", "B"), ("Y", "Y", "Y")):
        if all(n in channels for n in names):
            return np.stack([channels[n] for n in names], axis=-1).astype(np.float64)
    raise IblError(f"{path}: EXR has no R,G,B or Y channels (has {', '.join(sorted(channels))})")


def _read_oiio(path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise IblError(f"{path}: cannot read image: {oiio.geterror().strip() or 'unknown format'}")
    try:
        spec = inp.spec()
        if spec.width <= 0 or spec.height <= 0:
            raise IblError(f"{path}: image has no pixels ({spec.width}x{spec.height})")
        integer = spec.format.basetype in (oiio.UINT8, oiio.UINT16, oiio.INT8, oiio.INT16)
        data = inp.read_image(0, 0, 0, min(spec.nchannels, 3), "float")
        err = inp.geterror()
    finally:
        inp.close()
    if data is None or err:
        raise IblError(f"{path}: cannot decode image: {err.strip() or 'truncated or corrupt'}")
    data = np.asarray(data, dtype=np.float64)
    if data.ndim == 2:
        data = data[..., None]
    if data.shape[-1] == 1:
        data = np.repeat(data, 3, axis=-1)
    elif data.shape[-1] == 2:  # grey + alpha
        data = np.repeat(data[..., :1], 3, axis=-1)
    return srgb_to_linear(data) if integer else data


def read_texels(path: str | Path) -> np.ndarray:
    """Linear RGB texels of an image file, (H, W, 3) float64; IblError on bad input."""
    path = Path(path)
    if not path.is_file():
        raise IblError(f"{path}: texture file not found")
    if path.stat().st_size == 0:
        raise IblError(f"{path}: texture file is empty (0 bytes)")
    data = _read_exr(path) if path.suffix.lower() == ".exr" else _read_oiio(path)
    if data.size == 0:
        raise IblError(f"{path}: image has no pixels")
    return data


def check_texels(L: np.ndarray, where: str, sanitize: bool) -> tuple[np.ndarray, int]:
    """The bad-texel policy, in one place: NaN, Inf and negative values.

    Without ``sanitize`` any bad texel is an IblError naming the count and the first one;
    with it, NaN/Inf become 0 and negatives are clamped to 0. Returns (texels, replaced).
    """
    bad = ~np.isfinite(L) | (L < 0)
    count = int(bad.any(axis=-1).sum())
    if not count:
        return L, 0
    if not sanitize:
        j, i = np.argwhere(bad.any(axis=-1))[0]
        kind = "NaN" if np.isnan(L[j, i]).any() else ("Inf" if np.isinf(L[j, i]).any() else "negative")
        raise IblError(f"{where}: {count} bad texel(s) (NaN, Inf or negative); first is {kind} "
                       f"at column {i}, row {j}; use --sanitize to replace them with 0")
    L = np.where(bad, 0.0, L)
    return L, count


def load_radiance_map(path: str | None, layout: str = "automatic", sanitize: bool = False) -> RadianceMap:
    """Read a dome texture into a :class:`RadianceMap` (lat-long, dome frame).

    ``path = None`` is an untextured dome (Tex = 1), returned as a constant 512x256 map.
    A lat-long texture that is not 2:1 is stretched in u and v, as Storm does, with a warning.
    """
    if path is None:
        L = np.ones((256, 512, 3))  # fine enough that the texel quadrature of E = π is ~2e-5
        return RadianceMap(L=L, source="", content_hash=_hash(L), layout="latlong")
    if layout not in SUPPORTED_LAYOUTS:
        raise IblError(f"{path}: texture layout {layout!r} is not supported yet "
                       f"(supported: {', '.join(SUPPORTED_LAYOUTS)})")
    L = read_texels(path)
    H, W, _ = L.shape
    warnings = []
    if W != 2 * H:
        if layout == "automatic":
            raise IblError(f"{path}: {W}x{H} is not 2:1, so the layout cannot be inferred; "
                           f"set inputs:texture:format (e.g. \"latlong\")")
        warnings.append(f"{path}: lat-long texture is {W}x{H}, not 2:1; mapped stretched in u and v (as Storm does)")
    L, replaced = check_texels(L, str(path), sanitize)
    if replaced:
        warnings.append(f"{path}: replaced {replaced} bad texel(s) with 0 (--sanitize)")
    return RadianceMap(L=L, source=str(path), content_hash=_hash(L), layout="latlong",
                       warnings=tuple(warnings), sanitized=replaced)


def _hash(L: np.ndarray) -> str:
    h = hashlib.sha256(np.ascontiguousarray(L, dtype=np.float32).tobytes())
    h.update(repr(L.shape).encode())
    return h.hexdigest()


def orthonormal_part(m: np.ndarray) -> np.ndarray:
    """Closest orthonormal matrix to ``m`` (3x3), keeping a reflection if det < 0."""
    u, _, vt = np.linalg.svd(m)
    return u @ vt


def dome_offset(pole_axis: str) -> np.ndarray:
    """The 3x3 domeOffset (row-vector convention): +90° about X for a Z pole axis."""
    if pole_axis == "Z":
        return np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # +Y -> +Z
    return np.eye(3)


def world_to_dome(l2w: np.ndarray, pole_axis: str) -> np.ndarray:
    """3x3 matrix taking world directions (row vectors) into the dome frame."""
    m = dome_offset(pole_axis) @ np.asarray(l2w, dtype=np.float64)[:3, :3]
    return np.linalg.inv(orthonormal_part(m))


def blackbody_rgb(kelvin: float) -> np.ndarray:
    """UsdLux's blackbody colour (Rec.709, luminance 1) for ``kelvin``."""
    from pxr import UsdLux

    return np.array(UsdLux.BlackbodyTemperatureAsRgb(float(kelvin)), dtype=np.float64)


def dome_radiance(dome, radiance_map: RadianceMap) -> DomeRadiance:
    """Combine a dome's per-time inputs (a ``scene.DomeData``) with its texture map."""
    n = len(dome.l2w)
    scale = np.empty((n, 3))
    for k in range(n):
        s = np.asarray(dome.color[k], dtype=np.float64) * dome.intensity[k] * 2.0 ** dome.exposure[k]
        if dome.enable_color_temperature[k]:
            s = s * blackbody_rgb(dome.color_temperature[k])
        scale[k] = s
    if not np.isfinite(scale).all():
        raise IblError(f"dome {dome.path}: intensity/exposure/color give a non-finite radiance scale")
    w2d = np.stack([world_to_dome(m, dome.pole_axis) for m in dome.l2w])
    return DomeRadiance(path=dome.path, map=radiance_map, times=list(dome.times),
                        world_to_dome=w2d, scale=scale, diffuse=np.asarray(dome.diffuse, dtype=np.float64))
