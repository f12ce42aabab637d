"""Options, declared once: name, default, parser, choices, help, the commands that take it
and its checks against the other options.

Every option a user can set is one :class:`Option`. A stage's ``Options`` dataclass is
made from the declarations it reads (:func:`options_class`); the runner's ``RunOptions``,
``validate``'s options and every CLI flag are derived from the same declarations
(``pipeline.run``, ``validation.validate``, ``pipeline.cli``), so adding an option is one
declaration plus its use (docs/stages.md, "Adding a stage"). An option read by several
stages is declared here; one read by a single stage is declared in that stage's file.

Nothing here imports numpy or USD: ``ibl-pipeline --help`` reads these.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stages.common import defaults

#: The commands an option can belong to.
RUN, RENDER, VALIDATE, BAKE, PROBES = "run", "render", "validate", "bake", "probes"
#: Options of every command that reads a scene.
SCENE_COMMANDS = (RUN, RENDER, VALIDATE)


class OptionError(ValueError):
    """A value a parser refuses (the CLI reports it as a usage error, exit 2)."""


@dataclass(frozen=True)
class Option:
    """One option.

    Attributes
    ----------
    name
        The field name in every options dataclass (``occlusion_rays``).
    default
        Its value when not given (the CLI shows it in ``--help``).
    help
        One sentence for ``--help`` and docs/cli.md, or a function returning it (from a
        registry's entries).
    parse
        ``parse(text) -> value`` for the CLI (raises :class:`OptionError`); None: the text.
    choices
        The valid values, or a function returning them (a registry's names).
    flags
        The CLI spellings; default ``("--" + name with dashes,)``; ``()``: not a flag (an
        operand the CLI spells itself, like the scene).
    commands
        The commands that take the flag.
    check
        ``check(options) -> message | None``: a usage error against the other options
        (``--write-transfer needs --occlusion transfer``).
    metavar, const
        argparse's: the placeholder in ``--help``; the value of a flag given without one.
    repeat
        The flag may be given several times; the value is the tuple of the parsed ones.
    """

    name: str
    default: Any = None
    help: str | Callable[[], str] = ""
    parse: Callable[[str], Any] | None = None
    choices: tuple | Callable[[], tuple] | None = None
    flags: tuple[str, ...] | None = None
    commands: tuple[str, ...] = (RUN,)
    check: Callable[[Any], str | None] | None = None
    metavar: str | None = None
    const: Any = None
    repeat: bool = False

    @property
    def cli_flags(self) -> tuple[str, ...]:
        return ("--" + self.name.replace("_", "-"),) if self.flags is None else self.flags

    def help_text(self) -> str:
        return self.help() if callable(self.help) else self.help

    def valid_choices(self) -> tuple | None:
        return self.choices() if callable(self.choices) else self.choices


def options_class(name: str, *options: Option, doc: str = "", namespace: dict | None = None,
                  frozen: bool = True) -> type:
    """A dataclass with one field per option (its default; options without a default
    first), carrying the declarations as ``__options__``."""
    required = [(o.name, Any) for o in options if o.default is dataclasses.MISSING]
    optional = [(o.name, Any, dataclasses.field(default=o.default)) for o in options
                if o.default is not dataclasses.MISSING]
    cls = dataclasses.make_dataclass(name, required + optional, frozen=frozen, namespace=namespace or {})
    cls.__options__ = tuple(options)
    cls.__doc__ = doc or f"The options {name} reads: " + ", ".join(o.name for o in options) + "."
    cls.__module__ = sys._getframe(1).f_globals.get("__name__", __name__)  # as namedtuple does
    return cls


def declarations(cls: type) -> tuple[Option, ...]:
    """The options a dataclass was made from (empty for a hand-written one)."""
    return getattr(cls, "__options__", ())


def merge(*groups) -> tuple[Option, ...]:
    """The options of ``groups`` (tuples of options, or option dataclasses), each once by
    name; two different declarations of one name are a ValueError (declared once)."""
    seen: dict[str, Option] = {}
    for g in groups:
        for o in (declarations(g) if isinstance(g, type) else g):
            if o.name in seen and seen[o.name] is not o:
                raise ValueError(f"option {o.name!r} is declared twice")
            seen[o.name] = o
    return tuple(seen.values())


def problems(opts, options) -> list[str]:
    """The usage errors of ``opts`` by the ``check`` of each of ``options``."""
    out = []
    for o in options:
        if o.check is not None:
            msg = o.check(opts)
            if msg:
                out.append(msg)
    return out


# --- parsers -------------------------------------------------------------------------

def size(text: str) -> tuple[int, int]:
    """``WxH`` -> (W, H), both positive."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise OptionError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if w < 1 or h < 1:
        raise OptionError(f"size must be positive, got {text!r}")
    return w, h


def map_size(text: str) -> tuple[int, int]:
    """A diffuse-map size within :data:`defaults.MAX_RESOLUTION`."""
    w, h = size(text)
    mw, mh = defaults.MAX_RESOLUTION
    if max(w, h) > mw or w * h > mw * mh:
        raise OptionError(
            f"{text}: at most {mw}x{mh} ({mw * mh:,} texels: the bake would hold {w * h * 24 / 2**20:,.0f} MiB "
            f"of float64 irradiance plus its kernels)")
    return w, h


def image_size(text: str) -> tuple[int, int]:
    """A render size within the OpenGL limits of :mod:`stages.common.defaults`."""
    w, h = size(text)
    if max(w, h) > defaults.MAX_RENDER_SIDE or w * h > defaults.MAX_RENDER_PIXELS:
        raise OptionError(
            f"{text}: at most {defaults.MAX_RENDER_SIDE} pixels a side and {defaults.MAX_RENDER_PIXELS:,} in all "
            f"({w * h * 16 / 2**30:.1f} GiB of float32 RGBA asked)")
    return w, h


def int_in(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An integer within [lo, hi] (hi None: unbounded)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise OptionError(f"expected an integer, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise OptionError(f"{v} is outside {lo}..{hi if hi is not None else ''}")
        return v
    return parse


def float_in(lo: float | None = None, hi: float | None = None, open_lo: bool = True,
             open_hi: bool = True) -> Callable[[str], float]:
    """A finite float within (lo, hi) (ends open unless said otherwise; None: unbounded)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise OptionError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or (lo is not None and (v <= lo if open_lo else v < lo)) \
                or (hi is not None and (v >= hi if open_hi else v > hi)):
            span = f"{'(' if open_lo else '['}{lo if lo is not None else '-inf'}, " \
                   f"{hi if hi is not None else 'inf'}{')' if open_hi else ']'}"
            raise OptionError(f"{text} is not a finite number in {span}")
        return v
    return parse


def frames(text: str) -> tuple[float, ...]:
    """``A:B`` or ``A:B:STEP`` -> the time codes A, A+STEP, ..., B (inclusive).

    >>> frames("1:2:0.5")
    (1.0, 1.5, 2.0)
    """
    try:
        parts = [float(x) for x in text.split(":")]
    except ValueError:
        parts = []
    if len(parts) not in (2, 3) or not all(map(math.isfinite, parts)) \
            or (len(parts) == 3 and parts[2] <= 0) or parts[1] < parts[0]:
        raise OptionError(f"expected A:B or A:B:STEP with A <= B and STEP > 0, got {text!r}")
    a, b, step = parts[0], parts[1], parts[2] if len(parts) == 3 else 1.0
    n = math.floor((b - a) / step + 1e-9) + 1
    return tuple(float(a + i * step) for i in range(n))


def path(text: str) -> Path:
    return Path(text)


def point(text: str) -> tuple[float, float, float]:
    """``X,Y,Z`` -> three finite floats.

    >>> point("1,2.5,-3")
    (1.0, 2.5, -3.0)
    """
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(map(math.isfinite, v)):
        raise OptionError(f"expected X,Y,Z (three finite numbers), got {text!r}")
    return v


def grid(text: str) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[int, int, int]]:
    """``X0,Y0,Z0:X1,Y1,Z1:NX,NY,NZ`` -> (corner, opposite corner, probes along each axis):
    finite corners, 1..64 probes an axis, and an axis with more than one probe has extent.

    >>> grid("0,0,0:2,1,0:3,2,1")
    ((0.0, 0.0, 0.0), (2.0, 1.0, 0.0), (3, 2, 1))
    """
    parts = text.split(":")
    if len(parts) != 3:
        raise OptionError(f"expected X0,Y0,Z0:X1,Y1,Z1:NX,NY,NZ, got {text!r}")
    lo, hi = point(parts[0]), point(parts[1])
    try:
        n = tuple(int(x) for x in parts[2].split(","))
    except ValueError:
        n = ()
    if len(n) != 3:
        raise OptionError(f"expected three probe counts NX,NY,NZ after the second ':', got {parts[2]!r}")
    if min(n) < 1 or max(n) > 64:
        raise OptionError(f"probe counts {parts[2]} must each be 1..64 (a grid of zero cells has no probes)")
    for axis, a, b, k in zip("XYZ", lo, hi, n):
        if k > 1 and a == b:
            raise OptionError(f"{k} probes along {axis} between {a:g} and {b:g}: the grid has no extent there")
    return lo, hi, n


# --- options several stages read ---------------------------------------------------------

def registry_names(module: str, registry: str) -> Callable[[], tuple[str, ...]]:
    """The names of registry ``module.registry``, looked up when first asked for: the
    registry's owner sits above this layer, so it is named, not imported."""
    def names() -> tuple[str, ...]:
        import importlib

        return getattr(importlib.import_module(module), registry).names
    return names


SCENE = Option("scene", dataclasses.MISSING, "input .usda/.usdc/.usdz (never modified)", parse=path, flags=(),
               commands=SCENE_COMMANDS)
COLOR_SPACE = Option(
    "color_space", defaults.DEFAULT_WORKING_SPACE, "linear working colour space of the bake, the references and "
    "every colour written (primvars, EXR)", choices=defaults.WORKING_SPACES, commands=(*SCENE_COMMANDS, BAKE, PROBES))
RESOLUTION = Option(
    "resolution", defaults.RESOLUTION, "diffuse-map size WxH (at most {}x{})".format(*defaults.MAX_RESOLUTION),
    parse=map_size, commands=(*SCENE_COMMANDS, BAKE))


def _method_help() -> str:
    import importlib

    methods = importlib.import_module("stages.envmap.bake").BAKE_METHODS
    return "bake method: " + "; ".join(f"{m.name}: {m.help}" for m in methods.values())


METHOD = Option("method", "auto", _method_help, choices=registry_names("stages.envmap.bake", "BAKE_METHODS"),
                commands=(*SCENE_COMMANDS, BAKE))
TOLERANCE = Option("tolerance", defaults.TOLERANCE, "auto: largest relative RMS (and max) error of E over the sphere",
                   parse=float_in(0.0, 1.0), commands=(*SCENE_COMMANDS, BAKE))
SH_ORDER = Option("sh_order", 2, f"sh: SH order, 0..{defaults.MAX_SH_ORDER} (2 = 9 coefficients)",
                  parse=int_in(0, defaults.MAX_SH_ORDER), commands=(*SCENE_COMMANDS, BAKE))
SH_WINDOW = Option("sh_window", "none", "sh: window on the SH bands (auto: narrow until E >= 0)",
                   choices=("none", "hann", "lanczos", "auto"), commands=(*SCENE_COMMANDS, BAKE))
FRAMES = Option("frames", (), "render time codes A..B (inclusive) as a numbered sequence NAME.####.png",
                parse=frames, metavar="A:B[:STEP]", commands=(RUN, RENDER),
                check=lambda o: "--frames and --turntable: give one of them"
                if o.frames and getattr(o, "turntable", 0) else None)
WRITE_MAPS = Option("write_maps", None, "also write the diffuse maps (and the specular ladder) as EXR into DIR",
                    parse=path, metavar="DIR")
SHADING = Option("shading", "vertex", "vertex: the paper's per-vertex colours; pixel: diffuse-map lookup per fragment",
                 choices=("vertex", "pixel"), commands=SCENE_COMMANDS)
SPECULAR = Option("specular", "on", "pixel shading: the materials' specular lobes from the dome's prefiltered "
                  "ladder (on), or diffuse only (off)", choices=("on", "off"), commands=SCENE_COMMANDS)
SANITIZE = Option("sanitize", None, "replace bad texels instead of failing: NaN/Inf by 0 (zero) or by the mean "
                  "of their good neighbours (mean); negatives by 0", choices=("zero", "mean"), const="zero",
                  commands=(*SCENE_COMMANDS, BAKE, PROBES))
MAX_MAP_WIDTH = Option("max_map_width", defaults.MAX_MAP_WIDTH, "lat-long maps wider than this are reduced "
                       "(power-preserving) while read", parse=int_in(defaults.MIN_MAP_WIDTH, defaults.MAX_MAP_WIDTH_LIMIT),
                       metavar="PIXELS")
USE_PROBES = Option("probes", "on", "light each element by the scene's IblLightProbe prims around it (on), or by its "
                    "domes alone, as other renderers do (off)", choices=("on", "off"), commands=SCENE_COMMANDS)
