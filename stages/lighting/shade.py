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

import numpy as np

import schemas
from stages.common.defaults import DEFAULT_WORKING_SPACE
from stages.common.errors import IblError
from stages.common.keys import unique_keys
from stages.envmap import sh
from stages.geometry.mesh import face_varying_map, time_index, world_normals
from stages.looks.graph import constant_material


@dataclass(eq=False)
class Primvar:
    """One output primvar of a mesh: (T, n, k) float32 values, one slice per output time,
    with their interpolation and indices (None: not indexed)."""

    values: np.ndarray
    interpolation: str
    indices: np.ndarray | None = None


@dataclass(eq=False)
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
    occlusion_ratio: np.ndarray | None = None  # (T, n, 3) occluded / unoccluded E, for per-pixel renders
    clamped: int = 0  # values where the transfer took more light away than there was (E clamped to 0)
    #: With bounces: {"bounces": taken, "residual": the last bounce's share of E, "buried": receivers filled}.
    bounce_info: dict | None = None
    #: Lit by light probes: ``occlusion_ratio`` is E over the probes' unoccluded E at the
    #: element (ones without occlusion), and a pixel render blends the probes' own maps per
    #: fragment by the elements' weights (docs/probes.md, "Pixel renders").
    probe_lit: bool = False
    #: With sun shadows per pixel (``transfer`` under one dome with bright clusters): per
    #: traced time the vertices' :func:`sky_ratio` and their indirect E (T, n, 3) float32.
    sun_split: tuple | None = None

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


@dataclass(eq=False)
class Occlusion:
    """What shading with occlusion needs of the occlusion stages, for one mesh: its
    ``visibility.MeshVisibility``, the model, and for ``transfer`` the ``shadows.Shadows``
    product (cluster visibility of this mesh per dome, and each dome's sources)."""

    model: str
    visibility: object
    shadows: object | None = None
    path: str = ""
    write_transfer: bool = False
    order: int = 0
    probes: tuple | None = None  # (probe_lighting, the mesh's Weights per time): ao under the probes


def _lookup(dmap, dirs: np.ndarray, w2d: np.ndarray) -> np.ndarray:
    """E (n, 3) float64 of ``dmap`` at world directions ``dirs`` (n, 3) taken into the dome's
    frame by ``w2d``: the compiled float32 lookup (:mod:`stages.kernels.shade`, within ~5e-7
    of max E of :meth:`~stages.envmap.diffuse_map.DiffuseMap.lookup`; zero-length directions get 0)."""
    from stages.kernels import shade as shade_kernel

    n = len(dirs)
    E, Ed, bad = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, bool)
    shade_kernel.shade_dome(dirs, np.eye(4), w2d, dmap, 1.0, 1.0, True, E, Ed, bad)
    return E.astype(np.float64)


def dome_irradiance(domes, maps, N: np.ndarray, t) -> np.ndarray:
    """The domes' unoccluded ``Σ_d scale_d E_d(N)`` at world normals N (n, 3) float64: what
    the probes replace (validation's single-dome comparison)."""
    E = np.zeros((len(N), 3))
    for dome, dmap in zip(domes, maps):
        j = time_index(dome.times, t)
        E += _lookup(dmap, N, dome.world_to_dome[j]) * dome.scale[j]
    return E


