"""Shade stage: diffuse maps + meshes -> per-vertex irradiance and radiance.

For every mesh and output time, world normals ``N_w = N_l · inverse(L2W)ᵀ`` (row vectors,
normals by the inverse transpose, docs/conventions.md) are taken into each dome's frame,
looked up bilinearly in that dome's diffuse map, scaled by the dome's factors and summed:

    E(N)  = Σ_domes scale_d(t) · E_d(N_d)                          (W·m⁻²)
    Lo(N) = (ρ/π) · Σ_domes diffuse_d(t) · scale_d(t) · E_d(N_d)    (W·sr⁻¹·m⁻²)

the paper's vertex colour for a Lambertian surface of albedo ρ (Unger et al. 2003, §3).
Zero-length normals have no direction: they get E = 0 and are counted in the notes.

Product ``vertex_values``: one :class:`MeshShading` per mesh of the scene, holding its
output primvars by schema name (:data:`schemas.PRIMVARS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import schemas
from stages.common.contract import Stage
from stages.common.errors import IblError
from stages.geometry import face_varying_map, world_normals


@dataclass
class Primvar:
    """One output primvar of a mesh: (T, n, k) float32 values, one slice per output time,
    with their interpolation and indices (None: not indexed)."""

    values: np.ndarray
    interpolation: str
    indices: np.ndarray | None = None


@dataclass
class MeshShading:
    """Per-vertex results for one mesh, ready to author: ``primvars`` by schema name
    (``ibl:irradiance``, ``ibl:radiance``, ...), values per entry of ``times`` (None = the
    default time)."""

    path: str
    times: list
    primvars: dict[str, Primvar]
    instance_roots: list[str]
    degenerate_normals: int
    albedo_source: str
    normals_source: str
    notes: list[str] = field(default_factory=list)

    @property
    def irradiance(self) -> np.ndarray:
        """E (T, n, 3) float32, W·m⁻²."""
        return self.primvars[schemas.PRIMVAR_IRRADIANCE].values

    @property
    def interpolation(self) -> str:
        return self.primvars[schemas.PRIMVAR_IRRADIANCE].interpolation

    @property
    def indices(self) -> np.ndarray | None:
        return self.primvars[schemas.PRIMVAR_IRRADIANCE].indices

    @property
    def radiance(self) -> np.ndarray:
        """Lo (T, m, 3) float32, W·sr⁻¹·m⁻²."""
        return self.primvars[schemas.PRIMVAR_RADIANCE].values

    @property
    def radiance_interpolation(self) -> str:
        return self.primvars[schemas.PRIMVAR_RADIANCE].interpolation

    @property
    def radiance_indices(self) -> np.ndarray | None:
        return self.primvars[schemas.PRIMVAR_RADIANCE].indices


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
    primvars = {
        schemas.PRIMVAR_IRRADIANCE: Primvar(E.astype(np.float32, copy=False), interp, indices),
        schemas.PRIMVAR_RADIANCE: Primvar(radiance.astype(np.float32, copy=False), r_interp, r_indices),
    }
    return MeshShading(
        path=mesh.path, times=list(mesh.times), primvars=primvars, instance_roots=list(mesh.instance_roots),
        degenerate_normals=degenerate, albedo_source=mesh.albedo_source, normals_source=mesh.normals_source,
    )


@dataclass(frozen=True)
class Options:
    """What the shade stage reads of a run's options."""

    scene: Path
    color_space: str = "lin_rec709_scene"


def _run(inputs: dict, opts: Options, ctx) -> dict:
    from stages.shade_kernel import MIN_NORMALS

    scene, domes, maps = inputs["scene"], inputs["radiance"], inputs["diffuse_maps"]
    if not scene.meshes:
        raise IblError(f"{opts.scene}: no meshes to light" +
                       (f" ({len(scene.skipped)} prims skipped)" if scene.skipped else ""))
    # The compiled kernel pays for its load (~0.4 s) once the scene has enough normals.
    compiled = sum(len(m.local_normals[0]) * len(m.times) for m in scene.meshes) >= MIN_NORMALS
    shadings = [shade_mesh(m, domes, maps.by_dome, opts.color_space, compiled)
                for m in ctx.progress(scene.meshes, "shade")]
    explained = {m.path: m.zero_normals for m in scene.meshes}
    left = [(s.path, s.degenerate_normals - explained[s.path]) for s in shadings
            if s.degenerate_normals > explained[s.path]]
    if left:
        ctx.warn(f"{sum(n for _, n in left)} normal(s) of zero length in world space got E = 0 "
                 f"({len(left)} mesh(es), the first {left[0][0]})")
    return {"vertex_values": shadings}


STAGE = Stage(
    name="shade", needs=("scene", "radiance", "diffuse_maps"), makes=("vertex_values",), options=Options,
    run=_run, summary="maps + meshes -> per-vertex E, Lo",
    describe=lambda made, o: (f"{len(made['vertex_values'])} meshes, "
                              f"{sum(x.irradiance[0].shape[0] for x in made['vertex_values'])} values"),
)
