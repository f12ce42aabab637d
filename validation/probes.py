"""``validate`` on a scene with light probes (docs/probes.md, "Validation").

The judge is Mitsuba's path tracing of the **whole scene** (actors present) lit by its
dome: at each validated element, the occluded MIS direct irradiance plus the ``path``
integrator's indirect irradiance (all bounces), as for ``--bounces``
(:func:`validation.reference.irradiance`, :func:`validation.reference.indirect`). A second
reference of the **static set alone** (the actors left out, as the probes were captured)
is what a perfect interpolation of the probes would give: our error against it is the
**interpolation error**; the gap between the two references is what the probes cannot
know (the actor's own shadow and bounce light, and its shadow on the set).

Beside the run's scheme every scheme of :data:`stages.lighting.probes.SCHEMES` is judged
on the same points (their E without occlusion; the run's own E with its ``--occlusion``),
and the single dome (what ``--probes off`` gives). With ``--sweep`` the
probe grid is also thinned (every 2nd, 3rd probe along each axis) for error against probe
spacing x scheme (``probes_sweep.png``), and the **popping** along each moving mesh's path
is measured: the largest frame-to-frame jump of its mean E, ours against the reference's.
"""

from __future__ import annotations

import time

import numpy as np

from validation.common import compare
from validation.reference import back_face_hits


def _scene(mit, result, meshes, shadings, t_index: int = 0):
    """The Mitsuba scene of the dome and ``meshes`` at their time index ``t_index``."""
    from validation import convert, reference
    from validation.common import dome_index

    d = result["radiance"][0]
    j = dome_index(d, result["scene"].meshes)
    shapes = convert.scene_shapes(mit, meshes, shadings, result["materials"], result.options.color_space,
                                  k_of=lambda m: min(t_index, len(m.times) - 1))
    return reference.envmap_scene(mit, convert.dome_texels(d, j, True), convert.world_to_dome_to_world(d.world_to_dome[j]),
                                  shapes)


def _subset(pts, keep: np.ndarray):
    import dataclasses

    return dataclasses.replace(pts, points=pts.points[keep], normals=pts.normals[keep], E=pts.E[keep],
                               mesh=pts.mesh[keep], element=pts.element[keep], E_probes=pts.E_probes[keep])


def _all_bounce(mit, scene, P, N, spp: int, seed: int):
    from validation import reference

    direct = reference.irradiance(mit, scene, P, N, spp, occluded=True, seed=seed)
    ind = reference.indirect(mit, scene, P, N, spp, -1, seed)
    return direct.E + ind.E, np.sqrt(direct.stderr ** 2 + ind.stderr ** 2)


def buried(mit, scene, P: np.ndarray, N: np.ndarray, rays: int = 16) -> np.ndarray:
    """Which points lie inside geometry (a floor's vertex under a wall): more than half of
    ``rays`` cosine-distributed rays first hit a back face. Their reference sees the inside
    of a solid, so they are left out of the comparison."""
    mi, dr = mit.mi, mit.dr
    n = len(P)
    if n == 0:
        return np.zeros(0, bool)
    idx = dr.arange(mi.UInt32, n * rays) // rays
    Pm = dr.gather(mi.Point3f, mi.Point3f(*(mi.Float(np.ascontiguousarray(P[:, c])) for c in range(3))), idx)
    Nm = dr.gather(mi.Vector3f, mi.Vector3f(*(mi.Float(np.ascontiguousarray(N[:, c])) for c in range(3))), idx)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(7, n * rays)
    d = mi.Frame3f(Nm).to_world(mi.warp.square_to_cosine_hemisphere(sampler.next_2d()))
    bbox = scene.bbox()
    eps = max(1e-5 * float(dr.norm(bbox.max - bbox.min)), 1e-6)
    back = back_face_hits(mit, scene, mi.Ray3f(Pm + Nm * eps, d))
    return back.reshape(n, rays).mean(axis=1) > 0.5


def dome_irradiance(result, N: np.ndarray, t=None) -> np.ndarray:
    """The single dome's unoccluded E (what ``--probes off`` gives) at world normals N."""
    from stages.lighting import shade

    return shade.dome_irradiance(result["radiance"], result["diffuse_maps"].by_dome, N, t)


