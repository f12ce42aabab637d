"""Reference irradiance E(p, N) from Mitsuba 3: MIS of envmap and cosine sampling.

For each point p with unit normal N, every sample draws one direction from the envmap's
own importance sampling and one from the cosine-weighted hemisphere, and combines them
with the power heuristic (Veach 1997, §9.2):

    F = L(ω_e) cos⁺θ_e / p_e(ω_e) · w_e  +  L(ω_c) cos⁺θ_c / p_c(ω_c) · w_c,
    w_x = p_x² / (p_e² + p_c²),  p_c = cos⁺θ / π,

an unbiased estimate of E = ∫ L(ω) cos⁺θ dω (W·m⁻²). Cosine sampling alone misses a small
sun; envmap sampling alone starves the sky; ``irradiancemeter`` is cosine-only (docs/conventions.md,
"Mitsuba"). With ``occluded`` each direction is ray-tested against the scene's shapes (the
paper's no-self-occlusion assumption made visible).

Samples are randomised quasi-Monte Carlo: ``R`` = 8 replicates of a scrambled Sobol' set
of ``spp/R`` 4-D points (scipy), each shifted by its own uniform offset per point
(Cranley–Patterson), so every replicate is an unbiased, independent estimate; E is their
mean and its standard error their standard deviation over √R (the usual RQMC error
estimate: a per-sample deviation would overstate the error of a low-discrepancy set many
times over). On the vectorized variants the lanes build their samples in the kernel and
each replicate is summed there (:func:`_replicate_means`): only points x replicates x 3
numbers come back (``bench --only reference`` times it).
``sampler="independent"`` draws plain uniform numbers, with the per-sample standard error.

The envmap sees the texels through Mitsuba's convention (columns at (i+½)/W, rows at
j/(H−1), bilinear); :func:`aligned_map` rewrites a map so that this convention
reproduces the cell-constant function our texel sums integrate (docs/conventions.md, "Texels and exactness", "Mitsuba").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Reference:
    """E (n, 3) and its standard error (n, 3), W·m⁻²; the settings and the seconds taken."""

    E: np.ndarray
    stderr: np.ndarray
    spp: int
    occluded: bool
    seconds: float
    variant: str


def aligned_map(L: np.ndarray, factor: int | None = None, max_width: int = 4096) -> np.ndarray:
    """``L`` (H, W, 3) rewritten so Mitsuba's bilinear envmap approximates its texels as cells.

    Columns are repeated ``factor`` times (Mitsuba's column centres then straddle every
    cell boundary symmetrically); rows become ``factor·H + 1`` samples at v = r/(factor·H)
    (Mitsuba's align-corners rows), each the value of its cell, and the average of the
    two cells on a boundary. The function Mitsuba then sees equals the cell-constant one
    except in bands of 1/(factor·W) and 1/(factor·H) around the cell edges, where it ramps
    linearly — symmetric, so the band's first-order contribution cancels.

    >>> aligned_map(np.arange(2.0).reshape(2, 1, 1) * np.ones(3), 2)[:, 0, 0].tolist()
    [0.0, 0.0, 0.5, 1.0, 1.0]
    """
    H, W = L.shape[:2]
    k = factor or max(1, min(8, max_width // W))
    r = np.arange(k * H + 1)
    lower = np.minimum(r // k, H - 1)
    upper = np.maximum(np.minimum((r - 1) // k, H - 1), 0)
    boundary = (r % k == 0) & (r > 0) & (r < k * H)
    rows = np.where(boundary[:, None, None], 0.5 * (L[lower] + L[upper]), L[lower])
    return np.repeat(rows, k, axis=1)


#: RQMC replicates per point (independent random shifts of one Sobol' set).
REPLICATES = 8


_BELOW_ONE = float(np.nextafter(np.float32(1), np.float32(0)))


def _rqmc_parts(n: int, spp: int, seed: int, replicates: int) -> tuple[np.ndarray, np.ndarray]:
    """The scrambled Sobol' set (spp // replicates, 4) and the per-point, per-replicate
    shifts (n, replicates, 4), float64, drawn from ``seed``."""
    from scipy.stats import qmc

    rng = np.random.default_rng(seed)
    base = qmc.Sobol(4, scramble=True, seed=rng).random(spp // replicates)  # a power of two: a balanced net
    return base, rng.random((n, replicates, 4))


def _samples(n: int, spp: int, seed: int, sampler: str, replicates: int) -> np.ndarray:
    """(n·spp, 4) float32 samples in [0, 1): point-major, ``spp`` consecutive per point, in
    ``replicates`` consecutive groups of ``spp // replicates`` shifted Sobol' points."""
    if sampler == "independent":
        return np.random.default_rng(seed).random((n * spp, 4), dtype=np.float32)
    base, shift = _rqmc_parts(n, spp, seed, replicates)
    u = np.mod(base[None, None] + shift[:, :, None], 1.0).reshape(-1, 4)
    return np.minimum(u, _BELOW_ONE).astype(np.float32)


def envmap_scene(mit, L: np.ndarray, to_world: np.ndarray | None = None, shapes: dict | None = None):
    """A Mitsuba scene with ``L`` (H, W, 3, linear, negatives clamped) as its envmap.

    ``to_world`` (4x4, column-vector convention) takes dome-local directions to world;
    identity is USD's dome orientation (docs/conventions.md, "Mitsuba"). ``shapes`` adds named objects
    (shapes, and for an image a sensor and an integrator)."""
    mi = mit.mi
    bmp = mi.Bitmap(np.ascontiguousarray(np.maximum(L, 0.0), dtype=np.float32), mi.Bitmap.PixelFormat.RGB)
    env = {"type": "envmap", "bitmap": bmp}
    if to_world is not None:
        env["to_world"] = mi.ScalarTransform4f(np.asarray(to_world, dtype=np.float64).tolist())
    scene = {"type": "scene", "env": env}
    scene.update(shapes or {})
    return mi.load_dict(scene, optimize=False)


def back_face_hits(mit, scene, ray) -> np.ndarray:
    """Per lane of ``ray`` (an ``mi.Ray3f``): whether its first hit in ``scene`` is a back face
    (the geometric normal along the ray). Most rays from a point doing so: the point is inside
    a solid (a probe in a wall, a floor's vertex under a box)."""
    dr = mit.dr
    si = scene.ray_intersect(ray)
    return np.array(si.is_valid(), bool) & (np.array(dr.dot(si.n, ray.d), np.float64) > 0)


def _zeros(mit, cls):
    """A zero-initialised Mitsuba record (scalar variants cannot ``dr.zeros`` some of them)."""
    return mit.dr.zeros(cls) if mit.vectorized else cls()


def _lane_values(mit, scene, emitter, P, N, u, occluded: bool, eps: float):
    """One MIS sample (both techniques) of E per lane; mi types, vectorised or scalar."""
    mi, dr = mit.mi, mit.dr
    it = _zeros(mit, mi.Interaction3f)
    it.p = P
    # Envmap sampling.
    ds, w = emitter.sample_direction(it, mi.Point2f(u[0], u[1]))
    cos_e = dr.maximum(dr.dot(N, ds.d), 0.0)
    pc_e = cos_e / dr.pi
    w_e = dr.select(ds.pdf > 0, dr.square(ds.pdf) / (dr.square(ds.pdf) + dr.square(pc_e)), 0.0)
    val = w * cos_e * w_e
    if occluded:
        hit = scene.ray_test(mi.Ray3f(P + N * eps, ds.d))
        val = dr.select(hit, 0.0, val)
    # Cosine sampling.
    local = mi.warp.square_to_cosine_hemisphere(mi.Point2f(u[2], u[3]))
    d = mi.Frame3f(N).to_world(local)
    si = _zeros(mit, mi.SurfaceInteraction3f)
    si.p = P
    si.wi = -d
    Lc = emitter.eval(si)
    dsc = _zeros(mit, mi.DirectionSample3f)
    dsc.d = d
    pe_c = emitter.pdf_direction(it, dsc)
    pc = local.z / dr.pi
    w_c = dr.select(pc > 0, dr.square(pc) / (dr.square(pc) + dr.square(pe_c)), 0.0)
    val_c = Lc * dr.pi * w_c  # L cos / p_c = π L
    if occluded:
        hit = scene.ray_test(mi.Ray3f(P + N * eps, d))
        val_c = dr.select(hit, 0.0, val_c)
    return val + val_c


def _to_numpy(x, lanes: int) -> np.ndarray:
    a = np.array(x, dtype=np.float64)
    return a.T if a.shape[0] == 3 and a.shape != (lanes, 3) else a


def irradiance(mit, scene, points: np.ndarray, normals: np.ndarray, spp: int = 1024, occluded: bool = False,
               sampler: str = "rqmc", seed: int = 0, eps: float | None = None, chunk_lanes: int = 1 << 22) -> Reference:
    """Reference E at ``points`` (n, 3) with unit ``normals`` (n, 3), world space, W·m⁻².

    ``spp`` samples per point (each one envmap and one cosine direction); ``occluded``
    ray-tests every direction against the scene's shapes from ``p + eps·N`` (``eps``
    defaults to 1e-4 of the scene's bounding-box diagonal, at least 1e-6).
    """
    import time

    mi, dr = mit.mi, mit.dr
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = len(points)
    if eps is None:
        bbox = scene.bbox()
        diag = float(dr.norm(bbox.max - bbox.min)) if bbox.valid() else 0.0
        eps = max(1e-5 * diag if np.isfinite(diag) else 0.0, 1e-6)
    emitter = scene.environment()
    t0 = time.perf_counter()
    replicates = REPLICATES if sampler != "independent" and spp >= 2 * REPLICATES else 1
    spp -= spp % replicates
    if mit.vectorized and replicates > 1:
        means = _replicate_means(mit, scene, emitter, points, normals, spp, seed, replicates, occluded, eps,
                                 chunk_lanes)
        E = means.mean(axis=1)
        se = means.std(axis=1, ddof=1) / np.sqrt(replicates)
        return Reference(E, se, spp, occluded, time.perf_counter() - t0, mit.variant)
    u = _samples(n, spp, seed, sampler, replicates)
    values = np.empty((n * spp, 3))
    if mit.vectorized:
        per = max(1, chunk_lanes // spp)
        for a in range(0, n, per):
            b = min(n, a + per)
            lanes = (b - a) * spp
            idx = np.repeat(np.arange(a, b), spp)
            P = mi.Point3f(*(mi.Float(points[idx, c]) for c in range(3)))
            N = mi.Vector3f(*(mi.Float(normals[idx, c]) for c in range(3)))
            uu = [mi.Float(u[a * spp:b * spp, c]) for c in range(4)]
            val = _lane_values(mit, scene, emitter, P, N, uu, occluded, eps)
            values[a * spp:b * spp] = _to_numpy(val, lanes)  # converting waits for the kernels
    else:
        for lane in range(n * spp):
            i = lane // spp
            val = _lane_values(mit, scene, emitter, mi.Point3f(*points[i]), mi.Vector3f(*normals[i]),
                               [float(x) for x in u[lane]], occluded, eps)
            values[lane] = [val[0], val[1], val[2]]
    if replicates > 1:
        means = values.reshape(n, replicates, spp // replicates, 3).mean(axis=2)
        E = means.mean(axis=1)
        se = means.std(axis=1, ddof=1) / np.sqrt(replicates)
    else:
        values = values.reshape(n, spp, 3)
        E = values.mean(axis=1)
        se = values.std(axis=1, ddof=1) / np.sqrt(spp) if spp > 1 else np.full_like(E, np.inf)
    return Reference(E, se, spp, occluded, time.perf_counter() - t0, mit.variant)


def _replicate_means(mit, scene, emitter, points, normals, spp: int, seed: int, replicates: int, occluded: bool,
                     eps: float, chunk_lanes: int) -> np.ndarray:
    """Each point's mean of each RQMC replicate, (n, replicates, 3), computed in the kernel:
    the lanes gather their point, normal and sample (the Sobol' point plus its replicate's
    shift, mod 1: the values :func:`_samples` gives) from arrays of n and spp/R entries,
    and each replicate is summed there (float64) — so only n·R·3 numbers come back, not
    n·spp·3 (host-side samples, lanes and sums were half the time)."""
    mi, dr = mit.mi, mit.dr
    n = len(points)
    per_rep = spp // replicates
    base, shift = _rqmc_parts(n, spp, seed, replicates)
    base_d = [mi.Float64(np.ascontiguousarray(base[:, c])) for c in range(4)]
    out = np.empty((n, replicates, 3))
    per = max(1, chunk_lanes // spp)
    for a in range(0, n, per):
        b = min(n, a + per)
        lane = dr.arange(mi.UInt32, (b - a) * spp)
        point = lane // spp
        group, within = lane // per_rep, lane % per_rep  # group = point · R + replicate
        P = dr.gather(mi.Point3f, mi.Point3f(*(mi.Float(np.ascontiguousarray(points[a:b, c])) for c in range(3))),
                      point)
        N = dr.gather(mi.Vector3f, mi.Vector3f(*(mi.Float(np.ascontiguousarray(normals[a:b, c])) for c in range(3))),
                      point)
        sh = shift[a:b].reshape(-1, 4)
        u = []
        for c in range(4):
            x = dr.gather(mi.Float64, base_d[c], within) + dr.gather(mi.Float64, mi.Float64(np.ascontiguousarray(sh[:, c])),
                                                                      group)
            x = dr.select(x >= 1.0, x - 1.0, x)  # np.mod(x, 1) for x in [0, 2)
            u.append(mi.Float(dr.minimum(x, _BELOW_ONE)))
        val = _lane_values(mit, scene, emitter, P, N, u, occluded, eps)
        val = [mi.Float64(val[c]) for c in range(3)]
        dr.eval(*val)  # one kernel for the three channels
        sums = [dr.block_sum(x, per_rep) for x in val]
        dr.eval(*sums)
        out[a:b] = np.stack([np.array(x, dtype=np.float64) for x in sums], axis=1).reshape(b - a, replicates, 3)
    return out / per_rep


def indirect(mit, scene, points: np.ndarray, normals: np.ndarray, spp: int = 1024, max_depth: int = -1,
             seed: int = 0, eps: float | None = None, chunk_lanes: int = 1 << 21) -> Reference:
    """The irradiance the bounces between surfaces bring to ``points`` (n, 3) with unit
    ``normals``: Mitsuba's ``path`` integrator with ``hide_emitters`` (a ray that escapes to
    the dome counts zero, so only light reflected by the scene's shapes arrives) from each
    point along ``spp`` cosine-weighted directions, E_ind = π · mean(L). ``max_depth`` =
    bounces + 1 (2: one bounce), -1 for all of them. The shapes' BSDFs are the scene's
    (diffuse, ``twosided`` where the mesh is doubleSided). Vectorised variants only
    (``None`` on scalar ones: one lane a call would take hours)."""
    import time

    if not mit.vectorized:
        return None
    mi, dr = mit.mi, mit.dr
    points = np.asarray(points, np.float64).reshape(-1, 3)
    normals = np.asarray(normals, np.float64).reshape(-1, 3)
    n = len(points)
    if eps is None:
        bbox = scene.bbox()
        diag = float(dr.norm(bbox.max - bbox.min)) if bbox.valid() else 0.0
        eps = max(1e-5 * diag if np.isfinite(diag) else 0.0, 1e-6)
    integrator = mi.load_dict({"type": "path", "max_depth": int(max_depth), "hide_emitters": True})
    t0 = time.perf_counter()
    E, se = np.zeros((n, 3)), np.zeros((n, 3))
    per = max(1, chunk_lanes // spp)
    for a in range(0, n, per):
        b = min(n, a + per)
        lanes = (b - a) * spp
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed * 1_000_003 + a, lanes)
        idx = dr.arange(mi.UInt32, lanes) // spp
        P = dr.gather(mi.Point3f, mi.Point3f(*(mi.Float(np.ascontiguousarray(points[a:b, c])) for c in range(3))), idx)
        N = dr.gather(mi.Vector3f, mi.Vector3f(*(mi.Float(np.ascontiguousarray(normals[a:b, c])) for c in range(3))),
                      idx)
        d = mi.Frame3f(N).to_world(mi.warp.square_to_cosine_hemisphere(sampler.next_2d()))
        spec, _, _ = integrator.sample(scene, sampler, mi.Ray3f(P + N * eps, d))
        L = np.stack([np.array(spec[c], np.float64) for c in range(3)], axis=1).reshape(b - a, spp, 3)
        E[a:b] = np.pi * L.mean(axis=1)
        se[a:b] = np.pi * L.std(axis=1, ddof=1) / np.sqrt(spp) if spp > 1 else np.inf
    return Reference(E, se, spp, True, time.perf_counter() - t0, mit.variant)
