"""Validating the specular lobes: Mitsuba BSDFs matching each material, and the two errors
of the split sum measured apart.

**The Mitsuba BSDF of a material** (``principled``, Mitsuba 3's Disney-style BSDF: GGX with
α = roughness², Schlick Fresnel towards ``base_color`` for metals, ``specular`` = F0 / 0.08
for dielectrics), from the material's specular parameters (``MeshMaterial.specular``):

| ours (UsdPreviewSurface / MaterialX) | Mitsuba ``principled`` |
|---|---|
| roughness (perceptual) | ``roughness`` |
| metallic / metalness m | ``metallic`` |
| base colour (ρ / (1 − m); F0 for m = 1) | ``base_color`` (per vertex: ``mesh_attribute``) |
| dielectric F0 = ((1 − ior)/(1 + ior))² | ``specular`` = F0 / 0.08 (0.5 for ior 1.5) |
| clearcoat c, clearcoatRoughness r_c | ``clearcoat`` = c, ``clearcoat_gloss`` = 1 − r_c |

Textured roughness or F0 are taken at their mean over the texture (said in the report).
Known differences by design: Mitsuba's lobes scatter once (ours adds Fdez-Agüera's
multiple-scattering energy, which grows with roughness), and its diffuse lobe is Disney's
(retro-reflective at grazing angles, not weighted by 1 − F).

**The split-sum error** is ours against the same single-scattering lobe integrated by
brute force over every dome texel (``Σ_t L_t Ω_t f(l_t, v) (n·l_t)``, GGX, separable Smith,
Schlick) at points of the lit surfaces the camera sees; the **prefilter error** is the
ladder's lookup (bilinear, blended between levels) against the exact texel sum at the
same R and α. The rest of the difference from Mitsuba is the BSDF models and its noise.
"""

from __future__ import annotations

import numpy as np


def principled(material) -> dict | None:
    """The ``principled`` dict (without its base colour) of a ``MeshMaterial``, and the
    metallic it assumes; None for a diffuse-only mesh (no surface or no lobe)."""
    surface = material.surface
    spec = material.specular
    if surface is None or spec is None or not surface.has_specular:
        return None
    f0, rough = _specular_constants(spec)
    metallic = _constant(surface.param("metallic"))
    dielectric_f0 = float(np.clip(_dielectric_f0(surface), 0.0, 0.08 * 2))
    return {"type": "principled", "roughness": float(np.clip(rough, 0.0, 1.0)), "metallic": float(metallic),
            "specular": dielectric_f0 / 0.08, "clearcoat": float(spec.clearcoat),
            "clearcoat_gloss": float(1.0 - spec.clearcoat_roughness), "_f0": f0}


def _specular_constants(spec) -> tuple[np.ndarray, float]:
    if spec.texture is not None:
        t = spec.texture.reshape(-1, 4)
        return t[:, :3].mean(axis=0), float(t[:, 3].mean())
    return np.asarray(spec.f0, float), float(spec.roughness)


def _constant(v) -> float:
    from stages.looks.graph import Const

    return float(v.value[0]) if isinstance(v, Const) else float(np.mean(v.bake(256)[..., 0]))


def _dielectric_f0(surface) -> float:
    from stages.envmap.ladder import f0_from_ior

    f0 = float(f0_from_ior(_constant(surface.param("ior"))))
    if surface.model != "UsdPreviewSurface":
        f0 *= _constant(surface.param("specular"))
    return f0


def base_colours(material, rho: np.ndarray, bsdf: dict) -> np.ndarray:
    """Per-corner base colour for ``principled``: ρ / (1 − m), or F0 where m = 1."""
    m = bsdf["metallic"]
    if m >= 1.0 - 1e-6:
        return np.broadcast_to(bsdf["_f0"], rho.shape)
    return rho / (1.0 - m)


# ---- the split-sum and prefilter errors ------------------------------------------------------

def _ggx_single(n, v, ls, f0, alpha):
    """f_ss(l, v) (n·l) for unit n, v (3,) and directions ls (k, 3): GGX D, separable Smith
    G, Schlick F (what the split sum approximates), (k, 3)."""
    from stages.envmap.ladder import smith_g1

    nl = ls @ n
    nv = float(n @ v)
    h = ls + v
    h /= np.maximum(np.linalg.norm(h, axis=1), 1e-12)[:, None]
    nh = np.clip(h @ n, 0, 1)
    vh = np.clip(h @ v, 0, 1)
    a2 = alpha * alpha
    D = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
    G = smith_g1(np.array(nv), alpha) * smith_g1(np.clip(nl, 1e-6, 1), alpha)
    F = f0[None, :] + (1 - f0[None, :]) * ((1 - vh) ** 5)[:, None]
    val = (D * G / (4 * np.maximum(nl, 1e-6) * nv))[:, None] * F * np.maximum(nl, 0)[:, None]
    return np.where((nl > 0)[:, None], val, 0.0)


