"""MaterialX looks, read with the ``MaterialX`` package, as UsdMtlx would compose them.

usd-core has no file-format plugin for ``.mtlx``: an arc such as OpenChessSet's
``def Scope "Materials" (references = @./Pawn_mat.mtlx@</MaterialX/Materials>)`` fails to
compose and the bindings to ``</Pawn/Materials/M_Pawn_Body_B>`` point at nothing. Here:

* :func:`find_arcs` finds every reference or payload to a ``.mtlx`` in the composed stage's
  prim stacks (variants included: the stack is the composed one), resolving the asset
  path from the authoring layer through Ar;
* each document is read once, with MaterialX's standard libraries (offline) as its data
  library; relative image names resolve against the document's directory and the
  ``fileprefix`` in force;
* as UsdMtlx does, a target of ``/MaterialX/Materials`` makes every material of the
  document a child ``<referencing prim>/<material name>`` (a target of one material makes
  the referencing prim that material); :func:`stub` defines those Material prims in the
  stage's session layer, so that UsdShade's own binding resolution (strength, purpose,
  inheritance, collections) finds them;
* :func:`surface` reduces a material's surface shader to a
  :class:`~stages.looks.graph.Surface`: ``standard_surface``, ``open_pbr_surface`` and
  ``UsdPreviewSurface``, their inputs from constants or node graphs of ``image`` /
  ``tiledimage`` (with their colour space and address modes), ``texcoord`` /
  ``geompropvalue`` for the texture coordinates, and ``constant``, ``multiply``, ``divide``,
  ``add``, ``subtract``, ``mix``, ``convert``, ``extract``, ``separate2/3/4``,
  ``combine2/3/4`` (what a 1.38 ``swizzle`` becomes when MaterialX upgrades the document),
  ``dot`` and ``normalmap``. Any other node gives the input's default, with one note naming
  the node and the material.

Diffuse albedo per model (the Autodesk Standard Surface and OpenPBR specifications;
subsurface taken as diffuse light of its colour, as a per-vertex model can):

    standard_surface:  (1 − metalness)(1 − transmission)[(1 − subsurface) base · base_color + subsurface · subsurface_color]
    open_pbr_surface:  (1 − base_metalness)(1 − transmission_weight)[(1 − subsurface_weight) base_weight · base_color
                       + subsurface_weight · subsurface_color]

References
----------
MaterialX Specification 1.39 (standard nodes, ``image``, colour spaces); Autodesk Standard
Surface 1.0.1; OpenPBR Surface 1.1; OpenUSD ``usdMtlx`` (the namespace mapping).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from stages.common.errors import IblError
from stages.images import color
from stages.looks.graph import Const, Field, Images, Surface, Value, as_colour, broadcast, combine, image_field, scaled

MATERIALS_ROOT = "/MaterialX/Materials"

#: MaterialX colour-space names -> ours (USD tokens).
COLOR_SPACES = {
    "lin_rec709": "lin_rec709_scene", "srgb_texture": "srgb_rec709_scene", "g22_rec709": "g22_rec709_scene",
    "g18_rec709": "g18_rec709_scene", "rec709_display": "g24_rec709_scene", "acescg": "lin_ap1_scene",
    "lin_ap1": "lin_ap1_scene", "g22_ap1": "g22_ap1_scene", "srgb_ap1": "srgb_ap1_scene",
    "lin_adobergb": "lin_adobergb_scene", "adobergb": "g22_adobergb_scene", "lin_displayp3": "lin_p3d65_scene",
    "srgb_displayp3": "srgb_p3d65_scene", "none": "raw", "": "lin_rec709_scene",
}
_ADDRESS = {"periodic": "repeat", "clamp": "clamp", "mirror": "mirror", "constant": "black"}


@dataclass(frozen=True)
class Arc:
    """A reference or payload to a MaterialX document: the prim it is on, the document
    (absolute path) and the target prim path in it."""

    prim: str
    document: str
    target: str


@dataclass
class Look:
    """One document's materials mapped into the scene: prim path -> material node."""

    document: str
    materials: dict = field(default_factory=dict)