def probe_blend(lighting, w, normals: np.ndarray, t, domes=(), maps=(), l2w=None, f=None, out=None):
    """Light probes at ``normals`` (n, 3; local under ``l2w``, world when None):
    ``Σ_i w_i scale_i E_i(N_i)`` and the same with each probe's diffuse factor, (n, 3) float32
    each, and the zero-length normals (docs/probes.md). ``lighting`` is the
    ``probe_lighting`` product, ``w`` the elements' ``Weights`` at time ``t``: one compiled
    pass (:func:`stages.kernels.shade.shade_probes`). Elements that see no probe (slot -1)
    are lit by ``domes`` with their diffuse ``maps``. ``f`` (3,) multiplies the second
    output (ρ/π for a constant albedo: it is then Lo); ``out`` = (E, Ed, bad) to write into."""
    from stages.kernels import shade as shade_kernel

    l2w = np.eye(4) if l2w is None else l2w
    probes = lighting.probes
    n = len(normals)
    if out is None:
        out = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32), np.empty(n, bool)
    E, Ed, bad = out
    f = np.ones(3) if f is None else np.asarray(f, np.float64).reshape(-1)[:3]
    js = [time_index(p.times, t) for p in probes]
    shade_kernel.shade_probes(normals, l2w, [p.world_to_dome[j] for p, j in zip(probes, js)], lighting.maps.by_dome,
                              np.stack([p.scale[j] for p, j in zip(probes, js)]),
                              np.stack([p.scale[j] * p.diffuse[j] * f for p, j in zip(probes, js)]),
                              w.probe, w.weight, E, Ed, bad)
    by_domes = w.dome_rows
    if len(by_domes) and domes:
        sub = np.asarray(normals)[by_domes]
        first = True
        e, ed = np.empty((len(by_domes), 3), np.float32), np.empty((len(by_domes), 3), np.float32)
        b = np.empty(len(by_domes), bool)
        for dome, dmap in zip(domes, maps):
            j = time_index(dome.times, t)
            shade_kernel.shade_dome(sub, l2w, dome.world_to_dome[j], dmap, dome.scale[j], dome.diffuse[j] * f, first, e,
                                    ed, b)
            first = False
        share = np.where(w.probe[by_domes] < 0, w.weight[by_domes], 0.0).sum(axis=1)[:, None]
        E[by_domes] += e * share
        Ed[by_domes] += ed * share
    return E, Ed, bad


