"""Colour spaces: decoding textures and converting colours into the run's working space.

Names are USD's colour-space tokens (``Gf.ColorSpaceNames``, USD 26.11), each a pair of
RGB primaries/white point and a transfer function:

======================  ============================  ==========
token                   colour-science colourspace     transfer
======================  ============================  ==========
``lin_rec709_scene``    ITU-R BT.709                   linear
``srgb_rec709_scene``   ITU-R BT.709                   sRGB
``g22_rec709_scene``    ITU-R BT.709                   gamma 2.2
``g24_rec709_scene``    ITU-R BT.709                   gamma 2.4
``g18_rec709_scene``    ITU-R BT.709                   gamma 1.8
``lin_ap1_scene``       ACEScg                         linear
``srgb_ap1_scene``      ACEScg                         sRGB
``g22_ap1_scene``       ACEScg                         gamma 2.2
``lin_ap0_scene``       ACES2065-1                     linear
``lin_rec2020_scene``   ITU-R BT.2020                  linear
``lin_p3d65_scene``     P3-D65                         linear
``srgb_p3d65_scene``    P3-D65                         sRGB
``lin_adobergb_scene``  Adobe RGB (1998)               linear
``g22_adobergb_scene``  Adobe RGB (1998)               gamma 563/256
``lin_ciexyzd65_scene`` CIE XYZ (D65)                  linear
``raw``, ``data``,      none: values used as they are
``identity``
======================  ============================  ==========

Primaries are converted with colour-science's ``matrix_RGB_to_RGB`` and Bradford
chromatic adaptation — the same matrices as ``Gf.ColorSpace.Convert`` (checked in the
tests to 3e-5; Adobe RGB's primaries differ from Gf's in the fifth digit). Only
*working* spaces must be linear (:data:`WORKING_SPACES`).

References
----------
IEC 61966-2-1 (sRGB); SMPTE ST 2065-1 / S-2014-004 (ACES, ACEScg); ITU-R BT.709, BT.2020;
OpenUSD ``GfColorSpace``; colour-science ``colour.RGB_to_RGB``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from stages.common.defaults import WORKING_SPACES
from stages.common.errors import IblError

_SPACES = {
    "lin_rec709_scene": ("ITU-R BT.709", "linear"),
    "srgb_rec709_scene": ("ITU-R BT.709", "srgb"),
    "g22_rec709_scene": ("ITU-R BT.709", 2.2),
    "g24_rec709_scene": ("ITU-R BT.709", 2.4),
    "g18_rec709_scene": ("ITU-R BT.709", 1.8),
    "lin_ap1_scene": ("ACEScg", "linear"),
    "srgb_ap1_scene": ("ACEScg", "srgb"),
    "g22_ap1_scene": ("ACEScg", 2.2),
    "lin_ap0_scene": ("ACES2065-1", "linear"),
    "lin_rec2020_scene": ("ITU-R BT.2020", "linear"),
    "lin_p3d65_scene": ("P3-D65", "linear"),
    "srgb_p3d65_scene": ("P3-D65", "srgb"),
    "lin_adobergb_scene": ("Adobe RGB (1998)", "linear"),
    "g22_adobergb_scene": ("Adobe RGB (1998)", 563 / 256),  # Adobe's 2.19921875, as Gf uses
    "lin_ciexyzd65_scene": ("XYZ", "linear"),
}
PASSTHROUGH = ("raw", "data", "identity")
# The spaces a run may work in (stages.common.defaults.WORKING_SPACES) are the linear ones here.
assert WORKING_SPACES == tuple(k for k, (_, tf) in _SPACES.items() if tf == "linear")
#: Aliases seen in files and older USD (OIIO's "Rec709" for PFM, "sRGB", "linear", ...).
_ALIASES = {
    "srgb": "srgb_rec709_scene", "srgb_texture": "srgb_rec709_scene", "srgb_tx": "srgb_rec709_scene",
    "linear": "lin_rec709_scene", "rec709": "lin_rec709_scene", "lin_srgb": "lin_rec709_scene",
    "scene-linear rec.709-srgb": "lin_rec709_scene", "acescg": "lin_ap1_scene",
    "aces2065-1": "lin_ap0_scene", "lin_rec2020": "lin_rec2020_scene", "xyz": "lin_ciexyzd65_scene",
}


def canonical(name: str, where: str = "") -> str:
    """The USD token for a colour-space name (case-insensitive aliases accepted)."""
    key = str(name).strip()
    if key in _SPACES or key in PASSTHROUGH:
        return key
    alias = _ALIASES.get(key.lower())
    if alias is None:
        raise IblError(f"{where + ': ' if where else ''}unknown colour space {name!r} "
                       f"(known: {', '.join(list(_SPACES) + list(PASSTHROUGH))})")
    return alias


def linear_of(space: str) -> str:
    """The linear space with the same primaries (``srgb_rec709_scene`` -> ``lin_rec709_scene``)."""
    space = canonical(space)
    if space in PASSTHROUGH:
        return "lin_rec709_scene"
    prim = _SPACES[space][0]
    return next(k for k, (p, tf) in _SPACES.items() if p == prim and tf == "linear")


def decode_transfer(rgb: np.ndarray, space: str) -> np.ndarray:
    """Encoded values -> linear values of ``space``'s primaries."""
    space = canonical(space)
    if space in PASSTHROUGH:
        return np.asarray(rgb, dtype=np.float64)
    tf = _SPACES[space][1]
    c = np.asarray(rgb, dtype=np.float64)
    if tf == "linear":
        return c
    if tf == "srgb":
        return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)
    return np.sign(c) * np.abs(c) ** tf


