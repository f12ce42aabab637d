"""Specular benchmarks (``python -m bench.run --only specular``).

* The ladder of quarry_01_1k (1024x512): all seven prefiltered levels, exact texel sums,
  in fresh processes (median of three; floor <= 1 s), against reading the HDR in the same
  process; peak memory of the work arrays (tracemalloc) in one of them.
* A 1280x720 pixel frame with the materials' specular lobes against the same frame
  diffuse only, in one GL context (floor: <= 2x), for the sphere sample and OpenChessSet.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time

from bench.common import ROOT, SHARED, timed

_LADDER = """
import json, sys, time, tracemalloc
t0 = time.perf_counter()
from stages.envmap.radiance import read_texels
from stages.envmap import ladder as sm
L = read_texels(sys.argv[1])
t1 = time.perf_counter()
if sys.argv[2] == "mem":
    tracemalloc.start()
sm.build_ladder(L)
t2 = time.perf_counter()
peak = tracemalloc.get_traced_memory()[1] if sys.argv[2] == "mem" else 0
print(json.dumps({"read_s": t1 - t0, "ladder_s": t2 - t1, "peak_mb": peak / 2**20}))
"""


def bench_ladder(results, repeats: int = 3):
    hdr = SHARED / "hdr/quarry_01_1k.hdr"
    runs = []
    for k in range(repeats + 1):
        out = subprocess.run([sys.executable, "-c", _LADDER, str(hdr), "mem" if k == repeats else "time"], cwd=ROOT,
                             capture_output=True, text=True, check=True)
        runs.append(json.loads(out.stdout))
    timed_runs = runs[:repeats]
    r = {"ladder_s": statistics.median(x["ladder_s"] for x in timed_runs),
         "read_s": statistics.median(x["read_s"] for x in timed_runs),
         "runs": [x["ladder_s"] for x in timed_runs], "peak_mb": runs[-1]["peak_mb"]}
    r["ratio_to_read"] = r["ladder_s"] / r["read_s"]
    results["specular_ladder"] = r
    print(f"specular ladder quarry_01_1k 1024x512 -> 7 levels: {r['ladder_s']:.2f} s fresh (runs "
          f"{', '.join(f'{x:.2f}' for x in r['runs'])}; {r['ratio_to_read']:.1f}x reading the HDR with imports), "
          f"peak {r['peak_mb']:.0f} MB traced  [floor <= 1 s]")
    return r


def bench_frames(results):
    import io

    from pipeline.run import RunOptions, run
    from stages.gl.camera import frame_bounds, scene_bounds, scene_camera
    from stages.gl.render import Renderer

    quarry = SHARED / "hdr/quarry_01_1k.hdr"
    scenes = {"spheres": (ROOT / "samples/spheres.usda", False),
              "OpenChessSet": (SHARED / "usd/OpenChessSet/chess_set.usda", True)}
    for name, (path, expand) in scenes.items():
        res = run(RunOptions(scene=path, env=quarry, shading="pixel", expand_instancers=expand, cache_dir=None,
                             wants=frozenset({"vertex_values", "specular_maps"})), stream=io.StringIO())
        scene, shadings, mats = res["scene"], res["vertex_values"], res["materials"]
        if name == "spheres":
            camera = scene_camera(scene, None, 1280 / 720, (None,))[0](None)
        else:
            camera = frame_bounds(*scene_bounds(scene.meshes), 1280 / 720, scene.up_axis)
        row = {}
        for mode, spec in (("diffuse", None), ("specular", res["specular_maps"])):
            with Renderer((1280, 720), res["radiance"], res["diffuse_maps"].by_dome, "pixel", res.options.color_space,
                          spec) as r:
                t0 = time.perf_counter()
                r.frame(scene.meshes, shadings, camera, mats)
                first = time.perf_counter() - t0
                steady, runs = timed(lambda: r.frame(scene.meshes, shadings, camera, mats), repeat=5)
            row[mode] = {"seconds": steady, "first_frame_seconds": first, "runs": runs}
        row["ratio"] = row["specular"]["seconds"] / row["diffuse"]["seconds"]
        results[f"specular_frame_{name}_1280x720"] = row
        print(f"pixel frame 1280x720 {name}: specular {row['specular']['seconds'] * 1e3:.0f} ms, diffuse only "
              f"{row['diffuse']['seconds'] * 1e3:.0f} ms = {row['ratio']:.2f}x (first frames "
              f"{row['specular']['first_frame_seconds']:.2f} / {row['diffuse']['first_frame_seconds']:.2f} s)"
              "  [floor <= 2x]")
