"""Image files: reading dome textures (pixels plus what the file says about them), and
writing the float32 EXRs and 8-bit PNGs the stages make.

OpenEXR files are read with the OpenEXR bindings (half, float and uint channels; RGB,
RGBA or Y; the first part that has R, G, B — or the first ``layer.R/G/B`` — of a
multi-part file; ``chromaticities`` and ``envmap`` honoured). Everything else (Radiance
``.hdr``, ``.pfm``, PNG, JPEG, TIFF, ...) goes through OpenImageIO, which also reads
maps too large to hold, in strips of scanlines (:func:`read_strips`).

Radiance files in XYZE are the same RGBE bytes with another meaning: OpenImageIO only
takes the RGBE header, so the header's FORMAT line is rewritten in a temporary copy and
the pixels are returned as CIE XYZ (``lin_ciexyzd65_scene``).

Values are returned as stored (integer formats normalised to [0, 1]); the transfer
function and primaries are the colour stage's business (:mod:`stages.images.color`).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.common.atomic import output_path
from stages.common.capture import captured_stderr
from stages.common.errors import IblError


@dataclass(frozen=True)
class ImageInfo:
    """What a texture file says about itself."""

    path: Path
    width: int
    height: int
    color_space: str | None  # a colour-space name the file declares, if any
    chromaticities: tuple | None  # EXR chromaticities (rx ry gx gy bx by wx wy)
    layout: str | None  # a layout the file declares (EXR envmap)
    integer: bool  # stored as integers (8/16-bit): sRGB-encoded unless declared otherwise


def localize(resolved: str, cache_dir: Path) -> Path:
    """A file on disk for a resolved asset path: itself, or — for an asset inside a USDZ
    package (``pkg.usdz[inner/file.png]``) — its bytes copied out through Ar into ``cache_dir``.

    Raises IblError when the asset cannot be opened.
    """
    if "[" not in resolved or Path(resolved).is_file():
        return Path(resolved)
    from pxr import Ar

    asset = Ar.GetResolver().OpenAsset(Ar.ResolvedPath(resolved))
    if asset is None:
        raise IblError(f"{resolved}: cannot open packaged asset")
    inner = resolved[resolved.rindex("[") + 1:-1]
    target = Path(cache_dir) / f"{abs(hash(resolved)):x}_{Path(inner).name}"
    if not target.exists():
        target.write_bytes(asset.GetBuffer())
    return target


def _one_line(message: str) -> str:
    """A library's (possibly multi-line) error message as one line: its lines joined by '; '."""
    return "; ".join(x.strip() for x in str(message).splitlines() if x.strip())


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise IblError(f"{path}: texture file not found")
    if path.stat().st_size == 0:
        raise IblError(f"{path}: texture file is empty (0 bytes)")


def _is_exr(path: Path) -> bool:
    return path.suffix.lower() == ".exr"


def _rgbe_copy(path: Path) -> tuple[Path | None, bool]:
    """For an XYZE Radiance file, a temporary RGBE-headed copy (and True)."""
    if path.suffix.lower() not in (".hdr", ".rgbe", ".pic"):
        return None, False
    with open(path, "rb") as f:
        head = f.read(4096)
    if b"FORMAT=32-bit_rle_xyze" not in head:
        return None, False
    fd, tmp = tempfile.mkstemp(suffix=".hdr")
    with os.fdopen(fd, "wb") as out, open(path, "rb") as f:
        data = f.read()
        out.write(data.replace(b"FORMAT=32-bit_rle_xyze", b"FORMAT=32-bit_rle_rgbe", 1))
    return Path(tmp), True


#: The most pixels an image file may declare (16384²: a 16384x8192 dome is read, reduced in
#: strips, well inside it). The declared size is checked when the file is opened, before a
#: pixel is decoded: a small PNG that declares 40000x20000 (a decompression bomb) is refused
#: instead of taking gigabytes.
MAX_IMAGE_PIXELS = 1 << 28


