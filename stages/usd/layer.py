"""Write stage: per-vertex values -> a non-destructive USD output layer.

Product ``layer``: a :class:`WrittenLayer` (its path and how many meshes it lights).

The layer sublayers the input scene, holds only ``over`` specs (plus a DomeLight_1 it
authored for ``--env`` and, with ``--expand-instancers``, the ``def`` prims of the
PointInstancer expansion from :mod:`stages.usd.instancers`), copies the stage metadata (which is not read through
sublayers; docs/conventions.md, "USD"), and is written atomically: a temporary file beside the target,
then ``os.replace``. Authoring goes through the Sdf API, so no stage is composed and
instance proxies need no special care beyond ``instanceable = false`` on their roots.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import schemas
from stages.common.atomic import check_destinations, output_path
from stages.common.errors import IblError


@dataclass(frozen=True)
class Provenance:
    """customData stored on every authored primvar."""

    method: str
    map_size: tuple[int, int]
    hdr_hashes: tuple[str, ...]
    domes: tuple[str, ...]
    version: str
    color_space: str = schemas.COLOR_SPACE
    extra: dict = field(default_factory=dict)


def _rel(target: Path, start: Path) -> str:
    try:
        rel = os.path.relpath(target, start)
    except ValueError:  # different drives
        return str(target)
    return rel if rel.startswith(".") else "./" + rel


def _set_values(layer, attr, times, values, vt_type, dtype=np.float32, earliest_as_default: bool = False) -> None:
    """``values[k]`` at ``times[k]``: the default for the one default time, else time samples
    (and, with ``earliest_as_default``, the earliest as the default too, for readers at the
    default time)."""
    if len(times) == 1 and times[0] is None:
        attr.default = vt_type.FromNumpy(np.ascontiguousarray(values[0], dtype=dtype))
        return
    first = earliest_as_default
    for t, v in zip(times, values):
        if t is not None:
            value = vt_type.FromNumpy(np.ascontiguousarray(v, dtype=dtype))
            layer.SetTimeSample(attr.path, float(t), value)
            if first:
                attr.default, first = value, False


_VT_TYPES = {"color3f[]": "Vec3fArray", "float3[]": "Vec3fArray", "normal3f[]": "Vec3fArray", "float[]": "FloatArray"}


def _author_primvar(layer, prim_spec, name, primvar, times, custom, color_space=schemas.COLOR_SPACE) -> None:
    """Author ``primvar`` (a ``shade.Primvar``) as ``primvars:<name>`` with the type
    :data:`schemas.PRIMVARS` gives it."""
    from pxr import Sdf, Vt

    spec = schemas.PRIMVARS[name]
    attr = Sdf.AttributeSpec(prim_spec, "primvars:" + name, Sdf.ValueTypeNames.Find(spec.type))
    attr.SetInfo("interpolation", primvar.interpolation)
    if spec.type.startswith("color"):
        attr.SetInfo("colorSpace", color_space)
    if spec.type == "float[]" and primvar.values.shape[2] > 1:
        attr.SetInfo("elementSize", int(primvar.values.shape[2]))
    attr.customData = custom
    values = primvar.values
    vt = getattr(Vt, _VT_TYPES[spec.type])
    if primvar.values.shape[2] == 1 or spec.type != "float[]":
        indexed = [_indexed(v, primvar.indices) for v in values]
        if any(ix is not None for _, ix in indexed):  # repeated values: indexed (smaller, and what clients ask for)
            ia = Sdf.AttributeSpec(prim_spec, "primvars:" + name + ":indices", Sdf.ValueTypeNames.IntArray)
            # the earliest sample also as the default: readers at the default time (validators) see it
            _set_values(layer, attr, times, [v.reshape(-1) if spec.type == "float[]" else v for v, _ in indexed], vt,
                        earliest_as_default=True)
            _set_values(layer, ia, times, [np.arange(len(v)) if ix is None else ix for v, ix in indexed], Vt.IntArray,
                        np.int32, earliest_as_default=True)
            return
    if spec.type == "float[]":
        values = values.reshape(values.shape[0], -1)
    _set_values(layer, attr, times, values, vt)
    if primvar.indices is not None or name == schemas.PRIMVAR_DISPLAY_COLOR:
        # displayColor may be indexed in the input: block its indices when ours are not.
        ia = Sdf.AttributeSpec(prim_spec, "primvars:" + name + ":indices", Sdf.ValueTypeNames.IntArray)
        ia.default = (Vt.IntArray.FromNumpy(np.asarray(primvar.indices, dtype=np.int32))
                      if primvar.indices is not None else Sdf.ValueBlock())


def _indexed(values: np.ndarray, indices: np.ndarray | None):
    """(distinct values (u, k) float32, indices (n,) int32) of one time's values (m, k) under
    their own ``indices`` (None: none), when some value repeats; (values, indices) as they are
    otherwise (indices None where none were given and nothing repeats)."""
    from stages.common.keys import unique_keys

    v = np.ascontiguousarray(values, dtype=np.float32)
    # the rows' bits hashed to one integer each and grouped by an integer sort (many times
    # np.unique's byte-string sort's speed), the grouping checked bit for bit: that sort where two differ
    bits = v.view(np.uint32)
    key = bits[:, 0].astype(np.uint64) << np.uint64(32)
    for c in range(1, bits.shape[1]):
        key ^= bits[:, c].astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15 >> (c - 1))
    uniq, first, inv = unique_keys(key)
    if not np.array_equal(bits[first][inv], bits):
        rows = v.view(np.dtype((np.void, v.dtype.itemsize * v.shape[1]))).reshape(-1)
        uniq, first, inv = np.unique(rows, return_index=True, return_inverse=True)
    if len(uniq) == len(v):
        return v, (None if indices is None else np.asarray(indices, dtype=np.int32))
    inv = inv.reshape(-1).astype(np.int32)
    idx = inv if indices is None else inv[np.asarray(indices)]
    return v[first], np.ascontiguousarray(idx, dtype=np.int32)


def write_layer(out: str | Path, scene_path: str, metadata: dict, shadings, provenance: Provenance,
                dome_edits=(), display_color: bool = False, expansion_layer: str | None = None,
                dome_sh=(), tx=None) -> Path:
    """Author the output layer at ``out`` atomically and return its path.

    Parameters
    ----------
    out
        Target ``.usda``/``.usdc`` file; its directory must exist.
    scene_path
        The input scene, sublayered by relative path.
    metadata
        Stage metadata to copy (upAxis, metersPerUnit, time range, defaultPrim, ...).
    shadings
        ``shade.MeshShading`` results.
    expansion_layer
        USDA text of a PointInstancer expansion, copied in before the primvars.
    dome_edits
        ``scene.DomeEdit`` per dome ``--env`` changed or authored.
    dome_sh
        ``sh_export.DomeSH`` per dome: authored as ``ibl:sh:*`` attributes on the dome.
    tx
        The run's output transaction (None: a one-file one).
    """
    from pxr import Vt

    out = Path(out)
    check_destinations([out], [scene_path])
    custom = {schemas.CUSTOM_DATA_KEY: {
        "method": provenance.method,
        "diffuseMapSize": f"{provenance.map_size[0]}x{provenance.map_size[1]}",
        "hdrHashes": Vt.StringArray(list(provenance.hdr_hashes)),
        "domes": Vt.StringArray(list(provenance.domes)),
        "version": provenance.version,
        **provenance.extra,
    }}
    check_values(shadings)
    from pxr import Tf

    from stages.usd import read as usd_read

    try:
        with usd_read.usd_diagnostics() as diagnostics:
            _write(out, scene_path, metadata, shadings, custom, dome_edits, display_color, expansion_layer,
                   provenance.color_space, dome_sh, tx)
    except OSError as exc:
        raise IblError(f"{out}: cannot write output: {exc.strerror or exc}") from None
    except Tf.ErrorException as exc:
        raise IblError(f"{out}: cannot write output: {usd_read.tf_message(exc)}") from None
    except IblError as exc:
        said = usd_read.summarise(diagnostics, "writing it")
        raise IblError(f"{exc}" + (f" ({said})" if said else "")) from None
    return out


def check_values(shadings) -> None:
    """Never author a non-finite or negative value: the stages before guarantee it, and a
    primvar that broke it would mislead every renderer downstream, so it is an error."""
    for s in shadings:
        for name, pv in s.primvars.items():
            v = pv.values
            bad = ~np.isfinite(v) | ((v < 0) if schemas.PRIMVARS[name].nonnegative else False)
            if bad.any():
                raise IblError(f"mesh {s.path}: primvars:{name} would hold {int(bad.any(axis=-1).sum())} non-finite "
                               "or negative value(s); nothing was written")


def _copy_expansion(layer, text: str) -> None:
    from pxr import Sdf

    src = Sdf.Layer.CreateAnonymous("expansion.usda")
    src.ImportFromString(text)
    for root in src.rootPrims:
        Sdf.CopySpec(src, root.path, layer, root.path)


def _author_dome_sh(layer, entry, color_space) -> None:
    from pxr import Sdf, Vt

    spec = Sdf.CreatePrimInLayer(layer, entry.path)
    for name, values in ((schemas.ATTR_SH_RADIANCE, entry.radiance), (schemas.ATTR_SH_IRRADIANCE, entry.irradiance)):
        a = Sdf.AttributeSpec(spec, name, Sdf.ValueTypeNames.Float3Array)
        a.default = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(values, dtype=np.float32))
        a.SetInfo("colorSpace", color_space)
        a.documentation = schemas.SH_BASIS
    order = Sdf.AttributeSpec(spec, schemas.ATTR_SH_ORDER, Sdf.ValueTypeNames.Int)
    order.default = int(entry.order)
    win = Sdf.AttributeSpec(spec, schemas.ATTR_SH_WINDOW, Sdf.ValueTypeNames.Token)
    win.default = entry.window


def _write(out, scene_path, metadata, shadings, custom, dome_edits, display_color, expansion_layer,
           color_space, dome_sh=(), tx=None) -> None:
    from pxr import Sdf

    with output_path(out, tx) as tmp:
        layer = Sdf.Layer.CreateNew(str(tmp), args={"format": layer_format(out)})
        if layer is None:
            raise IblError(f"{out}: cannot create USD layer")
        layer.subLayerPaths.append(_rel(Path(scene_path), out.parent.resolve()))
        for key, value in metadata.items():
            layer.pseudoRoot.SetInfo(key, value)
        if expansion_layer:
            _copy_expansion(layer, expansion_layer)
        with Sdf.ChangeBlock():
            for edit in dome_edits:
                spec = Sdf.CreatePrimInLayer(layer, edit.path)
                if edit.define:
                    spec.specifier = Sdf.SpecifierDef
                    spec.typeName = "DomeLight_1"
                    fmt = Sdf.AttributeSpec(spec, "inputs:texture:format", Sdf.ValueTypeNames.Token)
                    fmt.default = "latlong"
                tex = Sdf.AttributeSpec(spec, "inputs:texture:file", Sdf.ValueTypeNames.Asset)
                tex.default = Sdf.AssetPath(_rel(Path(edit.texture).resolve(), out.parent.resolve()))
            for entry in dome_sh:
                _author_dome_sh(layer, entry, color_space)
            # by depth, then path: a set's order varies with the hash seed, and the layer must not
            roots = sorted({r for s in shadings for r in s.instance_roots}, key=lambda p: (p.count("/"), p))
            for root in roots:
                Sdf.CreatePrimInLayer(layer, root).SetInfo("instanceable", False)
            for s in shadings:
                spec = Sdf.CreatePrimInLayer(layer, s.path)
                primvars = dict(s.primvars)
                if display_color:
                    primvars[schemas.PRIMVAR_DISPLAY_COLOR] = primvars[schemas.PRIMVAR_RADIANCE]
                for name, pv in primvars.items():
                    _author_primvar(layer, spec, name, pv, s.times, custom, color_space)
        if not layer.Save():
            raise IblError(f"{out}: cannot save USD layer")


@dataclass(frozen=True)
class WrittenLayer:
    """Product ``layer``: the output layer's path and how many meshes it lights."""

    path: Path
    meshes: int


