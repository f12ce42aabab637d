"""Write stage: per-vertex values -> a non-destructive USD output layer.

The layer sublayers the input scene, holds only ``over`` specs (plus a DomeLight_1 it
authored for ``--env`` and, with ``--expand-instancers``, the ``def`` prims of the
PointInstancer expansion from :mod:`stages.instancers`), copies the stage metadata (which is not read through
sublayers, DESIGN.md §6), and is written atomically: a temporary file beside the target,
then ``os.replace``. Authoring goes through the Sdf API, so no stage is composed and
instance proxies need no special care beyond ``instanceable = false`` on their roots.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import schemas
from pipeline.atomic import atomic_path
from pipeline.errors import IblError


@dataclass(frozen=True)
class DomeEdit:
    """What the output layer says about a dome: a new DomeLight_1, or a texture override."""

    path: str
    texture: str
    define: bool  # True: author `def DomeLight_1`; False: `over` with a new texture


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


def check_output_path(out: Path, inputs: list[str]) -> None:
    """Refuse an output that would overwrite an input or cannot be written."""
    out = Path(out)
    resolved = out.resolve()
    for p in inputs:
        if p and Path(p).resolve() == resolved:
            raise IblError(f"{out}: output would overwrite the input file {p}")
    if not out.parent.is_dir():
        raise IblError(f"{out}: output directory {out.parent} does not exist")
    if out.is_dir():
        raise IblError(f"{out}: output path is a directory")
    if not os.access(out.parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise IblError(f"{out}: output is not writable")


def _set_values(layer, attr, times, values: np.ndarray) -> None:
    from pxr import Vt

    if len(times) == 1 and times[0] is None:
        attr.default = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(values[0], dtype=np.float32))
        return
    for t, v in zip(times, values):
        if t is not None:
            layer.SetTimeSample(attr.path, float(t), Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(v, dtype=np.float32)))


def _author_primvar(layer, prim_spec, name, interpolation, indices, times, values, custom,
                    color_space=schemas.COLOR_SPACE) -> None:
    from pxr import Sdf, Vt

    attr = Sdf.AttributeSpec(prim_spec, "primvars:" + name, Sdf.ValueTypeNames.Color3fArray)
    attr.SetInfo("interpolation", interpolation)
    attr.SetInfo("colorSpace", color_space)
    attr.customData = custom
    _set_values(layer, attr, times, values)
    if indices is not None or name == schemas.PRIMVAR_DISPLAY_COLOR:
        # displayColor may be indexed in the input: block its indices when ours are not.
        ia = Sdf.AttributeSpec(prim_spec, "primvars:" + name + ":indices", Sdf.ValueTypeNames.IntArray)
        ia.default = (Vt.IntArray.FromNumpy(np.asarray(indices, dtype=np.int32))
                      if indices is not None else Sdf.ValueBlock())


def write_layer(out: str | Path, scene_path: str, metadata: dict, shadings, provenance: Provenance,
                dome_edits: list[DomeEdit] = (), display_color: bool = False,
                expansion_layer: str | None = None, dome_sh=()) -> Path:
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
    dome_sh
        ``sh_export.DomeSH`` per dome: authored as ``ibl:sh:*`` attributes on the dome.
    """
    from pxr import Vt

    out = Path(out)
    check_output_path(out, [scene_path])
    custom = {schemas.CUSTOM_DATA_KEY: {
        "method": provenance.method,
        "diffuseMapSize": f"{provenance.map_size[0]}x{provenance.map_size[1]}",
        "hdrHashes": Vt.StringArray(list(provenance.hdr_hashes)),
        "domes": Vt.StringArray(list(provenance.domes)),
        "version": provenance.version,
        **provenance.extra,
    }}
    try:
        _write(out, scene_path, metadata, shadings, custom, dome_edits, display_color, expansion_layer,
               provenance.color_space, dome_sh)
    except OSError as exc:
        raise IblError(f"{out}: cannot write output: {exc.strerror or exc}") from None
    return out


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
           color_space, dome_sh=()) -> None:
    from pxr import Sdf

    with atomic_path(out) as tmp:
        layer = Sdf.Layer.CreateNew(str(tmp))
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
            roots = sorted({r for s in shadings for r in s.instance_roots}, key=lambda p: p.count("/"))
            for root in roots:
                Sdf.CreatePrimInLayer(layer, root).SetInfo("instanceable", False)
            for s in shadings:
                spec = Sdf.CreatePrimInLayer(layer, s.path)
                _author_primvar(layer, spec, schemas.PRIMVAR_IRRADIANCE, s.interpolation, s.indices,
                                s.times, s.irradiance, custom, color_space)
                _author_primvar(layer, spec, schemas.PRIMVAR_RADIANCE, s.radiance_interpolation,
                                s.radiance_indices, s.times, s.radiance, custom, color_space)
                if display_color:
                    _author_primvar(layer, spec, schemas.PRIMVAR_DISPLAY_COLOR, s.radiance_interpolation,
                                    s.radiance_indices, s.times, s.radiance, custom, color_space)
        if not layer.Save():
            raise IblError(f"{out}: cannot save USD layer")
