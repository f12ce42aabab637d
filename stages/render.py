"""Render stage: the lit scene as pictures, through OpenGL (moderngl on headless EGL).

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

import numpy as np

from pipeline.errors import IblError

SHADING_MODES = ("vertex", "pixel")

_MESH_VS = """
#version 330
uniform mat4 view_proj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
out vec3 v_normal;
out vec3 v_color;
void main() {
    gl_Position = view_proj * vec4(in_pos, 1.0);
    v_normal = in_normal;
    v_color = in_color;
}
"""

_MESH_FS = """
#version 330
uniform int pixel_mode;
uniform sampler2D diffuse_map;
uniform mat3 world_to_dome;
uniform vec3 scale;
in vec3 v_normal;
in vec3 v_color;
out vec4 frag;
const float PI = 3.14159265358979;
void main() {
    if (pixel_mode == 0) { frag = vec4(v_color, 1.0); return; }
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    vec3 d = world_to_dome * n;
    float u = fract(0.5 - atan(d.x, d.z) / (2.0 * PI));
    float v = acos(clamp(d.y, -1.0, 1.0)) / PI;
    vec3 E = texture(diffuse_map, vec2(u, v)).rgb * scale;
    frag = vec4(v_color * E, 1.0);   // v_color holds diffuse * rho / pi in pixel mode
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


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: world-to-view and projection matrices (column-vector convention)."""

    view: np.ndarray  # 4x4
    proj: np.ndarray  # 4x4
    source: str  # camera path, or "framed on the bounding box"


def perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / np.tan(fov_y / 2.0)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])


def camera_from_usd(cam, aspect: float) -> Camera:
    """A ``scene.CameraData`` -> :class:`Camera` (USD's camera looks down its local -Z).

    The field of view is fit to the image height: ``2 atan(verticalAperture / 2f)``
    with the vertical aperture conformed to the image aspect (USD's default fit).
    """
    l2w = np.asarray(cam.l2w, dtype=np.float64).T  # USD row-vector -> column-vector
    view = np.linalg.inv(l2w)
    v_ap = cam.horizontal_aperture / aspect if cam.horizontal_aperture / cam.vertical_aperture > aspect \
        else cam.vertical_aperture
    fov = 2.0 * np.arctan(v_ap / (2.0 * cam.focal_length))
    near, far = cam.clipping
    return Camera(view, perspective(fov, aspect, near, far), cam.path)


def frame_bounds(lo: np.ndarray, hi: np.ndarray, aspect: float, up_axis: str = "Y") -> Camera:
    """A camera looking at the box [lo, hi] from its front (+Z for Y-up, -Y for Z-up)."""
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    fov = np.radians(40.0)
    dist = radius / np.sin(fov / 2) * (1.0 if aspect >= 1 else 1.0 / aspect)
    up = np.array([0, 0, 1.0]) if up_axis == "Z" else np.array([0, 1.0, 0])
    back = np.array([0, -1.0, 0]) if up_axis == "Z" else np.array([0, 0, 1.0])
    eye = centre + back * dist
    f = (centre - eye) / np.linalg.norm(centre - eye)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = s, u, -f
    view[:3, 3] = -view[:3, :3] @ eye
    return Camera(view, perspective(fov, aspect, dist / 100, dist * 10), "framed on the lit geometry's bounding box")


def triangulate(face_counts: np.ndarray) -> np.ndarray:
    """Fan triangulation over face-vertex (corner) indices: (n_tri, 3)."""
    starts = np.concatenate([[0], np.cumsum(face_counts)[:-1]])
    ntri = face_counts - 2
    face = np.repeat(np.arange(len(face_counts)), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    s = starts[face]
    return np.stack([s, s + k, s + k + 1], axis=1)


def world_points(mesh, k: int = 0) -> np.ndarray:
    """World positions (n_points, 3) of a ``scene.MeshData`` at its time index ``k``."""
    l2w = np.asarray(mesh.l2w[k], dtype=np.float64)
    return np.asarray(mesh.local_points[k], dtype=np.float64) @ l2w[:3, :3] + l2w[3, :3]


def mesh_corners(mesh, shading, k: int, diffuse_scale: float, working_space: str):
    """World positions, world normals and colours per face-vertex corner for time index k.

    Colour: Lo (vertex mode) and diffuse·ρ/π (pixel mode), both per corner.
    """
    from stages import color
    from stages.shade import face_varying_map, world_normals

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
    Lo = shading.radiance[k][rmap]
    rho = color.to_working(np.asarray(mesh.albedo, dtype=np.float64), mesh.albedo_color_space, working_space)
    if rho.ndim == 1 or mesh.albedo_interpolation == "constant":
        rho_c = np.broadcast_to(rho.reshape(-1)[:3], (len(pos), 3))
    else:
        rho_c = rho[face_varying_map(mesh.albedo_interpolation, mesh.face_counts, mesh.face_indices)]
    return pos, normals, Lo, rho_c * diffuse_scale / np.pi


def render(meshes, shadings, domes, maps, camera: Camera, size: tuple[int, int], shading: str = "vertex",
           working_space: str = "lin_rec709_scene") -> np.ndarray:
    """Render (H, W, 3) float32 linear radiance at each mesh's first output time."""
    import moderngl

    if shading not in SHADING_MODES:
        raise IblError(f"unknown shading {shading!r} (valid: {', '.join(SHADING_MODES)})")
    if shading == "pixel" and len(domes) != 1:
        raise IblError(f"--shading pixel renders one dome; the scene has {len(domes)}")
    W, H = size
    try:
        ctx = moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # no EGL / Mesa on this machine
        raise IblError(f"cannot create a headless OpenGL (EGL) context: {exc}") from None
    try:
        fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), 4, dtype="f4")],
                              depth_attachment=ctx.depth_renderbuffer((W, H)))
        fbo.use()
        ctx.viewport = (0, 0, W, H)
        fbo.clear(0, 0, 0, 1, depth=1.0)
        vp = camera.proj @ camera.view
        dome = domes[0]
        j = 0
        w2d = np.asarray(dome.world_to_dome[j], dtype=np.float64)  # row-vector: d = w @ w2d
        # Background.
        L = np.ascontiguousarray(dome.map.L, dtype=np.float32)
        tex = ctx.texture((L.shape[1], L.shape[0]), 3, L.tobytes(), dtype="f4")
        tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        tex.repeat_x, tex.repeat_y = True, False
        bg = ctx.program(vertex_shader=_BG_VS, fragment_shader=_BG_FS)
        bg["inv_view_proj"].write(np.linalg.inv(vp).T.astype("f4").tobytes())
        bg["world_to_dome"].write(w2d.astype("f4").tobytes())  # column-major of w2dᵀ = w2d read row-wise
        bg["scale"].value = tuple(float(x) for x in dome.scale[j])
        tex.use(0)
        bg["radiance"].value = 0
        quad = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], dtype="f4").tobytes())
        ctx.disable(moderngl.DEPTH_TEST)
        ctx.vertex_array(bg, [(quad, "2f", "in_xy")]).render(moderngl.TRIANGLES)
        # Meshes.
        ctx.enable(moderngl.DEPTH_TEST)
        prog = ctx.program(vertex_shader=_MESH_VS, fragment_shader=_MESH_FS)
        prog["view_proj"].write(vp.T.astype("f4").tobytes())
        prog["pixel_mode"].value = 1 if shading == "pixel" else 0
        if shading == "pixel":
            E = np.ascontiguousarray(maps[0].E, dtype=np.float32)
            dtex = ctx.texture((E.shape[1], E.shape[0]), 3, E.tobytes(), dtype="f4")
            dtex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            dtex.repeat_x, dtex.repeat_y = True, False
            dtex.use(1)
            prog["diffuse_map"].value = 1
            prog["world_to_dome"].write(w2d.astype("f4").tobytes())
            prog["scale"].value = tuple(float(x) for x in dome.scale[j])
        for m, s in zip(meshes, shadings):
            k = 0  # the first output time: --frames is not implemented yet
            pos, nrm, Lo, rho = mesh_corners(m, s, k, float(dome.diffuse[j]), working_space)
            col = Lo if shading == "vertex" else rho
            data = np.concatenate([pos, nrm, col], axis=1).astype("f4")
            tri = triangulate(m.face_counts).astype("i4")
            vbo = ctx.buffer(data.tobytes())
            ibo = ctx.buffer(tri.tobytes())
            if m.double_sided:
                ctx.disable(moderngl.CULL_FACE)
            else:
                ctx.enable(moderngl.CULL_FACE)
                det = np.linalg.det(np.asarray(m.l2w[k])[:3, :3])
                ccw = (m.orientation == "rightHanded") == (det > 0)  # DESIGN.md §6
                ctx.front_face = "ccw" if ccw else "cw"
            vao = ctx.vertex_array(prog, [(vbo, "3f 3f 3f", "in_pos", "in_normal", "in_color")], ibo)
            vao.render(moderngl.TRIANGLES)
        raw = fbo.read(components=3, dtype="f4")
        img = np.frombuffer(raw, dtype=np.float32).reshape(H, W, 3)[::-1].copy()
    finally:
        ctx.release()
    return img


def to_display(img: np.ndarray, exposure: float = 0.0) -> np.ndarray:
    """Linear radiance -> 8-bit sRGB display values: ``2^exposure``, clip, sRGB encode."""
    x = np.clip(np.asarray(img, dtype=np.float64) * 2.0**exposure, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def write_png(path, img8: np.ndarray):
    """Write an 8-bit RGB PNG atomically."""
    from pathlib import Path

    import OpenImageIO as oiio

    from pipeline.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(path))
        if out is None or not out.open(str(tmp), oiio.ImageSpec(img8.shape[1], img8.shape[0], 3, "uint8")):
            raise IblError(f"{path}: cannot write PNG: {oiio.geterror()}")
        out.write_image(np.ascontiguousarray(img8))
        out.close()
    return path
