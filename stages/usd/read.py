"""Reading USD: opening a stage, time samples, transforms, colour spaces, shader inputs.

Helpers for the stages that read the composed stage (scene, materials); the USD facts
they rely on are in docs/conventions.md ("USD").
"""

from __future__ import annotations

import contextlib
import os
import re
from functools import lru_cache
from pathlib import Path

import numpy as np

import schemas
from stages.common.capture import captured_stderr
from stages.common.errors import IblError


def array(value, dtype) -> np.ndarray:
    """A USD array value (VtArray, a list, or None for no value) as a numpy array of
    ``dtype``: a zero-copy view through the buffer protocol, then one cast. Asking
    ``np.asarray`` for the dtype directly goes element by element (about 8x slower)."""
    if value is None:
        return np.zeros(0, dtype=dtype)
    return np.asarray(value).astype(dtype, copy=False)


def at_or_under(path: str, root: str) -> bool:
    """Whether prim path ``path`` is ``root`` or below it (``/A/B`` is under ``/A``, not
    under ``/A/Be``; every path is under ``/``)."""
    root = root.rstrip("/")
    return path == root or path.startswith(root + "/")


def open_stage(path: str | Path):
    """Open a USD stage with every payload loaded; IblError on a missing or bad file."""
    from pxr import Tf, Usd

    schemas.register_usd()  # IblLightProbe, where pxr was loaded before the schemas package
    path = Path(path)
    if not path.exists():
        raise IblError(f"{path}: scene file not found")
    if path.is_dir():
        raise IblError(f"{path}: the scene is a directory, not a USD file")
    checked = check_layer_files(path)  # held while the stage opens: USD finds them open, not parses them again
    try:
        stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        raise IblError(f"{path}: cannot open USD stage: {tf_message(exc)}") from None
    del checked  # the stage holds its layers now
    if stage is None:
        raise IblError(f"{path}: cannot open USD stage")
    return stage


#: Layer files USD opens by reading them whole: each must be a regular file first (USD
#: opens a FIFO or a character device blocking, and would wait for ever).
LAYER_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")


def _regular(path: Path, what: str) -> None:
    import stat

    try:
        mode = os.stat(path).st_mode
    except OSError:
        return  # missing: USD says so, as a composition error
    if not stat.S_ISREG(mode):
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) \
            else "a socket" if stat.S_ISSOCK(mode) else "not a regular file"
        raise IblError(f"{path}: {what} is {kind}, not a USD file (it would be read for ever)")


def check_layer_files(root: Path) -> list:
    """Refuse a scene whose root layer, or any layer file it composes (sublayers, references,
    payloads, recursively), is not a regular file; the layers are opened only once checked.
    Returns the layers opened, for the caller to hold while it opens the stage."""
    from pxr import Sdf

    _regular(Path(root), "the scene")
    seen, todo, layers = set(), [str(Path(root).resolve())], []
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            layer = Sdf.Layer.FindOrOpen(p)
        except Exception:
            layer = None
        if layer is None:
            continue
        layers.append(layer)
        for dep in layer.GetCompositionAssetDependencies():
            dep_path = layer.ComputeAbsolutePath(dep) if dep else ""
            if not dep_path or "[" in dep_path or "://" in dep_path:
                continue  # a package member or another resolver's asset
            if Path(dep_path).suffix.lower() in LAYER_SUFFIXES:
                _regular(Path(dep_path), f"a layer of {Path(p).name}")
                todo.append(dep_path)
    return layers


def tf_message(exc: Exception) -> str:
    """The message of a ``Tf.ErrorException`` without USD's C++ location noise: of each
    ``Error in 'fn' at line N in file F : 'message'`` the message, the first (most
    specific) one, without the ``pxrInternal_...::`` namespace.

    >>> tf_message(Exception("\\n\\tError in 'f' at line 4 in file x.cpp : 'Failed to open layer @a@'"))
    'Failed to open layer @a@'
    """
    import re

    try:
        text = str(exc)
    except UnicodeDecodeError:  # USD's message quotes the file's own bytes, which are not UTF-8
        return "the file holds bytes that are not UTF-8 text where USD expects text"
    messages = []
    for part in re.split(r"\n?\s*Error in '", text):
        m = re.search(r" in file \S+ : '(.*)'\s*$", part, re.S)
        if m:
            messages.append(" ".join(m.group(1).split()))
    text = messages[0] if messages else first_line(exc)
    return re.sub(r"pxrInternal_v[\d_]+__pxrReserved__::", "", text)


def first_line(exc: Exception) -> str:
    try:
        text = str(exc)
    except UnicodeDecodeError:
        return type(exc).__name__
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    for ln in lines:
        if ln.startswith("Error") or "Failed" in ln or "error" in ln.lower():
            return ln
    return lines[-1] if lines else type(exc).__name__


def matrix(m) -> np.ndarray:
    return np.array(m, dtype=np.float64).reshape(4, 4)