def shade_occluded(mesh, domes, maps, occ: Occlusion):
    """E, diffuse-weighted E, the unoccluded E, zero normals, clamped values, the extra
    primvars of one mesh under the ``ao`` or ``transfer`` model, at every traced time, and
    for ``transfer`` under one dome with bright clusters the sunlight (T, n, 3) pair
    (``Σ_c E_c(N)``, ``Σ_c V_c E_c(N)`` over the dome split's ``pixel`` clusters
    (:func:`stages.lighting.shadows.pixel_clusters`), the dome's scale in) that a pixel render
    shadows per fragment instead (:func:`sky_ratio`), else None."""
    vis = occ.visibility
    times = vis.times
    T, n = len(times), mesh.local_normals[0].shape[0]
    E, Ed, Eu = (np.zeros((T, n, 3)) for _ in range(3))
    sun, per_pixel = None, ()
    if occ.model == "transfer" and occ.probes is None and len(domes) == 1 and occ.shadows.domes[0].maps:
        per_pixel = set(occ.shadows.domes[0].pixel)
        sun = (np.zeros((T, n, 3), np.float32), np.zeros((T, n, 3), np.float32)) if per_pixel else None
    degenerate = clamped = 0
    transfer = np.zeros((T, n, (occ.order + 1) ** 2), np.float32) if occ.write_transfer else None
    for ti, t in enumerate(times):
        k = time_index(mesh.times, t)
        N, bad = world_normals(mesh.local_normals[k], mesh.l2w[k])
        degenerate = max(degenerate, int(bad.sum()))
        if transfer is not None:
            lobe = sh.lobe_vector(occ.order)
            transfer[ti] = (sh.basis(N, occ.order) * lobe[:, None]).T - vis.transfer_occluded[ti]
        if occ.probes is not None and occ.model == "transfer":
            E[ti], Ed[ti], c = _probes_transferred(mesh, t, ti, N, occ, domes, maps)
            E[ti][bad] = Ed[ti][bad] = 0.0
            clamped += c
            Eu[ti] = probe_blend(occ.probes[0], occ.probes[1][k], N, t, domes, maps)[0]
            Eu[ti][bad] = 0.0
            continue
        if occ.probes is not None:  # ao under probes: V̄ · Σ_i w_i E_i(bent); Eu: the unoccluded blend at N
            w = occ.probes[1][k]
            e, ed, _ = probe_blend(occ.probes[0], w, vis.bent[ti], t, domes, maps)
            u = probe_blend(occ.probes[0], w, N, t, domes, maps)[0].astype(np.float64)
            for a in (u, e, ed):
                a[bad] = 0.0
            E[ti], Ed[ti], Eu[ti] = e * vis.occlusion[ti][:, None], ed * vis.occlusion[ti][:, None], u
            continue
        for q, (dome, dmap) in enumerate(zip(domes, maps)):
            j = time_index(dome.times, t)
            w2d = dome.world_to_dome[j]
            full = _lookup(dmap, N, w2d)
            if occ.model == "ao":
                e = vis.occlusion[ti][:, None] * _lookup(dmap, vis.bent[ti], w2d)
            else:
                src = occ.shadows.domes[q]
                lost = vis.transfer_occluded[ti] @ src.rest_world_lm[j]
                V = occ.shadows.meshes[occ.path][q][ti]
                for c, cmap in enumerate(src.maps):
                    ec = _lookup(cmap, N, w2d)
                    lost += (1 - V[:, c])[:, None] * ec
                    if sun is not None and c in per_pixel:
                        ec = ec * dome.scale[j]
                        ec[bad] = 0.0
                        sun[0][ti] += ec
                        sun[1][ti] += V[:, c][:, None] * ec
                e = full - lost
                # Below zero by a sliver: the order-n SH of the sky overestimating what was
                # lost where nearly everything is; beyond 1% of the unoccluded E: counted.
                clamped += int((e < -0.01 * np.abs(full)).any(axis=1).sum())
                np.maximum(e, 0.0, out=e)
            e *= dome.scale[j]
            e[bad] = 0.0
            u = full * dome.scale[j]
            u[bad] = 0.0
            E[ti] += e
            Ed[ti] += e * dome.diffuse[j]
            Eu[ti] += u
    extra = {schemas.PRIMVAR_OCCLUSION: vis.occlusion[:, :, None],
             schemas.PRIMVAR_BENT_NORMAL: _object_space_bent(mesh, vis)}
    if transfer is not None:
        extra[schemas.PRIMVAR_TRANSFER] = transfer
    return E, Ed, Eu, degenerate, clamped, extra, sun


def sky_ratio(E_direct: np.ndarray, Eu: np.ndarray, sun) -> np.ndarray:
    """A pixel render's per-vertex factor on the sky without its bright clusters:
    ``(E_direct − Σ V_c E_c) / (E_unoccluded − Σ E_c)`` (T, n, 3) float32 (docs/rendering.md,
    "Sun shadows per pixel"): the occluded share of the rest of the dome, which the render
    multiplies by the per-fragment map less the clusters' maps, adding each cluster's map
    where its shadow map finds the fragment lit. 1 where that rest is under 1e-6 of the
    unoccluded E (it then adds nothing)."""
    full, lit = sun
    num, den = E_direct - lit, Eu - full
    ok = den > 1e-6 * np.maximum(Eu, 1e-300)
    return np.clip(np.divide(num, den, out=np.ones_like(num, dtype=np.float64), where=ok), 0.0, None).astype(np.float32)


def _object_space_bent(mesh, vis) -> np.ndarray:
    """The visibility's bent normals (world, length up to 2/3) as unit vectors in the mesh's
    own space (normals go to world by the inverse transpose, so back by the transpose), per
    traced time (T, n, 3) float32; zero where no direction is visible."""
    out = np.zeros(vis.bent.shape, np.float32)
    for ti, t in enumerate(vis.times):
        M = np.asarray(mesh.l2w[time_index(mesh.times, t)], dtype=np.float64)[:3, :3]
        b = np.asarray(vis.bent[ti], dtype=np.float64) @ M.T
        n = np.linalg.norm(b, axis=1, keepdims=True)
        out[ti] = np.divide(b, n, out=np.zeros_like(b), where=n > 1e-12)
    return out