def check_declared_size(path, width: int, height: int) -> None:
    """Refuse an image whose declared size exceeds :data:`MAX_IMAGE_PIXELS`."""
    if width * height > MAX_IMAGE_PIXELS:
        raise IblError(f"{path}: the image declares {width}x{height} pixels ({width * height:,}), more than the "
                       f"{MAX_IMAGE_PIXELS:,} an image may have here (a decompression bomb, or a texture to reduce)")


def _open_oiio(path: Path):
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # colour as stored in the file, not times alpha
    config.attribute("pnm:pfmflip", 0)  # PFM rows in file order (bottom up); read_strips flips them
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise IblError(f"{path}: cannot read image: {_one_line(oiio.geterror()) or 'unknown format'}")
    spec = inp.spec()
    try:
        check_declared_size(path, int(spec.width), int(spec.height))
    except IblError:
        inp.close()
        raise
    return inp


def _oiio_rgb_channels(spec) -> list[int]:
    names = list(spec.channelnames)
    for want in (("R", "G", "B"), ("Y",)):
        if all(n in names for n in want):
            idx = [names.index(n) for n in want]
            return idx * 3 if len(idx) == 1 else idx
    n = spec.nchannels
    if n >= 3:
        return [0, 1, 2]
    return [0, 0, 0]  # grey, or grey + alpha


def probe(path: str | Path) -> ImageInfo:
    """Read a texture's header: size, declared colour space and layout, storage type."""
    path = Path(path)
    _check_file(path)
    if _is_exr(path):
        import OpenEXR

        try:
            with OpenEXR.File(str(path), header_only=True) as f:
                header = dict(f.header())  # the dict is emptied when the file closes
        except Exception as exc:
            raise IblError(f"{path}: cannot read EXR: {exc}") from None
        if "dataWindow" not in header:
            raise IblError(f"{path}: cannot read EXR: no dataWindow in the header (truncated or corrupt)")
        (x0, y0), (x1, y1) = header["dataWindow"]
        check_declared_size(path, int(x1 - x0 + 1), int(y1 - y0 + 1))
        envmap = header.get("envmap")
        layout = {0: "latlong", 1: "cube"}.get(int(envmap)) if envmap is not None else None
        chroma = tuple(float(c) for c in header["chromaticities"]) if "chromaticities" in header else None
        return ImageInfo(path, int(x1 - x0 + 1), int(y1 - y0 + 1), None, chroma, layout, False)
    import OpenImageIO as oiio

    copy, xyze = _rgbe_copy(path)
    try:
        inp = _open_oiio(copy or path)
        spec = inp.spec()
        inp.close()
    finally:
        if copy:
            copy.unlink()
    if spec.width <= 0 or spec.height <= 0:
        raise IblError(f"{path}: image has no pixels ({spec.width}x{spec.height})")
    integer = spec.format.basetype in (oiio.UINT8, oiio.UINT16, oiio.INT8, oiio.INT16)
    cs = "lin_ciexyzd65_scene" if xyze else (spec.getattribute("oiio:ColorSpace") or None)
    return ImageInfo(path, spec.width, spec.height, cs, None, None, integer)


def _exr_pixels(path: Path) -> np.ndarray:
    import OpenEXR

    probe(path)  # the declared size, before any pixel is decoded
    try:
        with captured_stderr() as said:  # OpenEXR prints its read errors: they become our one line
            with OpenEXR.File(str(path), separate_channels=True) as f:
                parts = [{name: np.asarray(ch.pixels) for name, ch in p.channels.items()} for p in f.parts]
    except Exception as exc:  # OpenEXR raises RuntimeError/ValueError with no path context
        raise IblError(f"{path}: cannot read EXR: {exc}") from None
    complaint = " ".join(said[0].split()) if said and said[0].strip() else ""
    for channels in parts:
        for names in (("R", "G", "B"), ("Y", "Y", "Y")):
            if all(n in channels for n in names):
                with np.errstate(invalid="ignore", over="ignore"):  # bad texels: check_texels' business
                    return np.stack([channels[n] for n in names], axis=-1).astype(np.float64)
    for channels in parts:  # layered names: "<layer>.R"
        for layer in sorted({n.rsplit(".", 1)[0] for n in channels if "." in n}):
            names = [f"{layer}.{c}" for c in "RGB"]
            if all(n in channels for n in names):
                with np.errstate(invalid="ignore", over="ignore"):
                    return np.stack([channels[n] for n in names], axis=-1).astype(np.float64)
    found = sorted({n for ch in parts for n in ch})
    if not found:
        why = f" ({complaint[:200]})" if complaint else ""
        raise IblError(f"{path}: cannot read EXR: no pixel data could be read; the file is truncated or corrupt{why}")
    raise IblError(f"{path}: EXR has no R,G,B or Y channels (has {', '.join(found)})")