def scheme_irradiance(result, meshes, pts, scheme: str, keep=None) -> np.ndarray:
    """E at the validated points by ``scheme`` (over the probes ``keep``, a boolean mask;
    None: all), weights computed as the probes stage computes them."""
    import dataclasses

    from stages.common.contract import LocalContext
    from stages.lighting.probes.light import ProbeLighting, light_scene
    from stages.lighting.probes.weights import Weights
    from stages.lighting.shade import probe_blend

    pl = result["probe_lighting"]
    scene = result["scene"]
    if keep is not None:
        idx = np.flatnonzero(keep)
        scene = dataclasses.replace(scene, probes=[scene.probes[i] for i in idx])
        maps = dataclasses.replace(pl.maps, by_dome=[pl.maps.by_dome[i] for i in idx])
        pl = ProbeLighting([pl.probes[i] for i in idx], maps, scheme)
    sub = dataclasses.replace(scene, meshes=[meshes[i] for i in sorted(set(pts.mesh.tolist()))])
    lit = light_scene(sub, pl.probes, pl.maps, scheme, result.options.probe_set, LocalContext())
    E = np.zeros((len(pts.points), 3))
    for i in sorted(set(pts.mesh.tolist())):
        sel = np.flatnonzero(pts.mesh == i)
        w = lit.meshes[meshes[i].path][0]
        ws = Weights(w.probe[pts.element[sel]], w.weight[pts.element[sel]], unseen=w.unseen)
        e, _, _ = probe_blend(lit, ws, pts.normals[sel], None,
                           result["radiance"], result["diffuse_maps"].by_dome)
        E[sel] = e
    return E


def _thinned(positions: np.ndarray, step: int) -> np.ndarray | None:
    """The probes on every ``step``-th grid line along each axis (the last line kept: a
    coarser grid over the same box); None when that is no coarser or leaves one probe."""
    keep = np.ones(len(positions), bool)
    for a in range(3):
        v = np.unique(positions[:, a])
        lines = v[::step]
        if lines[-1] != v[-1]:
            lines = np.append(lines, v[-1])
        keep &= np.isin(positions[:, a], lines)
    if step > 1 and (keep.all() or keep.sum() < 2):
        return None
    return keep


def validate_probes(mit, result, meshes, pts, opts, rep: dict, out_dir, tx) -> list:
    """The report's ``probes`` section (module docstring); the files written."""
    from stages.lighting.probes import SCHEMES
    from stages.lighting.probes.light import static_set

    pl = result["probe_lighting"]
    shadings = {s.path: s for s in result["vertex_values"]}
    t0 = time.perf_counter()
    everything = _scene(mit, result, meshes, [shadings[m.path] for m in meshes])
    static = static_set(meshes, opts.probe_set)
    static_scene = _scene(mit, result, static, [shadings[m.path] for m in static])
    inside = buried(mit, everything, pts.points, pts.normals)
    if inside.any():
        pts = _subset(pts, ~inside)
    E_all, se_all = _all_bounce(mit, everything, pts.points, pts.normals, opts.spp, opts.seed)
    E_static, se_static = _all_bounce(mit, static_scene, pts.points, pts.normals, opts.spp, opts.seed + 1)
    ref_seconds = time.perf_counter() - t0
    E_dome = dome_irradiance(result, pts.normals)
    moving = np.isin(pts.mesh, [i for i, m in enumerate(meshes) if m.path not in {x.path for x in static}])
    out = {
        "probes": len(pl.probes), "layout": pl.layout_kind, "scheme": pl.scheme, "points": int(len(pts.points)),
        "buried_excluded": int(inside.sum()), "moving_points": int(moving.sum()),
        "total_error": compare(pts.E_probes, E_all, se_all),
        "interpolation_error": compare(pts.E_probes, E_static, se_static),
        "what_probes_cannot_know": compare(E_static, E_all, se_all),
        "single_dome_error": compare(E_dome, E_all, se_all),
        "schemes": {},  # each scheme's E without occlusion (the run's scheme: the run's E)
        "seconds": {"references": ref_seconds},
    }
    if moving.any():
        out["moving"] = {"total_error": compare(pts.E_probes[moving], E_all[moving], se_all[moving]),
                         "single_dome_error": compare(E_dome[moving], E_all[moving], se_all[moving])}
    for scheme in SCHEMES.names:
        try:
            E = pts.E_probes if scheme == pl.scheme else scheme_irradiance(result, meshes, pts, scheme)
        except Exception as exc:  # trilinear on a set that is not a grid
            out["schemes"][scheme] = {"skipped": str(exc)}
            continue
        out["schemes"][scheme] = {"total_error": compare(E, E_all, se_all)["rms"],
                                  "interpolation_error": compare(E, E_static, se_static)["rms"]}
        if moving.any():
            out["schemes"][scheme]["moving_total_error"] = compare(E[moving], E_all[moving])["rms"]
    files = []
    if opts.sweep:
        out["sweep"], f = _sweep(result, meshes, pts, E_all, E_static, out_dir, tx)
        files += f
        out["popping"] = popping(mit, result, meshes, opts)
    rep["probes"] = out
    return files