def _probes_transferred(mesh, t, ti: int, N: np.ndarray, occ: Occlusion, domes, maps):
    """``transfer`` under light probes at traced time index ``ti``: ``Σ_i w_i (E_i(N) − lost_i)``
    with each probe's own lost light (its rest's SH through the occluded transfer, and its
    bright clusters' maps where their shadow ray is blocked; the occluders are the moving
    meshes: docs/probes.md); elements that see no probe get the domes' unoccluded E.
    (E, the diffuse-weighted E, clamped values), (n, 3) float64."""
    lighting, per_time = occ.probes
    w = per_time[time_index(mesh.times, t)]
    vis = occ.visibility
    n, K = w.probe.shape
    E, Ed = np.zeros((n, 3)), np.zeros((n, 3))
    flat_p, flat_w = w.probe.reshape(-1), w.weight.reshape(-1)
    keep = np.flatnonzero((flat_w > 0) & (flat_p >= 0))
    order = keep[np.argsort(flat_p[keep], kind="stable")]
    bounds = np.searchsorted(flat_p[order], np.arange(len(lighting.probes) + 1))
    clamped = 0
    for q, (probe, pmap) in enumerate(zip(lighting.probes, lighting.maps.by_dome)):
        sel = order[bounds[q]:bounds[q + 1]]
        if not len(sel):
            continue
        rows, wq = sel // K, flat_w[sel].astype(np.float64)[:, None]
        j = time_index(probe.times, t)
        w2d, Nr = probe.world_to_dome[j], N[rows]
        full = _lookup(pmap, Nr, w2d)
        src = occ.shadows.domes[q]
        lost = vis.transfer_occluded[ti][rows] @ src.rest_world_lm[j]
        V = occ.shadows.meshes[occ.path][q][ti][rows]
        for c, cmap in enumerate(src.maps):
            lost += (1 - V[:, c])[:, None] * _lookup(cmap, Nr, w2d)
        e = full - lost
        clamped += int((e < -0.01 * np.abs(full)).any(axis=1).sum())
        e = np.maximum(e, 0.0) * probe.scale[j]
        E[rows] += wq * e
        Ed[rows] += wq * e * probe.diffuse[j]
    if len(w.dome_rows) and domes:
        share = np.where(w.probe[w.dome_rows] < 0, w.weight[w.dome_rows], 0.0).sum(axis=1)[:, None]
        for dome, dmap in zip(domes, maps):
            jd = time_index(dome.times, t)
            e = _lookup(dmap, N[w.dome_rows], dome.world_to_dome[jd]) * dome.scale[jd] * share
            E[w.dome_rows] += e
            Ed[w.dome_rows] += e * dome.diffuse[jd]
    return E, Ed, clamped


