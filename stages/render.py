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

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.common.contract import Stage
from stages.common.errors import IblError
from stages.geometry import face_varying_map, first_time, time_index, triangulate, world_normals, world_points
from stages.image_io import write_exr, write_png

SHADING_MODES = ("vertex", "pixel")

_MESH_VS = """
#version 330
uniform mat4 view_proj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_st;
in vec3 in_ratio;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_st;
out vec3 v_ratio;
out vec3 v_pos;
void main() {
    gl_Position = view_proj * vec4(in_pos, 1.0);
    v_pos = in_pos;
    v_normal = in_normal;
    v_color = in_color;
    v_st = in_st;
    v_ratio = in_ratio;
}
"""

# Pixel mode: E from the diffuse map at the renormalised normal (bilinear, longitude
# repeating), times rho/pi. A textured diffuseColor is sampled per fragment exactly as
# stages.uv_texture does on the CPU: texelFetch bilinear, st (0, 0) at the lower left,
# wrap modes repeat 0 / mirror 1 / clamp 2 / black 3, then scale and bias, then into the
# working space; alpha below opacityThreshold (opacity from the same texture's a) is cut out.
# With a specular lobe: the split sum of stages.specular_maps (the ladder blended between
# its two levels around alpha, the (A, B) table, Fdez-Aguera's multiple scattering, a
# clearcoat lobe on top), line for line as specular_maps.split_sum on the CPU.
_MESH_FS = """
#version 330
uniform int pixel_mode;
uniform sampler2D diffuse_map;
uniform mat3 world_to_dome;
uniform vec3 scale;
uniform int textured;
uniform sampler2D albedo_tex;
uniform ivec2 wrap;
uniform vec4 tex_scale;
uniform vec4 tex_bias;
uniform float opacity_threshold;
uniform mat3 tex_to_working;
uniform float diffuse_over_pi;
uniform int specular;            // 0: diffuse only; 1: constant F0 and roughness; 2: from spec_tex
uniform sampler2D spec_tex;      // F0 rgb, perceptual roughness a
uniform vec3 f0_const;
uniform float rough_const;
uniform float coat;
uniform float coat_rough;
uniform float specular_factor;   // the dome's inputs:specular
uniform vec3 eye;
uniform sampler2D brdf_table;    // (A, B): x = roughness, y = n.v
uniform sampler2D level0;        // the ladder: level 0 is the dome itself
uniform sampler2D level1;
uniform sampler2D level2;
uniform sampler2D level3;
uniform sampler2D level4;
uniform sampler2D level5;
uniform sampler2D level6;
uniform sampler2D level7;
uniform float alphas[8];
in vec3 v_normal;
in vec3 v_color;
in vec2 v_st;
in vec3 v_ratio;
in vec3 v_pos;
out vec4 frag;
const float PI = 3.14159265358979;

int wrap_index(int i, int n, int mode, inout float inside) {
    if (mode == 2) return clamp(i, 0, n - 1);
    if (mode == 3) { if (i < 0 || i >= n) inside = 0.0; return clamp(i, 0, n - 1); }
    if (mode == 1) { int p = int(mod(float(i), float(2 * n))); return p < n ? p : 2 * n - 1 - p; }
    return int(mod(float(i), float(n)));
}

vec4 texel_at(sampler2D tex, ivec2 modes, vec2 st) {
    ivec2 n = textureSize(tex, 0);
    vec2 xy = vec2(st.x * float(n.x) - 0.5, (1.0 - st.y) * float(n.y) - 0.5);
    ivec2 i0 = ivec2(floor(xy));
    vec2 f = xy - vec2(i0);
    vec4 acc = vec4(0.0);
    for (int dx = 0; dx < 2; ++dx) {
        for (int dy = 0; dy < 2; ++dy) {
            float inside = 1.0;
            int i = wrap_index(i0.x + dx, n.x, modes.x, inside);
            int j = wrap_index(i0.y + dy, n.y, modes.y, inside);
            float w = (dx == 0 ? 1.0 - f.x : f.x) * (dy == 0 ? 1.0 - f.y : f.y) * inside;
            acc += w * texelFetch(tex, ivec2(i, j), 0);
        }
    }
    return acc;
}

vec2 latlong_uv(vec3 d) {
    return vec2(fract(0.5 - atan(d.x, d.z) / (2.0 * PI)), acos(clamp(d.y, -1.0, 1.0)) / PI);
}

vec3 level(int k, vec2 uv) {
    if (k == 0) return texture(level0, uv).rgb;
    if (k == 1) return texture(level1, uv).rgb;
    if (k == 2) return texture(level2, uv).rgb;
    if (k == 3) return texture(level3, uv).rgb;
    if (k == 4) return texture(level4, uv).rgb;
    if (k == 5) return texture(level5, uv).rgb;
    if (k == 6) return texture(level6, uv).rgb;
    return texture(level7, uv).rgb;
}

vec3 prefiltered(vec3 d, float alpha) {   // specular_maps.level_weights, then the two levels blended
    vec2 uv = latlong_uv(d);
    alpha = clamp(alpha, 0.0, alphas[7]);
    int hi = 1;
    while (hi < 7 && alphas[hi] <= alpha) ++hi;
    int lo = hi - 1;
    float f = lo == 0 ? alpha / alphas[1] : log(max(alpha, 1e-12) / alphas[lo]) / log(alphas[hi] / alphas[lo]);
    f = clamp(f, 0.0, 1.0);
    return mix(level(lo, uv), level(hi, uv), f);
}

void main() {
    if (pixel_mode == 0) { frag = vec4(v_color, 1.0); return; }
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    vec3 E = texture(diffuse_map, latlong_uv(world_to_dome * n)).rgb * scale * v_ratio;  // occlusion: the vertices' ratio
    vec3 rho_d = v_color;  // rho diffuse / pi per corner
    if (textured == 1) {
        vec4 t = texel_at(albedo_tex, wrap, v_st) * tex_scale + tex_bias;  // rgb: the albedo as stored; a: opacity
        if (t.a < opacity_threshold) discard;  // UsdPreviewSurface opacityThreshold cut-out
        rho_d = tex_to_working * t.rgb * diffuse_over_pi;
    }
    if (specular == 0) { frag = vec4(rho_d * E, 1.0); return; }
    vec4 sp = specular == 2 ? texel_at(spec_tex, ivec2(0, 0), v_st) : vec4(f0_const, rough_const);
    vec3 f0 = sp.rgb;
    float r = clamp(sp.a, 0.0, 1.0);
    vec3 V = normalize(eye - v_pos);
    float nv = dot(n, V);
    if (nv < 1e-4) { n = normalize(n + (1e-4 - nv) * V); nv = 1e-4; }  // a normal facing away: turned to the eye
    vec3 R = 2.0 * nv * n - V;
    vec2 ab = texture(brdf_table, vec2(r, nv)).rg;
    vec3 fss_ess = f0 * ab.x + ab.y;
    float e_ms = 1.0 - (ab.x + ab.y);
    vec3 f_avg = f0 + (1.0 - f0) / 21.0;
    vec3 f_ms = fss_ess * f_avg / (1.0 - e_ms * f_avg);
    vec3 P = prefiltered(world_to_dome * R, r * r) * scale * specular_factor;
    vec3 Lo = fss_ess * P + f_ms * e_ms * E / PI * specular_factor + rho_d * E * (1.0 - fss_ess - f_ms * e_ms);
    if (coat > 0.0) {
        vec2 cab = texture(brdf_table, vec2(coat_rough, nv)).rg;
        float fc = 0.04 * cab.x + cab.y;
        vec3 Pc = prefiltered(world_to_dome * R, coat_rough * coat_rough) * scale * specular_factor;
        Lo = Lo * (1.0 - coat * fc) + coat * fc * Pc;
    }
    frag = vec4(Lo, 1.0);
}
"""