def version() -> str:
    import MaterialX as mx

    return mx.getVersionString()


def find_arcs(stage) -> list[Arc]:
    """Every reference or payload to a ``.mtlx`` asset in the composed prim stacks
    (prepended, appended, explicit and legacy ``add`` items alike)."""
    from pxr import Sdf, Usd

    arcs, seen = [], set()
    for prim in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate)):
        if not (prim.HasAuthoredReferences() or prim.HasAuthoredPayloads()):
            continue  # no arc in any spec of its stack (a cheap query; the stack walk is not)
        for spec in prim.GetPrimStack():
            items = []
            # the list op as one value: its proxies (spec.referenceList.prependedItems, ...)
            # cost more per access than the whole read of one list op
            for key, has in (("references", spec.hasReferences), ("payload", spec.hasPayloads)):
                if has:
                    items += spec.GetInfo(key).GetAddedOrExplicitItems()
            for item in items:
                if not item.assetPath.lower().endswith(".mtlx"):
                    continue
                doc = Sdf.ComputeAssetPathRelativeToLayer(spec.layer, item.assetPath)
                key = (str(prim.GetPath()), doc, str(item.primPath))
                if key not in seen:
                    seen.add(key)
                    arcs.append(Arc(str(prim.GetPath()), _resolve(doc), str(item.primPath) or MATERIALS_ROOT))
    return arcs


def _resolve(asset: str) -> str:
    from pxr import Ar

    resolved = Ar.GetResolver().Resolve(asset)
    return str(resolved) if resolved else asset


@lru_cache(maxsize=1)
def _stdlib():
    import MaterialX as mx

    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    return lib


def read_document(path: str):
    """The MaterialX document at ``path``, the standard libraries as its data library;
    IblError naming the file when it is missing or malformed.

    The document is not put through ``Document.validate()`` (a large part of reading
    OpenChessSet's seven): what the evaluator reads is checked as it is read (a missing
    texture, an unknown node or surface is named), and a malformed file fails to parse."""
    import MaterialX as mx

    if not Path(path).is_file():
        raise IblError(f"{path}: MaterialX document not found")
    doc = mx.createDocument()
    try:
        mx.readFromXmlFile(doc, path)
    except Exception as exc:  # MaterialX raises its own ExceptionParseError and friends
        raise IblError(f"{path}: cannot read MaterialX document: {' '.join(str(exc).split())[:200]}") from None
    return doc


def looks(arcs: list[Arc]) -> tuple[list[Look], dict, list[str]]:
    """Read each document once and map its materials into the scene namespace: (looks, the
    documents by path, notes)."""
    docs, out, notes = {}, [], []
    for arc in arcs:
        if arc.document not in docs:
            docs[arc.document] = read_document(arc.document)
        doc = docs[arc.document]
        nodes = {m.getName(): m for m in doc.getMaterialNodes()}
        look = Look(arc.document)
        target = arc.target.rstrip("/")
        if target == MATERIALS_ROOT:
            for name, node in nodes.items():
                look.materials[f"{arc.prim}/{name}"] = node
        elif target.startswith(MATERIALS_ROOT + "/") and target.rsplit("/", 1)[1] in nodes:
            look.materials[arc.prim] = nodes[target.rsplit("/", 1)[1]]
        else:
            notes.append(f"{arc.prim}: MaterialX target {arc.target} of {Path(arc.document).name} is not read "
                         f"(only {MATERIALS_ROOT} and its materials)")
        out.append(look)
    return out, docs, notes


def stub(stage, looks: list[Look]) -> None:
    """Define each mapped material as a Material prim in the session layer (no shading:
    only for UsdShade's binding resolution)."""
    from pxr import Sdf

    layer = stage.GetSessionLayer()
    with Sdf.ChangeBlock():
        for look in looks:
            for path in look.materials:
                spec = Sdf.CreatePrimInLayer(layer, path)
                spec.specifier = Sdf.SpecifierDef
                spec.typeName = "Material"


# ---- node graphs -------------------------------------------------------------------------

