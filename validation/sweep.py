"""Error against run time: every bake method and setting, and Mitsuba at 16...4096 spp.

At a subset of the validated vertices, a high-sample reference (:data:`HIGH_SPP`, texel
aligned, unoccluded) is the judge. Each bake setting is timed from the radiance map to E
at those vertices (bake + lookup, one call, in this process: a size's first fft call
builds its kernels), and each Mitsuba setting from the samples to E. One point per
setting goes on a log-log plot of relative RMS error against seconds; the Pareto front
(no other setting both faster and more accurate) is marked.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

#: Samples per vertex of the sweep's judge, and the vertices it is computed at.
HIGH_SPP = 16384
SWEEP_POINTS = 256
MITSUBA_SPP = (16, 64, 256, 1024, 4096)
#: With ``--occlusion``: (model, rays, SH order) of every occlusion setting swept (the direct
#: light: ``--bounces 0``), judged
#: against the occluded reference at the same vertices.
OCCLUSION_SETTINGS = ([("ao", k, 0) for k in (32, 128, 512)]
                      + [("transfer", k, n) for n in (2, 4, 8) for k in (32, 128, 512)])
#: With ``--occlusion transfer``: (bounces, rays) of every bounce setting swept, judged
#: against the all-bounce reference (the occluded direct light plus Mitsuba's path).
BOUNCE_SETTINGS = [(b, 128) for b in (0, 1, 2, 4)] + [("auto", k) for k in (64, 128, 256)]


def bake_settings() -> list[tuple[str, str, tuple[int, int], dict]]:
    """(family, label, diffuse-map size, bake parameters) of every bake setting swept: the
    ``sweep`` entries of :data:`stages.envmap.bake.BAKE_METHODS`."""
    from stages.envmap.bake import BAKE_METHODS

    out = []
    for m in BAKE_METHODS.values():
        sizes = {size for size, _ in m.sweep}
        for size, params in m.sweep:
            words = [m.name] + ([f"{size[0]}x{size[1]}"] if len(sizes) > 1 else [])
            words += [f"{v:g}" if isinstance(v, float) else str(v) for v in params.values() if v != "none"]
            family = m.name + (f" {params['window']}" if params.get("window", "none") != "none" else "")
            out.append((family, " ".join(words), size, {"method": m.name, **params}))
    return out


def pareto(seconds: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """Mask of the settings no other setting beats on both time and error.

    >>> pareto(np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.6, 0.1])).tolist()
    [True, False, True]
    """
    order = np.argsort(seconds, kind="stable")
    best = np.inf
    mask = np.zeros(len(seconds), dtype=bool)
    for i in order:
        if errors[i] < best:
            mask[i], best = True, errors[i]
    return mask


def _occlusion_rows(result, pts, n, judge, opts, bar) -> list[dict]:
    """One row per :data:`OCCLUSION_SETTINGS`: the pipeline rerun with that setting (no
    cache, so the stages' seconds are the tracing's own), its E at the first ``n``
    validated vertices against the occluded ``judge``."""
    import io

    from pipeline.run import run
    from validation.common import compare, run_options

    rows = []
    for model, rays, order in OCCLUSION_SETTINGS:
        res = run(run_options(opts, occlusion=model, occlusion_rays=rays, cache_dir=None,
                              occlusion_order=order or opts.occlusion_order,
                              bounces=0 if model == "transfer" else None), stream=io.StringIO())
        secs = sum(s.seconds for s in res.stages if s.name in ("visibility", "shadows", "shade"))
        values = res["vertex_values"]
        E = np.array([values[m].irradiance[0][x] for m, x in zip(pts.mesh[:n], pts.element[:n])], dtype=np.float64)
        err = compare(E, judge)
        label = f"{model} {rays} rays" + (f" SH {order}" if model == "transfer" else "")
        rows.append({"family": model, "label": label, "seconds": secs, "rms": err["rms"], "max": err["max"],
                     "judge": "occluded"})
        bar.update(1)
    return rows


def _bounce_rows(pts, n, judge, opts, bar) -> list[dict]:
    """One row per :data:`BOUNCE_SETTINGS`: the pipeline rerun with ``--occlusion transfer``
    and that many bounces and rays (no cache), against the all-bounce ``judge``."""
    import io

    from pipeline.run import run
    from validation.common import compare, run_options

    rows = []
    for bounces, rays in BOUNCE_SETTINGS:
        res = run(run_options(opts, occlusion="transfer", occlusion_rays=rays, cache_dir=None, bounces=bounces),
                  stream=io.StringIO())
        secs = sum(s.seconds for s in res.stages if s.name in ("visibility", "shadows", "shade"))
        values = res["vertex_values"]
        E = np.array([values[m].irradiance[0][x] for m, x in zip(pts.mesh[:n], pts.element[:n])], dtype=np.float64)
        err = compare(E, judge)
        rows.append({"family": "bounces", "label": f"transfer {rays} rays, {bounces} bounces", "seconds": secs,
                     "rms": err["rms"], "max": err["max"], "judge": "all bounces"})
        bar.update(1)
    return rows


def _our_E(result, dmaps, normals) -> np.ndarray:
    from validation.common import dome_index

    E = np.zeros((len(normals), 3))
    for d, m in zip(result["radiance"], dmaps):
        j = dome_index(d, result["scene"].meshes)
        E += m.lookup(normals @ d.world_to_dome[j]) * d.scale[j]
    return E


def sweep(mit, result, pts, scenes, opts, out_dir: Path, stream, tx=None) -> tuple[dict, list[Path]]:
    """Run the sweep at ``pts`` with the texel-aligned Mitsuba ``scenes`` (one per dome); its
    summary (one row per setting) and the files written."""
    from tqdm import tqdm

    from stages.envmap import bake
    from validation import reference
    from validation.common import compare

    n = min(SWEEP_POINTS, len(pts.points))
    P, N = pts.points[:n], pts.normals[:n]
    settings = bake_settings()
    occlusion = OCCLUSION_SETTINGS if opts.occlusion != "none" else []
    bounce_rows = BOUNCE_SETTINGS if opts.occlusion == "transfer" else []
    rows = []
    with tqdm(total=1 + len(settings) + len(MITSUBA_SPP) + len(occlusion) + len(bounce_rows), desc="sweep",
              file=stream, leave=False, disable=None) as bar:
        high = [reference.irradiance(mit, sc, P, N, HIGH_SPP, seed=opts.seed + 1000) for sc in scenes]
        judge = sum(r.E for r in high)
        bar.update(1)
        if occlusion:
            occluded_judge = sum(reference.irradiance(mit, sc, P, N, HIGH_SPP, occluded=True, seed=opts.seed + 2000).E
                                 for sc in scenes)
            rows += _occlusion_rows(result, pts, n, occluded_judge, opts, bar)
        if bounce_rows:
            indirect = [reference.indirect(mit, sc, P, N, HIGH_SPP // 4, -1, opts.seed + 3000) for sc in scenes]
            if all(r is not None for r in indirect):
                rows += _bounce_rows(pts, n, occluded_judge + sum(r.E for r in indirect), opts, bar)
        for family, label, size, params in settings:
            params = dict(params)
            method = params.pop("method")
            t0 = time.perf_counter()
            dmaps = [bake.bake(d.map.L, size, method, **params) for d in result["radiance"]]
            E = _our_E(result, dmaps, N)
            secs = time.perf_counter() - t0
            err = compare(E, judge)
            rows.append({"family": family, "label": label, "seconds": secs, "rms": err["rms"], "max": err["max"]})
            bar.update(1)
        for spp in MITSUBA_SPP:
            refs = [reference.irradiance(mit, sc, P, N, spp, seed=opts.seed + spp) for sc in scenes]
            err = compare(sum(r.E for r in refs), judge)
            rows.append({"family": "mitsuba", "label": f"mitsuba {spp} spp", "seconds": sum(r.seconds for r in refs),
                         "rms": err["rms"], "max": err["max"]})
            bar.update(1)
    for occluded in (False, True):  # each judge has its own front
        group = [r for r in rows if (r.get("judge") == "occluded") == occluded]
        if group:
            front = pareto(np.array([r["seconds"] for r in group]), np.array([r["rms"] for r in group]))
            for r, p in zip(group, front):
                r["pareto"] = bool(p)
    judge_noise = compare(judge, judge, np.sqrt(sum(r.stderr**2 for r in high)))["reference_noise_rms"]
    summary = {"vertices": n, "judge_spp": HIGH_SPP, "judge_noise_rms": judge_noise, "points": rows}
    return summary, [plot(out_dir / "error_vs_time.png", rows, judge_noise, n, tx)]


_COLOURS = {"ao": "tab:olive", "transfer": "tab:cyan", "brute": "tab:gray", "fft": "tab:blue", "sh": "tab:orange",
            "sh hann": "tab:brown",
            "hybrid": "tab:green", "auto": "tab:purple", "mitsuba": "tab:red", "bounces": "tab:pink"}


def plot(path: Path, rows: list[dict], judge_noise: float, n: int, tx=None) -> Path:
    """Log-log error against seconds, one labelled point per setting, the Pareto front drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stages.common.atomic import output_path

    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=100)
    floor = max(judge_noise, 1e-7)
    for family, colour in _COLOURS.items():
        sel = [r for r in rows if r["family"] == family]
        if sel:
            occluded = sel[0].get("judge") == "occluded"
            ax.scatter([r["seconds"] for r in sel], [max(r["rms"], floor) for r in sel], color=colour, s=30, zorder=3,
                       marker="s" if occluded else "o",
                       label=f"--occlusion {family} (vs occluded judge)" if occluded else family)
    for r in rows:
        ax.annotate(r["label"], (r["seconds"], max(r["rms"], floor)), fontsize=6, xytext=(3, 3),
                    textcoords="offset points")
    for occluded, style in ((False, "--"), (True, ":")):
        front = sorted((r for r in rows if r["pareto"] and (r.get("judge") == "occluded") == occluded),
                       key=lambda r: r["seconds"])
        if front:
            ax.step([r["seconds"] for r in front], [max(r["rms"], floor) for r in front], where="post", color="k",
                    lw=1, ls=style, label="Pareto front" + (" (occlusion)" if occluded else ""), zorder=2)
    ax.axhline(judge_noise, color="tab:red", lw=0.6, ls=":", label=f"judge's own noise ({judge_noise:.1e})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("seconds (bake + lookup at the vertices, Mitsuba samples, or the occlusion stages)")
    ax.set_ylabel("relative RMS error of E")
    ax.set_title(f"error against run time at {n} vertices (judge: Mitsuba {HIGH_SPP} spp)")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    with output_path(path, tx) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(path)