def shade_mesh(mesh, domes, maps, working_space: str = DEFAULT_WORKING_SPACE,
               reference: bool = False, occlusion: Occlusion | None = None, material=None,
               occluded=None, indirect: np.ndarray | None = None, probes: tuple | None = None) -> MeshShading:
    """Shade one ``scene.MeshData`` under ``domes`` (radiance.DomeRadiance) with ``maps``.

    ``maps[k]`` is the :class:`~stages.envmap.diffuse_map.DiffuseMap` of ``domes[k]``'s texture. E is in
    ``working_space`` (the maps are); ρ is converted there from its own colour space.
    The unoccluded lookup runs in :mod:`stages.kernels.shade` (blocked float32, every core);
    ``reference`` takes the float64 :meth:`~stages.envmap.diffuse_map.DiffuseMap.lookup` instead
    (what the tests compare the kernel against).
    ``occlusion`` shades with the ``ao`` or ``transfer`` model instead of the paper's
    unoccluded lookup (docs/conventions.md, "Occlusion"). ``material`` (a
    ``material_graph.MeshMaterial``; None: ρ = 0.18) gives the diffuse albedo.
    ``occluded`` is :func:`shade_occluded`'s result where the caller has it already;
    ``indirect`` (T, n, 3) the E the bounces add (:mod:`stages.lighting.bounce`): E is then
    their sum, and both parts are written too. ``probes`` (the ``probe_lighting`` product
    and this mesh's weights per time) lights it by the probes around each element instead
    of the domes (:func:`probe_blend`).
    """
    from stages.images import color
    from stages.kernels import shade as shade_kernel

    times = list(mesh.times) if occlusion is None else list(occlusion.visibility.times)
    T = len(times)
    n_values = mesh.local_normals[0].shape[0]
    material = constant_material() if material is None else material
    albedo = np.asarray(material.albedo)  # float32 when sampled from textures: kept so (half the bytes)
    if color.is_identity(material.albedo_color_space, working_space):
        rho = albedo if albedo.dtype == np.float32 else albedo.astype(np.float64)
    else:
        rho = color.to_working(albedo, material.albedo_color_space, working_space)
    constant_albedo = material.albedo_interpolation == "constant" or rho.ndim == 1
    degenerate = 0
    extra, ratio, clamped, sun_split = {}, None, 0, None
    if occlusion is not None:
        E, Ed, Eu, degenerate, clamped, extra, sun = occluded if occluded is not None else \
            shade_occluded(mesh, domes, maps, occlusion)
        if sun is not None:
            sun_split = (sky_ratio(E, Eu, sun), np.zeros(E.shape, np.float32) if indirect is None
                         else np.asarray(indirect, np.float32))
        if indirect is not None:
            extra = {**extra, schemas.PRIMVAR_IRRADIANCE_DIRECT: E.astype(np.float32),
                     schemas.PRIMVAR_IRRADIANCE_INDIRECT: indirect}
            E, Ed = E + indirect, Ed + indirect
        ratio = np.divide(E, Eu, out=np.ones_like(E), where=Eu > 1e-30).astype(np.float32)
        lo_done = False
    elif probes is not None:  # as the dome's pass: for a constant albedo the second output is Lo
        f = rho.reshape(-1)[:3] / np.pi if constant_albedo else np.ones(3)
        E = np.empty((T, n_values, 3), dtype=np.float32)
        Ed = np.empty_like(E)
        bad = np.empty(n_values, bool)
        ratio = np.ones_like(E)
        for k, t in enumerate(mesh.times):  # ratio: ones (a pixel render blends the probes' maps itself)
            probe_blend(probes[0], probes[1][k], mesh.local_normals[k], t, domes, maps, mesh.l2w[k], f,
                        (E[k], Ed[k], bad))
            degenerate = max(degenerate, int(bad.sum()))
        lo_done = constant_albedo
    elif not reference and domes:
        # One fused float32 pass per dome (stages.kernels.shade); for a constant albedo the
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
        # Different interpolations: expand both to faceVarying and multiply there (a
        # faceVarying side is already in face-vertex order: no gather).
        # float32 throughout (Ed is, on the kernel's path; the primvar is): half the bytes
        Ed = Ed.astype(np.float32, copy=False)
        if interp == "faceVarying" and indices is None:
            radiance = Ed.copy()
        else:
            emap = face_varying_map(interp, mesh.face_counts, mesh.face_indices)
            radiance = np.take(Ed, emap if indices is None else indices[emap], axis=1)
        r = (rho / np.pi).astype(np.float32, copy=False)
        if material.albedo_interpolation != "faceVarying":
            r = np.take(r, face_varying_map(material.albedo_interpolation, mesh.face_counts, mesh.face_indices), axis=0)
        radiance *= r[None]
        r_interp, r_indices = "faceVarying", None
    primvars = {
        schemas.PRIMVAR_IRRADIANCE: Primvar(E.astype(np.float32, copy=False), interp, indices),
        schemas.PRIMVAR_RADIANCE: Primvar(radiance.astype(np.float32, copy=False), r_interp, r_indices),
    }
    for name, values in extra.items():
        primvars[name] = Primvar(np.asarray(values, np.float32), interp, indices)
    return MeshShading(
        path=mesh.path, times=times, primvars=primvars, instance_roots=list(mesh.instance_roots),
        degenerate_normals=degenerate, albedo_source=material.albedo_source, normals_source=mesh.normals_source,
        occlusion_ratio=ratio, clamped=clamped, sun_split=sun_split,
        probe_lit=probes is not None or (occlusion is not None and occlusion.probes is not None),
    )