_CHANNELS = {"float": 1, "color3": 3, "vector3": 3, "color4": 4, "vector4": 4, "vector2": 2, "integer": 1,
             "boolean": 1}


#: MaterialX types whose values are numbers (a colour, a vector, a float, ...).
_NUMERIC_TYPES = ("float", "integer", "boolean", "color3", "color4", "vector2", "vector3", "vector4")


class _Graph:
    """Evaluates the inputs of one material's surface shader into Const / Field values."""

    def __init__(self, material: str, images: Images, working: str, document: str):
        self.material, self.images, self.working = material, images, working
        self.directory = Path(document).parent
        self.notes: list[str] = []
        self.memo: dict = {}  # one value per (node, output, channels): a node read twice is one object
        self.document = document
        self._active: list = []  # the nodes being evaluated, outermost first: a cycle is named by them
        self._open: dict = {}  # their names (how many times each is open), for an O(1) cycle test

    def input(self, node, name: str, channels: int):
        """Input ``name`` of ``node``: its value, its connection, or the nodedef's default."""
        inp = node.getInput(name)
        if inp is None:
            doc = node.getDocument()
            if not doc.hasDataLibrary():  # the standard libraries, loaded when a default is first needed
                doc.setDataLibrary(_stdlib())
            nd = node.getNodeDef()
            default = nd.getActiveInput(name) if nd is not None else None
            return self.constant(default, channels) if default is not None else None
        return self.value(inp, channels)

    def value(self, inp, channels: int):
        upstream = inp.getConnectedNode()
        if upstream is not None:
            # the output of a multi-output node (separate3's outr, ...): named on the input,
            # or on the node graph's output the input connects to
            via = inp.getConnectedOutput() if inp.getNodeGraphString() else None
            return self.node(upstream, channels, (via if via is not None else inp).getOutputString())
        if inp.hasInterfaceName():
            graph = inp.getParent().getParent()
            iface = graph.getInput(inp.getInterfaceName()) if graph is not None else None
            if iface is not None:
                return self.value(iface, channels)
        return self.constant(inp, channels)

    def numbers(self, inp, length: int | None = None, integer: bool = False, lo=None, hi=None) -> np.ndarray:
        """The finite number(s) of input ``inp`` ((k,) float64), or an IblError naming the
        document, the node and the input: a foreseeable bad value (a string or a matrix
        where a colour is read, NaN, a wrong count, an index out of range) is one line."""
        where = f"{self.document}: MaterialX input {inp.getName()} of {inp.getParent().getName()} in {self.material}"
        if inp.getType() not in _NUMERIC_TYPES:
            raise IblError(f"{where} has type {inp.getType()}; a number or colour is expected here")
        v = inp.getValue()
        try:
            arr = np.atleast_1d(np.asarray(v.asTuple() if hasattr(v, "asTuple") else v, dtype=np.float64))
        except (TypeError, ValueError):
            raise IblError(f"{where}: {inp.getValueString()!r} is not a number") from None
        if arr.ndim != 1 or not np.isfinite(arr).all() or (length is not None and len(arr) != length) \
                or (integer and not np.array_equal(arr, np.round(arr))) \
                or (lo is not None and (arr < lo).any()) or (hi is not None and (arr > hi).any()):
            want = f"{length} finite number(s)" if length else "finite numbers"
            want += " that are whole" if integer else ""
            want += f" within {lo}..{hi}" if lo is not None or hi is not None else ""
            raise IblError(f"{where}: {inp.getValueString()!r} is not {want}")
        return arr

    def constant(self, inp, channels: int):
        if inp.getValue() is None:
            return None
        arr = self.numbers(inp)
        if inp.getType() in ("color3", "color4"):
            space = COLOR_SPACES.get(inp.getActiveColorSpace(), None)
            if space is None:
                space = color.canonical(inp.getActiveColorSpace(), f"MaterialX {self.material}")
            arr = np.concatenate([color.to_working(color.decode_transfer(arr[:3], space), color.linear_of(space),
                                                   self.working), arr[3:]])
        return Const(broadcast(arr[None, :], channels)[0])

    def node(self, node, channels: int, output: str = ""):
        key = (node.getNamePath(), output, channels)
        if key not in self.memo and key[0] in self._open:
            start = next(i for i, k in enumerate(self._active) if k[0] == key[0])
            loop = " -> ".join(k[0] for k in self._active[start:]) + f" -> {key[0]}"
            raise IblError(f"{self.document}: MaterialX graph of {self.material} has a cycle: {loop}")
        if key not in self.memo:
            self._active.append(key)
            self._open[key[0]] = self._open.get(key[0], 0) + 1
            try:
                self._evaluate(node, channels, output, key)
            finally:
                self._active.pop()
                self._open[key[0]] -= 1
                if not self._open[key[0]]:
                    del self._open[key[0]]
        return self.memo[key]

    def _evaluate(self, node, channels: int, output: str, key) -> None:
        cat = node.getCategory()
        if cat in ("separate2", "separate3", "separate4"):
            self.memo[key] = self._separate(node, channels, output)
        elif hasattr(self, "_" + cat):
            self.memo[key] = getattr(self, "_" + cat)(node, channels)
        else:
            self.notes.append(f"MaterialX node {node.getName()} ({cat}) of {self.material} is not read; "
                              "the input's default is used")
            self.memo[key] = None

    def _texcoords(self, node):
        """The st primvar an image reads: its texcoord input's texcoord/geompropvalue node."""
        inp = node.getInput("texcoord")
        up = inp.getConnectedNode() if inp is not None else None
        if up is None:
            return "st"
        if up.getCategory() == "texcoord":
            index = up.getInput("index")
            i = int(self.numbers(index, 1, integer=True, lo=0, hi=7)[0]) if index is not None else 0
            return "st" if i == 0 else f"st{i}"
        if up.getCategory() == "geompropvalue":
            prop = up.getInput("geomprop")
            return str(prop.getValue()) if prop is not None else "st"
        self.notes.append(f"texcoord of {node.getName()} in {self.material} comes from {up.getCategory()}, "
                          "which is not read; st is used")
        return "st"

    def _image(self, node, channels: int, tiled: bool = False):
        file_in = node.getInput("file")
        if file_in is None or not file_in.getValueString():
            return self.input(node, "default", channels)
        name = file_in.getActiveFilePrefix() + file_in.getValueString()  # what getResolvedValueString
        # gives without its string resolver (slow per call); a <UDIM> or other token is not read
        if "<" in name:
            self.notes.append(f"MaterialX image {node.getName()} of {self.material} names {name!r}: "
                              "tokens such as <UDIM> are not read; the input's default is used")
            return self.input(node, "default", channels)
        path = Path(name) if Path(name).is_absolute() else self.directory / name
        if not path.is_file():
            raise IblError(f"{path}: texture of MaterialX image {node.getName()} ({self.material}) not found")
        ntype = node.getType()
        space = "raw"
        if ntype in ("color3", "color4"):
            cs = file_in.getActiveColorSpace()
            space = COLOR_SPACES.get(cs) or color.canonical(cs, f"MaterialX image {node.getName()}")
        u = node.getInput("uaddressmode")
        v = node.getInput("vaddressmode")
        wrap_s = _ADDRESS.get(u.getValueString() if u is not None else "periodic", "repeat")
        wrap_t = _ADDRESS.get(v.getValueString() if v is not None else "periodic", "repeat")
        tiling, offset = (1.0, 1.0), (0.0, 0.0)
        if tiled:
            t, o = node.getInput("uvtiling"), node.getInput("uvoffset")
            tiling = tuple(self.numbers(t, 2)) if t is not None else (1.0, 1.0)
            offset = tuple(self.numbers(o, 2)) if o is not None else (0.0, 0.0)
        out_channels = _CHANNELS.get(ntype, 3)
        f = image_field(self.images, str(path), space, min(out_channels, 3), wrap_s, wrap_t,
                        st_name=self._texcoords(node), tiling=tiling, offset=offset,
                        working=self.working if ntype.startswith("color") else "lin_rec709_scene",
                        pick=0 if out_channels == 1 else None)
        return f if f.channels == channels else combine(lambda a: broadcast(a, channels), f, channels=channels)

    def _tiledimage(self, node, channels: int):
        return self._image(node, channels, tiled=True)

    def _constant(self, node, channels: int):
        return self.input(node, "value", channels)

    def _binary(self, node, channels: int, op):
        a, b = self.input(node, "in1", channels), self.input(node, "in2", channels)
        if a is None or b is None:
            return None
        return combine(lambda x, y: op(broadcast(x, channels), broadcast(y, channels)), a, b, channels=channels)

    def _multiply(self, node, channels):
        return self._binary(node, channels, np.multiply)

    def _add(self, node, channels):
        return self._binary(node, channels, np.add)

    def _subtract(self, node, channels):
        return self._binary(node, channels, np.subtract)

    def _divide(self, node, channels):
        def divide(x, y):
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.where(y != 0, x / np.where(y != 0, y, 1.0), 0.0)  # x / 0 taken as 0, not inf

        return self._binary(node, channels, divide)

    def _mix(self, node, channels):
        fg, bg, m = (self.input(node, n, c) for n, c in (("fg", channels), ("bg", channels), ("mix", 1)))
        if fg is None or bg is None or m is None:
            return None
        return combine(lambda f, b, t: b + (f - b) * t[..., :1], fg, bg, m, channels=channels)

    def _convert(self, node, channels):
        v = self.input(node, "in", _CHANNELS.get(node.getInput("in").getType(), 3) if node.getInput("in") else 3)
        return None if v is None else combine(lambda x: broadcast(x, channels), v, channels=channels)

    def _dot(self, node, channels):
        return self.input(node, "in", channels)

    def _normalmap(self, node, channels):
        """The tangent-space normal, decoded as MaterialX's ``normalmap`` defines it:
        ``(2 in − 1)`` with x and y times ``scale`` (docs/specular.md, "Normal maps")."""
        v = self.input(node, "in", 3)
        sc = node.getInput("scale")
        s = float(self.numbers(sc, 1)[0]) if sc is not None else 1.0
        if v is None:
            return None
        return combine(lambda x: (2.0 * broadcast(x, 3) - 1.0) * np.array([s, s, 1.0]), v, channels=3)

    def _extract(self, node, channels):
        src = node.getInput("in")
        v = self.input(node, "in", _CHANNELS.get(src.getType(), 3) if src is not None else 3)
        idx = node.getInput("index")
        i = int(self.numbers(idx, 1, integer=True, lo=0, hi=3)[0]) if idx is not None else 0
        return None if v is None else combine(lambda x: broadcast(x[..., i:i + 1], channels), v, channels=channels)

    def _separate(self, node, channels, output: str):
        src = node.getInput("in")
        v = self.input(node, "in", _CHANNELS.get(src.getType(), 3) if src is not None else 3)
        i = "rgba".find(output[-1:]) if output[-1:] in "rgba" else "xyzw".find(output[-1:])
        if v is None or not output or i < 0:
            return None
        return combine(lambda x: broadcast(x[..., i:i + 1], channels), v, channels=channels)

    def _combine(self, node, channels, n: int):
        parts = [self.input(node, f"in{k + 1}", 1) for k in range(n)]
        if any(p is None for p in parts):
            return None
        return combine(lambda *xs: broadcast(np.concatenate([x[..., :1] for x in xs], axis=-1), channels), *parts,
                       channels=channels)

    def _combine2(self, node, channels):
        return self._combine(node, channels, 2)

    def _combine3(self, node, channels):
        return self._combine(node, channels, 3)

    def _combine4(self, node, channels):
        return self._combine(node, channels, 4)

    def _swizzle(self, node, channels):
        src = node.getInput("in")
        v = self.input(node, "in", _CHANNELS.get(src.getType(), 3) if src is not None else 3)
        pattern = node.getInput("channels")
        picks = ["rgbaxyzw".index(c) % 4 for c in (pattern.getValueString() if pattern is not None else "r")]
        return None if v is None else combine(lambda x: broadcast(x[..., picks], channels), v, channels=channels)


