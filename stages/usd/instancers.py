"""PointInstancer expansion: one referenced copy of the prototype per instance.

A PointInstancer draws its prototypes many times with one set of primvars, so per-instance
lighting (each instance faces the dome differently) cannot be authored on it. Expansion
authors, beside each instancer ``/A/P``::

    def Xform "P_expanded"            # P's local transform
        def Xform "instance_0007"     # the instance transform (UsdGeom, ExcludeProtoXform)
            def "Pawn" (references = </A/P/Pawn>)   # the prototype, its own xform included

and hides ``P`` (``visibility = invisible``), so the composed stage shows the same picture
with ordinary meshes on which the shade stage can author primvars. Instance transforms
follow ``UsdGeomPointInstancer::ComputeInstanceTransformsAtTime`` (positions,
orientations, scales, velocities at baseTime = time) and ``ComputeMaskAtTime``
(``invisibleIds``, ``inactiveIds``); masked instances are left out.

The expansion is built in a layer of its own; :func:`expand_point_instancers` returns it as
USDA text so scene data stays plain and the write stage copies it into the output layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.usd import read as usd_read

EXPANDED_SUFFIX = "_expanded"


@dataclass(eq=False)
class Expansion:
    """What expansion did: the USDA text of its layer, what it expanded and what it could not."""

    layer_text: str
    expanded: list[tuple[str, str]]  # (instancer path, summary)
    skipped: list[tuple[str, str]]  # (instancer path, reason)


def _instancer_times(pi, time_range) -> list:
    attrs = [pi.GetPositionsAttr(), pi.GetOrientationsAttr(), pi.GetOrientationsfAttr(),
             pi.GetScalesAttr(), pi.GetProtoIndicesAttr(), pi.GetInvisibleIdsAttr(),
             pi.GetIdsAttr(), pi.GetVelocitiesAttr(), pi.GetAngularVelocitiesAttr()]
    own = usd_read.attr_times([a for a in attrs if a], time_range)
    return sorted(own), sorted(usd_read.xform_times(pi.GetPrim(), time_range) - own)


def _is_nested(prim) -> bool:
    """True when ``prim`` lies under another PointInstancer (a prototype of it)."""
    from pxr import UsdGeom

    p = prim.GetParent()
    while p and not p.IsPseudoRoot():
        if p.IsA(UsdGeom.PointInstancer):
            return True
        p = p.GetParent()
    return False


def expand_point_instancers(stage, instancers, time_range) -> Expansion:
    """Build the expansion of ``instancers`` (UsdGeom.PointInstancer prims) on ``stage``.

    Nested instancers (inside another instancer's prototypes), instancers inside native
    instances, and instancers whose instance count changes over time are skipped with
    the reason; the rest are expanded.
    """
    from pxr import Sdf, Usd, UsdGeom

    layer = Sdf.Layer.CreateAnonymous("ibl_expansion.usda")
    expanded, skipped = [], []
    for prim in instancers:
        path = prim.GetPath()
        pi = UsdGeom.PointInstancer(prim)
        if _is_nested(prim):
            skipped.append((str(path), "PointInstancer inside another PointInstancer's prototype: not expanded"))
            continue
        if prim.IsInstanceProxy():
            skipped.append((str(path), "PointInstancer inside a native instance: not expanded"))
            continue
        protos = pi.GetPrototypesRel().GetForwardedTargets()
        own_times, xf_times = _instancer_times(pi, time_range)
        codes = [Usd.TimeCode(t) for t in own_times] or [Usd.TimeCode.Default()]
        masks, xforms, indices = [], [], []
        for code in codes:
            indices.append(usd_read.array(pi.GetProtoIndicesAttr().Get(code), np.int64))
            xforms.append(np.array(pi.ComputeInstanceTransformsAtTime(
                code, code, UsdGeom.PointInstancer.ExcludeProtoXform, UsdGeom.PointInstancer.IgnoreMask),
                dtype=np.float64).reshape(-1, 4, 4))
            mask = pi.ComputeMaskAtTime(code)
            masks.append(np.ones(len(indices[-1]), bool) if not mask else np.asarray(mask, bool))
        bad = [(len(m), len(i)) for m, i in zip(xforms, indices) if len(m) != len(i)]
        bad += [(len(k), len(i)) for k, i in zip(masks, indices) if len(k) != len(i)]
        if bad:
            skipped.append((str(path), f"PointInstancer arrays disagree in length ({bad[0][0]} transforms or mask "
                                       f"entries for {bad[0][1]} protoIndices): not expanded"))
            continue
        counts = {len(i) for i in indices}
        if len(counts) != 1 or any(not np.array_equal(i, indices[0]) for i in indices):
            skipped.append((str(path), "PointInstancer whose instance count or prototypes change over time: "
                                       "not expanded"))
            continue
        proto_idx = indices[0]
        if proto_idx.size and (proto_idx.min() < 0 or proto_idx.max() >= len(protos)):
            skipped.append((str(path), f"PointInstancer protoIndices reference prototype {proto_idx.max()} "
                                       f"but it has {len(protos)}: not expanded"))
            continue
        visible = np.logical_or.reduce(masks)
        root_path = path.GetParentPath().AppendChild(path.name + EXPANDED_SUFFIX)
        if stage.GetPrimAtPath(root_path):
            skipped.append((str(path), f"{root_path} already exists: not expanded"))
            continue

        hide = Sdf.CreatePrimInLayer(layer, path)
        vis = Sdf.AttributeSpec(hide, "visibility", Sdf.ValueTypeNames.Token)
        vis.default = UsdGeom.Tokens.invisible

        root = Sdf.CreatePrimInLayer(layer, root_path)
        root.specifier, root.typeName = Sdf.SpecifierDef, "Xform"
        xf = UsdGeom.Xformable(prim)
        local_times = sorted(set(xf_times) | set(xf.GetTimeSamples()))
        _author_transform(layer, root, [(t, np.array(xf.GetLocalTransformation(
            Usd.TimeCode(t) if t is not None else Usd.TimeCode.Default()), dtype=np.float64))
            for t in (local_times or [None])])
        for i in np.flatnonzero(visible):
            inst = Sdf.PrimSpec(root, f"instance_{i:04d}", Sdf.SpecifierDef, "Xform")
            samples = [(None if code.IsDefault() else code.GetValue(), m[i]) for code, m in zip(codes, xforms)]
            _author_transform(layer, inst, samples)
            if len(codes) > 1 or not codes[0].IsDefault():
                hidden = [c.GetValue() for c, m in zip(codes, masks) if not m[i]]
                if hidden:
                    v = Sdf.AttributeSpec(inst, "visibility", Sdf.ValueTypeNames.Token)
                    for code, m in zip(codes, masks):
                        layer.SetTimeSample(v.path, code.GetValue(),
                                            UsdGeom.Tokens.inherited if m[i] else UsdGeom.Tokens.invisible)
            proto = protos[int(proto_idx[i])]
            child = Sdf.PrimSpec(inst, proto.name, Sdf.SpecifierDef)
            child.referenceList.Prepend(Sdf.Reference("", proto))
        n_protos = len(set(proto_idx[visible].tolist()))
        expanded.append((str(path), f"expanded {int(visible.sum())} of {len(proto_idx)} instances "
                                    f"({n_protos} prototypes) into {root_path}"))
    return Expansion(layer.ExportToString(), expanded, skipped)


def _author_transform(layer, spec, samples) -> None:
    """Author ``xformOp:transform`` (and its order) from [(time or None, 4x4 matrix)]."""
    from pxr import Gf, Sdf

    attr = Sdf.AttributeSpec(spec, "xformOp:transform", Sdf.ValueTypeNames.Matrix4d)
    for t, m in samples:
        value = Gf.Matrix4d(*[float(x) for x in np.asarray(m).ravel()])
        if t is None:
            attr.default = value
        else:
            layer.SetTimeSample(attr.path, float(t), value)
    order = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, variability=Sdf.VariabilityUniform)
    order.default = ["xformOp:transform"]
