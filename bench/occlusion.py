"""Occlusion benchmarks (``python -m bench.run --only occlusion``).

* OpenChessSet, instancers expanded, ``--occlusion transfer`` at the default rays and
  order, in a fresh process: seconds (floor <= 60 s), peak RSS (floor <= 4 GB), rays/s,
  and the same scene relit by another HDR with the cache warm: the second run's tracing
  (visibility + shadows seconds) against the first's (floor <= 10%).
* The same OpenChessSet run (bounces: auto, the default of transfer) against the same run
  with ``--bounces 0`` and no cache, each twice: the ratio of the best seconds of each
  (target <= 1.3), peak RSS (target
  <= 3 GB), and the bounce iterations' time against the tracing (target <= 10%).
* Throughput: the visibility stage's rays/s with its hit records against raw embreex
  closest-hit queries on the same rays, on one and two threads (target >= 85%).
* Growth with the receiver count: a sphere on a floor tessellated from 10k to 640k
  vertices, visibility seconds and rays/s, with the fitted exponent.
"""

from __future__ import annotations

import re
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import ROOT, SHARED


def _stage_seconds(stderr: str) -> dict:
    out = {}
    for line in stderr.splitlines():
        m = re.match(r"\[(\w+)\s*\]\s+(ran|cached)\s+([\d.]+) s", line)
        if m:
            out[m.group(1)] = float(m.group(3))
    return out


def _traced(stderr: str) -> float:
    """Millions of rays the stage lines say were traced (visibility + shadows)."""
    total = 0.0
    for pattern in (r"([\d.]+)M rays traced", r"([\d.]+)M shadow rays"):
        total += sum(float(x) for x in re.findall(pattern, stderr))
    return total


