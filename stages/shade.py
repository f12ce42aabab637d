"""Shade stage: diffuse maps + meshes -> per-vertex irradiance and radiance.

For every mesh and output time, world normals ``N_w = N_l · inverse(L2W)ᵀ`` (row vectors,
normals by the inverse transpose, DESIGN.md §6) are taken into each dome's frame, looked
up bilinearly in that dome's diffuse map, scaled by the dome's factors and summed:

    E(N)  = Σ_domes scale_d(t) · E_d(N_d)                          (W·m⁻²)
    Lo(N) = (ρ/π) · Σ_domes diffuse_d(t) · scale_d(t) · E_d(N_d)    (W·sr⁻¹·m⁻²)

the paper's vertex colour for a Lambertian surface of albedo ρ (Unger et al. 2003, §3).
Zero-length normals have no direction: they get E = 0 and are counted in the notes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class MeshShading:
    """Per-vertex results for one mesh, ready to author.

    ``irradiance`` and ``radiance`` are (T, n, 3) float32, one slice per entry of
    ``times`` (None = the default time).
    """

    path: str
    times: list
    interpolation: str
    indices: np.ndarray | None
    irradiance: np.ndarray
    radiance_interpolation: str
    radiance_indices: np.ndarray | None
    radiance: np.ndarray
    instance_roots: list[str]
    degenerate_normals: int
    albedo_source: str
    normals_source: str


def face_varying_map(interpolation: str, face_counts: np.ndarray, face_indices: np.ndarray) -> np.ndarray:
    """For each face-vertex, the index of the element a primvar of ``interpolation`` uses."""
    if interpolation in ("vertex", "varying"):
        return face_indices
    if interpolation == "faceVarying":
        return np.arange(face_indices.size)
    if interpolation == "uniform":
        return np.repeat(np.arange(face_counts.size), face_counts)
    return np.zeros(face_indices.size, dtype=np.int64)  # constant


def world_normals(local: np.ndarray, l2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit world normals (n, 3) and a mask of the zero-length ones."""
    m = np.asarray(l2w, dtype=np.float64)[:3, :3]
    n = local @ np.linalg.inv(m).T
    length = np.linalg.norm(n, axis=1, keepdims=True)
    bad = (length[:, 0] <= 1e-30) | ~np.isfinite(length[:, 0])
    n = np.divide(n, length, out=np.zeros_like(n), where=~bad[:, None])
    n[bad] = (0.0, 1.0, 0.0)  # any direction: these get E = 0
    return n, bad


def shade_mesh(mesh, domes, maps, working_space: str = "lin_rec709_scene",
               compiled: bool | None = None) -> MeshShading:
    """Shade one ``scene.MeshData`` under ``domes`` (radiance.DomeRadiance) with ``maps``.

    ``maps[k]`` is the :class:`~stages.bake.DiffuseMap` of ``domes[k]``'s texture. E is in
    ``working_space`` (the maps are); ρ is converted there from its own colour space.
    ``compiled`` picks the numba kernel (:mod:`stages.shade_kernel`) or numpy; None
    decides by this mesh's size (a caller shading many meshes decides for all of them).
    """
    from stages import color, shade_kernel

    T = len(mesh.times)
    n_values = mesh.local_normals[0].shape[0]
    rho = color.to_working(np.asarray(mesh.albedo, dtype=np.float64), mesh.albedo_color_space, working_space)
    constant_albedo = mesh.albedo_interpolation == "constant" or rho.ndim == 1
    degenerate = 0
    if compiled is None:
        compiled = n_values >= shade_kernel.MIN_NORMALS
    if compiled and domes:
        # One fused float32 pass per dome (stages.shade_kernel); for a constant albedo the
        # second output is Lo itself, otherwise the diffuse-weighted E.
        f = rho.reshape(-1)[:3] / np.pi if constant_albedo else np.ones(3)
        E = np.empty((T, n_values, 3), dtype=np.float32)
        Ed = np.empty_like(E)
        for k, t in enumerate(mesh.times):
            bad = np.zeros(n_values, dtype=bool)
            for q, (dome, dmap) in enumerate(zip(domes, maps)):
                j = dome.times.index(t)
                shade_kernel.shade_dome(mesh.local_normals[k], mesh.l2w[k], dome.world_to_dome[j], dmap,
                                        dome.scale[j], dome.diffuse[j] * f, q == 0, E[k], Ed[k], bad)
            degenerate = max(degenerate, int(bad.sum()))
        lo_done = constant_albedo
    else:
        E = np.zeros((T, n_values, 3))
        Ed = np.zeros((T, n_values, 3))
        for k, t in enumerate(mesh.times):
            N, bad = world_normals(mesh.local_normals[k], mesh.l2w[k])
            degenerate = max(degenerate, int(bad.sum()))
            for dome, dmap in zip(domes, maps):
                j = dome.times.index(t)
                e = dmap.lookup(N @ dome.world_to_dome[j]) * dome.scale[j]
                e[bad] = 0.0
                E[k] += e
                Ed[k] += e * dome.diffuse[j]
        lo_done = False

    interp, indices = mesh.normals_interpolation, mesh.normal_indices
    if lo_done:
        radiance = Ed
        r_interp, r_indices = interp, indices
    elif constant_albedo:
        radiance = Ed * (rho.reshape(-1)[:3] / np.pi)
        r_interp, r_indices = interp, indices
    else:
        # Different interpolations: expand both to faceVarying and multiply there.
        emap = face_varying_map(interp, mesh.face_counts, mesh.face_indices)
        if indices is not None:
            emap = indices[emap]
        amap = face_varying_map(mesh.albedo_interpolation, mesh.face_counts, mesh.face_indices)
        radiance = Ed[:, emap] * (rho[amap] / np.pi)[None]
        r_interp, r_indices = "faceVarying", None
    return MeshShading(
        path=mesh.path, times=list(mesh.times), interpolation=interp, indices=indices,
        irradiance=E.astype(np.float32, copy=False), radiance_interpolation=r_interp, radiance_indices=r_indices,
        radiance=radiance.astype(np.float32, copy=False), instance_roots=list(mesh.instance_roots),
        degenerate_normals=degenerate, albedo_source=mesh.albedo_source,
        normals_source=mesh.normals_source,
    )
