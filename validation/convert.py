"""Our scene data -> Mitsuba 3 objects: meshes, the dome as an envmap, the camera.

* Meshes are triangulated (fan) and unwelded per face-vertex corner, in world space, with
  the shading normals the shade stage uses and ρ per corner as a ``vertex_color``
  attribute read by a ``diffuse`` BSDF (``twosided`` for doubleSided prims; Mitsuba's
  diffuse is one-sided). Triangles wind so their geometric normal agrees with the
  shading normal (orientation and negative-determinant transforms, docs/conventions.md, "USD").
* A dome becomes an ``envmap`` whose ``to_world`` is the inverse of our world -> dome
  rotation (identity = USD's dome orientation, docs/conventions.md, "Mitsuba") and whose texels are the
  dome's radiance map times its scale (intensity · 2^exposure · colour · temperature).
* A camera becomes a ``perspective`` sensor: ``to_world = L2W · diag(−1, 1, −1, 1)``
  (USD looks down −Z with +X right, Mitsuba down +Z with +X left), vertical field of view
  from our projection matrix; film ``hdrfilm`` float32 RGB with a box filter (the
  defaults, float16 and gaussian, turn suns into inf and blur edges).
"""

from __future__ import annotations

import numpy as np


def world_to_dome_to_world(w2d: np.ndarray) -> np.ndarray:
    """Our row-vector world -> dome 3x3 ``w2d`` (``d = w @ w2d``) -> Mitsuba's 4x4 to_world.

    Column vectors: d = w2dᵀ w, so to_world = (w2dᵀ)⁻¹.

    >>> world_to_dome_to_world(np.eye(3)).tolist()[0]
    [1.0, 0.0, 0.0, 0.0]
    """
    m = np.eye(4)
    m[:3, :3] = np.linalg.inv(np.asarray(w2d, dtype=np.float64)[:3, :3].T)
    return m


def dome_texels(dome, j: int = 0, aligned: bool = True) -> np.ndarray:
    """The radiance Mitsuba should see for ``dome`` (radiance.DomeRadiance) at time index j."""
    from validation.reference import aligned_map

    L = np.maximum(np.asarray(dome.map.L, dtype=np.float64), 0.0) * np.asarray(dome.scale[j], dtype=np.float64)
    return aligned_map(L) if aligned else L


def mesh_triangles(mesh, shading, material, k: int, working_space: str, st_source=None):
    """World positions, unit normals and ρ per corner (3 per triangle), triangles wound
    counter-clockwise about their shading normal: (n_tri·3, 3) arrays each; with
    ``st_source`` (st, interpolation) also the texture coordinates per corner (n_tri·3, 2)."""
    from stages.geometry.mesh import triangulate
    from stages.gl.render import mesh_corners

    pos, nrm, _, rho, st, _ = mesh_corners(mesh, shading, material, k, np.pi, working_space,
                                           st_source=st_source)  # scale π: ρ
    tri = triangulate(mesh.face_counts)
    P, N, R, S = pos[tri], nrm[tri], rho[tri], st[tri]
    geo = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    flip = np.einsum("ij,ij->i", geo, N.sum(axis=1)) < 0
    P[flip], N[flip], R[flip], S[flip] = P[flip][:, ::-1], N[flip][:, ::-1], R[flip][:, ::-1], S[flip][:, ::-1]
    out = P.reshape(-1, 3), N.reshape(-1, 3), R.reshape(-1, 3)
    return out if st_source is None else (*out, S.reshape(-1, 2))


