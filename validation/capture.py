"""``ibl-pipeline probes``: capture light probes by path tracing the scene with Mitsuba 3.

Each probe is a lat-long panorama of the radiance arriving at its position from the scene
lit by its dome, with every bounce (Mitsuba's ``path`` integrator, ``max_depth = -1``),
the excluded prims (the actors, ``--exclude``) left out. The panorama is our dome
convention exactly (docs/conventions.md, "Dome orientation"; docs/probes.md, "Capture"):
texel (i, j) is the cell ``u ∈ [i/W, (i+1)/W)``, ``v ∈ [j/H, (j+1)/H)`` of the probe's frame
(identity rotation: world axes, +Y the pole), and its value is the **mean radiance over
the cell's solid angle**, estimated from ``spp`` directions drawn uniformly in solid angle
within the cell (u uniform, cos θ uniform): a box filter on the sphere, in float32, which
the texel sums of the bake integrate exactly. The rays are generated here and handed to
the integrator (``integrator.sample``), as a spherical camera would: Mitsuba has none, and
no film or reconstruction filter stands between the samples and the texel means.

Variance: the sun of a real sky is far smaller than a texel, so a texel's samples that
reach it are few and the plain estimate is noisy. Each sample ``f(ω)`` is paired with the
envmap's own radiance ``c(ω)`` in that direction (what ``f`` is wherever the direction
escapes to the sky), whose cell mean ``C`` is known to quadrature precision (32 x 32
strata a texel, no rays); the texel is ``mean(f) − β (mean(c) − C)`` with the
coefficient β = Cov(f, c)/Var(c) of its own samples, clipped to [0, 1] (a control variate:
β = 1 and the texel exact where the whole cell sees the sky; β ≈ 0 where geometry hides
it, the plain mean). The estimated β biases the mean by O(1/spp) of its noise.

A probe inside geometry (more than half of its first hits are back faces) is moved to the
nearest of a few positions around it that is clearly outside (1/8 to 1/2 of the probe
spacing along the axes and diagonals), or dropped, with a warning either way. Each
panorama's noise is reported (conservatively: the spread of the samples over √spp, which
overstates a stratified mean's error): the relative standard error of its power
``Σ Ω L`` and the median texel's. Files are written as one transaction: ``DIR/probe_NNNN.exr``
and ``DIR/probes.usda``, the ``IblLightProbe`` prims to sublayer onto the scene.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import schemas
from stages.common.errors import IblError

#: A probe with more than this share of back-face first hits is inside geometry.
INSIDE_SHARE = 0.5
#: Lanes per Mitsuba call (memory: ~100 bytes a lane).
CHUNK_LANES = 1 << 21
#: Strata per texel side for the control variate's cell means.
CV_STRATA = 32


def positions(opts) -> np.ndarray:
    """The probe positions (P, 3) of ``--grid`` (X fastest, then Y, then Z) or ``--at``."""
    if opts.grid is not None:
        lo, hi, n = opts.grid
        axes = [np.linspace(a, b, k) if k > 1 else np.array([0.5 * (a + b)]) for a, b, k in zip(lo, hi, n)]
        z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    return np.asarray(opts.at, dtype=np.float64).reshape(-1, 3)


def cell_directions(W: int, H: int, spp: int, rng) -> np.ndarray:
    """(H·W·spp, 3) unit directions, ``spp`` per texel (row-major texels), uniform in solid
    angle within each texel's cell (module docstring): the first s² = ⌊√spp⌋² jittered in an
    s x s grid of strata in (u, cos θ), the rest uniform over the cell (each part an unbiased
    cell mean; strata resolve a sun's edge far better than independent samples)."""
    s = int(np.sqrt(spp))
    k = np.tile(np.arange(spp), H * W)
    strat = k < s * s
    j = np.repeat(np.arange(H), W * spp)
    i = np.tile(np.repeat(np.arange(W), spp), H)
    a = np.where(strat, (k % s + rng.random(len(k))) / s, rng.random(len(k)))
    b = np.where(strat, ((k // s) % s + rng.random(len(k))) / s, rng.random(len(k)))
    u = (i + a) / W
    c0, c1 = np.cos(np.pi * j / H), np.cos(np.pi * (j + 1) / H)
    y = c1 + (c0 - c1) * b
    lon = np.pi * (1.0 - 2.0 * u)
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    return np.stack([np.sin(lon) * r, y, np.cos(lon) * r], axis=1)


def env_radiance(mit, scene, D: np.ndarray) -> np.ndarray:
    """Mitsuba's envmap radiance (what an escaping path sample returns) at world directions
    ``D`` (n, 3), in chunks: (n, 3) float64."""
    from validation.reference import _zeros

    mi = mit.mi
    emitter = scene.environment()
    out = np.empty((len(D), 3))
    for a in range(0, len(D), CHUNK_LANES):
        b = min(len(D), a + CHUNK_LANES)
        si = _zeros(mit, mi.SurfaceInteraction3f)
        si.wi = -mi.Vector3f(*(mi.Float(np.ascontiguousarray(D[a:b, c], np.float32)) for c in range(3)))
        v = emitter.eval(si)
        out[a:b] = np.stack([np.array(v[c], np.float64) for c in range(3)], axis=1)
    return out


def cell_means(mit, scene, size: tuple[int, int], strata: int = CV_STRATA) -> np.ndarray:
    """The mean over each probe texel's solid angle of the envmap's radiance (H, W, 3), by
    ``strata`` x ``strata`` stratum centres uniform in (u, cos θ), one row of texels at a time."""
    W, H = size
    s = (np.arange(strata) + 0.5) / strata
    out = np.empty((H, W, 3))
    for j in range(H):
        c0, c1 = np.cos(np.pi * j / H), np.cos(np.pi * (j + 1) / H)
        y = c1 + (c0 - c1) * s
        u = (np.arange(W)[:, None] + s[None, :]) / W  # (W, strata)
        lon = np.pi * (1.0 - 2.0 * u)
        r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
        D = np.stack(np.broadcast_arrays(np.sin(lon)[:, :, None] * r[None, None, :], y[None, None, :],
                                         np.cos(lon)[:, :, None] * r[None, None, :]), axis=-1)
        out[j] = env_radiance(mit, scene, D.reshape(-1, 3)).reshape(W, strata * strata, 3).mean(axis=1)
    return out


def _excluded(path: str, exclude) -> bool:
    from stages.usd.read import at_or_under

    return any(at_or_under(path, e) for e in exclude)


def capture_scene(mit, result, exclude, k_time=None):
    """The Mitsuba scene of ``result`` (a pipeline run's scene, materials and radiance): the
    meshes not under ``exclude`` with their diffuse albedo, the one dome as the envmap."""
    from stages.geometry.mesh import time_index
    from validation import convert, reference

    scene, domes = result["scene"], result["radiance"]
    if not domes:
        raise IblError(f"{scene.path}: the scene has no dome light to capture probes under")
    if len(domes) > 1:
        raise IblError(f"{scene.path}: {len(domes)} dome lights; a capture takes one (Mitsuba has one envmap)")
    meshes = [m for m in scene.meshes if not _excluded(m.path, exclude)]
    shapes = {}
    for i, m in enumerate(meshes):
        k = time_index(m.times, k_time)
        P, N, R = convert.mesh_triangles(m, None, result["materials"][m.path], k, result.options.color_space)
        if len(P):
            shapes[f"mesh_{i:04d}"] = convert.mitsuba_mesh(mit, m.path, P, N, R, m.double_sided)
    d = domes[0]
    j = time_index(d.times, k_time)
    return reference.envmap_scene(mit, convert.dome_texels(d, j, True), convert.world_to_dome_to_world(d.world_to_dome[j]),
                                  shapes), len(meshes)


def render_probe(mit, scene, p: np.ndarray, size: tuple[int, int], spp: int, seed: int, means=None):
    """One probe's panorama at ``p``: (L (H, W, 3) float64 mean radiance per texel, its
    standard error (H, W, 3)). With ``means`` (:func:`cell_means`) the control variate of
    the module docstring is used."""
    mi = mit.mi
    W, H = size
    rng = np.random.default_rng(seed)
    D = cell_directions(W, H, spp, rng)
    n = len(D)
    integrator = mi.load_dict({"type": "path", "max_depth": -1})
    vals = np.empty((n, 3))
    for a in range(0, n, CHUNK_LANES):
        b = min(n, a + CHUNK_LANES)
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(int(seed) * 1_000_003 + a, b - a)
        d = mi.Vector3f(*(mi.Float(np.ascontiguousarray(D[a:b, c], np.float32)) for c in range(3)))
        o = mi.Point3f(*(mi.Float(np.full(b - a, p[c], np.float32)) for c in range(3)))
        spec, _, _ = integrator.sample(scene, sampler, mi.Ray3f(o, d))
        vals[a:b] = np.stack([np.array(spec[c], np.float64) for c in range(3)], axis=1)
    L = vals.reshape(H, W, spp, 3)
    mean = L.mean(axis=2)
    if means is not None:  # the control variate, its coefficient per texel and channel
        c = env_radiance(mit, scene, D).reshape(H, W, spp, 3)
        cm = c.mean(axis=2)
        var_c = ((c - cm[:, :, None]) ** 2).mean(axis=2)
        cov = ((L - mean[:, :, None]) * (c - cm[:, :, None])).mean(axis=2)
        beta = np.clip(np.divide(cov, var_c, out=np.zeros_like(cov), where=var_c > 0), 0.0, 1.0)
        L = L - beta[:, :, None] * c
        mean = np.maximum(L.mean(axis=2) + beta * means, 0.0)
    se = L.std(axis=2, ddof=1) / np.sqrt(spp) if spp > 1 else np.full_like(mean, np.inf)
    return mean, se


def back_share(mit, scene, p: np.ndarray, rays: int = 1024) -> float:
    """The share of ``rays`` directions (a Fibonacci sphere) from ``p`` whose first hit is a
    back face: over :data:`INSIDE_SHARE`, ``p`` is inside geometry."""
    from validation.reference import back_face_hits

    mi = mit.mi
    i = np.arange(rays) + 0.5
    z = 1 - 2 * i / rays
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    D = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    d = mi.Vector3f(*(mi.Float(np.ascontiguousarray(D[:, c], np.float32)) for c in range(3)))
    o = mi.Point3f(*(mi.Float(np.full(rays, p[c], np.float32)) for c in range(3)))
    return float(back_face_hits(mit, scene, mi.Ray3f(o, d)).mean())


#: Where an inside probe is looked for outside: these fractions of the probe spacing, along
#: the six axis directions and then the eight diagonals.
MOVE_STEPS = (0.125, 0.25, 0.5)


def moved_out(mit, scene, p: np.ndarray, spacing: float) -> np.ndarray | None:
    """The nearest of a few positions around ``p`` (:data:`MOVE_STEPS` of ``spacing``) that
    is clearly outside geometry (back-face share under 5%), or None."""
    dirs = np.concatenate([np.eye(3), -np.eye(3),
                           np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) / np.sqrt(3)])
    for step in MOVE_STEPS:
        for d in dirs:
            q = p + step * spacing * d
            if back_share(mit, scene, q, 256) < 0.05:
                return q
    return None


def spacing_of(pos: np.ndarray, scene) -> float:
    """The probes' spacing: the smallest distance between two of them, or (one probe) a
    hundredth of the scene's bounding-box diagonal."""
    if len(pos) > 1:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(pos).query(pos, k=2)
        good = d[:, 1][d[:, 1] > 0]
        if len(good):
            return float(good.min())
    bbox = scene.bbox()
    return max(float(np.linalg.norm(np.array(bbox.max) - np.array(bbox.min))) / 100.0, 1e-3)


def noise(L: np.ndarray, se: np.ndarray) -> tuple[float, float]:
    """(relative standard error of the panorama's power Σ Ω L, the median texel's relative
    standard error), by luminance."""
    from stages.envmap import latlong

    H, W = L.shape[:2]
    om = latlong.row_solid_angles(W, H)[:, None]
    y = np.array([0.2126, 0.7152, 0.0722])
    Ly, sy = L @ y, se @ y
    power = float((om * Ly).sum())
    total = float(np.sqrt(((om * sy) ** 2).sum())) / max(power, 1e-300)
    rel = sy[Ly > 0] / Ly[Ly > 0]
    return total, float(np.median(rel)) if rel.size else 0.0


def probes_layer(entries: list[dict], up_axis: str, source: str, default_prim: str | None = None,
                 meters_per_unit: float | None = None) -> str:
    """USDA text of the ``IblLightProbe`` prims under ``IblProbes``, itself under the scene's
    default prim when it has one (``over``: the layer adds to the scene's root, as clients
    expect of a sublayer; world positions, so the default prim must carry no transform of
    its own — checked by the caller)."""
    from pxr import Sdf, Usd, UsdGeom

    schemas.register_usd()
    stage = Usd.Stage.CreateInMemory()
    stage.GetRootLayer().documentation = f"Light probes captured by ibl-pipeline probes from {source}"
    UsdGeom.SetStageUpAxis(stage, up_axis)
    if meters_per_unit is not None:
        UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    base = "/IblProbes"
    if default_prim:
        stage.OverridePrim(f"/{default_prim}")
        stage.SetDefaultPrim(stage.GetPrimAtPath(f"/{default_prim}"))
        base = f"/{default_prim}/IblProbes"
    stage.DefinePrim(base, "Scope")
    if default_prim:  # DefinePrim made the scene's root a (typeless) def: it is only an over here
        stage.GetRootLayer().GetPrimAtPath(f"/{default_prim}").specifier = Sdf.SpecifierOver
    for e in entries:
        prim = stage.DefinePrim(f"{base}/{e['name']}", schemas.PROBE_TYPE)
        # created with their types: authoring works even where USD loaded before the schema
        prim.CreateAttribute("inputs:texture:file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"./{e['file']}"))
        prim.CreateAttribute("inputs:texture:format", Sdf.ValueTypeNames.Token).Set("latlong")
        UsdGeom.Xformable(prim).AddTranslateOp().Set(tuple(float(x) for x in e["position"]))
        prim.SetCustomDataByKey(schemas.CUSTOM_DATA_KEY, {
            "spp": int(e["spp"]), "noise_power": float(e["noise_power"]), "noise_texel_median": float(e["noise_texel"]),
            "back_face_share": float(e["back"])})
    return stage.GetRootLayer().ExportToString()


def _root_of(result) -> tuple[str | None, float | None]:
    """(the scene's default prim, if it has one with no transform of its own: the probes go
    under it; its metersPerUnit)."""
    stage = result["scene"].usd_stage
    md = result["scene"].metadata
    mpu = md.get("metersPerUnit")
    prim = stage.GetDefaultPrim() if stage is not None else None
    if prim is None or not prim.IsValid():
        return None, mpu
    from pxr import UsdGeom

    xf = UsdGeom.Xformable(prim)
    if xf and xf.GetOrderedXformOps():
        return None, mpu  # world positions would move with it: the probes stay at the root
    return prim.GetName(), mpu


def capture(opts, stream=None) -> dict:
    """Capture every probe of ``opts`` (a ``CaptureOptions``): the report's lines and the
    files written, all in one transaction (nothing is written when a probe fails)."""
    import sys

    from pipeline.run import RunOptions, run
    from stages.common.atomic import Transaction, check_destinations, make_directory

    stream = sys.stderr if stream is None else stream
    pos = positions(opts)
    if not np.isfinite(pos).all():
        raise IblError("probe positions must be finite")
    out = Path(opts.probe_dir)
    frames = () if opts.time is None else (float(opts.time),)
    ropts = RunOptions(scene=opts.scene, probes="off", occlusion="none", cache_dir=opts.cache_dir,
                       color_space=opts.color_space, sanitize=opts.sanitize, frames=frames,
                       wants=frozenset({"scene", "materials", "radiance"}))
    result = run(ropts, stream=stream)
    missing = [e for e in opts.exclude if not any(_excluded(m.path, [e]) for m in result["scene"].meshes)]
    if missing:
        raise IblError(f"--exclude {missing[0]}: no lit mesh at or under that path")
    with Transaction() as tx:
        make_directory(out, tx, "probe directory")
        targets = [out / f"probe_{i:04d}.exr" for i in range(len(pos))] + [out / "probes.usda"]
        check_destinations(targets, ropts.inputs())
        return _capture(opts, pos, result, out, tx, stream)


def _capture(opts, pos, result, out: Path, tx, stream) -> dict:
    from stages.common.progress import progress
    from stages.images.io import write_exr
    from validation import mitsuba_env

    mit = mitsuba_env.load()
    if not mit.vectorized:
        raise IblError("capturing probes needs a vectorised Mitsuba variant (llvm_ad_rgb); "
                       f"this one is {mit.variant}" + (f": {mit.warning}" if mit.warning else ""))
    t0 = time.perf_counter()
    scene, n_meshes = capture_scene(mit, result, opts.exclude, opts.time)
    means = cell_means(mit, scene, opts.panorama_size)
    entries, lines, dropped = [], [], []
    panoramas = []
    spacing = spacing_of(pos, scene)
    moved = []
    for i in progress(range(len(pos)), "probes", stream):
        p = pos[i]
        back = back_share(mit, scene, p)
        if back > INSIDE_SHARE:  # inside geometry: moved out, or dropped
            q = moved_out(mit, scene, p, spacing)
            if q is None:
                dropped.append(i)
                continue
            moved.append((p, q))
            p, back = q, back_share(mit, scene, q)
        L, se = render_probe(mit, scene, p, opts.panorama_size, opts.capture_spp, opts.seed * 7919 + i, means)
        total, texel = noise(L, se)
        name = f"probe_{len(entries):04d}"
        entries.append({"name": name, "file": name + ".exr", "position": p, "spp": opts.capture_spp,
                        "noise_power": total, "noise_texel": texel, "back": back})
        panoramas.append(L)
    seconds = time.perf_counter() - t0
    if not entries:
        raise IblError(f"all {len(pos)} probe position(s) are inside geometry (most first hits are back faces); "
                       "nothing written")
    files = [write_exr(out / e["file"], L, tx) for e, L in zip(entries, panoramas)]
    with tx.path(out / "probes.usda") as tmp:
        tmp.write_text(probes_layer(entries, result["scene"].up_axis, Path(opts.scene).name, *_root_of(result)))
    files.append(out / "probes.usda")
    W, H = opts.panorama_size
    worst = max(entries, key=lambda e: e["noise_power"])
    lines.append(f"captured {len(entries)} probe(s) at {W}x{H}, {opts.capture_spp} spp, Mitsuba {mit.variant} path "
                 f"(all bounces), {n_meshes} mesh(es){f', {len(opts.exclude)} excluded path(s)' if opts.exclude else ''}"
                 f" in {seconds:.1f} s")
    if opts.capture_spp > 1:
        lines.append(f"noise: the panoramas' power within {100 * worst['noise_power']:.2f}% (one standard error, worst "
                     f"probe {worst['name']}); the median texel within "
                     f"{100 * float(np.median([e['noise_texel'] for e in entries])):.1f}%")
    else:
        lines.append("noise: not estimated (one sample a texel has no spread; --spp 2 or more gives it)")
    for p, q in moved:
        lines.append(f"warning: the probe at {tuple(round(float(x), 6) for x in p)} is inside geometry (most of its "
                     f"first hits are back faces): moved out to {tuple(round(float(x), 6) for x in q)}")
    for i in dropped:
        lines.append(f"warning: the probe at {tuple(round(float(x), 6) for x in pos[i])} is inside geometry "
                     f"(most of its first hits are back faces) and no position within {MOVE_STEPS[-1]:g} of the "
                     "probe spacing is outside: dropped")
    lines.append(f"wrote {out}/probe_0000.exr .. {entries[-1]['file']} and {out / 'probes.usda'} "
                 "(sublayer it onto the scene)")
    return {"lines": lines, "files": [str(f) for f in files], "seconds": seconds, "entries": entries}
