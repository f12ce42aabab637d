"""Radiance stage: a dome light and its file -> linear lat-long radiance in the dome frame.

Product ``radiance``: one :class:`DomeRadiance` per dome of the scene (a texture shared
by several domes is read once).

The texture is read once (OpenEXR for .exr, OpenImageIO for everything else), decoded to
linear values (8- and 16-bit integer images are sRGB-encoded), checked for bad texels, and
returned with the per-time factors (docs/conventions.md, "Radiance"):

    L(ω) = Tex(uv(d_local)) ⊙ color ⊙ [B(T) if enableColorTemperature] × intensity × 2^exposure

B(T) is ``UsdLux.BlackbodyTemperatureAsRgb`` as renderers use it (6500 K is
(1.043, 0.984, 1.035), not white): we match renderers rather than divide by B(6500).

World -> dome frame (docs/conventions.md, "Dome orientation"): ``d_local = w · inverse(domeOffset · L2W)`` (row
vectors) with only the orthonormal part of the matrix kept; ``domeOffset`` is +90° about X
for a DomeLight_1 whose pole axis resolves to Z.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from stages.common import defaults
from stages.common.contract import Codec
from stages.common.defaults import DEFAULT_WORKING_SPACE
from stages.common.digest import sha256
from stages.common.errors import IblError
from stages.envmap import latlong, layouts
from stages.images import color
from stages.images import io as image_io

#: Lat-long maps wider than this are reduced while they are read (``--max-map-width``).
#: Measured: halving quarry_01_1k (1024 -> 512) moves E by <= 0.18% (spot1Lux, a one-texel
#: light, 0.43%), and the error shrinks with the texel size, so 4096 keeps it ~0.05%.
#: The number itself lives in :mod:`stages.common.defaults`, with the CLI's other defaults.
DEFAULT_MAX_WIDTH = defaults.MAX_MAP_WIDTH

SANITIZE_MODES = ("zero", "mean")
#: Largest irradiance a dome may give (W·m⁻²): float32's maximum over 16, so that a few
#: domes summed and a radiance times ρ/π stay finite in the float32 primvars and images.
FLOAT32_HEADROOM = float(np.finfo(np.float32).max) / 16

@dataclass(frozen=True, eq=False)
class RadianceMap:
    """Linear radiance texels of one dome texture (before the dome's own factors).

    Attributes
    ----------
    L
        Radiance (W·sr⁻¹·m⁻²), (H, W, 3) float64, lat-long, row 0 = +Y of the dome frame.
        Built from ``texels``: the array itself, or, for a map from the cache, a function
        that reads it when ``L`` is first used (a warm run whose bake is cached never reads
        the 12 MB of quarry_01_1k's map).
    shape
        ``L.shape``, known without reading it.
    source
        The file it came from ("" for an untextured dome, Tex = 1).
    content_hash
        sha256 of the float32 texels and shape: the cache's identity for the map.
    layout
        The file's layout before resampling to lat-long.
    color_space
        The colour space the texels were decoded from; ``L`` is in the run's working space.
    warnings, sanitized
        What the reader noticed, and how many bad texels ``sanitize`` replaced.
    bound
        Per channel, the larger of the map's power ``Σ L Ω`` (W·m⁻², an upper bound of the
        irradiance it gives) and its brightest texel; from :func:`irradiance_bound` when
        not given (kept with a cached map).
    """

    texels: np.ndarray | Callable[[], np.ndarray] = field(repr=False)
    source: str
    content_hash: str
    layout: str = "latlong"
    color_space: str = "lin_rec709_scene"
    warnings: tuple[str, ...] = ()
    sanitized: int = 0
    bound: tuple[float, float, float] | None = None
    shape: tuple[int, int, int] | None = None

    def __post_init__(self):
        if self.shape is None:
            object.__setattr__(self, "shape", tuple(self.L.shape))
        if self.bound is None:
            object.__setattr__(self, "bound", irradiance_bound(self.L))

    @cached_property
    def L(self) -> np.ndarray:
        return self.texels if isinstance(self.texels, np.ndarray) else self.texels()


def irradiance_bound(L: np.ndarray) -> tuple[float, float, float]:
    """Per channel ``max(Σ L Ω, max L)`` of a lat-long map (H, W, 3): E <= scale · Σ L Ω
    for any normal, since the cosine is at most 1. One matrix-vector product and three
    strided maxima (reductions over (0, 1) with 3 channels last are ~4x slower)."""
    H, W = L.shape[:2]
    power = (latlong.row_solid_angles(W, H) @ L.reshape(H, W * 3)).reshape(W, 3).sum(axis=0)
    flat = L.reshape(-1, 3)
    return tuple(float(max(power[c], flat[:, c].max())) for c in range(3))


@dataclass(frozen=True, eq=False)
class DomeRadiance:
    """A dome's radiance, ready for shading: its map plus per-time frame and factors."""

    path: str
    map: RadianceMap
    times: list[float]
    world_to_dome: np.ndarray  # (T, 3, 3): d_local = w @ world_to_dome[t]
    scale: np.ndarray  # (T, 3): color ⊙ B(T) × intensity × 2^exposure
    diffuse: np.ndarray  # (T,)
    specular: np.ndarray | None = None  # (T,): inputs:specular, the specular lobes' factor (ones if None)
    notes: tuple[str, ...] = field(default=())
    visible: bool = True  # an invisible dome lights, but a render draws no background for it


def read_texels(path: str | Path) -> np.ndarray:
    """Linear Rec.709 texels of an image file with the default decoding, (H, W, 3) float64.

    The file's own declarations are honoured (colour space, chromaticities); integer
    images without one are sRGB-decoded.
    """
    info = image_io.probe(path)
    space = _file_space(info)
    rgb = color.decode_transfer(image_io.read_pixels(path), space)
    m = _primaries(info, space, None, DEFAULT_WORKING_SPACE)
    return rgb if m is None else rgb @ m.T


def _file_space(info, authored: str | None = None) -> str:
    """The colour space to decode with: authored, else the file's, else by storage type."""
    if authored:
        return color.canonical(authored, f"{info.path}: authored colorSpace")
    if info.color_space:
        return color.canonical(info.color_space, f"{info.path}: colour space in file")
    return "srgb_rec709_scene" if info.integer else "lin_rec709_scene"


def _primaries(info, space: str, authored: str | None, working: str):
    """3x3 primaries conversion into ``working``, or None when there is nothing to do."""
    if info.chromaticities is not None and not authored:
        m = color.chromaticities_matrix(info.chromaticities, working)
    else:
        m = color.primaries_matrix(space, working)
    return None if np.allclose(m, np.eye(3), atol=1e-12) else m


def check_texels(L: np.ndarray, where: str, sanitize: str | None, row0: int = 0) -> tuple[np.ndarray, int]:
    """The bad-texel policy, in one place: NaN, Inf and negative values.

    Without ``sanitize`` any bad texel is an IblError naming the count and the first one
    (``row0`` offsets the row number for strips); ``sanitize = "zero"`` sets NaN/Inf to 0,
    ``"mean"`` to the mean of the good texels among its 8 neighbours (0 if none);
    negatives become 0 in both. Returns (texels, replaced).
    """
    bad = ~np.isfinite(L) | (L < 0)
    count = int(bad.any(axis=-1).sum())
    if not count:
        return L, 0
    if not sanitize:
        j, i = np.argwhere(bad.any(axis=-1))[0]
        kind = "NaN" if np.isnan(L[j, i]).any() else ("Inf" if np.isinf(L[j, i]).any() else "negative")
        raise IblError(f"{where}: {count} bad texel(s) (NaN, Inf or negative); first is {kind} "
                       f"at column {i}, row {j + row0}; use --sanitize to replace them")
    if sanitize not in SANITIZE_MODES:
        raise IblError(f"unknown --sanitize mode {sanitize!r} (valid: {', '.join(SANITIZE_MODES)})")
    negative = np.isfinite(L) & (L < 0)
    out = np.where(bad, 0.0, L)
    if sanitize == "mean":
        nonfinite = ~np.isfinite(L)
        good = (~bad).astype(np.float64)
        total = np.zeros_like(out)
        n = np.zeros_like(out)
        for dj in (-1, 0, 1):
            for di in (-1, 0, 1):
                if dj or di:
                    total += np.roll(np.roll(out * good, di, axis=1), dj, axis=0)
                    n += np.roll(np.roll(good, di, axis=1), dj, axis=0)
        mean = np.divide(total, n, out=np.zeros_like(total), where=n > 0)
        out = np.where(nonfinite, mean, out)
    out[negative] = 0.0
    return out, count


def _reduction(width: int, height: int, max_width: int) -> int:
    """Smallest factor k dividing both sides with width / k <= max_width (1: none fits)."""
    if width <= max_width:
        return 1
    for k in range(-(-width // max_width), width + 1):
        if width % k == 0 and height % k == 0:
            return k
    return 1


def _reduce_rows(L: np.ndarray, k: int, omega: np.ndarray) -> np.ndarray:
    """k x k blocks of a lat-long strip -> one texel each, weighted by solid angle.

    ``omega`` is the solid angle of each of the strip's rows at full resolution; the block
    value is its power over its own solid angle, so power is kept exactly.
    """
    h, w, c = L.shape
    P = (L * omega[:, None, None]).reshape(h // k, k, w // k, k, c).sum(axis=(1, 3))
    om = omega.reshape(h // k, k).sum(axis=1) * k
    return P / om[:, None, None]


def load_radiance_map(path: str | None, layout: str = "automatic", sanitize: str | None = None,
                      working_space: str = DEFAULT_WORKING_SPACE, color_space: str | None = None,
                      max_width: int = DEFAULT_MAX_WIDTH) -> RadianceMap:
    """Read a dome texture into a :class:`RadianceMap` (lat-long, dome frame, working space).

    Parameters
    ----------
    path
        The texture, or None for an untextured dome (Tex = 1, a constant 512x256 map).
    layout
        ``inputs:texture:format``: one of :data:`stages.envmap.layouts.LAYOUTS` or ``automatic``
        (the file's own declaration, else 2:1 lat-long or 3:4 vertical cross).
    sanitize
        None (bad texels are an error), ``"zero"`` or ``"mean"``.
    working_space
        The run's linear working colour space.
    color_space
        A colour space authored on the texture attribute (wins over the file's).
    max_width
        Lat-long maps wider than this are reduced in strips while read (bounded memory).
    """
    warnings: list[str] = []
    if path is None:
        L = np.ones((256, 512, 3))  # fine enough that the texel quadrature of E = π is ~2e-5
        return RadianceMap(texels=L, source="", content_hash=_hash(L), layout="latlong", color_space="")
    info = image_io.probe(path)
    W, H = info.width, info.height
    if layout == "automatic":
        if info.layout == "cube":
            raise IblError(f"{path}: the EXR declares an OpenEXR cube map (envmap = cube), which is not read; "
                           f"convert it to cubeMapVerticalCross and set inputs:texture:format")
        fmt = info.layout or layouts.infer_layout(W, H, str(path))
    elif layout in layouts.LAYOUTS:
        fmt = layout
    else:
        raise IblError(f"{path}: unknown texture layout {layout!r} "
                       f"(valid: automatic, {', '.join(layouts.LAYOUTS)})")
    if fmt == "latlong" and W != 2 * H:
        warnings.append(f"{path}: lat-long texture is {W}x{H}, not 2:1; mapped stretched in u and v (as Storm does)")
    elif fmt != "latlong":
        layouts.check_size(fmt, W, H, str(path))
    space = _file_space(info, color_space)
    M = _primaries(info, space, color_space, working_space)

    def decode(strip, row0):
        strip, n = check_texels(strip, str(path), sanitize, row0)
        strip = color.decode_transfer(strip, space)
        return (strip if M is None else strip @ M.T), n

    k = _reduction(W, H, max_width) if fmt == "latlong" else 1
    if k > 1:
        omega = latlong.row_solid_angles(W, H)
        rows, replaced = [], 0
        for j, strip in image_io.read_strips(path, rows=k * max(1, 256 // k)):
            strip, n = decode(strip, j)
            replaced += n
            rows.append(_reduce_rows(strip, k, omega[j:j + strip.shape[0]]))
        L = np.concatenate(rows, axis=0)
        warnings.append(f"{path}: {W}x{H} reduced to {W // k}x{H // k} while read (power-preserving, "
                        f"--max-map-width {max_width})")
    else:
        L, replaced = decode(image_io.read_pixels(path), 0)
        if fmt != "latlong":
            L = layouts.to_latlong(L, fmt)
            warnings.append(f"{path}: {fmt} {W}x{H} resampled to lat-long {L.shape[1]}x{L.shape[0]}")
    if replaced:
        warnings.append(f"{path}: replaced {replaced} bad texel(s) (--sanitize {sanitize})")
    out_of_gamut = int((L < 0).any(axis=-1).sum())
    if out_of_gamut:
        L = np.maximum(L, 0.0)
        warnings.append(f"{path}: {out_of_gamut} texel(s) outside the {working_space} gamut clamped to 0")
    # Held at float32 precision (what the files give: RGBE has 8 mantissa bits, half 11,
    # float 24), so that the cached map (stored as float32) equals a fresh read bit for bit.
    L = np.ascontiguousarray(L.astype(np.float32), dtype=np.float64)  # row-major, as the cached map is
    return RadianceMap(texels=L, source=str(path), content_hash=_hash(L), layout=fmt, color_space=space,
                       warnings=tuple(warnings), sanitized=replaced)


def _hash(L: np.ndarray) -> str:
    h = sha256(np.ascontiguousarray(L, dtype=np.float32).tobytes())
    h.update(repr(L.shape).encode())  # the working space is in the values themselves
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
    """UsdLux's blackbody colour (Rec.709, luminance 1) for ``kelvin``, clamped to UsdLux's
    table (1000-10000 K). A non-finite temperature is refused here too: UsdLux crashes on it."""
    from pxr import UsdLux

    if not np.isfinite(kelvin):
        raise IblError(f"colour temperature {kelvin} K is not finite")
    kelvin = float(np.clip(kelvin, 1000.0, 10000.0))

    return np.array(UsdLux.BlackbodyTemperatureAsRgb(float(kelvin)), dtype=np.float64)


def dome_radiance(dome, radiance_map: RadianceMap, working_space: str = DEFAULT_WORKING_SPACE,
                  what: str = "dome") -> DomeRadiance:
    """Combine a dome's per-time inputs (a ``scene.DomeData``) with its texture map.

    ``inputs:color`` (in the colour space authored on it, else linear Rec.709) and the
    blackbody colour (Rec.709) are converted into ``working_space`` before they multiply
    the texels, which are already there — as renderers do with their rendering space.
    """
    n = len(dome.l2w)
    m_color = color.primaries_matrix(getattr(dome, "color_space", None) or "lin_rec709_scene", working_space)
    m_bb = color.primaries_matrix("lin_rec709_scene", working_space)
    scale = np.empty((n, 3))
    for k in range(n):
        s = m_color @ np.asarray(dome.color[k], dtype=np.float64) * dome.intensity[k] * 2.0 ** dome.exposure[k]
        if dome.enable_color_temperature[k]:
            s = s * (m_bb @ blackbody_rgb(dome.color_temperature[k]))
        scale[k] = s
    if not np.isfinite(scale).all():
        raise IblError(f"{what} {dome.path}: inputs:intensity, exposure and color give a non-finite radiance scale")
    # E <= scale · Σ L Ω (the cosine is at most 1): refuse a scale that would overflow the
    # float32 primvars and images rather than write inf.
    peak = np.asarray(radiance_map.bound)
    worst = int(np.argmax((scale * peak).max(axis=1)))
    if (scale[worst] * peak).max() > FLOAT32_HEADROOM:
        raise IblError(f"{what} {dome.path}: inputs:intensity = {dome.intensity[worst]:g} and inputs:exposure = "
                       f"{dome.exposure[worst]:g} scale its texels past what float32 primvars hold "
                       f"(irradiance up to {(scale[worst] * peak).max():.3g} W/m²)")
    w2d = np.stack([world_to_dome(m, dome.pole_axis) for m in dome.l2w])
    return DomeRadiance(path=dome.path, map=radiance_map, times=list(dome.times),
                        world_to_dome=w2d, scale=scale, diffuse=np.asarray(dome.diffuse, dtype=np.float64),
                        specular=np.asarray(dome.specular, dtype=np.float64), visible=getattr(dome, "visible", True))


def _reader_fingerprint() -> str:
    """The installed OpenImageIO's distribution name (with its version), found without
    importing it: its decoding is part of what a cached map depends on."""
    import importlib.util

    spec = importlib.util.find_spec("OpenImageIO")
    if spec is None or not spec.origin:
        return "none"
    site = Path(spec.origin).parent.parent
    return ",".join(sorted(p.name for p in site.glob("[Oo]pen[Ii]mage[Ii][Oo]-*.dist-info"))) or "unknown"


def _encode_map(m: RadianceMap) -> tuple[dict, dict]:
    return ({"L": m.L.astype(np.float32)},
            {"source": m.source, "content_hash": m.content_hash, "layout": m.layout, "color_space": m.color_space,
             "warnings": list(m.warnings), "sanitized": m.sanitized, "bound": list(m.bound)})


def _decode_map(arrays, meta: dict) -> RadianceMap:
    """A cached map, its texels read when first used (their dtype and shape checked now,
    their sign then: a map with negative texels is a bad entry, rebuilt)."""
    dtype, shape = arrays.spec("L")
    if dtype != np.float32 or len(shape) != 3 or shape[2] != 3 or shape[1] < 1:
        raise ValueError(f"a float32 (H, W, 3) map of radiance was expected, not {dtype} {shape}")
    if len(meta["bound"]) != 3:
        raise ValueError("the map's irradiance bound should have 3 channels")
    def texels():
        L = arrays.take("L", lambda a: "holds negative radiance" if (a < 0).any() else None)
        return L.astype(np.float64)

    return RadianceMap(texels=texels, source=str(meta["source"]),
                       content_hash=str(meta["content_hash"]), layout=str(meta["layout"]),
                       color_space=str(meta["color_space"]), warnings=tuple(str(w) for w in meta["warnings"]),
                       sanitized=int(meta["sanitized"]), bound=tuple(float(b) for b in meta["bound"]), shape=shape)


_MAP_CODEC = Codec(_encode_map, _decode_map)


def read_domes(scene, sanitize: str | None, working: str, max_width: int, ctx, lights=None) -> list[DomeRadiance]:
    """The radiance stage's product: each dome of ``scene`` (or each of ``lights``, a list of
    ``scene.DomeData``: the light probes) with its map (read once per texture, cached on the
    file's bytes and every reader option) and its frames and factors. A probe's texture that
    cannot be read is one error naming the probe."""
    maps, domes = {}, []
    for d in scene.domes if lights is None else lights:
        key = (d.texture, d.texture_format, d.texture_color_space)
        if key not in maps:
            def read(d=d):
                try:
                    return load_radiance_map(d.texture, d.texture_format, sanitize, working,
                                             d.texture_color_space, max_width)
                except IblError as exc:
                    if lights is None:
                        raise
                    raise IblError(f"light probe {d.path}: {exc}") from None
            if d.texture is None or not Path(d.texture).is_file():
                maps[key] = read()  # untextured (a constant), or the reader's own error
            else:
                # Cached on the file's bytes and every option the reader reads: a warm run
                # neither imports OpenImageIO nor decodes.
                maps[key] = ctx.cached({"file": str(d.texture), "bytes": ctx.file_digest(d.texture),
                                        "layout": d.texture_format, "texture_space": d.texture_color_space,
                                        "sanitize": sanitize, "space": working,
                                        "max_width": max_width, "reader": _reader_fingerprint()},
                                       read, _MAP_CODEC, what=Path(d.texture).name)
            for w in maps[key].warnings:
                ctx.warn(w)
        domes.append(dome_radiance(d, maps[key], working, "dome" if lights is None else "light probe"))
    return domes