def mitsuba_mesh(mit, name: str, P: np.ndarray, N: np.ndarray, rho: np.ndarray, two_sided: bool,
                 bsdf: dict | None = None, uv: np.ndarray | None = None):
    """An unwelded ``mi.Mesh`` (one vertex per corner) with a diffuse BSDF of per-vertex ρ,
    or ``bsdf`` (a dict whose colour input is the per-vertex ``vertex_color`` attribute);
    ``uv`` (n, 2): Mitsuba texture coordinates per corner (v down the image)."""
    mi = mit.mi
    if bsdf is None:
        bsdf = {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}}
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "twosided", "bsdf": bsdf} if two_sided else bsdf)
    n = len(P)
    mesh = mi.Mesh(name, n, n // 3, props=props, has_vertex_normals=True, has_vertex_texcoords=uv is not None)
    params = mi.traverse(mesh)
    # The buffers' own types: mi.Float is an array under llvm/cuda variants but a plain
    # float under scalar ones, whose mesh buffers are drjit.scalar.ArrayXf/ArrayXu.
    Floats, UInts = type(params["vertex_positions"]), type(params["faces"])
    params["vertex_positions"] = Floats(np.ascontiguousarray(P, dtype=np.float32).ravel())
    params["faces"] = UInts(np.arange(n, dtype=np.uint32))
    params["vertex_normals"] = Floats(np.ascontiguousarray(N, dtype=np.float32).ravel())
    if uv is not None:
        params["vertex_texcoords"] = Floats(np.ascontiguousarray(uv, dtype=np.float32).ravel())
    params.update()
    mesh.add_attribute("vertex_color", 3, Floats(np.ascontiguousarray(rho, dtype=np.float32).ravel()))
    return mesh


def scene_shapes(mit, meshes, shadings, materials: dict, working_space: str, k_of=lambda m: 0,
                 specular=None, per_pixel: bool = False) -> dict:
    """Mitsuba meshes for every lit mesh, keyed ``mesh_0000`` ... (for load_dict); ρ from
    ``materials`` (mesh path -> MeshMaterial). ``specular`` (the split-sum table, or
    ``("principled", table)``) gives each mesh with a lobe our model as a Mitsuba BSDF
    (validation.mitsuba_bsdf), or Mitsuba's own ``principled`` (validation.specular);
    ``per_pixel`` adds what a per-pixel render shades: a look's normal map as Mitsuba's
    ``normalmap`` around its BSDF (the map's signed normals encoded (n + 1)/2, raw; the
    mesh's st as Mitsuba UVs, t flipped: Mitsuba's image rows run down). A partial opacity
    is not converted: Mitsuba's ``direct`` integrator does not continue a camera ray through
    a ``mask``."""
    from stages.gl.render import texture_st
    from validation import specular as spec_check

    out = {}
    principled = isinstance(specular, tuple)
    table = specular[1] if principled else specular
    if table is not None and not principled:
        from validation import mitsuba_bsdf

        mitsuba_bsdf.register(mit)
    for i, (m, s) in enumerate(zip(meshes, shadings)):
        mat = materials[m.path]
        nmap = mat.normal_map if per_pixel else None
        spec = mat.specular if table is not None and not principled else None
        textured = spec is not None and spec.texture is not None and spec.st is not None
        albedo = mat.albedo_texture if per_pixel and not principled else None
        base = None if albedo is None else albedo_bitmap(mit, albedo, working_space)
        st = texture_st(mat, albedo is not None, textured, per_pixel)  # one st for all, as the renderer's
        if st is None:
            P, N, R = mesh_triangles(m, s, mat, k_of(m), working_space)
            uv = None
        else:
            P, N, R, S = mesh_triangles(m, s, mat, k_of(m), working_space, st)
            uv = np.stack([S[:, 0], 1.0 - S[:, 1]], axis=1)
        bsdf = spec_check.principled(mat) if table is not None else None
        if bsdf is not None and principled:
            R = spec_check.base_colours(mat, R, bsdf)
            bsdf = {k: v for k, v in bsdf.items() if not k.startswith("_")}
            bsdf["base_color"] = {"type": "mesh_attribute", "name": "vertex_color"}
        elif bsdf is not None:
            from validation import mitsuba_bsdf

            f0, rough = spec_check._specular_constants(mat.specular)
            bsdf = mitsuba_bsdf.bsdf_dict(mit, f0, rough, np.asarray(table), spec.texture if textured else None)
            if base is not None:
                bsdf["base_color"] = base
            glass = transmission_bsdf(mat.specular, rough)
            if glass is not None:
                t = float(np.clip(mat.specular.transmission, 0.0, 1.0))
                bsdf = glass if t >= 1.0 else {"type": "blendbsdf", "weight": t, "bsdf_0": bsdf, "bsdf_1": glass}
        two_sided = m.double_sided and (bsdf is None or bsdf.get("type") not in ("dielectric", "roughdielectric",
                                                                                  "thindielectric", "blendbsdf"))
        if bsdf is None and base is not None:
            bsdf = {"type": "diffuse", "reflectance": base}
        if nmap is not None:
            base = bsdf if bsdf is not None else {"type": "diffuse",
                                                  "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}}
            encoded = np.ascontiguousarray(np.clip((nmap.image + 1.0) / 2.0, 0.0, 1.0), np.float32)
            bsdf = {"type": "normalmap", "bsdf": base,
                    "normalmap": {"type": "bitmap", "bitmap": mit.mi.Bitmap(encoded), "raw": True,
                                  "filter_type": "bilinear", "wrap_mode": "repeat"}}
        if len(P):
            out[f"mesh_{i:04d}"] = mitsuba_mesh(mit, m.path, P, N, R, two_sided, bsdf, uv)
    return out


#: Our texture wraps (UsdUVTexture's wrapS/wrapT) as Mitsuba's ``wrap_mode`` (one for both
#: axes; "black" has no Mitsuba counterpart and clamps).
_MITSUBA_WRAP = {"repeat": "repeat", "mirror": "mirror", "clamp": "clamp", "black": "clamp"}


def albedo_bitmap(mit, tex, working_space: str) -> dict:
    """A look's albedo texture (``preview_surface.AlbedoTexture``) as the Mitsuba ``bitmap``
    texture of the ρ a pixel render reads per fragment: texel · scale + bias, in the working
    space, bilinear (as the renderer's ``texel_at``), raw, image rows as stored (the mesh's st
    as UVs with t flipped, as :func:`scene_shapes` gives them)."""
    from stages.images import color

    img = tex.image[..., :3].astype(np.float64) * np.asarray(tex.scale, float)[:3] + np.asarray(tex.bias, float)[:3]
    img = img @ color.primaries_matrix(tex.color_space, working_space).T
    return {"type": "bitmap", "bitmap": mit.mi.Bitmap(np.ascontiguousarray(img, np.float32)), "raw": True,
            "filter_type": "bilinear", "wrap_mode": _MITSUBA_WRAP.get(tex.wrap_s, "repeat")}


def transmission_bsdf(spec, roughness: float) -> dict | None:
    """The transmitted lobe of a look with ``transmission`` > 0 as Mitsuba's dielectric: a
    ``thindielectric`` for a thin wall, else a ``dielectric`` (``roughdielectric``, GGX α =
    roughness², from roughness 0.05), ``int_ior`` the look's IOR. Mitsuba multiplies each
    refraction by ``specular_transmittance``: a solid is crossed twice, so it gets the square
    root of the tint (ours tints once, docs/specular.md, "Transmission"). None without."""
    if spec is None or spec.transmission <= 0.0:
        return None
    tint = np.clip(np.asarray(spec.transmission_color, np.float64), 0.0, 1.0)
    ior = float(max(spec.ior, 1.0 + 1e-4))
    if spec.thin_walled:
        return {"type": "thindielectric", "int_ior": ior, "ext_ior": 1.0,
                "specular_transmittance": {"type": "rgb", "value": tint.tolist()}}
    out = {"type": "dielectric", "int_ior": ior, "ext_ior": 1.0,
           "specular_transmittance": {"type": "rgb", "value": np.sqrt(tint).tolist()}}
    if roughness >= 0.05:
        out.update(type="roughdielectric", distribution="ggx", alpha=float(roughness) ** 2)
    return out


def sensor(mit, camera, size: tuple[int, int]) -> dict:
    """A ``perspective`` sensor dict for our ``render.Camera`` (view, proj) at ``size`` (W, H)."""
    mi = mit.mi
    l2w = np.linalg.inv(np.asarray(camera.view, dtype=np.float64)) @ np.diag([-1.0, 1.0, -1.0, 1.0])
    proj = np.asarray(camera.proj, dtype=np.float64)
    fov_y = np.degrees(2 * np.arctan(1.0 / proj[1, 1]))
    a, b = proj[2, 2], proj[2, 3]
    near, far = b / (a - 1), b / (a + 1)
    W, H = size
    return {
        "type": "perspective", "fov": float(fov_y), "fov_axis": "y",
        "near_clip": float(near), "far_clip": float(far),
        "to_world": mi.ScalarTransform4f(l2w.tolist()),
        "film": {"type": "hdrfilm", "width": int(W), "height": int(H), "pixel_format": "rgb",
                 "component_format": "float32", "rfilter": {"type": "box"}},
    }