def bench_chess(results):
    from pipeline.measure import run_measuring_peak

    scene = SHARED / "usd/OpenChessSet/chess_set.usda"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        args = ["run", scene, "--expand-instancers", "--occlusion", "transfer", "--cache-dir", tmp / "cache"]
        t0 = time.perf_counter()
        first, peak_kb = run_measuring_peak(args + ["--env", SHARED / "hdr/quarry_01_1k.hdr", "-o", tmp / "a.usd"],
                                            ROOT)
        first_s = time.perf_counter() - t0
        if first.returncode:
            raise RuntimeError(first.stderr)
        t0 = time.perf_counter()
        second, _ = run_measuring_peak(args + ["--env", SHARED / "hdr/venice_sunset_1k.hdr", "-o", tmp / "b.usd"],
                                       ROOT)
        second_s = time.perf_counter() - t0
        if second.returncode:
            raise RuntimeError(second.stderr)
        t0 = time.perf_counter()  # the baseline: the same run without bounces, no cache
        direct, direct_kb = run_measuring_peak(args[:-1] + [tmp / "cache0", "--bounces", "0", "--env",
                                                            SHARED / "hdr/quarry_01_1k.hdr", "-o", tmp / "c.usd"], ROOT)
        direct_s = time.perf_counter() - t0
        if direct.returncode:
            raise RuntimeError(direct.stderr)
        # each of the pair once more, cold (this VM's speed drifts by a third within minutes):
        # the ratio is of the best of two
        again = {}
        for name, extra in (("bounces", []), ("direct", ["--bounces", "0"])):
            t0 = time.perf_counter()
            proc, _ = run_measuring_peak(args[:-1] + [tmp / f"cache_{name}"] + extra + [
                "--env", SHARED / "hdr/quarry_01_1k.hdr", "-o", tmp / f"{name}.usd"], ROOT)
            again[name] = time.perf_counter() - t0
            if proc.returncode:
                raise RuntimeError(proc.stderr)
    s1, s2, s0 = _stage_seconds(first.stderr), _stage_seconds(second.stderr), _stage_seconds(direct.stderr)
    trace1 = s1.get("visibility", 0) + s1.get("shadows", 0)
    trace2 = s2.get("visibility", 0) + s2.get("shadows", 0)
    rays = _traced(first.stderr) * 1e6
    row = {"seconds": first_s, "peak_rss_gb": peak_kb / 2**20, "stages": s1, "rays": rays,
           "rays_per_second": rays / max(trace1, 1e-9), "relit_seconds": second_s, "relit_stages": s2,
           "relit_tracing_ratio": trace2 / max(trace1, 1e-9)}
    results["occlusion_chess_transfer"] = row
    bounce_s = s1.get("shade", 0) - s0.get("shade", 0)
    best_b, best_d = min(first_s, again["bounces"]), min(direct_s, again["direct"])
    row.update(direct_seconds=direct_s, direct_peak_rss_gb=direct_kb / 2**20, bounce_seconds=bounce_s,
               ratio_to_direct=best_b / best_d, bounces_share_of_tracing=bounce_s / max(trace1, 1e-9),
               pairs=[[first_s, direct_s], [again["bounces"], again["direct"]]])
    note = next((ln for ln in first.stdout.splitlines() if "bounce(s) of light" in ln), "")
    print(f"occlusion: OpenChessSet bounces (auto) against the same run with --bounces 0 (no cache), best of two each: "
          f"{best_b:.1f} s / {best_d:.1f} s = {best_b / best_d:.2f}x [target <= 1.3x] (the pairs: {first_s:.1f} / "
          f"{direct_s:.1f} s, {again['bounces']:.1f} / {again['direct']:.1f} s), peak RSS {row['peak_rss_gb']:.2f} / "
          f"{row['direct_peak_rss_gb']:.2f} GB [target <= 3 GB]; the bounces (shade's extra time) {bounce_s:.2f} s = "
          f"{100 * row['bounces_share_of_tracing']:.1f}% of the tracing [target <= 10%]; {note.strip()}")
    print(f"occlusion: OpenChessSet + quarry, instancers expanded, transfer (128 rays, SH 8), fresh process: "
          f"{first_s:.1f} s [floor <= 60 s], peak RSS {row['peak_rss_gb']:.2f} GB [floor <= 4 GB]; "
          f"{rays / 1e6:.0f}M rays at {row['rays_per_second'] / 1e6:.1f}M rays/s (visibility {s1.get('visibility', 0):.1f} s, "
          f"shadows {s1.get('shadows', 0):.1f} s)")
    print(f"occlusion: relit with venice_sunset_1k (cache warm): {second_s:.1f} s; tracing {trace2:.2f} s = "
          f"{100 * row['relit_tracing_ratio']:.1f}% of the first run's {trace1:.1f} s [floor <= 10%]")