_BG_VS = """
#version 330
in vec2 in_xy;
out vec2 v_xy;
void main() { v_xy = in_xy; gl_Position = vec4(in_xy, 1.0, 1.0); }
"""

_BG_FS = """
#version 330
uniform mat4 inv_view_proj;
uniform sampler2D radiance;
uniform mat3 world_to_dome;
uniform vec3 scale;
in vec2 v_xy;
out vec4 frag;
const float PI = 3.14159265358979;
void main() {
    vec4 a = inv_view_proj * vec4(v_xy, -1.0, 1.0);
    vec4 b = inv_view_proj * vec4(v_xy, 1.0, 1.0);
    vec3 w = normalize(b.xyz / b.w - a.xyz / a.w);
    vec3 d = world_to_dome * w;
    float u = fract(0.5 - atan(d.x, d.z) / (2.0 * PI));
    float v = acos(clamp(d.y, -1.0, 1.0)) / PI;
    frag = vec4(texture(radiance, vec2(u, v)).rgb * scale, 1.0);
}
"""


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: world-to-view and projection matrices (column-vector convention)."""

    view: np.ndarray  # 4x4
    proj: np.ndarray  # 4x4
    source: str  # camera path, or "framed on the bounding box"


def perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / np.tan(fov_y / 2.0)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])


def camera_from_usd(cam, aspect: float, time=None) -> Camera:
    """A ``scene.CameraData`` at ``time`` -> :class:`Camera` (USD cameras look down local -Z).

    The field of view is fit to the image height: ``2 atan(verticalAperture / 2f)``
    with the vertical aperture conformed to the image aspect (USD's default fit).
    """
    l2w = np.asarray(cam.l2w_for(time), dtype=np.float64).T  # USD row-vector -> column-vector
    view = np.linalg.inv(l2w)
    v_ap = cam.horizontal_aperture / aspect if cam.horizontal_aperture / cam.vertical_aperture > aspect \
        else cam.vertical_aperture
    fov = 2.0 * np.arctan(v_ap / (2.0 * cam.focal_length))
    near, far = cam.clipping
    return Camera(view, perspective(fov, aspect, near, far), cam.path)


def _up(up_axis: str) -> np.ndarray:
    return np.array([0, 0, 1.0]) if up_axis == "Z" else np.array([0, 1.0, 0])


def frame_bounds(lo: np.ndarray, hi: np.ndarray, aspect: float, up_axis: str = "Y",
                 elevation_deg: float = 15.0) -> Camera:
    """A camera looking at the box [lo, hi] from its front (+Z for Y-up, -Y for Z-up),
    raised by ``elevation_deg``, far enough that the box's bounding sphere fits the frame."""
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    fov = np.radians(40.0)
    dist = radius / np.sin(fov / 2) * (1.0 if aspect >= 1 else 1.0 / aspect)
    up = _up(up_axis)
    back = np.array([0, -1.0, 0]) if up_axis == "Z" else np.array([0, 0, 1.0])
    el = np.radians(elevation_deg)
    eye = centre + (np.cos(el) * back + np.sin(el) * up) * dist
    f = (centre - eye) / np.linalg.norm(centre - eye)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = s, u, -f
    view[:3, 3] = -view[:3, :3] @ eye
    return Camera(view, perspective(fov, aspect, dist / 100, dist * 10), "framed on the lit geometry's bounding box")


def orbit(camera: Camera, centre: np.ndarray, up_axis: str, angle: float) -> Camera:
    """``camera`` turned by ``angle`` (radians, counter-clockwise seen from above) about the
    up axis through ``centre``: one turntable frame. The scene and the dome stay put."""
    k = _up(up_axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = np.eye(4)
    rot[:3, :3] = np.eye(3) - np.sin(angle) * K + (1 - np.cos(angle)) * K @ K  # Rodrigues, by -angle
    to, back = np.eye(4), np.eye(4)
    to[:3, 3], back[:3, 3] = centre, -centre
    return Camera(camera.view @ to @ rot @ back, camera.proj, camera.source)


def scene_bounds(meshes, times=(None,)) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box (lo, hi) of ``meshes`` over every time in ``times``."""
    allp = np.concatenate([world_points(m, time_index(m.times, t)) for m in meshes for t in set(times)])
    return allp.min(axis=0), allp.max(axis=0)


def scene_camera(scene, camera_path: str | None, aspect: float, times=(None,)):
    """The camera a render uses: ``camera_path``, else the scene's first camera, else the lit
    geometry's bounding box over ``times`` framed (held still). Returns (camera at a time,
    a note for the run summary or None)."""
    cams = {c.path: c for c in scene.camera_data}
    if camera_path is not None and camera_path not in cams:
        raise IblError(f"{scene.path}: no camera {camera_path} (cameras: {', '.join(cams) or 'none'})")
    data = cams[camera_path] if camera_path is not None else (scene.camera_data or [None])[0]
    if data is not None:
        return (lambda t: camera_from_usd(data, aspect, t)), None
    framed = frame_bounds(*scene_bounds(scene.meshes, times), aspect, scene.up_axis)
    return (lambda t: framed), f"the scene has no camera; {framed.source}"


def mesh_corners(mesh, shading, material, k: int, diffuse_scale: float, working_space: str, time=None,
                 st_source: tuple | None = None):
    """Per face-vertex corner at the mesh's time index k (and the shading's values at
    ``time``): world positions, world normals, Lo, ρ·diffuse/π, texture coordinates st
    (``st_source`` = (st, interpolation) of the textures a per-pixel render samples;
    zeros without) and the occlusion ratio (occluded / unoccluded E; ones without occlusion)."""
    from stages import color

    ks = time_index(shading.times, time) if time is not None else min(k, len(shading.times) - 1)
    l2w = np.asarray(mesh.l2w[k], dtype=np.float64)
    pos = world_points(mesh, k)[mesh.face_indices]
    nmap = face_varying_map(mesh.normals_interpolation, mesh.face_counts, mesh.face_indices)
    if mesh.normal_indices is not None:
        nmap = mesh.normal_indices[nmap]
    N, _ = world_normals(mesh.local_normals[k], l2w)
    normals = N[nmap]
    rmap = face_varying_map(shading.radiance_interpolation, mesh.face_counts, mesh.face_indices)
    if shading.radiance_indices is not None:
        rmap = shading.radiance_indices[rmap]
    Lo = shading.radiance[ks][rmap]
    rho = color.to_working(np.asarray(material.albedo, dtype=np.float64), material.albedo_color_space, working_space)
    if rho.ndim == 1 or material.albedo_interpolation == "constant":
        rho_c = np.broadcast_to(rho.reshape(-1)[:3], (len(pos), 3))
    else:
        rho_c = rho[face_varying_map(material.albedo_interpolation, mesh.face_counts, mesh.face_indices)]
    if st_source is not None:
        st = st_source[0][face_varying_map(st_source[1], mesh.face_counts, mesh.face_indices)]
    else:
        st = np.zeros((len(pos), 2))
    if shading.occlusion_ratio is not None:  # its elements are the irradiance primvar's
        emap = face_varying_map(shading.interpolation, mesh.face_counts, mesh.face_indices)
        ratio = shading.occlusion_ratio[ks][emap if shading.indices is None else shading.indices[emap]]
    else:
        ratio = np.ones((len(pos), 3))
    return pos, normals, Lo, rho_c * diffuse_scale / np.pi, st, ratio


_WRAP_CODES = {"repeat": 0, "mirror": 1, "clamp": 2, "black": 3}


class Renderer:
    """One headless OpenGL context, its programs and dome textures, for many frames.

    >>> # with Renderer((W, H), domes, maps, "vertex", "lin_rec709_scene") as r:
    >>> #     img = r.frame(meshes, shadings, camera, materials, time)
    """

    def __init__(self, size: tuple[int, int], domes, maps, shading: str = "vertex",
                 working_space: str = "lin_rec709_scene", specular_maps=None):
        import moderngl

        if shading not in SHADING_MODES:
            raise IblError(f"unknown shading {shading!r} (valid: {', '.join(SHADING_MODES)})")
        if shading == "pixel" and len(domes) != 1:
            raise IblError(f"--shading pixel renders one dome; the scene has {len(domes)}")
        self.size, self.domes, self.maps = size, domes, maps
        self.shading, self.working_space = shading, working_space
        self._mgl = moderngl
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as exc:  # no EGL / Mesa on this machine
            raise IblError(f"cannot create a headless OpenGL (EGL) context: {exc}") from None
        ctx = self.ctx
        W, H = size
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
        self.fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), 4, dtype="f4")],
                                   depth_attachment=ctx.depth_renderbuffer((W, H)))
        dome = domes[0]
        L = np.ascontiguousarray(dome.map.L, dtype=np.float32)
        self.bg_tex = ctx.texture((L.shape[1], L.shape[0]), 3, L.tobytes(), dtype="f4")
        self.bg_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.bg_tex.repeat_x, self.bg_tex.repeat_y = True, False
        self.bg = ctx.program(vertex_shader=_BG_VS, fragment_shader=_BG_FS)
        quad = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], dtype="f4").tobytes())
        self.bg_vao = ctx.vertex_array(self.bg, [(quad, "2f", "in_xy")])
        self.prog = ctx.program(vertex_shader=_MESH_VS, fragment_shader=_MESH_FS)
        self.prog["pixel_mode"].value = 1 if shading == "pixel" else 0
        if shading == "pixel":
            E = np.ascontiguousarray(maps[0].E, dtype=np.float32)
            self.diffuse_tex = ctx.texture((E.shape[1], E.shape[0]), 3, E.tobytes(), dtype="f4")
            self.diffuse_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.diffuse_tex.repeat_x, self.diffuse_tex.repeat_y = True, False
        self.specular_maps = specular_maps if shading == "pixel" else None
        if self.specular_maps is not None:
            self._upload_specular(self.specular_maps)
        self._albedo_textures: dict = {}
        self._buffers: dict = {}
        self._transient: list = []  # the previous frame's buffers of animated meshes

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

    def _st_source(self, material):
        """The texture coordinates a per-pixel frame samples this material's textures at."""
        if self.shading != "pixel":
            return None
        tex = material.albedo_texture
        if tex is not None:
            return tex.st, tex.st_interpolation
        spec = material.specular if self.specular_maps is not None else None
        if spec is not None and spec.texture is not None:
            return spec.st, spec.st_interpolation
        return None

    def _mesh_vao(self, i, mesh, shading, material, k, diffuse, time=None):
        """Vertex and index buffers of mesh ``i`` at time index ``k`` (kept for static meshes)."""
        key = (i, k)
        if key not in self._buffers:
            pos, nrm, Lo, rho, st, ratio = mesh_corners(mesh, shading, material, k, diffuse, self.working_space, time,
                                                        self._st_source(material))
            col = Lo if self.shading == "vertex" else rho
            data = np.concatenate([pos, nrm, col, st, ratio], axis=1).astype("f4")
            tri = triangulate(mesh.face_counts).astype("i4")
            vbo, ibo = self.ctx.buffer(data.tobytes()), self.ctx.buffer(tri.tobytes())
            vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f 2f 3f", "in_pos", "in_normal", "in_color", "in_st",
                                                     "in_ratio")], ibo)
            if len(mesh.times) > 1 or len(shading.times) > 1:  # animated: rebuilt per frame, released at the next one
                self._transient += [vao, vbo, ibo]
                return vao
            self._buffers[key] = vao
        return self._buffers[key]

    def frame(self, meshes, shadings, camera: Camera, materials: dict, time=None) -> np.ndarray:
        """(H, W, 3) float32 linear radiance of one frame at output time ``time``; ``materials``
        (mesh path -> ``material_graph.MeshMaterial``, the materials stage's product) gives
        each mesh's albedo."""
        from stages import color

        mgl, ctx = self._mgl, self.ctx
        for obj in self._transient:
            obj.release()
        self._transient = []
        W, H = self.size
        self.fbo.use()
        ctx.viewport = (0, 0, W, H)
        self.fbo.clear(0, 0, 0, 1, depth=1.0)
        vp = camera.proj @ camera.view
        dome = self.domes[0]
        j = time_index(dome.times, time)
        w2d = np.asarray(dome.world_to_dome[j], dtype=np.float64)  # row-vector: d = w @ w2d
        # Background: the dome's radiance through the camera, same world -> dome transform.
        self.bg["inv_view_proj"].write(np.linalg.inv(vp).T.astype("f4").tobytes())
        self.bg["world_to_dome"].write(w2d.astype("f4").tobytes())  # column-major of w2dᵀ = w2d row-wise
        self.bg["scale"].value = tuple(float(x) for x in dome.scale[j])
        self.bg_tex.use(0)
        self.bg["radiance"].value = 0
        ctx.disable(mgl.DEPTH_TEST)
        self.bg_vao.render(mgl.TRIANGLES)
        # Meshes.
        ctx.enable(mgl.DEPTH_TEST)
        prog = self.prog
        prog["view_proj"].write(vp.T.astype("f4").tobytes())
        diffuse = float(dome.diffuse[j])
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
                prog["eye"].value = tuple(float(x) for x in np.linalg.inv(camera.view)[:3, 3])
                spec_factor = dome.specular[j] if dome.specular is not None else 1.0
                prog["specular_factor"].value = float(spec_factor)
        for i, (m, s) in enumerate(zip(meshes, shadings)):
            k = time_index(m.times, time)
            mat = materials[m.path]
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
                self._set_specular(prog, mat)
            if m.double_sided:
                ctx.disable(mgl.CULL_FACE)
            else:
                ctx.enable(mgl.CULL_FACE)
                det = np.linalg.det(np.asarray(m.l2w[k])[:3, :3])
                ccw = (m.orientation == "rightHanded") == (det > 0)  # docs/conventions.md, "USD"
                ctx.front_face = "ccw" if ccw else "cw"
            self._mesh_vao(i, m, s, mat, k, diffuse, time).render(mgl.TRIANGLES)
        raw = self.fbo.read(components=3, dtype="f4")
        return np.frombuffer(raw, dtype=np.float32).reshape(H, W, 3)[::-1].copy()