def _sweep(result, meshes, pts, E_all, E_static, out_dir, tx):
    """Interpolation error against probe spacing x scheme on thinned grids; the plot."""
    from stages.lighting.probes import SCHEMES

    positions = np.stack([np.asarray(p.l2w[0])[3, :3] for p in result["scene"].probes])
    rows = []
    for step in (1, 2, 3):
        keep = _thinned(positions, step)
        if keep is None:
            continue
        for scheme in SCHEMES.names:
            try:
                E = scheme_irradiance(result, meshes, pts, scheme, None if step == 1 else keep)
            except Exception:
                continue
            rows.append({"step": step, "probes": int(keep.sum()), "scheme": scheme,
                         "interpolation_error": compare(E, E_static)["rms"], "total_error": compare(E, E_all)["rms"]})
    return rows, [_sweep_plot(out_dir / "probes_sweep.png", rows, compare(dome_irradiance(result, pts.normals),
                                                                          E_all)["rms"], tx)]


def _sweep_plot(path, rows, dome_error: float, tx):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stages.common.atomic import output_path

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for scheme in dict.fromkeys(r["scheme"] for r in rows):
        rs = [r for r in rows if r["scheme"] == scheme]
        ax.plot([r["probes"] for r in rs], [100 * r["total_error"] for r in rs], "o-", label=scheme)
    ax.axhline(100 * dome_error, color="k", ls="--", lw=1, label="single dome")
    ax.set_xlabel("probes (the grid thinned: every 1st, 2nd, 3rd line)")
    ax.set_ylabel("RMS error of E vs Mitsuba path tracing (%)")
    counts = sorted({r["probes"] for r in rows})
    ax.set_xscale("log")
    ax.set_xticks(counts, [str(c) for c in counts])
    ax.minorticks_off()
    ax.legend(fontsize=8)
    ax.set_title("light probes: error against probe count and scheme")
    fig.tight_layout()
    with output_path(path, tx, ".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def popping(mit, result, meshes, opts, max_frames: int = 12, points: int = 64) -> dict:
    """The largest frame-to-frame jump of each moving mesh's mean E over its path (relative to
    its mean E), ours against the whole-scene reference's, at up to ``max_frames`` frames."""
    from stages.geometry.mesh import INSET, element_positions, world_normals

    shadings = {s.path: s for s in result["vertex_values"]}
    out = {}
    for m in meshes:
        if len(m.times) < 2:
            continue
        ks = np.unique(np.linspace(0, len(m.times) - 1, min(max_frames, len(m.times))).round().astype(int))
        s = shadings[m.path]
        rng = np.random.default_rng(opts.seed)
        ours, ref = [], []
        pick = None
        for k in ks:
            P, count = element_positions(m, int(k), INSET)
            N, bad = world_normals(m.local_normals[int(k)], m.l2w[int(k)])
            ok = np.flatnonzero((count > 0) & ~bad)
            if pick is None:
                pick = np.sort(rng.choice(ok, min(points, len(ok)), replace=False))
            scene = _scene(mit, result, meshes, [shadings[x.path] for x in meshes], int(k))
            E_ref, _ = _all_bounce(mit, scene, P[pick], N[pick], max(64, opts.spp // 8), opts.seed + int(k))
            ours.append(float(np.asarray(s.irradiance[int(k)], np.float64)[pick].mean()))
            ref.append(float(E_ref.mean()))
        ours, ref = np.array(ours), np.array(ref)
        scale = max(float(ref.mean()), 1e-300)
        out[m.path] = {"frames": [m.times[int(k)] for k in ks], "ours": ours.tolist(), "reference": ref.tolist(),
                       "largest_jump": float(np.abs(np.diff(ours)).max() / scale),
                       "largest_jump_reference": float(np.abs(np.diff(ref)).max() / scale)}
    return out