def decode_levels(rgb: np.ndarray, space: str) -> np.ndarray:
    """:func:`decode_transfer` for values read from an 8- or 16-bit image (k / (2^b − 1)):
    by a lookup table of the 2^b levels (the same numbers up to the float32 rounding of
    the stored levels) in a quarter of the time; other values go through
    :func:`decode_transfer`.

    >>> x = np.array([0, 64, 255]) / 255.0
    >>> bool(np.array_equal(decode_levels(x, "srgb_rec709_scene"), decode_transfer(x, "srgb_rec709_scene")))
    True
    """
    c = np.asarray(rgb, dtype=np.float64)
    if canonical(space) in PASSTHROUGH or _SPACES[canonical(space)][1] == "linear":
        return c
    for top in (255, 65535):
        q = np.rint(c * top)
        # Within 1% of a level (float32 decoding of k / 65535 is off by up to 0.4%).
        if np.abs(c * top - q).max(initial=0.0) < 0.01 and q.min(initial=0.0) >= 0 and q.max(initial=0.0) <= top:
            lut = decode_transfer(np.arange(top + 1) / top, space)
            return lut[q.astype(np.int64)]
    return decode_transfer(c, space)


@lru_cache(maxsize=64)
def _matrix(src: str, dst: str) -> np.ndarray:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour warns about optional plotting back-ends
        import colour

    def cs(name):
        return None if name == "XYZ" else colour.RGB_COLOURSPACES[name]

    a, b = cs(_SPACES[src][0]), cs(_SPACES[dst][0])
    if a is not None and b is not None:
        return np.asarray(colour.matrix_RGB_to_RGB(a, b, chromatic_adaptation_transform="Bradford"))
    d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    if a is None and b is None:
        return np.eye(3)
    if a is None:  # XYZ (D65) -> RGB
        return _adapted(colour, b.matrix_XYZ_to_RGB, d65, b.whitepoint, inverse=False)
    return _adapted(colour, a.matrix_RGB_to_XYZ, a.whitepoint, d65, inverse=True)


def _adapted(colour, m, w_from, w_to, inverse):
    cat = colour.adaptation.matrix_chromatic_adaptation_VonKries(
        colour.xy_to_XYZ(w_from), colour.xy_to_XYZ(w_to), transform="Bradford")
    return np.asarray(cat @ m if inverse else m @ cat)


def primaries_matrix(src: str, dst: str) -> np.ndarray:
    """3x3 M with rgb_dst = M @ rgb_src for linear values (identity for pass-through)."""
    src, dst = canonical(src), canonical(dst)
    if src in PASSTHROUGH or dst in PASSTHROUGH or src == dst or _SPACES[src][0] == _SPACES[dst][0]:
        return np.eye(3)
    return _matrix(src, dst)


def chromaticities_matrix(chroma, dst: str) -> np.ndarray:
    """3x3 M from an EXR ``chromaticities`` (rx ry gx gy bx by wx wy) RGB into ``dst``."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    c = np.asarray(chroma, dtype=np.float64).reshape(4, 2)
    src = colour.RGB_Colourspace("EXR chromaticities", c[:3], c[3], use_derived_matrix_RGB_to_XYZ=True,
                                 use_derived_matrix_XYZ_to_RGB=True)
    if _SPACES[dst][0] == "XYZ":
        d65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
        return _adapted(colour, src.matrix_RGB_to_XYZ, src.whitepoint, d65, inverse=True)
    return np.asarray(colour.matrix_RGB_to_RGB(src, colour.RGB_COLOURSPACES[_SPACES[dst][0]],
                                               chromatic_adaptation_transform="Bradford"))


@lru_cache(maxsize=64)
def is_identity(space: str, working: str) -> bool:
    """Whether :func:`to_working` from ``space`` to ``working`` leaves values unchanged (a
    linear transfer and the same primaries), so that callers may skip it.

    >>> is_identity("lin_rec709_scene", "lin_rec709_scene"), is_identity("srgb_rec709_scene", "lin_rec709_scene")
    (True, False)
    """
    c = canonical(space)
    return (c in PASSTHROUGH or _SPACES[c][1] == "linear") and _same_primaries(space, working)


@lru_cache(maxsize=64)
def _same_primaries(space: str, working: str) -> bool:
    return bool(np.array_equal(primaries_matrix(space, working), np.eye(3)))


def to_working(rgb: np.ndarray, space: str, working: str) -> np.ndarray:
    """Encoded colour(s) in ``space`` -> linear ``working`` values (last axis RGB).

    >>> to_working(np.array([1.0, 1.0, 1.0]), "srgb_rec709_scene", "lin_rec709_scene").tolist()
    [1.0, 1.0, 1.0]
    """
    lin = decode_transfer(rgb, space)
    return lin if _same_primaries(space, working) else lin @ primaries_matrix(space, working).T
