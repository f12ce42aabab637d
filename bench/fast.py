"""Fast by default (``python -m bench.run --only fast``): what a fresh process pays.

Every figure is a ratio against a baseline timed in the same run (these machines are
noisy; the absolute seconds are printed for the record):

* the exact bake of quarry_01_1k (1024x512 -> 256x128) in fresh processes, against the
  time the same process took to read the HDR once its libraries were imported (target:
  bake <= read), and against the read with its imports;
* the exact bake into a map twice as wide as the dome's (the complex closed form) against
  the window sums those columns took before;
* the default ``auto`` against the exact ``fft`` on every shared HDR at 256x128, in one
  process (target: never slower, never outside the 0.5% tolerance), and auto's
  predicted exact-bake time against the measured one;
* the shade stage's work on a 4M-vertex grid without authored normals (smooth normals
  from the faces, then E and Lo), against a numpy copy of the normals in and the two
  float3 primvars out (target: <= 5x);
* whole processes with the default output (``<stem>.ibl.usd``, usdc) and a warm cache:
  McUsd and OpenChessSet with its instancers expanded, against a process that only
  imports numpy and USD (the floor no run can go under), with the stage seconds.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import ROOT, SHARED, UnitDome, timed

_FRESH_BAKE = """
import json, sys, time
t0 = time.perf_counter()
from stages.envmap.radiance import read_texels
import OpenImageIO
t_imported = time.perf_counter()
L = read_texels(sys.argv[1])
t1 = time.perf_counter()
from stages.envmap.bake import bake
D = bake(L, (256, 128), sys.argv[2])
t2 = time.perf_counter()
print(json.dumps({"read_s": t1 - t0, "bare_read_s": t1 - t_imported, "bake_s": t2 - t1,
                  "chosen": D.info.get("chosen", sys.argv[2])}))