def read_pixels(path: str | Path) -> np.ndarray:
    """All pixels, (H, W, 3) float64 as stored; IblError on a bad or truncated file."""
    path = Path(path)
    _check_file(path)
    if _is_exr(path):
        data = _exr_pixels(path)
    else:
        data = np.concatenate([s for _, s in read_strips(path)], axis=0)
    if data.size == 0:
        raise IblError(f"{path}: image has no pixels")
    # Row-major (H, W, 3): the strips come channel-planar, which made every later pass over
    # rows 2-3x slower.
    return np.ascontiguousarray(data)


def read_alpha(path: str | Path) -> np.ndarray | None:
    """The alpha channel (H, W) float64 of an 8/16-bit or float image, or None without one
    (OpenImageIO's ``alpha_channel``); rows top first, like :func:`read_pixels`."""
    path = Path(path)
    if _is_exr(path) or path.suffix.lower() in (".hdr", ".pfm"):
        return None
    inp = _open_oiio(path)
    try:
        spec = inp.spec()
        a = spec.alpha_channel
        if a < 0:
            return None
        data = inp.read_image(0, 0, a, a + 1, "float")
        if data is None:
            raise IblError(f"{path}: cannot decode alpha: {_one_line(inp.geterror()) or 'truncated or corrupt'}")
        return np.asarray(data, dtype=np.float64).reshape(spec.height, spec.width)
    finally:
        inp.close()


def read_strips(path: str | Path, rows: int = 256):
    """Yield (first row, pixels (rows, W, 3) float64) strips through OpenImageIO, top first.

    Memory stays at one strip whatever the image size; a truncated file raises an IblError
    at the strip that fails. PFM stores its scanlines bottom to top (Debevec's definition)
    and OpenImageIO hands them over in file order, so a PFM is read whole and flipped.
    """
    path = Path(path)
    if path.suffix.lower() == ".pfm":
        data = np.concatenate([s for _, s in _read_strips(path, rows)], axis=0)[::-1]
        for j in range(0, data.shape[0], rows):
            yield j, data[j:j + rows]
        return
    yield from _read_strips(path, rows)


def _read_strips(path: Path, rows: int):
    copy, _ = _rgbe_copy(path)
    try:
        inp = _open_oiio(copy or path)
        try:
            spec = None
            for sub in range(64):  # the first subimage (EXR part) with RGB
                if not inp.seek_subimage(sub, 0):
                    break
                s = inp.spec()
                if all(n in s.channelnames for n in "RGB") or sub == 0:
                    spec, chosen = s, sub
                    if all(n in s.channelnames for n in "RGB"):
                        break
            inp.seek_subimage(chosen, 0)
            if spec.width <= 0 or spec.height <= 0:
                raise IblError(f"{path}: image has no pixels ({spec.width}x{spec.height})")
            chans = _oiio_rgb_channels(spec)
            lo, hi = min(chans), max(chans) + 1
            y0 = spec.y
            for j in range(0, spec.height, rows):
                j1 = min(spec.height, j + rows)
                data = inp.read_scanlines(chosen, 0, y0 + j, y0 + j1, 0, lo, hi, "float")
                err = inp.geterror()
                if data is None or err:
                    raise IblError(f"{path}: cannot decode image at row {j}: {_one_line(err) or 'truncated or corrupt'}")
                with np.errstate(invalid="ignore", over="ignore"):  # bad texels: check_texels' business
                    data = np.asarray(data, dtype=np.float64).reshape(j1 - j, spec.width, hi - lo)
                yield j, data[..., [c - lo for c in chans]]
        finally:
            inp.close()
    finally:
        if copy:
            copy.unlink()