def _get(graph: _Graph, shader, name: str, channels: int, default):
    """A surface input: authored (a value or a connection), else ``default`` (the
    specification's, as its nodedef gives it)."""
    if shader.getInput(name) is None:
        return Const(np.asarray(default, float)[:channels])
    v = graph.input(shader, name, channels)
    return v if v is not None else Const(np.asarray(default, float)[:channels])


#: Each surface model's inputs under our canonical names (material_graph.SURFACE_DEFAULTS):
#: (the model's input, channels, its default in the model's specification).
MODEL_INPUTS = {
    "standard_surface": {
        "base": ("base", 1, 1.0), "base_color": ("base_color", 3, 0.8), "metallic": ("metalness", 1, 0.0),
        "transmission": ("transmission", 1, 0.0), "subsurface": ("subsurface", 1, 0.0),
        "subsurface_color": ("subsurface_color", 3, 1.0), "roughness": ("specular_roughness", 1, 0.2),
        "specular": ("specular", 1, 1.0), "specular_color": ("specular_color", 3, 1.0),
        "ior": ("specular_IOR", 1, 1.5), "clearcoat": ("coat", 1, 0.0), "clearcoat_roughness": ("coat_roughness", 1, 0.1),
        "clearcoat_color": ("coat_color", 3, 1.0), "opacity": ("opacity", 3, 1.0), "normal": ("normal", 3, None),
        "transmission_color": ("transmission_color", 3, 1.0), "thin_walled": ("thin_walled", 1, 0.0)},
    "open_pbr_surface": {
        "base": ("base_weight", 1, 1.0), "base_color": ("base_color", 3, 0.8), "metallic": ("base_metalness", 1, 0.0),
        "transmission": ("transmission_weight", 1, 0.0), "subsurface": ("subsurface_weight", 1, 0.0),
        "subsurface_color": ("subsurface_color", 3, 0.8), "roughness": ("specular_roughness", 1, 0.3),
        "specular": ("specular_weight", 1, 1.0), "specular_color": ("specular_color", 3, 1.0),
        "ior": ("specular_ior", 1, 1.5), "clearcoat": ("coat_weight", 1, 0.0),
        "clearcoat_roughness": ("coat_roughness", 1, 0.0), "clearcoat_color": ("coat_color", 3, 1.0),
        "opacity": ("geometry_opacity", 1, 1.0), "normal": ("geometry_normal", 3, None),
        "transmission_color": ("transmission_color", 3, 1.0), "thin_walled": ("geometry_thin_walled", 1, 0.0)},
    "UsdPreviewSurface": {
        "base_color": ("diffuseColor", 3, 0.18), "metallic": ("metallic", 1, 0.0), "roughness": ("roughness", 1, 0.5),
        "specular_color": ("specularColor", 3, 0.0), "use_specular_workflow": ("useSpecularWorkflow", 1, 0.0),
        "ior": ("ior", 1, 1.5), "clearcoat": ("clearcoat", 1, 0.0), "clearcoat_roughness": ("clearcoatRoughness", 1, 0.01),
        "opacity": ("opacity", 1, 1.0), "normal": ("normal", 3, None)},
}