#: The default output's suffix: a binary crate (``usdc``) layer; ``-o NAME.usda`` writes text.
DEFAULT_SUFFIX = ".ibl.usd"


def output_for(scene: str | Path, out: str | Path | None) -> Path:
    """The output layer: ``out``, else ``<scene stem>.ibl.usd`` (usdc) beside the scene."""
    if out is not None:
        return Path(out)
    scene = Path(scene)
    return scene.with_name(scene.name.split(".")[0] + DEFAULT_SUFFIX)


def layer_format(path: Path) -> str:
    """The file format a layer is written in: usda for ``.usda``, else usdc (``.usd`` would
    otherwise follow USD_DEFAULT_FILE_FORMAT; crate is 4-13x smaller and faster to write)."""
    return "usda" if Path(path).suffix.lower() == ".usda" else "usdc"


def write_run_layer(out: Path, scene_path: str, scene, domes, maps, shadings, vis, dome_sh, working: str, display_color: bool,
                    tx) -> WrittenLayer:
    """The write stage's product: the layer at ``out`` with the shadings of every mesh that
    is not a tessellated gprim, the provenance of the maps and of the visibility product
    ``vis`` (None: no occlusion)."""
    from stages.common import __version__

    extra = {}
    if vis is not None:
        extra["occlusion"] = {"model": vis.model, "rays": vis.rays}
        if vis.model == "transfer":
            extra["occlusion"].update(shOrder=vis.order, transferBasis=schemas.TRANSFER_BASIS)
        info = shadings[0].bounce_info if shadings else None
        if info is not None:
            extra["occlusion"].update(bounces=int(info["bounces"]), bounceResidual=float(info["residual"]),
                                      bounceRequest=str(vis.bounces), buriedReceivers=int(info["buried"]))
    prov = Provenance(method=maps.label, map_size=maps.size, hdr_hashes=tuple(d.map.content_hash for d in domes),
                      domes=tuple(d.path for d in domes), version=__version__, color_space=working, extra=extra)
    writable = [s for s, m in zip(shadings, scene.meshes) if m.gprim is None]
    path = write_layer(out, scene_path, scene.metadata, writable, prov, scene.dome_edits, display_color,
                       scene.expansion_layer, dome_sh or (), tx)
    return WrittenLayer(path, len(writable))