def shade_scene(where: str, scene, materials: dict, domes, maps, vis, shadows, working: str,
                write_transfer: bool, ctx, probes=None) -> list[MeshShading]:
    """The shade stage's product: every mesh's primvars (:func:`shade_mesh`), with the
    occlusion model of ``vis`` (None: the paper's unoccluded lookup), lit by the light
    probes of ``probes`` (the ``probe_lighting`` product; None: by the domes)."""
    from stages.geometry.mesh import per_position

    if not scene.meshes:
        raise IblError(f"{where}: no meshes to light" +
                       (f" ({len(scene.skipped)} prims skipped)" if scene.skipped else ""))

    def lit_by(m):
        return None if probes is None else (probes, probes.meshes[m.path])

    def occlusion_of(m):
        if vis is None:
            return None
        return Occlusion(vis.model, vis.meshes[m.path], shadows, m.path, write_transfer and vis.model == "transfer",
                         vis.order, lit_by(m))

    if vis is not None:
        meshes = vis.receivers
    else:  # under probes E varies over a surface: one element per position
        meshes = scene.meshes if probes is None else [per_position(m) for m in scene.meshes]
    if probes is not None:
        ctx.note(f"lit by {len(probes.probes)} light probe(s) ({probes.layout_kind}, {probes.scheme}) instead of "
                 f"the dome(s)" + (f"; {probes.blocked} element(s) had probes behind the static set "
                                   f"({len(probes.static)} mesh(es)) taken out" if probes.blocked else ""))
        if probes.unseen:
            ctx.note(f"{probes.unseen} element(s) see no light probe past the static set (a roof's top above every "
                     "probe, say): lit by the dome(s) there")
    if vis is not None and vis.bounces and vis.gathers:
        shadings = _shade_bounced(meshes, materials, domes, maps, vis, occlusion_of, working, ctx)
    else:
        shadings = [shade_mesh(m, domes, maps.by_dome, working, occlusion=occlusion_of(m), material=materials[m.path],
                               probes=lit_by(m) if vis is None else None)
                    for m in ctx.progress(meshes, "shade")]
    clamped = sum(s.clamped for s in shadings)
    if clamped:
        ctx.note(f"transfer estimated more lost light than there was at {clamped} of "
                 f"{sum(len(s.irradiance[0]) for s in shadings)} value(s), nearly fully occluded ones (the order-"
                 f"{vis.order} SH of the sky and {vis.rays} rays overshoot there by > 1% of their unoccluded "
                 "E); E clamped to 0 there")
    explained = {m.path: m.zero_normals for m in meshes}
    left = [(s.path, s.degenerate_normals - explained[s.path]) for s in shadings
            if s.degenerate_normals > explained[s.path]]
    if left:
        ctx.warn(f"{sum(n for _, n in left)} normal(s) of zero length in world space got E = 0 "
                 f"({len(left)} mesh(es), the first {left[0][0]})")
    return shadings