def _weighted(weight: Value, colour: Value) -> Value:
    """weight · colour (base · base_color), the colour itself at weight 1."""
    if _is(weight, 1.0):
        return colour
    return scaled(colour, weight) if isinstance(weight, Const) else combine(lambda w, c: w[..., :1] * c, weight,
                                                                            colour, channels=3)


#: The deepest chain of nodes a graph may have: each node is a few Python frames, evaluated
#: on a thread with a stack large enough for this many (a graph deeper than any look a
#: studio writes is refused, naming the document, rather than crashing the interpreter).
MAX_GRAPH_DEPTH = 20_000


def surface(material_node, document: str, images: Images, working: str) -> Surface:
    """The :class:`Surface` of a MaterialX ``surfacematerial`` (module docstring), evaluated
    where a chain of :data:`MAX_GRAPH_DEPTH` nodes fits (:func:`_deep`)."""
    return _deep(lambda: _surface(material_node, document, images, working), document)


def _deep(fn, document: str):
    """``fn()`` on a thread whose stack and recursion limit take a graph of
    :data:`MAX_GRAPH_DEPTH` nodes; its exception re-raised here (RecursionError: an IblError
    naming ``document``)."""
    import sys
    import threading

    out: dict = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:
            out["error"] = exc

    old_limit, old_stack = sys.getrecursionlimit(), threading.stack_size()
    sys.setrecursionlimit(max(old_limit, 8 * MAX_GRAPH_DEPTH))
    threading.stack_size(512 << 20)  # virtual: only the frames used are touched
    try:
        t = threading.Thread(target=run, name="mtlx-graph")
        t.start()
        t.join()
    finally:
        threading.stack_size(old_stack)
        sys.setrecursionlimit(old_limit)
    if isinstance(out.get("error"), RecursionError):
        raise IblError(f"{document}: a MaterialX node graph deeper than {MAX_GRAPH_DEPTH:,} nodes") from None
    if "error" in out:
        raise out["error"]
    return out["value"]