def write_exr(path: str | Path, rgb: np.ndarray, tx=None, finite_only: bool = True) -> Path:
    """Write (H, W, 3) linear RGB as a float32, ZIP-compressed scanline EXR, atomically (in
    the run's transaction ``tx`` when given). A NaN or infinite pixel is an IblError naming
    the file (``finite_only=False``: for tests that make bad inputs on purpose)."""
    import OpenEXR

    path = Path(path)
    if not path.parent.is_dir():
        raise IblError(f"{path}: directory does not exist")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    bad = int((~np.isfinite(rgb)).any(axis=-1).sum()) if rgb.size and finite_only else 0
    if bad:  # never write NaN or infinity: every consumer downstream would be misled
        raise IblError(f"{path}: {bad} pixel(s) are not finite (NaN or infinite): a material or dome input outside "
                       "its range reached them; nothing was written")
    with output_path(path, tx) as tmp:
        OpenEXR.File(header, {"RGB": rgb}).write(str(tmp))
    return path


def write_png(path: str | Path, img8: np.ndarray, tx=None) -> Path:
    """Write an 8-bit RGB PNG atomically (in the run's transaction ``tx`` when given)."""
    import OpenImageIO as oiio

    path = Path(path)
    with output_path(path, tx) as tmp:
        out = oiio.ImageOutput.create(str(path))
        if out is None or not out.open(str(tmp), oiio.ImageSpec(img8.shape[1], img8.shape[0], 3, "uint8")):
            raise IblError(f"{path}: cannot write PNG: {_one_line(oiio.geterror())}")
        out.write_image(np.ascontiguousarray(img8))
        out.close()
    return path


def read_texture(path: str | Path, want_alpha: bool = False) -> tuple[np.ndarray, np.ndarray | None, int]:
    """A material texture as stored: (colour channels (H, W, C) in the file's own type —
    uint8/uint16 for integer files, float32 otherwise —, alpha (H, W) float32 or None, the
    integer bit depth or 0). Read whole, in one OpenImageIO call (no float64 copy: a 2048²
    JPEG is 4 MB, not 100)."""
    import OpenImageIO as oiio

    path = Path(path)
    _check_file(path)
    if _is_exr(path) or path.suffix.lower() in (".hdr", ".pfm"):
        return read_pixels(path).astype(np.float32), None, 0
    inp = _open_oiio(path)
    try:
        spec = inp.spec()
        if spec.width <= 0 or spec.height <= 0:
            raise IblError(f"{path}: image has no pixels ({spec.width}x{spec.height})")
        base = spec.format.basetype
        bits = 8 if base in (oiio.UINT8, oiio.INT8) else 16 if base in (oiio.UINT16, oiio.INT16) else 0
        kind = "uint8" if bits == 8 else "uint16" if bits == 16 else "float"
        data = inp.read_image(0, 0, 0, spec.nchannels, kind)
        if data is None or inp.geterror():
            raise IblError(f"{path}: cannot decode image: {_one_line(inp.geterror()) or 'truncated or corrupt'}")
        data = np.asarray(data).reshape(spec.height, spec.width, spec.nchannels)
        a = spec.alpha_channel
        alpha = None
        if want_alpha and a >= 0:
            alpha = data[..., a].astype(np.float32) / (255.0 if bits == 8 else 65535.0 if bits == 16 else 1.0)
        colour = [c for c in range(spec.nchannels) if c != a][:3] or [0]
        if colour == list(range(len(colour))):  # the first channels: a view, no copy unless needed
            return (data if len(colour) == spec.nchannels else np.ascontiguousarray(data[..., :len(colour)])), \
                alpha, bits
        return np.ascontiguousarray(data[..., colour]), alpha, bits
    finally:
        inp.close()
