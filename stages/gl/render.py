"""Render stage: the lit scene as pictures, through OpenGL (moderngl on headless EGL).

Product ``images``: the PNG and EXR paths written (``--render IMAGE.png`` or
``ibl-pipeline render``), one pair per frame.

Mesa's llvmpipe where there is no GPU, the GPU where there is one: the same code path.
Two shading modes:

* ``vertex`` — the paper's method: the per-vertex radiance Lo from the shade stage,
  interpolated across triangles (Gouraud);
* ``pixel`` — the paper's future work: per fragment, the interpolated and renormalised
  world normal looks up the diffuse map (bilinear, longitude repeating), times ρ/π and
  the dome's factors.

The background is the dome's radiance through the camera, with the same world -> dome
transform as the bake (texels sampled nearest, as the texel sum sees them). Output: a
linear float32 EXR of the radiance and a display PNG (``2^exposure``, then the sRGB
transfer function), both written atomically.

Cameras follow USD: ``verticalAperture / focalLength`` gives the field of view, clipping
from ``clippingRange``; a scene without a camera is framed on the bounding box of the lit
geometry, looking along -Z of the stage's up axis frame, and the stage says so.

References
----------
Unger et al. (2003), §3 (per-vertex) and §6 (per-pixel future work); UsdGeomCamera;
moderngl ``create_standalone_context(backend="egl")``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import schemas
from stages.common.defaults import DEFAULT_WORKING_SPACE
from stages.common.errors import IblError
from stages.geometry.mesh import face_varying_map, first_time, time_index, triangulate, world_normals, world_points
from stages.gl import shaders
from stages.gl.camera import Camera, light_view_proj, orbit, scene_bounds, scene_camera
from stages.images.display import to_display
from stages.images.io import write_exr, write_png

SHADING_MODES = ("vertex", "pixel")
#: Sun shadows per pixel: each bright cluster's shadow map is a square tile of at most this
#: many texels a side, side by side in one depth texture at most SHADOW_ATLAS_WIDTH wide.
SHADOW_TILE = 2048
SHADOW_ATLAS_WIDTH = 8192
#: Clusters a pixel render shadows per fragment at most (the shader's arrays; the shadows
#: stage makes at most 8).
MAX_SUNS = 8
#: Light probes a pixel render blends per fragment at most for one face: the union of the
#: probes its corners use (two vec4 attributes).
PROBE_SLOTS = 8

def _corner_map(mesh, interpolation: str, indices) -> np.ndarray:
    """Per face-vertex corner of ``mesh``, its element of a primvar of ``interpolation``
    (through the primvar's ``indices`` where it is indexed)."""
    emap = face_varying_map(interpolation, mesh.face_counts, mesh.face_indices)
    return emap if indices is None else indices[emap]


def _shading_index(shading, k: int, time) -> int:
    """The index into ``shading``'s values of output time ``time`` (None: of the mesh's time
    index ``k``, at most its last)."""
    return time_index(shading.times, time) if time is not None else min(k, len(shading.times) - 1)


def mesh_corners(mesh, shading, material, k: int, diffuse_scale: float, working_space: str, time=None,
                 st_source: tuple | None = None):
    """Per face-vertex corner at the mesh's time index k (and the shading's values at
    ``time``): world positions, world normals, Lo, ρ·diffuse/π, texture coordinates st
    (``st_source`` = (st, interpolation) of the textures a per-pixel render samples;
    zeros without) and the occlusion ratio (occluded / unoccluded E; ones without occlusion).
    Without a ``shading`` (geometry and albedo alone: a capture's) Lo is zero."""
    from stages.images import color

    ks = 0 if shading is None else _shading_index(shading, k, time)
    l2w = np.asarray(mesh.l2w[k], dtype=np.float64)
    pos = world_points(mesh, k)[mesh.face_indices]
    N, _ = world_normals(mesh.local_normals[k], l2w)
    normals = N[_corner_map(mesh, mesh.normals_interpolation, mesh.normal_indices)]
    if shading is None:
        Lo = np.zeros((len(pos), 3))
    else:
        Lo = shading.radiance[ks][_corner_map(mesh, shading.radiance_interpolation, shading.radiance_indices)]
    rho = color.to_working(np.asarray(material.albedo, dtype=np.float64), material.albedo_color_space, working_space)
    if rho.ndim == 1 or material.albedo_interpolation == "constant":
        rho_c = np.broadcast_to(rho.reshape(-1)[:3], (len(pos), 3))
    else:
        rho_c = rho[_corner_map(mesh, material.albedo_interpolation, None)]
    if st_source is not None:
        st = st_source[0][_corner_map(mesh, st_source[1], None)]
    else:
        st = np.zeros((len(pos), 2))
    if shading is not None and shading.occlusion_ratio is not None:  # its elements are the irradiance primvar's
        ratio = shading.occlusion_ratio[ks][_corner_map(mesh, shading.interpolation, shading.indices)]
    else:
        ratio = np.ones((len(pos), 3))
    return pos, normals, Lo, rho_c * diffuse_scale / np.pi, st, ratio


def corner_visibility(mesh, shading, k: int, time=None) -> np.ndarray:
    """Per face-vertex corner, the visible fraction of the hemisphere (the occlusion
    primvar, with ``--occlusion``; ones without): the pixel shader's specular occlusion."""
    pv = None if shading is None else shading.primvars.get(schemas.PRIMVAR_OCCLUSION)
    if pv is None:
        return np.ones((len(mesh.face_indices), 1))
    values = np.asarray(pv.values[_shading_index(shading, k, time)], dtype=np.float64)
    return values[_corner_map(mesh, pv.interpolation, pv.indices)].reshape(-1, 1)


def texture_st(material, albedo: bool, specular: bool, normal: bool) -> tuple | None:
    """(st, interpolation) that every texture of ``material`` is sampled at per fragment: its
    albedo texture's, else its specular texture's, else its normal map's, each counted only
    where asked for (``albedo``, ``specular``, ``normal``); None without any."""
    tex = material.albedo_texture if albedo else None
    if tex is not None:
        return tex.st, tex.st_interpolation
    spec = material.specular if specular else None
    if spec is not None and spec.texture is not None:
        return spec.st, spec.st_interpolation
    nmap = material.normal_map if normal else None
    if nmap is not None:
        return nmap.st, nmap.st_interpolation
    return None


def corner_tangents(mesh, pos: np.ndarray, normals: np.ndarray, st: np.ndarray) -> np.ndarray:
    """Per face-vertex corner the tangent frame a normal map is laid along: (n_fv, 4), the
    unit tangent (the direction of increasing s, ``dP/ds`` of the triangles around the
    corner's point, made orthogonal to the corner's normal) and the handedness ±1 of
    (T, N × T, N) against ``dP/dt`` (Lengyel's per-triangle tangents, summed per point;
    zeros where the texture coordinates are degenerate)."""
    tri = triangulate(mesh.face_counts)
    p0, p1, p2 = pos[tri[:, 0]], pos[tri[:, 1]], pos[tri[:, 2]]
    s0, s1, s2 = st[tri[:, 0]], st[tri[:, 1]], st[tri[:, 2]]
    e1, e2, d1, d2 = p1 - p0, p2 - p0, s1 - s0, s2 - s0
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    r = np.divide(1.0, det, out=np.zeros_like(det), where=np.abs(det) > 1e-20)[:, None]
    T = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * r
    B = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * r
    point = np.asarray(mesh.face_indices)
    Tp, Bp = np.zeros((mesh.n_points, 3)), np.zeros((mesh.n_points, 3))
    for c in range(3):
        np.add.at(Tp, point[tri[:, c]], T)
        np.add.at(Bp, point[tri[:, c]], B)
    t, b = Tp[point], Bp[point]
    t = t - normals * (t * normals).sum(axis=1, keepdims=True)
    n = np.linalg.norm(t, axis=1, keepdims=True)
    t = np.divide(t, n, out=np.zeros_like(t), where=n > 1e-12)
    sign = np.where((np.cross(normals, t) * b).sum(axis=1) < 0, -1.0, 1.0)
    return np.concatenate([t, sign[:, None]], axis=1)


def opacity(material) -> float:
    """The constant opacity a render blends ``material`` with (UsdPreviewSurface ``opacity``,
    MaterialX ``opacity`` / ``geometry_opacity``: 1 for a cut-out, which discards instead, and
    for a textured opacity, which is not blended)."""
    from stages.looks.graph import Const

    s = None if material is None else material.surface
    if s is None or s.cutout is not None:
        return 1.0
    v = s.param("opacity")
    return float(np.clip(np.mean(v.value), 0.0, 1.0)) if isinstance(v, Const) else 1.0


def corner_sun(mesh, shading, k: int, time=None):
    """Per face-vertex corner, the vertices' sky ratio and indirect E of
    ``shading.sun_split`` ((n_fv, 3) each: the per-pixel sun shadows' inputs), or None."""
    if shading is None or shading.sun_split is None:
        return None
    ks, idx = _shading_index(shading, k, time), _corner_map(mesh, shading.interpolation, shading.indices)
    return shading.sun_split[0][ks][idx], shading.sun_split[1][ks][idx]


def corner_probes(mesh, shading, weights, domes_id: int):
    """Per face-vertex corner, the light probes its face blends per fragment and the corner's
    weight of each: ((n_fv, PROBE_SLOTS) float32 probe indices, the same for every corner of a
    face, with ``domes_id`` for the domes' share; (n_fv, PROBE_SLOTS) float32 weights), and how
    many faces use more than :data:`PROBE_SLOTS` probes (those with the least summed weight over
    the face dropped, each corner's weights renormalised). ``weights`` is the probes'
    ``Weights`` of ``shading``'s elements at the frame's time (docs/probes.md, "Pixel renders")."""
    S, F = PROBE_SLOTS, len(mesh.face_counts)
    idx = _corner_map(mesh, shading.interpolation, shading.indices)
    pid, pw = np.asarray(weights.probe)[idx], np.asarray(weights.weight, np.float64)[idx]
    n_fv, K = pid.shape
    pid = np.where(pid < 0, domes_id, pid).astype(np.int64)
    face = np.repeat(np.arange(F), np.asarray(mesh.face_counts))
    corner = np.repeat(np.arange(n_fv), K)
    p, w = pid.reshape(-1), pw.reshape(-1)
    keep = w > 0
    corner, p, w = corner[keep], p[keep], w[keep]
    f = face[corner]
    uniq, inv = np.unique(f * (domes_id + 1) + p, return_inverse=True)
    total = np.bincount(inv, weights=w, minlength=len(uniq))
    uf, up = uniq // (domes_id + 1), uniq % (domes_id + 1)
    order = np.lexsort((-total, uf))  # per face, the largest summed weight first
    start = np.searchsorted(uf[order], uf[order], side="left")
    rank = np.empty(len(uniq), np.int64)
    rank[order] = np.arange(len(uniq)) - start
    ok = rank < S
    ids = np.zeros((F, S), np.float32)
    ids[uf[ok], rank[ok]] = up[ok]
    sel = ok[inv]
    cw = np.bincount(corner[sel] * S + rank[inv[sel]], weights=w[sel], minlength=n_fv * S).reshape(n_fv, S)
    have, want = cw.sum(axis=1, keepdims=True), pw.sum(axis=1, keepdims=True)
    cw *= np.divide(want, have, out=np.zeros_like(have), where=have > 0)
    over = int((np.bincount(uf, minlength=F) > S).sum())
    return ids[face], cw.astype(np.float32), over


_WRAP_CODES = {"repeat": 0, "mirror": 1, "clamp": 2, "black": 3}


class Renderer:
    """One headless OpenGL context, its programs and dome textures, for many frames.

    >>> # with Renderer((W, H), domes, maps, "vertex", "lin_rec709_scene") as r:
    >>> #     img = r.frame(meshes, shadings, camera, materials, time)
    """

    def __init__(self, size: tuple[int, int], domes, maps, shading: str = "vertex",
                 working_space: str = DEFAULT_WORKING_SPACE, specular_maps=None, shadows=None, supersample: int = 1,
                 probes=None, ssr: bool = True):
        import moderngl

        if shading not in SHADING_MODES:
            raise IblError(f"unknown shading {shading!r} (valid: {', '.join(SHADING_MODES)})")
        if shading == "pixel" and len(domes) != 1:
            raise IblError(f"--shading pixel renders one dome; the scene has {len(domes)}")
        self.size, self.domes, self.maps = size, domes, maps
        self.shading, self.working_space = shading, working_space
        self.supersample = max(1, int(supersample))  # k: k x k samples a pixel, box-filtered
        self._mgl = moderngl
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as exc:  # no EGL / Mesa on this machine
            raise IblError(f"cannot create a headless OpenGL (EGL) context: {exc}") from None
        ctx = self.ctx
        W, H = size[0] * self.supersample, size[1] * self.supersample
        limit = min(int(ctx.info.get("GL_MAX_RENDERBUFFER_SIZE", 16384)), *ctx.info.get("GL_MAX_VIEWPORT_DIMS", (16384,)))
        if max(W, H) > limit:
            ctx.release()
            raise IblError(f"render size {W}x{H} exceeds this OpenGL's limit of {limit} pixels a side")
        tex_limit = int(ctx.info.get("GL_MAX_TEXTURE_SIZE", 16384))
        big = [m.L.shape[1] for m in (d.map for d in domes) if m.L.shape[1] > tex_limit]
        if big:
            ctx.release()
            raise IblError(f"a dome map {big[0]} texels wide exceeds this OpenGL's texture limit of {tex_limit}; "
                           "lower --max-map-width")
        # Pixel shading with lobes: the first pass into textures (radiance, and what the
        # screen-space reflections need: shaders.SSR_FS), the reflections into self.out_fbo.
        self.ssr = shading == "pixel" and specular_maps is not None and ssr
        if self.ssr:
            self.color_tex = ctx.texture((W, H), 4, dtype="f4")
            self.color_tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            self.color_tex.repeat_x = self.color_tex.repeat_y = False
            self.ssr_tex = [ctx.texture((W, H), 4, dtype="f4") for _ in range(4)]
            for t in self.ssr_tex:
                t.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self.depth_tex = ctx.depth_texture((W, H))
            self.depth_tex.compare_func = ""  # read as depth values, not compared
            self.depth_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self.depth_tex.repeat_x = self.depth_tex.repeat_y = False
            self.fbo = ctx.framebuffer(color_attachments=[self.color_tex, *self.ssr_tex],
                                       depth_attachment=self.depth_tex)
            self.out_fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), 4, dtype="f4")])
        else:
            self.fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), 4, dtype="f4")],
                                       depth_attachment=ctx.depth_renderbuffer((W, H)))
        dome = domes[0]
        L = np.ascontiguousarray(dome.map.L, dtype=np.float32)
        self.bg_tex = ctx.texture((L.shape[1], L.shape[0]), 3, L.tobytes(), dtype="f4")
        self.bg_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.bg_tex.repeat_x, self.bg_tex.repeat_y = True, False
        self.bg = ctx.program(vertex_shader=shaders.BG_VS, fragment_shader=shaders.BG_FS)
        quad = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], dtype="f4").tobytes())
        self.bg_vao = ctx.vertex_array(self.bg, [(quad, "2f", "in_xy")])
        if self.ssr:  # the reflections pass: the background's full-screen triangle
            self.ssr_prog = ctx.program(vertex_shader=shaders.BG_VS, fragment_shader=shaders.SSR_FS)
            self.ssr_vao = ctx.vertex_array(self.ssr_prog, [(quad, "2f", "in_xy")])
        self.prog = ctx.program(vertex_shader=shaders.MESH_VS, fragment_shader=shaders.MESH_FS)
        self.prog["pixel_mode"].value = 1 if shading == "pixel" else 0
        if shading == "pixel":
            E = np.ascontiguousarray(maps[0].E, dtype=np.float32)
            self.diffuse_tex = ctx.texture((E.shape[1], E.shape[0]), 3, E.tobytes(), dtype="f4")
            self.diffuse_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.diffuse_tex.repeat_x, self.diffuse_tex.repeat_y = True, False
        self.specular_maps = specular_maps if shading == "pixel" else None
        if self.specular_maps is not None:
            self._upload_specular(self.specular_maps)
        self.suns = None
        if shading == "pixel" and shadows is not None and shadows.domes and shadows.domes[0].pixel:
            self._upload_suns(shadows.domes[0], tex_limit)
        else:  # the shadow samplers' units hold textures of their types all the same (a draw is invalid otherwise)
            self.sun_tex = ctx.texture_array((1, 1, 1), 3, np.zeros(3, np.float32).tobytes(), dtype="f4")
            self.shadow_tex = ctx.depth_texture((1, 1))
            self.shadow_tex.compare_func = "<="
        self.prog["shadow_atlas"].value = 13
        self.prog["sun_maps"].value = 14
        self._upload_sun_ladder(shadows.domes[0] if self.suns is not None else None)
        self.probes = probes if shading == "pixel" else None
        if self.probes is not None:
            self._upload_probes(self.probes, maps[0])
        else:
            self.probe_tex = ctx.texture_array((1, 1, 1), 3, np.zeros(3, np.float32).tobytes(), dtype="f4")
            self.probe_table = self._float_texture(np.zeros((1, 4, 3)), 3, linear=False)
        self.prog["probe_maps"].value = 16
        self.prog["probe_table"].value = 17
        self.probe_faces_over = 0  # faces whose corners used more than PROBE_SLOTS probes (the least dropped)
        self._albedo_textures: dict = {}
        self._buffers: dict = {}
        self._transient: list = []  # the previous frame's buffers of animated meshes
        self._frame_depth: dict = {}  # this frame's depth-pass bindings of animated meshes

    def _float_texture(self, img: np.ndarray, components: int, linear: bool = True, repeat_x: bool = True):
        img = np.ascontiguousarray(img, dtype=np.float32)
        t = self.ctx.texture((img.shape[1], img.shape[0]), components, img.tobytes(), dtype="f4")
        mode = self._mgl.LINEAR if linear else self._mgl.NEAREST
        t.filter = (mode, mode)
        t.repeat_x, t.repeat_y = repeat_x, False
        return t

    def _upload_specular(self, spec) -> None:
        """The first dome's ladder (level 0 is the background's texture) and the (A, B) table."""
        ladder = spec.by_dome[0]
        if len(ladder.levels) != 8:
            raise IblError(f"the renderer samples an 8-level ladder; this one has {len(ladder.levels)}")
        self.ladder_tex = [self.bg_tex] + [self._float_texture(lv, 3) for lv in ladder.levels[1:]]
        table = np.asarray(spec.table, dtype=np.float32)  # (n·v rows, roughness columns, 2)
        self.table_tex = self._float_texture(table, 2, repeat_x=False)
        self.table_tex.repeat_x = False
        self.prog["alphas"].value = tuple(float(a) for a in ladder.alphas)

    def _upload_suns(self, src, tex_limit: int) -> None:
        """The first dome's bright clusters (the shadows stage's split): their exact diffuse
        maps as one texture array, and a depth texture holding one shadow-map tile each."""
        ctx, mgl = self.ctx, self._mgl
        chosen = list(src.pixel)[:MAX_SUNS]  # the others stay in the vertices' sky ratio
        maps = [src.maps[c] for c in chosen]
        stack = np.ascontiguousarray(np.stack([np.asarray(m.E, np.float32) for m in maps]))  # (C, H, W, 3)
        C, h, w = stack.shape[:3]
        self.sun_tex = ctx.texture_array((w, h, C), 3, stack.tobytes(), dtype="f4")
        self.sun_tex.filter = (mgl.LINEAR, mgl.LINEAR)
        self.sun_tex.repeat_x, self.sun_tex.repeat_y = True, False
        tile = max(64, min(SHADOW_TILE, min(SHADOW_ATLAS_WIDTH, tex_limit) // C))
        self.shadow_tex = ctx.depth_texture((C * tile, tile))
        self.shadow_tex.compare_func = "<="
        self.shadow_tex.filter = (mgl.LINEAR, mgl.LINEAR)
        self.shadow_tex.repeat_x, self.shadow_tex.repeat_y = False, False
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow_tex)
        self.depth_prog = ctx.program(vertex_shader=shaders.DEPTH_VS, fragment_shader=shaders.DEPTH_FS)
        self.suns = (np.asarray(src.directions, np.float64)[chosen], tile)

    def _upload_sun_ladder(self, src) -> None:
        """The first shadowed cluster's own GGX ladder (its texels' radiance above the split's
        threshold, prefiltered as the dome is: :func:`stages.envmap.ladder.build_ladder`), on
        texture units 18-25, where there is a ladder to take it from; 1x1 black levels
        otherwise (the samplers need textures all the same)."""
        from stages.envmap.ladder import build_ladder

        self.sun_spec = False
        levels = [np.zeros((1, 2, 3), np.float32)] * 8
        texels = None if src is None else src.sun_texels
        if self.specular_maps is not None and texels is not None and self.suns is not None:
            L = self.specular_maps.by_dome[0].levels[0]
            sun = np.zeros(np.asarray(L).shape, np.float32)
            sun[texels[0], texels[1]] = texels[2]
            levels = list(build_ladder(sun).levels)
            self.sun_spec = True
        self.sun_ladder_tex = [self._float_texture(np.asarray(lv, np.float32), 3) for lv in levels]
        for k in range(8):
            self.prog[f"sun_level{k}"].value = 18 + k
        self.prog["sun_spec"].value = int(self.sun_spec)

    def _upload_probes(self, lighting, dome_map) -> None:
        """The light probes' exact diffuse maps and the dome's, last (the elements' domes
        share), as one texture array; every layer on the first probe's grid (a map of another
        size is looked up at that grid's texel directions: a diffuse map is smooth)."""
        from stages.envmap.latlong import texel_directions

        maps = list(lighting.maps.by_dome) + [dome_map]
        limit = int(self.ctx.info.get("GL_MAX_ARRAY_TEXTURE_LAYERS", 256))
        if len(maps) > limit:
            raise IblError(f"--shading pixel blends at most {limit - 1} light probes in this OpenGL; the scene has "
                           f"{len(maps) - 1} (render with --shading vertex)")
        h, w = np.asarray(maps[0].E).shape[:2]
        dirs = None
        layers = []
        for m in maps:
            E = np.asarray(m.E, np.float32)
            if E.shape[:2] != (h, w):
                dirs = texel_directions(w, h).reshape(-1, 3) if dirs is None else dirs
                E = np.asarray(m.lookup(dirs), np.float32).reshape(h, w, 3)
            layers.append(E)
        stack = np.ascontiguousarray(np.stack(layers))
        self.probe_tex = self.ctx.texture_array((w, h, len(maps)), 3, stack.tobytes(), dtype="f4")
        self.probe_tex.filter = (self._mgl.LINEAR, self._mgl.LINEAR)
        self.probe_tex.repeat_x, self.probe_tex.repeat_y = True, False
        self.probe_table = self._float_texture(np.zeros((len(maps), 4, 3)), 3, linear=False)

    def _probe_rows(self, time, dome_w2d: np.ndarray, dome_scale) -> None:
        """This frame's probe table: per probe (the dome last) a row of its world -> probe
        rotation's rows and its scale, at output time ``time``."""
        rows = []
        for p in self.probes.probes:
            j = time_index(p.times, time)
            rows.append(np.vstack([np.asarray(p.world_to_dome[j], np.float64)[:3, :3], np.asarray(p.scale[j])]))
        rows.append(np.vstack([dome_w2d[:3, :3], np.asarray(dome_scale)]))
        self.probe_table.write(np.ascontiguousarray(np.stack(rows), dtype=np.float32).tobytes())

    def _shadow_maps(self, meshes, shadings, w2d: np.ndarray, time, bounds) -> None:
        """Each cluster's shadow map for this frame (the lit geometry's bounding sphere seen
        from the cluster's direction, orthographic) and the mesh pass's uniforms for them."""
        mgl, ctx, prog = self._mgl, self.ctx, self.prog
        dirs, tile = self.suns
        world = dirs @ w2d.T  # dome -> world (d_dome = w · w2d, a rotation)
        world /= np.maximum(np.linalg.norm(world, axis=1, keepdims=True), 1e-300)
        lo, hi = bounds
        vps = [light_view_proj(d, lo, hi) for d in world]
        self.shadow_fbo.use()
        self.shadow_fbo.clear(depth=1.0)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.polygon_offset = 1.5, 2.0  # slope-scaled depth bias against acne
        # The faces turned away from the light cast the shadows of one-sided meshes (a lit
        # face is then never its own occluder, and a wall meeting a ceiling stays in its
        # shadow up to the seam); a doubleSided one casts with both (a leaf card).
        ctx.cull_face = "front"
        for c, vp in enumerate(vps):
            ctx.viewport = (c * tile, 0, tile, tile)
            self.depth_prog["light_vp"].write(vp.T.astype("f4").tobytes())
            for i, (m, s) in enumerate(zip(meshes, shadings)):
                k = time_index(m.times, time)
                self._cull(m, k)
                self._mesh_vao(i, m, s, None, k, None, time, depth=True).render(mgl.TRIANGLES)
        ctx.cull_face = "back"
        ctx.polygon_offset = 0.0, 0.0
        C = len(vps)
        pad = np.zeros((MAX_SUNS, 4, 4), np.float32)
        pad[:C] = np.stack([vp.T for vp in vps])
        prog["light_vp"].write(pad.tobytes())
        d3 = np.zeros((MAX_SUNS, 3), np.float32)
        d3[:C] = world
        prog["sun_dir"].write(d3.tobytes())
        prog["sun_count"].value = C
        radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
        prog["shadow_texel"].value = 2.0 * radius / tile

    def _reflections(self, camera: Camera, eye: np.ndarray, bounds) -> None:
        """The screen-space reflections pass (shaders.SSR_FS) over the first pass's textures,
        into ``out_fbo``; ``bounds`` (lo, hi) of the lit geometry this frame."""
        mgl, ctx, prog = self._mgl, self.ctx, self.ssr_prog
        self.color_tex.build_mipmaps()
        self.out_fbo.use()
        ctx.disable(mgl.DEPTH_TEST)
        ctx.disable(mgl.CULL_FACE)
        for unit, (name, tex) in enumerate(zip(("color_tex", "depth_tex", "w_tex", "r_tex", "p_tex", "f_tex"),
                                               (self.color_tex, self.depth_tex, *self.ssr_tex)), start=18):
            tex.use(unit)
            prog[name].value = unit
        vp = camera.proj @ camera.view
        prog["view_proj"].write(vp.T.astype("f4").tobytes())
        prog["inv_view_proj"].write(np.linalg.inv(vp).T.astype("f4").tobytes())
        prog["eye"].value = tuple(float(x) for x in eye)
        lo, hi = bounds
        reach = max(float(np.linalg.norm(np.asarray(hi) - np.asarray(lo))), 1e-6)
        prog["reach"].value = reach
        prog["thickness"].value = 0.003 * reach
        self.ssr_vao.render(mgl.TRIANGLES)

    def _cull(self, mesh, k: int) -> None:
        """Face culling for ``mesh`` at time index ``k``: none for a doubleSided mesh, else its
        front faces by its orientation and the handedness of its transform."""
        mgl, ctx = self._mgl, self.ctx
        if mesh.double_sided:
            ctx.disable(mgl.CULL_FACE)
            return
        ctx.enable(mgl.CULL_FACE)
        det = np.linalg.det(np.asarray(mesh.l2w[k])[:3, :3])
        ccw = (mesh.orientation == "rightHanded") == (det > 0)  # docs/conventions.md, "USD"
        ctx.front_face = "ccw" if ccw else "cw"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.ctx.release()

    def _albedo_texture(self, tex):
        key = id(tex.image)
        if key not in self._albedo_textures:
            a = np.ones(tex.image.shape[:2], np.float32) if tex.alpha is None else tex.alpha
            img = np.ascontiguousarray(np.dstack([tex.image[..., :3], a]), dtype=np.float32)
            t = self.ctx.texture((img.shape[1], img.shape[0]), 4, img.tobytes(), dtype="f4")
            t.filter = (self._mgl.NEAREST, self._mgl.NEAREST)
            self._albedo_textures[key] = t
        return self._albedo_textures[key]

    def _set_specular(self, prog, material) -> None:
        """This mesh's specular uniforms: off without ladder or surface, else constants or
        the F0 + roughness texture."""
        spec = material.specular if self.specular_maps is not None else None
        if spec is None or material.surface is None or not material.surface.has_specular:
            prog["specular"].value = 0
            prog["transmission"].value = 0.0
            return
        if spec.texture is not None:
            key = id(spec.texture)
            if key not in self._albedo_textures:
                self._albedo_textures[key] = self._float_texture(spec.texture, 4, linear=False)
            self._albedo_textures[key].use(3)
            prog["spec_tex"].value = 3
            prog["specular"].value = 2
        else:
            prog["specular"].value = 1
            prog["f0_const"].value = tuple(float(x) for x in spec.f0)
            prog["rough_const"].value = float(spec.roughness)
        prog["coat"].value = float(np.clip(spec.clearcoat, 0.0, 1.0))
        prog["coat_rough"].value = float(np.clip(spec.clearcoat_roughness, 0.0, 1.0))
        prog["transmission"].value = float(np.clip(spec.transmission, 0.0, 1.0))
        prog["trans_color"].value = tuple(float(np.clip(x, 0.0, 1.0)) for x in spec.transmission_color)
        prog["thin_walled"].value = int(bool(spec.thin_walled))
        prog["ior_t"].value = float(max(spec.ior, 1e-3))

    def _st_source(self, material):
        """The texture coordinates a per-pixel frame samples this material's textures at."""
        pixel = self.shading == "pixel"
        return texture_st(material, pixel, pixel and self.specular_maps is not None, pixel)

    def _normal_map(self, material):
        """The material's normal map a pixel render perturbs the shading normal by, or None."""
        if self.shading != "pixel" or material is None:
            return None
        return material.normal_map

    def _mesh_vao(self, i, mesh, shading, material, k, diffuse, time=None, depth: bool = False):
        """Vertex and index buffers of mesh ``i`` at time index ``k`` (kept for static meshes),
        bound to the mesh pass, or with ``depth`` to the shadow maps' depth pass (the buffers
        the mesh pass made this frame: it draws after)."""
        key = (i, k)
        if depth:
            return self._buffers[key][1] if key in self._buffers else self._frame_depth[key]
        if key not in self._buffers:
            pos, nrm, Lo, rho, st, ratio = mesh_corners(mesh, shading, material, k, diffuse, self.working_space, time,
                                                        self._st_source(material))
            col = Lo if self.shading == "vertex" else rho
            ao = corner_visibility(mesh, shading, k, time)
            sun = corner_sun(mesh, shading, k, time) if self.suns is not None else None
            ind = np.zeros((len(pos), 3)) if sun is None else sun[1]
            if sun is not None:
                ratio = sun[0]  # the sky's share alone: the clusters are shadowed per fragment
            nmap = self._normal_map(material)
            tan = np.zeros((len(pos), 4)) if nmap is None else corner_tangents(mesh, pos, nrm, st)
            pid = pw = np.zeros((len(pos), PROBE_SLOTS))
            if self.probes is not None and shading is not None and shading.probe_lit:
                pid, pw, over = corner_probes(mesh, shading, self.probes.meshes[mesh.path][k], len(self.probes.probes))
                self.probe_faces_over += over
            data = np.concatenate([pos, nrm, col, st, ratio, ao, ind, tan, pid, pw], axis=1).astype("f4")
            tri = triangulate(mesh.face_counts).astype("i4")
            vbo, ibo = self.ctx.buffer(data.tobytes()), self.ctx.buffer(tri.tobytes())
            vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f 2f 3f 1f 3f 4f 4f 4f 4f 4f", "in_pos", "in_normal",
                                                     "in_color", "in_st", "in_ratio", "in_ao", "in_ind", "in_tangent",
                                                     "in_pid0", "in_pid1", "in_pw0", "in_pw1")], ibo)
            dvao = None if self.suns is None else \
                self.ctx.vertex_array(self.depth_prog, [(vbo, f"3f {4 * (data.shape[1] - 3)}x", "in_pos")], ibo)
            if len(mesh.times) > 1 or len(shading.times) > 1:  # animated: rebuilt per frame, released at the next one
                self._transient += [o for o in (vao, dvao, vbo, ibo) if o is not None]
                self._frame_depth[key] = dvao
                return vao
            self._buffers[key] = (vao, dvao)
        return self._buffers[key][0]

    def frame(self, meshes, shadings, camera: Camera, materials: dict, time=None) -> np.ndarray:
        """(H, W, 3) float32 linear radiance of one frame at output time ``time``; ``materials``
        (mesh path -> ``material_graph.MeshMaterial``, the materials stage's product) gives
        each mesh's albedo."""
        from stages.images import color

        mgl, ctx = self._mgl, self.ctx
        if self.shading == "pixel" and self.probes is None and any(s is not None and s.probe_lit for s in shadings):
            raise IblError("a pixel render of meshes lit by light probes needs the probes' lighting (probe_lighting)")
        for obj in self._transient:
            obj.release()
        self._transient, self._frame_depth = [], {}
        ss = self.supersample
        W, H = self.size[0] * ss, self.size[1] * ss
        dome = self.domes[0]
        j = time_index(dome.times, time)
        w2d = np.asarray(dome.world_to_dome[j], dtype=np.float64)  # row-vector: d = w @ w2d
        diffuse = float(dome.diffuse[j])
        vaos = [self._mesh_vao(i, m, s, materials[m.path], time_index(m.times, time), diffuse, time)
                for i, (m, s) in enumerate(zip(meshes, shadings))]
        eye = np.linalg.inv(camera.view)[:3, 3]
        # the lit geometry's bounds this frame: the shadow maps' and the reflections' reach
        bounds = scene_bounds(meshes, (time,)) if meshes and (self.suns is not None or self.ssr) else \
            (np.zeros(3), np.ones(3))
        if self.suns is not None:
            self._shadow_maps(meshes, shadings, w2d, time, bounds)
        self.fbo.use()
        ctx.viewport = (0, 0, W, H)
        self.fbo.clear(0, 0, 0, 1, depth=1.0)
        vp = camera.proj @ camera.view
        # Background: the dome's radiance through the camera, same world -> dome transform.
        self.bg["inv_view_proj"].write(np.linalg.inv(vp).T.astype("f4").tobytes())
        self.bg["world_to_dome"].write(w2d.astype("f4").tobytes())  # column-major of w2dᵀ = w2d row-wise
        self.bg["scale"].value = tuple(float(x) for x in dome.scale[j])
        self.bg_tex.use(0)
        self.bg["radiance"].value = 0
        ctx.disable(mgl.DEPTH_TEST)
        if dome.visible:  # an invisible dome lights the scene but leaves the background black (as Storm)
            self.bg_vao.render(mgl.TRIANGLES)
        # Meshes.
        ctx.enable(mgl.DEPTH_TEST)
        prog = self.prog
        self.shadow_tex.use(13)
        self.sun_tex.use(14)
        prog["view_proj"].write(vp.T.astype("f4").tobytes())
        if self.shading == "pixel":
            self.diffuse_tex.use(1)
            prog["diffuse_map"].value = 1
            prog["world_to_dome"].write(w2d.astype("f4").tobytes())
            prog["scale"].value = tuple(float(x) for x in dome.scale[j])
            prog["diffuse_over_pi"].value = diffuse / np.pi
            if self.specular_maps is not None:
                for unit, tex in enumerate(self.ladder_tex, start=4):
                    tex.use(unit)
                    prog[f"level{unit - 4}"].value = unit
                self.table_tex.use(12)
                prog["brdf_table"].value = 12
                for unit, tex in enumerate(self.sun_ladder_tex, start=18):
                    tex.use(unit)
                prog["eye"].value = tuple(float(x) for x in eye)
                spec_factor = dome.specular[j] if dome.specular is not None else 1.0
                prog["specular_factor"].value = float(spec_factor)
            if self.probes is not None:
                self._probe_rows(time, w2d, dome.scale[j])
                self.probe_tex.use(16)
                self.probe_table.use(17)
        # Opaque meshes first; then the partly transparent ones blended over them, the farthest
        # (by its bounding box's centre) first, without writing depth: one order for one view.
        alphas = [opacity(materials[m.path]) for m in meshes]
        order = [i for i in range(len(meshes)) if alphas[i] >= 1.0]
        see_through = [i for i in range(len(meshes)) if alphas[i] < 1.0]
        if see_through:
            def distance(i):
                k = time_index(meshes[i].times, time)
                p = world_points(meshes[i], k)
                return -float(np.linalg.norm((p.min(axis=0) + p.max(axis=0)) / 2 - eye)) if len(p) else 0.0

            order += sorted(see_through, key=lambda i: (distance(i), i))
        for i in order:
            m, s = meshes[i], shadings[i]
            k = time_index(m.times, time)
            mat = materials[m.path]
            prog["alpha"].value = alphas[i]
            if alphas[i] < 1.0:
                ctx.enable(mgl.BLEND)
                ctx.blend_func = mgl.SRC_ALPHA, mgl.ONE_MINUS_SRC_ALPHA
                self.fbo.depth_mask = False
                if self.ssr:  # the reflections stay those of what lies behind
                    self.fbo.color_mask = [(True,) * 4] + [(False,) * 4] * 3
            textured = self.shading == "pixel" and mat.albedo_texture is not None
            prog["textured"].value = int(textured)
            if textured:
                tex = mat.albedo_texture
                self._albedo_texture(tex).use(2)
                prog["albedo_tex"].value = 2
                prog["wrap"].value = (_WRAP_CODES.get(tex.wrap_s, 0), _WRAP_CODES.get(tex.wrap_t, 0))
                prog["tex_scale"].value = tuple(float(x) for x in (tuple(tex.scale) + (1, 1, 1, 1))[:4])
                prog["tex_bias"].value = tuple(float(x) for x in (tuple(tex.bias) + (0, 0, 0, 0))[:4])
                prog["opacity_threshold"].value = float(tex.opacity_threshold)
                m2w = color.primaries_matrix(tex.color_space, self.working_space)
                prog["tex_to_working"].write(np.ascontiguousarray(m2w.T, dtype="f4").tobytes())
            if self.shading == "pixel":
                nmap = self._normal_map(mat)
                prog["normal_mapped"].value = int(nmap is not None)
                if nmap is not None:
                    key = id(nmap.image)
                    if key not in self._albedo_textures:
                        self._albedo_textures[key] = self._float_texture(nmap.image, 3, linear=False)
                    self._albedo_textures[key].use(15)
                    prog["normal_tex"].value = 15
                self._set_specular(prog, mat)
                prog["probe_mode"].value = int(self.probes is not None and s is not None and s.probe_lit)
                prog["sun_mode"].value = int(self.suns is not None and s is not None and s.sun_split is not None)
            self._cull(m, k)
            vaos[i].render(mgl.TRIANGLES)
        ctx.disable(mgl.BLEND)
        self.fbo.depth_mask = True
        read_from = self.fbo
        if self.ssr:
            self.fbo.color_mask = [(True,) * 4] * 4
            self._reflections(camera, eye, bounds)
            read_from = self.out_fbo
        raw = read_from.read(components=3, dtype="f4")
        img = np.frombuffer(raw, dtype=np.float32).reshape(H, W, 3)[::-1]
        if ss > 1:  # the box filter of a path tracer's pixel: the mean of its ss x ss samples
            img = img.reshape(H // ss, ss, W // ss, ss, 3).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)
        return img.copy()


def _with_pixel_suns(shadows, shadings):
    """``shadows`` where some mesh leaves its suns to the fragments (``sun_split``: transfer
    under one dome with bright clusters, not light probes), else None (no shadow maps)."""
    return shadows if any(getattr(s, "sun_split", None) is not None for s in shadings) else None


def render(meshes, shadings, domes, maps, camera: Camera, size: tuple[int, int], materials: dict,
           shading: str = "vertex", working_space: str = DEFAULT_WORKING_SPACE, time=None,
           specular_maps=None, shadows=None, supersample: int = 1, probes=None, reflections: bool = True) -> np.ndarray:
    """Render one (H, W, 3) float32 frame of linear radiance at output time ``time``;
    ``specular_maps`` (the specular stage's product) adds the surfaces' specular lobes in
    pixel mode, ``shadows`` (the shadows stage's) shadows the dome's bright clusters per
    fragment there, ``probes`` (the probes stage's ``probe_lighting``) blends the light
    probes' maps per fragment for the meshes they light; ``supersample`` k renders k x k
    samples a pixel and averages them (a box filter, as a path tracer's pixel);
    ``reflections`` adds the screen-space reflections of the scene (shaders.SSR_FS)."""
    with Renderer(size, domes, maps, shading, working_space, specular_maps, _with_pixel_suns(shadows, shadings),
                  supersample, probes, reflections) as r:
        return r.frame(meshes, shadings, camera, materials, time)


def render_frames(scene, materials: dict, domes, maps, shadings, specular_maps, size: tuple[int, int],
                  shading: str, working: str, camera_path: str | None, frames, turntable: int, exposure: float,
                  tone: str, frame_files, ctx, shadows=None, probes=None, reflections: bool = True) -> list[Path]:
    """The render stage's product: cameras, OpenGL frames, EXR + PNG per frame in the run's
    transaction (``frame_files(times)`` names each frame's PNG).

    One frame at the first output time; with ``frames``, one per time code; with
    ``turntable`` N, N frames with the camera turned 360°/N each time.
    """
    W, H = size
    times = list(frames) or [first_time(scene.meshes)] * max(turntable, 1)
    camera_at, note = scene_camera(scene, camera_path, W / H, times)
    if note:
        ctx.note(f"render: {note}")
    if turntable:
        lo, hi = scene_bounds(scene.meshes, times)
    pngs = frame_files(times)
    written = []
    with Renderer((W, H), domes, maps.by_dome, shading, working, specular_maps, _with_pixel_suns(shadows, shadings),
                  probes=probes, ssr=reflections) as renderer:
        for i, t in enumerate(ctx.progress(times, "render")):
            camera = camera_at(t)
            if turntable:
                camera = orbit(camera, (lo + hi) / 2, scene.up_axis, 2 * np.pi * i / turntable)
            img = renderer.frame(scene.meshes, shadings, camera, materials, t)
            write_exr(pngs[i].with_suffix(".exr"), img, ctx.tx)
            write_png(pngs[i], to_display(img, exposure, tone), ctx.tx)
            written += [pngs[i], pngs[i].with_suffix(".exr")]
        if renderer.probe_faces_over:
            ctx.note(f"render: {renderer.probe_faces_over} face(s) blend more than {PROBE_SLOTS} light probes at their "
                     "corners: the probes of least weight there were dropped per fragment")
    return written