def bench_growth(results):
    import io

    from pipeline.run import RunOptions, run
    from samples.make_samples import define_dome, define_mesh, new_stage, uv_sphere

    rows = []
    for n_lon in (50, 100, 200, 400, 800):  # the first warms the compiled kernels up, and is dropped
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            stage = new_stage(tmp / "s.usda", "Y")
            define_mesh(stage, "/Ball", uv_sphere(n_lon, n_lon // 2))
            s = 4.0
            floor = (np.array([[-s, -1, -s], [s, -1, -s], [s, -1, s], [-s, -1, s]]), np.array([4]),
                     np.array([0, 3, 2, 1]), np.tile([0, 1.0, 0], (4, 1)))
            define_mesh(stage, "/Floor", floor)
            define_dome(stage, "/Dome", None)
            stage.GetRootLayer().Save()
            res = run(RunOptions(scene=tmp / "s.usda", out=tmp / "o.usda", cache_dir=None, occlusion="transfer"),
                      stream=io.StringIO())
            vis = next(r for r in res.stages if r.name == "visibility")
            receivers = sum(len(m.local_normals[0]) for m in res["scene"].meshes)
            rows.append({"receivers": receivers, "visibility_s": vis.seconds,
                         "rays_per_second": res["visibility"].traced / vis.seconds})
    rows = rows[1:]
    x = np.log([r["receivers"] for r in rows])
    y = np.log([r["visibility_s"] for r in rows])
    exponent = float(np.polyfit(x, y, 1)[0])
    results["occlusion_growth"] = {"rows": rows, "exponent": exponent}
    for r in rows:
        print(f"occlusion growth: {r['receivers']:>7} receivers: visibility {r['visibility_s']:.2f} s, "
              f"{r['rays_per_second'] / 1e6:.1f}M rays/s")
    print(f"occlusion growth: seconds ~ receivers^{exponent:.2f}")


def bench_throughput(results):
    """The visibility stage's rays/s with its hit records (closest hits, the bounce gather,
    the transfer's accumulation) against raw embreex closest-hit queries on the same rays
    (OpenChessSet's first six meshes as receivers, the whole set as occluders), on one and
    two threads (target: the stage >= 85% of raw on two); and the compiled caller's raw
    closest hits (``embree_trace``) beside embreex's."""
    from stages.geometry import rays
    from stages.geometry.mesh import per_position
    from stages.kernels import rays as rays_kernel
    from stages.lighting import bounce
    from stages.lighting.visibility import trace_meshes
    from stages.usd.scene import read_scene

    scene = read_scene(SHARED / "usd/OpenChessSet/chess_set.usda", expand_instancers=True)
    meshes = [per_position(m) for m in scene.meshes]
    verts, tris = rays.world_triangles(meshes, lambda m: 0)
    topo = bounce.topology(meshes)
    tn, spacing = bounce.triangle_frames(verts, tris, topo, bounce.world_element_normals(meshes, lambda m: 0))
    K, row = 128, {}
    receivers = meshes[:6]
    # the corners none buried, as most of this set's are: the contact scan runs over every ray, masking none
    everyone = [rays.receivers(m, 0) for m in meshes]
    P_all, N_all = (np.concatenate([r[i] for r in everyone]) for i in (0, 1))
    O, D = [], []
    for m in receivers:
        P, N, G, ok = rays.receivers(m, 0)
        idx = np.nonzero(ok)[0]
        u0, v0 = rays.lattice(K)
        o, d = rays_kernel.make_rays(P[idx], N[idx], G[idx], 1e-5 * np.ones(len(idx)), idx, u0, v0, rays.R2)
        O.append(o)
        D.append(d)
    O, D = np.concatenate(O), np.concatenate(D)
    for threads in (1, 2):
        raw_occl = rays.Occluders(verts, tris, native=False)
        occl = rays.Occluders(verts, tris)
        occl.threads = raw_occl.threads = threads
        gather = (topo, tn, np.ones(topo.corners, np.uint8), bounce.Contacts(spacing, P_all, N_all, occl.epsilon(P_all)))
        t0 = time.perf_counter()
        rays.closest(raw_occl, O, D)
        raw = len(O) / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        rays.closest(occl, O, D)
        native = len(O) / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        trace_meshes(occl, receivers, [0] * len(receivers), K, 8, gather)  # as the stage traces them: one pool
        stage = len(O) / (time.perf_counter() - t0)
        row[threads] = {"raw_rays_per_second": raw, "native_rays_per_second": native, "stage_rays_per_second": stage,
                        "share": stage / raw, "engine": "native" if occl.native else "embreex"}
    results["visibility_throughput"] = {"rays": len(O), **{f"threads_{k}": v for k, v in row.items()}}
    print(f"visibility throughput, OpenChessSet ({len(O) / 1e6:.0f}M rays, closest hits + bounce gather + SH 8): "
          + "; ".join(f"{k} thread(s): stage {v['stage_rays_per_second'] / 1e6:.2f}M/s = {100 * v['share']:.0f}% of raw "
                      f"embreex {v['raw_rays_per_second'] / 1e6:.2f}M/s (the compiled caller's raw "
                      f"{v['native_rays_per_second'] / 1e6:.2f}M/s)" for k, v in row.items())
          + " [target >= 85% on 2 threads]")