def _shade_bounced(meshes, materials: dict, domes, maps, vis, occlusion_of, working: str, ctx) -> list[MeshShading]:
    """Every mesh shaded with the bounces of ``vis`` added to its direct (shadowed) E."""
    from stages.lighting import bounce, refine

    srcs = [s for s in vis.sources if s is not None]
    everyone = list(meshes) + [s.mesh for s in srcs]
    occs = [occlusion_of(m) for m in everyone]
    direct = [shade_occluded(m, domes, maps.by_dome, o) for m, o in zip(ctx.progress(everyone, "shade"), occs)]
    parent_rho = {m.path: bounce.corner_albedo(m, materials[m.path], working) for m in meshes}
    rho_parts = [parent_rho[m.path] for m in meshes]
    for m, s in zip(meshes, vis.sources):
        if s is not None:
            rho_parts.append(refine.source_albedo(s, parent_rho[m.path]))
    rho = bounce.element_albedo(vis.topology, np.concatenate(rho_parts) if rho_parts else np.zeros((0, 3), np.float32))
    first = _contact_sun(vis, occs[0].shadows if occs and occs[0].probes is None else None, domes, rho)
    res = bounce.interreflect(vis.topology, vis.gathers, [d[0] for d in direct], rho, vis.bounces, first)
    rings = _rings(vis, meshes)
    if rings is not None:
        res.indirect[:len(meshes)] = _ring_filtered(rings, res.indirect)
    off = vis.topology.element_offsets
    buried = 0
    for i, m in enumerate(meshes):  # the receivers only: the sources are never written
        for ti, g in enumerate(vis.gathers):
            fill = bounce.fill_operator(m, g.buried[off[i]:off[i + 1]])
            if fill is not None:
                E, Ed, Eu, sun = direct[i][0], direct[i][1], direct[i][2], direct[i][6]
                buried = max(buried, len(fill.rows))
                for a in (E[ti], Ed[ti], Eu[ti], res.indirect[i][ti]) + (() if sun is None else (sun[0][ti], sun[1][ti])):
                    fill.apply(a)
    info = {"bounces": res.bounces, "residual": res.residual, "buried": buried}
    if any(schemas.PRIMVAR_TRANSFER in d[5] for d in direct):
        _bounce_transfer(vis, direct, rho, res.plans, rings)
    say = f"{res.bounces} bounce(s) of light between surfaces (the last added {res.residual:.2%} of E)"
    if res.capped:
        ctx.warn(f"bounces: stopped at {res.bounces} with the last bounce still adding {res.residual:.2%} of E "
                 "(a nearly closed scene of bright albedo); E is short by about that share over the bounces left")
    else:
        ctx.note(say)
    if buried:
        ctx.note(f"{buried} receiver(s) buried inside geometry (most of their rays hit back faces): E filled from "
                 "the receivers they share a face with")
    if srcs:
        ctx.note(f"{sum(s.mesh.n_points for s in srcs)} bounce source point(s) on {sum((s.level > 1).sum() for s in srcs)} "
                 "large triangle(s): E sampled finer there for the bounces")
    out = [shade_mesh(m, domes, maps.by_dome, working, occlusion=o, material=materials[m.path], occluded=d,
                      indirect=ind)
           for m, o, d, ind in zip(meshes, occs, direct, res.indirect)]
    for s in out:
        s.bounce_info = info
    return out


