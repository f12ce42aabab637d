"""Materials stage: each lit mesh's bound look -> its diffuse albedo, and its surface.

The material a mesh is bound to is UsdShade's answer (``ComputeBoundMaterial`` for the
``full`` purpose, falling back to all-purpose: binding strength, inheritance and
collections as UsdShade computes them; variant selections are already composed). Its
surface is read from the USD shading network (UsdPreviewSurface,
:mod:`stages.looks.preview_surface`) or from the MaterialX document the material came from
(:mod:`stages.looks.mtlx`: usd-core cannot compose ``.mtlx`` arcs, so their materials are
mapped into the scene as UsdMtlx would, and stubbed so the bindings resolve).

The **diffuse albedo** ρ of the paper's vertex colour ``Lo = (ρ/π) E`` is what the surface
model implies (docs/conventions.md, "Materials"); a textured ρ is sampled at each
vertex's texture coordinates (the primvar the texture reads, with the interpolation that
primvar has), exactly as each image is sampled bilinearly and then combined. Without a
readable material, ρ is ``displayColor`` (with inheritance), else 0.18; the reason is
kept as the albedo's source. Everything else of the surface (metalness, roughness,
specular colour and IOR, coat, opacity, normal map) stays in its
:class:`~stages.looks.graph.Surface` for the renderer.

Product ``materials``: ``{mesh path: MeshMaterial}``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.common.contract import Codec
from stages.common.digest import blake2b
from stages.common.errors import IblError
from stages.geometry.mesh import element_count
from stages.looks.graph import (
    Const,
    Field,
    Images,
    MeshMaterial,
    SpecularParams,
    Surface,
    broadcast,
    check_surface,
    combine,
    scalar,
)
from stages.looks.preview_surface import DEFAULT_ALBEDO, AlbedoTexture, preview_surface
from stages.usd import read as usd_read

#: The per-pixel albedo of a node graph (more than one image, or math on one) is baked
#: onto a grid of its finest image's resolution, at most this many texels a side.
BAKE_SIDE = 1024


def _bound_surfaces(scene, images: Images, working: str, ctx) -> tuple[dict, list[str]]:
    """({mesh path: (Surface or None, why there is none)} for every mesh of ``scene``, the
    MaterialX documents read)."""
    from pxr import UsdShade

    stage = scene.usd_stage
    arcs, index = [], {}
    if scene.mtlx_arcs:  # USD warned about .mtlx arcs: MaterialX's bindings are needed (imported only then)
        from stages.looks import mtlx

        arcs = mtlx.find_arcs(stage)
    ctx.reads(*{a.document for a in arcs})
    if arcs:
        looks, docs, notes = mtlx.looks(arcs)
        mtlx.stub(stage, looks)
        for look in looks:
            for path, node in look.materials.items():
                index[path] = (node, look.document)
        for n in notes:
            ctx.note(n)
        ctx.note(f"read {len(docs)} MaterialX document(s), {len({n.getName() for n, _ in index.values()})} "
                 f"material(s) mapped to {len(index)} prim(s), with MaterialX {mtlx.version()}"
                 + (f"; usd-core's {scene.mtlx_arcs} warning(s) about composing them are answered by this"
                    if scene.mtlx_arcs else ""))
    surfaces, out = {}, {}
    for mesh in scene.meshes:
        prim = stage.GetPrimAtPath(mesh.path)
        material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial(UsdShade.Tokens.full)
        if not material:
            out[mesh.path] = (None, None)
            continue
        key = str(material.GetPath())
        if key in index:  # one surface per document material, however many prims it was mapped to
            node, document = index[key]
            key = (document, node.getName())
        if key not in surfaces:
            if isinstance(key, tuple):
                surfaces[key] = (mtlx.surface(node, document, images, working), None)
            else:
                shader, _, _ = material.ComputeSurfaceSource()
                if shader and shader.GetShaderId() == "UsdPreviewSurface":
                    surfaces[key] = (preview_surface(shader, images, working, f"mesh {mesh.path}"), None)
                elif shader:
                    surfaces[key] = (None, f"material {key} is not UsdPreviewSurface")
                else:
                    surfaces[key] = (None, f"material {key} has no surface readable by usd-core")
            for note in (surfaces[key][0].notes if surfaces[key][0] is not None else []):
                ctx.note(note)
        out[mesh.path] = surfaces[key]
    return out, sorted({a.document for a in arcs})


def _st(prim, mesh, name: str, fallback) -> tuple[np.ndarray, str]:
    """The texture coordinates (n, 2) a field reads on ``mesh``, and their interpolation."""
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(prim).FindPrimvarWithInheritance(name) if name else None
    if pv and pv.HasValue() and mesh.gprim is None:
        values = np.asarray(pv.ComputeFlattened())
        values = values.reshape(-1, 2) if values.dtype in (np.float32, np.float64) else values.astype(
            np.float64).reshape(-1, 2)
        interp = str(pv.GetInterpolation())
        need = element_count(interp, mesh.n_points, mesh.face_counts)
        if interp != "constant" and len(values) != need:
            raise IblError(f"mesh {mesh.path}: primvars:{name} has {len(values)} values but {interp} "
                           f"interpolation needs {need}")
        if interp != "constant" and len(values) > 1:
            return values, interp
        return values[:1], "constant"
    return np.asarray([fallback], dtype=np.float64), "constant"


def _sample(field: Field, st: np.ndarray, memo: dict) -> np.ndarray:
    """``field`` at ``st`` (n, 2), (n, 3) float64: sampled once per distinct coordinate pair
    (a face-varying st repeats each value about four times) and once per distinct array
    (OpenChessSet's left and right pieces share one), ``memo`` holding what was sampled."""
    a = np.ascontiguousarray(st)
    key = (id(field), blake2b(a.tobytes(), digest_size=16).digest(), a.dtype.str)
    if key not in memo:
        rows = a.view(np.uint64).ravel() if a.dtype == np.float32 else a.view(
            np.dtype((np.void, 2 * a.dtype.itemsize))).ravel()
        _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
        memo[key] = np.take(field.sample(np.take(a, first, axis=0).astype(np.float64))[:, :3], inverse.ravel(), axis=0)
    return memo[key]


def _texture(field: Field, surface: Surface, st: np.ndarray, interp: str, working: str,
             images: Images) -> AlbedoTexture:
    """The per-pixel texture of a textured ρ: the image itself when ρ is one image (its own
    wrap, scale and bias, sampled exactly; an alpha cut-out of the same image kept), else
    the graph baked to a grid once per surface."""
    if field.texture is not None:
        t = field.texture()
        img = t["texture"].linear()[..., :3]
        if img.shape[2] == 1:
            img = np.repeat(img, 3, axis=2)
        alpha, threshold = None, 0.0
        if surface.cutout is not None and surface.cutout[0].images:
            path, space, _ = surface.cutout[0].images[0]
            alpha, threshold = images.get(path, space, True).alpha, surface.cutout[1]
        return AlbedoTexture(np.ascontiguousarray(img, np.float32), t["color_space"], st, interp, t["wrap_s"],
                             t["wrap_t"], t["scale"], t["bias"], alpha, threshold if alpha is not None else 0.0)
    if "albedo" not in surface.baked:
        surface.baked["albedo"] = np.ascontiguousarray(field.bake(BAKE_SIDE)[..., :3], np.float32)
    return AlbedoTexture(surface.baked["albedo"], working, st, interp, "repeat", "repeat",
                         (1.0, 1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 0.0))


def _display_color(prim, mesh, reason: str | None) -> MeshMaterial:
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(prim).FindPrimvarWithInheritance("displayColor")
    why = f" ({reason})" if reason else ""
    if pv and pv.HasValue():
        values = np.asarray(pv.ComputeFlattened() or [], dtype=np.float64).reshape(-1, 3)
        interp = str(pv.GetInterpolation())
        space = usd_read.authored_color_space(pv.GetAttr()) or "lin_rec709_scene"
        if (interp == "constant" or len(values) == 1) and len(values) >= 1:
            return MeshMaterial(values[0], "constant", "displayColor" + why, space)
        if interp != "constant":
            need = element_count(interp, mesh.n_points, mesh.face_counts)
            if len(values) != need:
                if mesh.gprim is not None:  # a per-vertex colour sized for another tessellation than ours
                    return MeshMaterial(np.asarray(DEFAULT_ALBEDO), "constant",
                                        f"default 0.18 (mesh {mesh.path}: primvars:displayColor has {len(values)} "
                                        f"values but {interp} interpolation needs {need})")
                raise IblError(f"mesh {mesh.path}: primvars:displayColor has {len(values)} values "
                               f"but {interp} interpolation needs {need}")
            if mesh.gprim is not None:  # an authored per-vertex colour has no tessellated vertices to go with
                return MeshMaterial(values.mean(axis=0), "constant", "displayColor" + why + " (mean)", space)
            return MeshMaterial(values, interp, "displayColor" + why, space)
    return MeshMaterial(np.asarray(DEFAULT_ALBEDO), "constant", "default 0.18" + why)


def _specular(prim, mesh, surface: Surface, note) -> SpecularParams:
    """The specular lobe's inputs of ``surface`` on ``mesh``: constants, or F0 and roughness
    baked together onto one texel grid when either is textured (as the albedo's graph is)."""
    f0, rough = surface.f0(), scalar(surface.param("roughness"))
    coat, coat_r = (_constant(surface, surface.param(n), n, note) for n in ("clearcoat", "clearcoat_roughness"))
    tint = surface.param("transmission_color")
    trans = {"transmission": _constant(surface, surface.param("transmission"), "transmission", note),
             "transmission_color": tuple(float(x) for x in np.broadcast_to(
                 tint.value if isinstance(tint, Const) else np.mean(tint.bake(256).reshape(-1, tint.channels), 0),
                 (3,))),
             "thin_walled": _constant(surface, surface.param("thin_walled"), "thin_walled", note) >= 0.5,
             "ior": _constant(surface, surface.param("ior"), "ior", note)}
    if isinstance(f0, Const) and isinstance(rough, Const):
        return SpecularParams(np.clip(f0.value[:3], 0.0, 1.0), float(np.clip(rough.value[0], 0.0, 1.0)),
                              clearcoat=coat, clearcoat_roughness=coat_r, **trans)
    def pack(f, r):  # a constant is one row (1, C): broadcast to the field's rows
        n = max(len(f), len(r))
        return np.concatenate([np.broadcast_to(broadcast(f, 3), (n, 3)), np.broadcast_to(r[..., :1], (n, 1))], axis=-1)

    both = combine(pack, f0, rough, channels=4)
    if "specular" not in surface.baked:
        surface.baked["specular"] = np.ascontiguousarray(np.clip(both.bake(BAKE_SIDE), 0.0, 1.0), np.float32)
    st, interp = _st(prim, mesh, both.st_name, both.st_fallback)
    return SpecularParams(None, None, surface.baked["specular"], st.astype(np.float64), interp, coat, coat_r, **trans)


def _constant(surface: Surface, v, name: str, note) -> float:
    """A surface input the renderer takes as one number: its value, or a textured one's mean
    over its texels (said once)."""
    if isinstance(v, Const):
        return float(v.value[0])
    if note is not None:
        note(f"{surface.model} {surface.material}: a textured {name} is rendered as its mean over the texture")
    return float(np.mean(v.bake(256)[..., 0]))


def material_of(prim, mesh, surface: Surface | None, reason: str | None, working: str,
                images: Images, memo: dict | None = None, note=None, sampled: np.ndarray | None = None) -> MeshMaterial:
    """A mesh's :class:`MeshMaterial` from its bound surface (module docstring); ``sampled``:
    its textured albedo at its st, when the stage's cache had it."""
    if surface is None:
        return _display_color(prim, mesh, reason)
    out = _material_of(prim, mesh, surface, working, images, memo, note, sampled)
    out.specular_fn = lambda: _specular(prim, mesh, surface, note)
    if surface.normal_map is not None:
        out.normal_fn = lambda: _normal_texture(prim, mesh, surface)
    return out


@dataclass(eq=False)
class NormalTexture:
    """A surface's normal map baked onto a texel grid: ``image`` (H, W, 3) float32 signed
    tangent-space normals (x along the texture's s, y along t, z the surface normal; row 0 at
    st t = 1, repeating), with the mesh's texture coordinates per element of
    ``st_interpolation`` (docs/specular.md, "Normal maps")."""

    image: np.ndarray
    st: np.ndarray
    st_interpolation: str


def _normal_texture(prim, mesh, surface: Surface) -> NormalTexture | None:
    field = surface.normal_map
    st, interp = _st(prim, mesh, field.st_name, field.st_fallback)
    if interp == "constant":
        return None  # no texture coordinates to lay a tangent frame along
    if "normal" not in surface.baked:
        surface.baked["normal"] = np.ascontiguousarray(field.bake(BAKE_SIDE)[..., :3], np.float32)
    return NormalTexture(surface.baked["normal"], st.astype(np.float64), interp)


def _material_of(prim, mesh, surface: Surface, working: str, images: Images, memo: dict | None,
                 note, sampled: np.ndarray | None = None) -> MeshMaterial:
    rho = surface.diffuse_albedo
    if isinstance(rho, Const):
        if rho.value.min() < 0 and note is not None:
            note(f"{surface.model} {surface.material}: albedo {tuple(np.round(rho.value[:3], 4))} lies outside "
                 f"{working}'s gamut and was clamped to 0 (a wider --color-space keeps it)")
        return MeshMaterial(np.maximum(rho.value[:3], 0.0), "constant", f"{surface.model} {surface.material}", working,
                            surface=surface)
    if sampled is not None:  # the stage sampled (or its cache had) the values: st only for a pixel render
        values = sampled  # float32 (what is cached); shade converts
        interp = "constant" if len(values) == 1 else _st_interpolation(prim, rho.st_name)
        st = None
    else:
        st, interp = _st(prim, mesh, rho.st_name, rho.st_fallback)
        values = _sample(rho, st, {} if memo is None else memo)
    if values.min() < 0:  # a wider gamut's colours outside the working space's (ACEScg in Rec.709)
        out_of_gamut = int((values < 0).any(axis=1).sum())
        values = np.maximum(values, 0.0)
        if note is not None:
            note(f"{surface.model} {surface.material}: {out_of_gamut} albedo value(s) on {mesh.path} lie outside "
                 f"{working}'s gamut and were clamped to 0 (a wider --color-space keeps them)")
    source = f"{surface.model} {surface.material} at {interp} {rho.st_name or 'fallback st'}"
    if interp == "constant" or len(values) == 1:
        return MeshMaterial(values[0], "constant", source, working, surface=surface)

    def texture():
        coords = st if st is not None else _st(prim, mesh, rho.st_name, rho.st_fallback)[0]
        return _texture(rho, surface, coords.astype(np.float64), interp, working, images)

    return MeshMaterial(values, interp, source, working, texture, surface)


def _st_interpolation(prim, name: str) -> str:
    """The interpolation of the st primvar ``name`` (without reading its values)."""
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(prim).FindPrimvarWithInheritance(name) if name else None
    return str(pv.GetInterpolation()) if pv and pv.HasValue() else "constant"


def _mtlx_version() -> str:
    from stages.looks import mtlx

    return mtlx.version()


def _albedo_codec(paths: list[str]) -> Codec:
    """The sampled per-vertex albedo of the textured meshes by mesh path, each distinct
    array stored once (instances of one asset sample the same st: OpenChessSet's 16 pawns
    are one array)."""
    def encode(values: dict):
        arrays, slot, order = {}, {}, []
        for p in paths:
            k = slot.setdefault(id(values[p]), len(slot))
            arrays.setdefault(f"a{k}", values[p])
            order.append(k)
        return arrays, {"paths": paths, "slots": order}

    def decode(arrays: dict, meta: dict):
        if list(meta.get("paths", [])) != paths or len(meta.get("slots", [])) != len(paths):
            raise ValueError("the entry holds other meshes")
        out = {}
        for p, k in zip(paths, meta["slots"]):
            a = arrays.get(f"a{int(k)}")
            if a is None or a.dtype != np.float32 or a.ndim != 2 or a.shape[1] != 3:
                raise ValueError(f"albedo of {p} is missing or has shape {getattr(a, 'shape', None)}")
            out[p] = a
        return out
    return Codec(encode, decode)


def surface_images(surface: Surface) -> set:
    """Every image (path, ...) a surface's inputs sample: its parameters, its albedo, its
    normal map and its cut-out's opacity."""
    values = [*surface.params.values(), surface.diffuse_albedo, surface.normal_map]
    if surface.cutout is not None:
        values.append(surface.cutout[0])
    return {w for v in values if isinstance(v, Field) for w in v.images}


def bind_materials(scene, working: str, ctx) -> dict:
    """The materials stage's product: ``{mesh path: MeshMaterial}`` for every mesh of
    ``scene``, colours in ``working``; the sampled albedo of textured meshes cached on every
    file it depends on."""
    images = Images()
    out, memo, said_once = {}, {}, set()

    def note(text: str) -> None:
        if text not in said_once:
            said_once.add(text)
            ctx.note(text)

    with images.decoding() as said:
        bound, docs = _bound_surfaces(scene, images, working, ctx)
        for surface, _ in bound.values():
            if surface is not None:
                check_surface(surface)
        textured = [m for m in scene.meshes if bound[m.path][0] is not None
                    and isinstance(bound[m.path][0].diffuse_albedo, Field)]
        wanted = sorted({w for m in textured for w in bound[m.path][0].diffuse_albedo.images})
        ctx.reads(*{w[0] for w in wanted})
        # Every image any surface input samples (roughness, F0, opacity, normal map: read
        # by pixel renders) is an input too, so that no output may replace one.
        ctx.reads(*{w[0] for s, _ in bound.values() if s is not None for w in surface_images(s)})

        def sample_all() -> dict:
            images.prefetch(wanted)  # every texture the albedo needs, decoded in the background meanwhile
            values, shared = {}, {}
            for mesh in textured:
                rho = bound[mesh.path][0].diffuse_albedo
                st, _ = _st(scene.usd_stage.GetPrimAtPath(mesh.path), mesh, rho.st_name, rho.st_fallback)
                # float32, stored and fresh alike, so that a cached run equals a fresh one bit for bit
                v = _sample(rho, st, memo)  # one array per distinct (field, st): shared by instances
                values[mesh.path] = shared.setdefault(id(v), v.astype(np.float32))
            return values

        sampled = {}
        if textured:
            # Sampling the textures (and decoding them) is most of this stage: cached on the
            # content of every file the values depend on (the layers with the meshes, st and
            # bindings; the MaterialX documents; the textures) and the working space.
            key = {"layers": [(p, ctx.file_digest(p)) for p in sorted(scene.inputs) if Path(p).is_file()],
                   "documents": [(str(p), ctx.file_digest(p)) for p in docs],
                   "materialx": _mtlx_version() if docs else None,  # its standard libraries define the nodes
                   "textures": [(w[0], w[1], ctx.file_digest(w[0])) for w in wanted],
                   "expansion": blake2b((scene.expansion_layer or "").encode(), digest_size=16).hexdigest(),
                   "space": working}
            sampled = ctx.cached(key, sample_all, _albedo_codec([m.path for m in textured]),
                                 what=f"albedo of {len(textured)} textured mesh(es)")
        for mesh in scene.meshes:  # no progress bar: stderr is captured while images decode
            prim = scene.usd_stage.GetPrimAtPath(mesh.path)
            surface, reason = bound[mesh.path]
            out[mesh.path] = material_of(prim, mesh, surface, reason, working, images, memo, note,
                                         sampled.get(mesh.path))
    if said:
        ctx.warn(f"decoding textures: {' '.join(' '.join(said).split())[:300]}")
    return out