def xform_times(prim, time_range) -> set[float]:
    """Authored xform sample times of ``prim`` and its ancestors."""
    from pxr import UsdGeom

    times: set[float] = set()
    p = prim
    while p and not p.IsPseudoRoot():
        xf = UsdGeom.Xformable(p)
        if xf:
            times.update(xf.GetTimeSamples())
        p = p.GetParent()
    return in_range(times, time_range)


def in_range(times, time_range) -> set[float]:
    if time_range is None:
        return set(times)
    lo, hi = time_range
    return {t for t in times if lo <= t <= hi}


def attr_times(attrs, time_range) -> set[float]:
    times: set[float] = set()
    for a in attrs:
        if a and a.IsValid():
            times.update(a.GetTimeSamples())
    return in_range(times, time_range)


def codes(times: list):
    """Time codes for a list of times, where None is the default time."""
    from pxr import Usd

    return [Usd.TimeCode.Default() if t is None else Usd.TimeCode(t) for t in times]


class XformCaches:
    """One UsdGeom.XformCache per time code, shared by every prim."""

    def __init__(self):
        self._caches = {}

    def l2w(self, prim, code) -> np.ndarray:
        from pxr import UsdGeom

        key = None if code.IsDefault() else code.GetValue()
        cache = self._caches.get(key)
        if cache is None:
            cache = self._caches[key] = UsdGeom.XformCache(code)
        return matrix(cache.GetLocalToWorldTransform(prim))


def authored_color_space(attr) -> str | None:
    """The colour space authored for ``attr``: its own metadata, else the nearest
    ``Usd.ColorSpaceAPI`` on its prim or an ancestor (USD 26.11); None if neither."""
    from pxr import Usd

    if not attr:
        return None
    if attr.HasColorSpace():
        return str(attr.GetColorSpace())
    prim = attr.GetPrim()
    while prim and not prim.IsPseudoRoot():
        if prim.HasAPI(Usd.ColorSpaceAPI):
            name = Usd.ColorSpaceAPI(prim).GetColorSpaceNameAttr().Get()
            if name:
                return str(name)
        prim = prim.GetParent()
    return None


def input_value(shader, name, default=None):
    """Value of a shader input, following connections to material interface inputs."""
    from pxr import UsdShade

    inp = shader.GetInput(name)
    if not inp:
        return default
    attrs = inp.GetValueProducingAttributes()
    if attrs and UsdShade.Input.IsInput(attrs[0]):
        v = attrs[0].Get()
        return default if v is None else v
    return default


@lru_cache(maxsize=1)
def temp_dir() -> Path:
    """The one directory (per process, removed at exit) for assets copied out of USDZ packages."""
    import atexit
    import shutil
    import tempfile

    from stages.common.atomic import private_tree_prefix

    d = Path(tempfile.mkdtemp(prefix=private_tree_prefix("usdz")))  # swept at the next start if we are killed
    atexit.register(shutil.rmtree, d, True)
    return d


#: The start of each diagnostic USD prints (TfDiagnosticMgr's default output).
_DIAGNOSTIC = re.compile(r"^(Warning|Error|Coding Error|Runtime Error|Fatal Error|Status): ", re.M)


def parse_diagnostics(text: str) -> list[str]:
    """USD's printed diagnostics -> one message each, without the C++ location prefix.

    >>> parse_diagnostics("Warning: in f at line 3 of x.cpp -- Could not open asset @a@\\n")
    ['Could not open asset @a@']
    """
    starts = [m.start() for m in _DIAGNOSTIC.finditer(text)]
    out = []
    for a, b in zip(starts, starts[1:] + [len(text)]):
        msg = " ".join(text[a:b].split())
        head, sep, tail = msg.partition(" -- ")
        out.append(tail if sep else msg.split(": ", 1)[1])
    return out


@contextlib.contextmanager
def usd_diagnostics():
    """Capture what USD prints on stderr while the block runs, instead of streaming it to
    the user; yields a list that holds the messages once the block ends."""
    messages: list[str] = []
    with captured_stderr() as text:
        yield messages
    messages.extend(parse_diagnostics(text[0] if text else ""))


def summarise(messages: list[str], what: str) -> str | None:
    """One line for many diagnostics: their count and the first one (None when there are none)."""
    if not messages:
        return None
    first = messages[0] if len(messages[0]) <= 300 else messages[0][:297] + "..."
    more = f" ({len(messages) - 1} more)" if len(messages) > 1 else ""
    return f"USD reported {len(messages)} problem(s) {what}; first: {first}{more}"


def check_composition(stage, path) -> None:
    """Refuse a stage whose composition has a cycle (USD only warns and drops the arc)."""
    from pxr import Pcp

    for err in stage.GetCompositionErrors():
        if err.errorType == Pcp.ErrorType_ArcCycle:
            text = " ".join(str(err).split())
            raise IblError(f"{path}: cyclic composition arc ({text[:240]})")