def _surface(material_node, document: str, images: Images, working: str) -> Surface:
    import MaterialX as mx

    name = f"{Path(document).name}:{material_node.getName()}"
    shaders = [s for s in mx.getShaderNodes(material_node) if s.getType() == "surfaceshader"]
    if not shaders:
        raise IblError(f"{document}: material {material_node.getName()} has no surface shader")
    shader = shaders[0]
    g = _Graph(name, images, working, document)
    model = shader.getCategory()
    table = MODEL_INPUTS.get(model)
    if table is None:
        g.notes.append(f"MaterialX surface {model} of {name} is not read; the default 0.18 albedo is used")
        return Surface(model, name, {}, Const(np.full(3, 0.18)), None, None, g.notes)
    v = {key: _get(g, shader, input_name, c, (d,) * c) for key, (input_name, c, d) in table.items()
         if key != "normal"}
    normal = g.input(shader, table["normal"][0], 3) if shader.getInput(table["normal"][0]) is not None else None
    base_color = v["base_color"]
    if "base" in v:
        v["base_color"] = _weighted(v.pop("base"), base_color)
    if v["opacity"].channels > 1:  # standard_surface's opacity is a colour
        v["opacity"] = combine(lambda o: o.mean(axis=-1, keepdims=True), v["opacity"], channels=1)
    zero = Const(np.zeros(1))
    if model == "UsdPreviewSurface" and _is(v["use_specular_workflow"], 1.0):
        diffuse = as_colour(base_color)
    else:
        diffuse = _diffuse(v["metallic"], v.get("transmission", zero), v.pop("subsurface", zero), v["base_color"],
                           v.pop("subsurface_color", base_color))
    return Surface(model, name, v, diffuse, normal if isinstance(normal, Field) else None, None, g.notes)


def _is(v, x: float) -> bool:
    return isinstance(v, Const) and bool(np.all(v.value == x))


def _diffuse(metal, trans, sss, base_color, sss_color) -> Value:
    """(1 − metal)(1 − trans)[(1 − sss) base_color + sss · sss_color] (module docstring),
    with the terms that cannot matter left out, so that no image is decoded for them and
    a single textured colour stays one image (sampled exactly per pixel): no subsurface
    term at sss = 0 or where the subsurface colour is the base colour itself (OpenChessSet
    wires both to one image), no factor at 1."""
    if _is(sss, 0.0) or (sss_color is base_color):
        colour = base_color
    else:
        colour = combine(lambda s, bc, sc: (1 - s[..., :1]) * bc + s[..., :1] * sc, sss, base_color, sss_color,
                         channels=3)
    factor = combine(lambda m, t: (1 - m[..., :1]) * (1 - t[..., :1]), metal, trans, channels=1)
    if _is(factor, 1.0):
        return as_colour(colour)
    if isinstance(factor, Const):
        return scaled(as_colour(colour), factor)
    return combine(lambda c, f: broadcast(c, 3) * f[..., :1], colour, factor, channels=3)