def _contact_sun(vis, shadows, domes, rho: np.ndarray) -> list | None:
    """Per traced time, the first bounce's correction (R, 3) where gather rays land beside a
    contact in a cell whose corners disagree about a bright cluster's shadow
    (docs/occlusion.md, "Contacts"): such a ray's blend of its corners' cluster light,
    ``Σ_j ŵ_j ρ_j Σ_c V_c(j) E_c(N_j)``, is replaced by the light at its own hit,
    ``ρ_h Σ_c V_c(h) E_c(n_h)`` (ρ_h, n_h: the corners' blend; V_c(h): the hit's own shadow
    rays, :attr:`stages.lighting.shadows.Shadows.contacts`), over the gather's rays per
    receiver. None where there is nothing to correct (no clusters, no such rays, probes)."""
    from stages.lighting import bounce

    if shadows is None or not shadows.contacts or len(domes) != 1 or not shadows.domes[0].maps:
        return None
    dome, src, topo = domes[0], shadows.domes[0], vis.topology
    out = []
    for ti, t in enumerate(vis.times):
        hits, got = vis.gathers[ti].contacts, shadows.contacts.get(ti)
        if hits is None or got is None or not len(got[0]):
            out.append(None)
            continue
        idx, lit_h = got
        j = time_index(dome.times, t)
        w2d, scale = dome.world_to_dome[j], np.asarray(dome.scale[j], np.float64)
        e = topo.corner_element[hits.corners[idx]]  # (m, 3)
        w = hits.weights[idx].astype(np.float64)[..., None]  # (m, 3, 1)
        V = np.concatenate([shadows.meshes[m.path][0][ti] for m in vis.lit])  # (R, C)
        N = bounce.world_element_normals(vis.lit, lambda m, t=t: time_index(m.times, t))
        u, _, inv = unique_keys(e.reshape(-1))
        n_h = (w * N[e]).sum(axis=1)
        n_h /= np.maximum(np.linalg.norm(n_h, axis=1, keepdims=True), 1e-300)
        sun_u, sun_h = np.zeros((len(u), 3)), np.zeros((len(idx), 3))
        for c, cmap in enumerate(src.maps):
            sun_u += V[u, c][:, None] * _lookup(cmap, N[u], w2d)
            sun_h += lit_h[:, c][:, None] * _lookup(cmap, n_h, w2d)
        rho_j = rho[e].astype(np.float64)  # (m, 3, 3)
        d = (w * rho_j).sum(axis=1) * sun_h - (w * rho_j * sun_u[inv].reshape(-1, 3, 3)).sum(axis=1)
        d *= scale / hits.rays
        r = hits.receiver[idx]
        out.append(np.stack([np.bincount(r, d[:, k], minlength=topo.receivers) for k in range(3)], axis=1))
    return out if any(x is not None for x in out) else None


def _rings(vis, meshes) -> list | None:
    """Per receiver mesh of ``vis`` (``meshes``, in order) and time, its ring average
    (:func:`stages.lighting.bounce.ring_operator`) where the gather read every s-th ray,
    s > 1; None where it read every ray."""
    from stages.lighting import bounce

    if vis.gather_stride <= 1:
        return None
    return [[bounce.ring_operator(m, time_index(m.times, t)) for t in vis.times] for m in meshes]


def _ring_filtered(rings: list, per_mesh: list) -> list:
    """The bounces' (T, n, k) results of the receiver meshes (``per_mesh`` may go on with the
    sources), each averaged over its receivers' :func:`_rings`."""
    out = list(per_mesh[:len(rings)])
    for i, ops in enumerate(rings):
        out[i] = np.stack([op.apply(x) for op, x in zip(ops, out[i])]).astype(out[i].dtype)
    return out


def _bounce_transfer(vis, direct: list, rho: np.ndarray, plans: list, rings: list | None) -> None:
    """Each mesh's transfer vectors (in ``direct``'s extra primvars) with the bounces of
    ``plans`` added: per colour channel (elementSize 3 (order+1)², R, G then B) where some
    albedo is coloured, else one vector; E = Σ_j T_j L_j then includes the bounces under any
    dome (docs/occlusion.md, "Bounces")."""
    from stages.lighting import bounce

    T_d = [d[5][schemas.PRIMVAR_TRANSFER] for d in direct]
    channels = 1 if np.all(rho == rho[:, :1]) else 3
    parts = []
    for c in range(channels):
        ind = bounce.apply_plan(vis.topology, vis.gathers, plans, T_d, rho[:, c])
        if rings is not None:
            ind[:len(rings)] = _ring_filtered(rings, ind)
        parts.append([td + x for td, x in zip(T_d, ind)])
    for i, d in enumerate(direct):
        d[5][schemas.PRIMVAR_TRANSFER] = np.concatenate([p[i] for p in parts], axis=2).astype(np.float32)