def render(meshes, shadings, domes, maps, camera: Camera, size: tuple[int, int], materials: dict,
           shading: str = "vertex", working_space: str = "lin_rec709_scene", time=None,
           specular_maps=None) -> np.ndarray:
    """Render one (H, W, 3) float32 frame of linear radiance at output time ``time``;
    ``specular_maps`` (the specular stage's product) adds the surfaces' specular lobes in
    pixel mode."""
    with Renderer(size, domes, maps, shading, working_space, specular_maps) as r:
        return r.frame(meshes, shadings, camera, materials, time)


TONE_CURVES = ("none", "filmic")


def filmic(x: np.ndarray) -> np.ndarray:
    """Narkowicz's fit of the ACES reference tone curve, linear -> [0, 1) display-linear.

    ``f(x) = x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14)``; f(0) = 0, f(∞) = 1.03 (clipped).
    Reference: K. Narkowicz, *ACES Filmic Tone Mapping Curve* (2016).

    >>> float(filmic(np.array(0.0)))
    0.0
    """
    x = np.maximum(np.asarray(x, dtype=np.float64), 0.0)
    return x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14)


def to_display(img: np.ndarray, exposure: float = 0.0, tone: str = "none") -> np.ndarray:
    """Linear radiance -> 8-bit sRGB display values: ``2^exposure``, the tone curve
    (``none``: clip at 1; ``filmic``: :func:`filmic`), then the sRGB transfer function."""
    if tone not in TONE_CURVES:
        raise IblError(f"unknown tone curve {tone!r} (valid: {', '.join(TONE_CURVES)})")
    x = np.asarray(img, dtype=np.float64) * 2.0**exposure
    x = np.clip(filmic(x) if tone == "filmic" else x, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


@dataclass(frozen=True)
class Options:
    """What the render stage reads of a run's options."""

    render: Path | None = None  # the PNG; an EXR of the radiance is written beside it
    render_size: tuple[int, int] = (640, 360)
    shading: str = "vertex"
    specular: str = "on"  # pixel mode: the surfaces' specular lobes from the prefiltered ladder
    exposure: float = 0.0
    camera: str | None = None
    frames: tuple[float, ...] = ()
    turntable: int = 0
    tone: str = "none"
    color_space: str = "lin_rec709_scene"


def frame_files(opts: Options, times: list) -> list[Path]:
    """The PNG of each frame: ``IMAGE.png`` for one frame; ``IMAGE.0001.png``, ... numbered by
    time code for ``frames`` (by frame for a turntable or fractional codes)."""
    png = Path(opts.render)
    if len(times) == 1 and not opts.frames:
        return [png]
    out = []
    for i, t in enumerate(times):
        number = i + 1 if opts.turntable or t is None or t != int(t) else int(t)
        out.append(png.with_name(f"{png.stem}.{number:04d}.png"))
    return out


def _destinations(opts: Options) -> list[Path]:
    times = list(opts.frames) or [None] * max(opts.turntable, 1)
    return [p for png in frame_files(opts, times) for p in (png, png.with_suffix(".exr"))]


def _run(inputs: dict, opts: Options, ctx) -> dict:
    """Cameras, OpenGL frames, EXR + PNG per frame in the run's transaction.

    One frame at the first output time; with ``frames``, one per time code; with
    ``turntable`` N, N frames with the camera turned 360°/N each time.
    """
    scene, domes, maps, shadings = inputs["scene"], inputs["radiance"], inputs["diffuse_maps"], inputs["vertex_values"]
    W, H = opts.render_size
    times = list(opts.frames) or [first_time(scene.meshes)] * max(opts.turntable, 1)
    camera_at, note = scene_camera(scene, opts.camera, W / H, times)
    if note:
        ctx.note(f"render: {note}")
    if opts.turntable:
        lo, hi = scene_bounds(scene.meshes, times)
    pngs = frame_files(opts, times)
    written = []
    with Renderer((W, H), domes, maps.by_dome, opts.shading, opts.color_space,
                  inputs.get("specular_maps")) as renderer:
        for i, t in enumerate(ctx.progress(times, "render")):
            camera = camera_at(t)
            if opts.turntable:
                camera = orbit(camera, (lo + hi) / 2, scene.up_axis, 2 * np.pi * i / opts.turntable)
            img = renderer.frame(scene.meshes, shadings, camera, inputs["materials"], t)
            write_exr(pngs[i].with_suffix(".exr"), img, ctx.tx)
            write_png(pngs[i], to_display(img, opts.exposure, opts.tone), ctx.tx)
            written += [pngs[i], pngs[i].with_suffix(".exr")]
    return {"images": written}


def _describe(made: dict, opts: Options) -> str:
    paths = made["images"]
    if len(paths) <= 2:
        return ", ".join(str(p) for p in paths)
    return f"{len(paths) // 2} frames: {paths[0]} ... {paths[-2]} (+ EXR)"


STAGE = Stage(
    name="render", needs=("scene", "materials", "radiance", "diffuse_maps", "vertex_values"), makes=("images",),
    may_need={"specular_maps": lambda o: o.shading == "pixel" and o.specular == "on"},
    options=Options, run=_run, describe=_describe, destinations=_destinations,
    absent="--render IMAGE not given", summary="scene + values -> OpenGL render (EXR + PNG)",
)