def split_sum_check(result, camera, points: int = 64, seed: int = 0) -> dict:
    """The split sum's two errors at up to ``points`` vertices of the specular meshes that
    face the camera (module docstring): RMS relative to the pixel's whole radiance, and the
    share of the multiple-scattering term."""
    from stages.envmap import ladder as sm
    from stages.envmap import latlong, zonal
    from stages.geometry.mesh import world_normals, world_points

    spec_maps = result["specular_maps"]
    dome, dmap = result["radiance"][0], result["diffuse_maps"].by_dome[0]
    ladder = spec_maps.by_dome[0]
    w2d = np.asarray(dome.world_to_dome[0])
    eye = np.linalg.inv(camera.view)[:3, 3]
    rng = np.random.default_rng(seed)
    L = np.asarray(dome.map.L, float) * dome.scale[0]
    dirs = latlong.texel_directions(L.shape[1], L.shape[0]).reshape(-1, 3)
    omega = np.repeat(latlong.row_solid_angles(L.shape[1], L.shape[0]), L.shape[1])
    Lw = L.reshape(-1, 3) * omega[:, None]
    rows = []
    for mesh in result["scene"].meshes:
        mat = result["materials"][mesh.path]
        bsdf = principled(mat)
        if bsdf is None:
            continue
        P = world_points(mesh, 0)
        N, _ = world_normals(mesh.local_normals[0], np.asarray(mesh.l2w[0]))
        if len(N) != len(P):  # normals per face corner: take each corner's point
            P = P[mesh.face_indices] if len(N) == len(mesh.face_indices) else P[: len(N)]
        V = eye - P
        V /= np.linalg.norm(V, axis=1)[:, None]
        ok = np.nonzero(np.einsum("ij,ij->i", N, V) > 0.2)[0]
        for i in rng.permutation(ok)[: max(1, points // max(1, len(result["scene"].meshes)))]:
            rows.append((N[i], V[i], mat, bsdf))
    if not rows:
        return {"points": 0}
    f0s, rough = [], []
    ss_err, pre_err, totals, ms_share = [], [], [], []
    for n, v, mat, _bsdf in rows[:points]:
        f0, r = _specular_constants(mat.specular)
        alpha = max(r * r, 1e-4)
        nv = float(n @ v)
        R = 2 * nv * n - v
        A, B = sm.table_lookup(spec_maps.table, np.array([nv]), np.array([r]))
        P_lad = ladder.lookup((R @ w2d)[None], np.array([r * r]))[0] * dome.scale[0]
        s, w = zonal.brute(dome.map.L, (R @ w2d)[None], sm.ggx_kernel(max(alpha, 1e-3)))
        P_exact = s[0] / w[0] * dome.scale[0]
        exact_ss = _brute_ss(n, v, dirs, w2d, Lw, f0, alpha)
        fss_ess = f0 * A[0] + B[0]
        E = dmap.lookup((n @ w2d)[None])[0] * dome.scale[0]
        rho = np.asarray(mat.albedo, float).reshape(-1, 3).mean(axis=0)
        total = sm.split_sum(f0, rho, A, B, P_lad[None], (E / np.pi)[None])[0]
        e_ms = 1 - (A[0] + B[0])
        f_avg = f0 + (1 - f0) / 21
        ms = fss_ess * f_avg / (1 - e_ms * f_avg) * e_ms * E / np.pi
        ss_err.append((fss_ess * P_exact - exact_ss) / np.maximum(total.mean(), 1e-12))
        pre_err.append(fss_ess * (P_lad - P_exact) / np.maximum(total.mean(), 1e-12))
        ms_share.append(ms.mean() / max(total.mean(), 1e-12))
        totals.append(total)
        f0s.append(f0)
        rough.append(r)
    ss, pre = np.array(ss_err), np.array(pre_err)
    return {"points": len(ss), "split_sum_rms": float(np.sqrt(np.mean(ss ** 2))),
            "split_sum_max": float(np.abs(ss).max()), "prefilter_rms": float(np.sqrt(np.mean(pre ** 2))),
            "prefilter_max": float(np.abs(pre).max()), "multiple_scattering_share": float(np.mean(ms_share)),
            "roughness": sorted({round(float(x), 4) for x in rough})}


def _brute_ss(n, v, dirs_dome, w2d, Lw, f0, alpha) -> np.ndarray:
    """∫ L f_ss (n·l) dl over every dome texel, in world space (dome directions turned back)."""
    world = dirs_dome @ np.linalg.inv(w2d)  # d_dome = w @ w2d
    out = np.zeros(3)
    for s in range(0, len(world), 1 << 16):
        out += (_ggx_single(n, v, world[s:s + (1 << 16)], f0, alpha) * Lw[s:s + (1 << 16)]).sum(axis=0)
    return out