"""


def _fresh(code: str, *args) -> dict:
    out = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@contextlib.contextmanager
def _bytecode_cached():
    """Child processes as users run them: with ``__pycache__`` (``PYTHONDONTWRITEBYTECODE``,
    set on the bench machines, makes every process recompile the project: ~0.12 s)."""
    saved = os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
    try:
        subprocess.run([sys.executable, "-c", "import pipeline.cli, stages.envmap.bake, stages.usd.scene"], cwd=ROOT, check=True)
        yield
    finally:
        if saved is not None:
            os.environ["PYTHONDONTWRITEBYTECODE"] = saved


def bench_fresh_bake(results: dict, repeat: int = 5) -> dict:
    hdr = SHARED / "hdr/quarry_01_1k.hdr"
    row = {}
    for method in ("fft", "auto"):
        with _bytecode_cached():
            runs = [_fresh(_FRESH_BAKE, hdr, method) for _ in range(repeat)]
        read = statistics.median(r["read_s"] for r in runs)
        bare = statistics.median(r["bare_read_s"] for r in runs)
        bake = statistics.median(r["bake_s"] for r in runs)
        row[method] = {"read_s": read, "bare_read_s": bare, "bake_s": bake, "ratio_bake_to_read": bake / read,
                       "ratio_bake_to_bare_read": bake / bare, "chosen": runs[0]["chosen"]}
        print(f"fresh process, {method} quarry_01_1k 1024x512 -> 256x128: bake {bake:.3f} s = {bake / bare:.2f}x "
              f"the read of the HDR ({bare:.3f} s, its libraries imported) [target <= 1], {bake / read:.2f}x the "
              f"read with its imports ({read:.3f} s)" + (f" (chose {runs[0]['chosen']})" if method == "auto" else ""))
    results["fresh_bake"] = row
    return row


def bench_auto(results: dict) -> list:
    from stages.envmap.bake import auto, bake
    from stages.envmap.radiance import read_texels

    rows = []
    for hdr in sorted((SHARED / "hdr").glob("*.hdr")):
        L = read_texels(hdr)
        bake(L, (256, 128), "fft")  # first touch of this size in the process
        runs = {"auto": [], "fft": []}
        for _ in range(9):  # interleaved, so that a noisy moment costs both alike (bakes of a few ms)
            for method in runs:
                runs[method].append(timed(lambda L=L, m=method: bake(L, (256, 128), m), 1)[0])
        t_auto, t_fft = statistics.median(runs["auto"]), statistics.median(runs["fft"])
        D, X = bake(L, (256, 128), "auto"), bake(L, (256, 128), "fft")
        err = float((np.abs(D.E - X.E).max(axis=(0, 1)) / X.E.max(axis=(0, 1))).max())
        predicted = auto.predicted_seconds(*L.shape[:2], 256, 128)["fft"]
        rows.append({"hdr": hdr.stem, "size": [L.shape[1], L.shape[0]], "auto_s": t_auto, "fft_s": t_fft,
                     "ratio_auto_to_fft": t_auto / t_fft, "max_error": err, "chosen": D.info["chosen"],
                     "predicted_fft_s": predicted})
        print(f"auto {hdr.stem:18s} {L.shape[1]}x{L.shape[0]}: {t_auto * 1e3:5.0f} ms vs fft {t_fft * 1e3:5.0f} ms "
              f"= {t_auto / t_fft:.2f}x [target <= 1], chose {D.info['chosen']}, max error {err:.2%} "
              f"[<= 0.50%], fft predicted {predicted * 1e3:.0f} ms")
    results["auto_vs_fft"] = rows
    return rows


def bench_upsampled(results: dict) -> dict:
    """The exact bake of a map twice as wide as the dome's (every output column a quarter
    texel off the input grid: the complex closed form), against the window sums the same
    columns took before, in one process: ennis 256x128 -> 512x256."""
    from stages.envmap.bake import bake
    from stages.envmap.radiance import read_texels

    L = read_texels(SHARED / "hdr/ennis.hdr")
    size = (2 * L.shape[1], 2 * L.shape[0])
    D = bake(L, size, "fft")
    t_fft, _ = timed(lambda: bake(L, size, "fft"), 3)
    t0 = time.perf_counter()
    X = bake(L, size, "window")
    t_win = time.perf_counter() - t0
    err = float(np.abs(D.E - X.E).max() / X.E.max())
    row = {"size": list(size), "fft_s": t_fft, "window_s": t_win, "speedup": t_win / t_fft, "max_difference": err}
    print(f"exact bake, ennis {L.shape[1]}x{L.shape[0]} -> {size[0]}x{size[1]} (2x wider): fft {t_fft:.3f} s, "
          f"window sums {t_win:.2f} s = {t_win / t_fft:.0f}x faster, equal to {err:.0e}")
    results["upsampled_bake"] = row
    return row


def bench_shade(results: dict, side: int = 2048) -> dict:
    """A flat side x side grid of quads (4.2M points at 2048) without authored normals."""
    from stages.envmap.bake import bake
    from stages.envmap.radiance import read_texels
    from stages.geometry.mesh import smooth_normals
    from stages.lighting.shade import shade_mesh
    from stages.usd.scene import MeshData

    dmap = bake(read_texels(SHARED / "hdr/quarry_01_1k.hdr"), (256, 128), "fft")
    u, v = np.meshgrid(np.linspace(0, 1, side), np.linspace(0, 1, side))
    pts = np.stack([u.ravel(), 0.05 * np.sin(8 * u.ravel()) * np.cos(8 * v.ravel()), v.ravel()], axis=1)
    q = (np.arange(side - 1)[None, :] + side * np.arange(side - 1)[:, None]).ravel()
    indices = np.stack([q, q + side, q + side + 1, q + 1], axis=1).ravel()
    counts = np.full(len(q), 4)
    n = len(pts)

    def work():
        N = smooth_normals(pts, counts, indices)
        m = MeshData(path="/grid", geometry_key="/grid", face_counts=counts, face_indices=indices, n_points=n,
                     normals_interpolation="vertex", normal_indices=None, normals_source="computed",
                     times=[None], local_normals=[N], l2w=[np.eye(4)])
        return shade_mesh(m, [UnitDome], [dmap])

    def copy_floor():
        c = pts.copy()
        a = np.empty((n, 3), np.float32)
        b = np.empty((n, 3), np.float32)
        a[:] = c
        b[:] = c
        return a, b

    work()
    t_work, _ = timed(work, 3)
    t_copy, _ = timed(copy_floor, 5)
    normals_s, _ = timed(lambda: smooth_normals(pts, counts, indices), 3)
    row = {"points": n, "shade_with_normals_s": t_work, "smooth_normals_s": normals_s, "copy_floor_s": t_copy,
           "ratio_to_copy": t_work / t_copy}
    print(f"shade {n / 1e6:.1f}M-point grid without normals: {t_work:.3f} s ({normals_s:.3f} s of it smooth "
          f"normals) = {t_work / t_copy:.1f}x the copy floor ({t_copy:.3f} s) [target <= 5x]")
    results["shade_4m"] = row
    return row


def bench_processes(results: dict, repeat: int = 5) -> list:
    with _bytecode_cached():
        return _bench_processes(results, repeat)


def _bench_processes(results: dict, repeat: int) -> list:
    from bench.scale import _process  # seconds, peak RSS, stage seconds of one ibl-pipeline process

    floor_code = "import numpy; from pxr import Usd, UsdGeom, UsdShade, UsdLux, Sdf"
    floor, _ = timed(lambda: subprocess.run([sys.executable, "-c", floor_code], check=True), repeat)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = [("McUsd", SHARED / "usd/McUsd/McUsd.usda", [], 0.6),
                 ("OpenChessSet --expand-instancers", SHARED / "usd/OpenChessSet/chess_set.usda",
                  ["--expand-instancers"], 1.5)]
        for name, scene, extra, target in cases:
            args = ["run", scene, "--env", SHARED / "hdr/quarry_01_1k.hdr", *extra,
                    "-o", Path(tmp) / (scene.stem + ".ibl.usd"), "--cache-dir", Path(tmp) / "cache"]
            _process(args, ROOT)  # the cache warm, as on every later run of a pipeline
            runs = [_process(args, ROOT) for _ in range(repeat)]
            secs = statistics.median(r[0] for r in runs)
            stages = {k: statistics.median(r[2].get(k, 0.0) for r in runs) for k in runs[0][2]}
            rows.append({"scene": name, "process_s": secs, "import_floor_s": floor, "ratio_to_floor": secs / floor,
                         "target_s": target, "stages_s": stages})
            print(f"process {name}: {secs:.2f} s [target {target} s] = {secs / floor:.1f}x a process that only "
                  f"imports numpy and USD ({floor:.2f} s); stages " +
                  ", ".join(f"{k} {v:.2f}" for k, v in stages.items() if v >= 0.005))
    results["processes"] = rows
    return rows
