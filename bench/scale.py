"""Growth curves: how bake, shade and USD I/O cost grows, and a heavy scene end to end.

Part of ``python -m bench.run`` (``--only scale``). Every number comes with a baseline
timed in the same run:

* bake: fft (exact, cold = kernel spectra built, and warm), SH order 8, and brute (the
  paper's texel sum, where it finishes in seconds) along two slices: input 256x128 ...
  4096x2048 at output 128x64 (brute at 32x16), and output 32x16 ... 512x256 at input
  1024x512 (brute from 256x128). Ratios: brute / method where both ran; fitted
  exponents of time against texel count (log-log least squares) for every method.
* peak memory: numpy-allocated peak (tracemalloc) of each bake and shade call, and the
  whole-process peak RSS of the USD and end-to-end runs;
* shade: normals per second from 1e3 to 1e7, both the float64 reference lookup and the
  compiled float32 kernel every run uses, against a plain numpy copy of the same
  normals (a memory roofline).
* USD: a grid mesh of 1e6 and 4e6 points written as usdc, read by the scene stage, lit
  and written (usdc); against ``numpy.tofile``/``fromfile`` of the same bytes; peak RSS.
* OpenChessSet (payloads, PointInstancers expanded) lit with quarry_01_1k, a whole
  process with no cache, against the same with a warm cache; peak RSS.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import ROOT, SHARED, UnitDome, timed

INPUTS = [(256, 128), (512, 256), (1024, 512), (2048, 1024), (4096, 2048)]
OUTPUTS = [(32, 16), (64, 32), (128, 64), (256, 128), (512, 256)]
BRUTE_BUDGET_S = 5.0  # brute is skipped where its predicted time exceeds this


def _timed(fn, repeat=1) -> float:
    return timed(fn, repeat)[0]


def _peak_mb(fn) -> float:
    """Peak of numpy-allocated memory (MB) during ``fn``, by tracemalloc (numpy reports its
    buffers to it; scipy.fft's internal work arrays are not seen). Run apart from timings."""
    import tracemalloc

    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def _quarry_at(w: int, h: int, base: np.ndarray) -> np.ndarray:
    """quarry_01_1k at (w, h): block means down, texel repeats up (the content of a real map)."""
    H, W = base.shape[:2]
    if w <= W:
        f = W // w
        return base.reshape(h, f, w, f, 3).mean(axis=(1, 3))
    f = w // W
    return np.repeat(np.repeat(base, f, axis=0), f, axis=1)


def exponent(sizes, seconds) -> float:
    """Least-squares slope of log(seconds) against log(texel count).

    >>> round(exponent([(2, 1), (4, 2), (8, 4)], [1.0, 4.0, 16.0]), 6)
    1.0
    """
    n = np.log([w * h for w, h in sizes])
    return float(np.polyfit(n, np.log(seconds), 1)[0])


def bench_bake_growth(results: dict) -> dict:
    from stages.envmap.bake import bake, fft
    from stages.envmap.radiance import read_texels

    base = read_texels(SHARED / "hdr/quarry_01_1k.hdr")
    curves = {}
    slices = [("input", [(s, (128, 64)) for s in INPUTS], [(s, (32, 16)) for s in INPUTS]),
              ("output", [((1024, 512), s) for s in OUTPUTS], [((256, 128), s) for s in OUTPUTS])]
    for axis, cases, brute_cases in slices:
        rows = []
        for size_in, size_out in cases:
            L = _quarry_at(*size_in, base)
            cold = []
            for _ in range(3):  # first touch of the kernel spectra is noisy on this VM: median of 3
                fft._plan.cache_clear()
                cold.append(_timed(lambda: bake(L, size_out, "fft")))
            cold = statistics.median(cold)
            warm = _timed(lambda: bake(L, size_out, "fft"), 3)
            sh = _timed(lambda: bake(L, size_out, "sh", order=8), 1)
            fft._plan.cache_clear()
            peak_fft = _peak_mb(lambda: bake(L, size_out, "fft"))  # cold: with its kernel spectra
            peak_sh = _peak_mb(lambda: bake(L, size_out, "sh", order=8))
            rows.append({"in": size_in, "out": size_out, "fft_cold_s": cold, "fft_warm_s": warm, "sh8_s": sh,
                         "fft_cold_peak_mb": peak_fft, "sh8_peak_mb": peak_sh})
        brute_rows = []
        predicted = None
        for size_in, size_out in brute_cases:
            if predicted is not None and predicted > BRUTE_BUDGET_S:
                break
            L = _quarry_at(*size_in, base)
            secs = _timed(lambda: bake(L, size_out, "brute"))
            # For the same brute slice the fft runs too, so the ratio is at equal sizes.
            fft_s = _timed(lambda: bake(L, size_out, "fft"), 3)
            brute_rows.append({"in": size_in, "out": size_out, "brute_s": secs, "fft_warm_s": fft_s,
                               "ratio_brute_over_fft": secs / fft_s})
            predicted = secs * 4  # every step quadruples the texels of the swept side
        key = "in" if axis == "input" else "out"
        fit = {"fft_cold": exponent([r[key] for r in rows], [r["fft_cold_s"] for r in rows]),
               "fft_warm": exponent([r[key] for r in rows], [r["fft_warm_s"] for r in rows]),
               "sh8": exponent([r[key] for r in rows], [r["sh8_s"] for r in rows])}
        if len(brute_rows) >= 2:
            fit["brute"] = exponent([r[key] for r in brute_rows], [r["brute_s"] for r in brute_rows])
        curves[axis] = {"rows": rows, "brute": brute_rows, "exponents": fit}
        print(f"bake growth over {axis} size: time ~ texels^" + ", ".join(f"{k} {v:.2f}" for k, v in fit.items()))
        for r in rows:
            print(f"  {r['in'][0]}x{r['in'][1]} -> {r['out'][0]}x{r['out'][1]}: fft {r['fft_cold_s']:.3f} s cold, "
                  f"{r['fft_warm_s']:.3f} s warm ({r['fft_cold_s'] / r['fft_warm_s']:.1f}x), sh8 {r['sh8_s']:.3f} s; "
                  f"peak {r['fft_cold_peak_mb']:.0f} / {r['sh8_peak_mb']:.0f} MB (the map: "
                  f"{r['in'][0] * r['in'][1] * 24 / 2**20:.0f} MB)")
        for r in brute_rows:
            print(f"  brute {r['in'][0]}x{r['in'][1]} -> {r['out'][0]}x{r['out'][1]}: {r['brute_s']:.2f} s = "
                  f"{r['ratio_brute_over_fft']:.0f}x fft warm")
    floor = next(r for r in curves["input"]["rows"] if r["in"] == (1024, 512))
    print(f"  floor: exact bake 1024x512 -> 128x64 in {floor['fft_cold_s']:.3f} s cold, "
          f"{floor['fft_warm_s']:.3f} s warm [floor <= 0.2 s]")
    results["bake_growth"] = curves
    return curves


def _mesh(n: int, rng):
    from stages.usd.scene import MeshData

    N = rng.normal(size=(n, 3))
    return MeshData(path="/m", geometry_key="/m", face_counts=np.array([3]), face_indices=np.array([0, 1, 2]),
                    n_points=n, normals_interpolation="vertex", normal_indices=None, normals_source="bench",
                    times=[None], local_normals=[N], l2w=[np.eye(4)])


def bench_shade(results: dict) -> list:
    from stages.envmap.bake import bake
    from stages.envmap.radiance import read_texels
    from stages.lighting.shade import shade_mesh

    rng = np.random.default_rng(0)
    dmap = bake(read_texels(SHARED / "hdr/quarry_01_1k.hdr"), (256, 128), "fft")
    rows = []
    for n in (10**3, 10**4, 10**5, 10**6, 10**7):
        m = _mesh(n, rng)
        row = {"normals": n, "copy_s": _timed(lambda: m.local_normals[0].copy(), 3)}
        for path, reference in (("numpy", True), ("compiled", False)):
            first = _timed(lambda: shade_mesh(m, [UnitDome], [dmap], reference=reference))
            secs = _timed(lambda: shade_mesh(m, [UnitDome], [dmap], reference=reference), 3)
            row[path] = {"seconds": secs, "first_call_s": first, "per_second": n / secs,
                         "ratio_to_copy": secs / row["copy_s"],
                         "peak_mb": _peak_mb(lambda: shade_mesh(m, [UnitDome], [dmap], reference=reference))}
        rows.append(row)
        c, p = row["compiled"], row["numpy"]
        print(f"shade {n:>8} normals: compiled kernel {c['per_second'] / 1e6:5.1f} M/s ({c['ratio_to_copy']:5.1f}x a "
              f"numpy copy of the normals, peak {c['peak_mb']:.0f} MB), float64 reference {p['per_second'] / 1e6:4.1f} "
              f"M/s ({p['ratio_to_copy']:5.0f}x, peak {p['peak_mb']:.0f} MB)")
    results["shade"] = rows
    return rows


def _grid_mesh_usdc(path: Path, n_side: int) -> int:
    """A flat grid of n_side² points with vertex normals, as usdc; returns the point count."""
    from pxr import Usd, UsdGeom, Vt

    xs = np.linspace(-1, 1, n_side, dtype=np.float32)
    X, Y = np.meshgrid(xs, xs)
    pts = np.stack([X.ravel(), Y.ravel(), 0.1 * np.sin(4 * X.ravel())], axis=1).astype(np.float32)
    i = np.arange(n_side - 1)
    a = (i[:, None] * n_side + i[None, :]).ravel()
    quads = np.stack([a, a + 1, a + n_side + 1, a + n_side], axis=1).ravel().astype(np.int32)
    nrm = np.tile(np.array([0, 0, 1], np.float32), (len(pts), 1))
    st = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(st, "Y")
    mesh = UsdGeom.Mesh.Define(st, "/Grid")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(quads) // 4, 4, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(quads))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(nrm))
    mesh.SetNormalsInterpolation("vertex")
    mesh.CreateSubdivisionSchemeAttr("none")
    st.Save()
    return len(pts)


def _process(args, cwd) -> tuple[float, float, dict]:
    """Seconds, peak RSS (GB, the child's VmHWM) and the stage seconds of one ``ibl-pipeline``
    process (parsed from its stage lines)."""
    import re

    from pipeline.measure import run_measuring_peak

    t0 = time.perf_counter()
    proc, peak_kb = run_measuring_peak([str(a) for a in args], cwd)
    secs = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr)
    stages = {m.group(1): float(m.group(2))
              for m in re.finditer(r"^\[(\w+)\s*\]\s+(?:ran|cached)\s+([\d.]+) s", proc.stderr, re.M)}
    return secs, peak_kb / 2**20, stages


def bench_usd(results: dict) -> list:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for side in (1000, 2000):
            scene = tmp / f"grid{side}.usdc"
            n = _grid_mesh_usdc(scene, side)
            nbytes = scene.stat().st_size
            out = tmp / f"grid{side}.ibl.usdc"
            args = ["run", scene, "--env", SHARED / "hdr/quarry_01_1k.hdr", "-o", out, "--cache-dir", tmp / "cache",
                    "--method", "fft"]
            _process(args, ROOT)
            secs, peak, st = _process(args, ROOT)  # warm cache: read, shade, write
            out_mb = out.stat().st_size / 2**20
            raw = np.random.default_rng(0).random(nbytes // 8)
            write_raw = _timed(lambda: raw.tofile(tmp / "raw.bin"), 3)
            read_raw = _timed(lambda: np.fromfile(tmp / "raw.bin"), 3)
            rows.append({"points": n, "usdc_mb": nbytes / 2**20, "out_mb": out_mb, "process_s": secs,
                         "read_s": st["scene"], "shade_s": st["shade"], "write_s": st["write"], "peak_rss_gb": peak,
                         "read_mb_per_s": nbytes / 2**20 / st["scene"], "write_mb_per_s": out_mb / st["write"],
                         "ratio_read_to_fromfile": st["scene"] / read_raw, "ratio_write_to_tofile": st["write"] / write_raw})
            print(f"usdc grid of {n / 1e6:.0f}M points: read {st['scene']:.2f} s ({nbytes / 2**20 / st['scene']:.0f} MB/s, "
                  f"{st['scene'] / read_raw:.0f}x numpy fromfile), shade {st['shade']:.2f} s, write {st['write']:.2f} s "
                  f"({out_mb / st['write']:.0f} MB/s, {st['write'] / write_raw:.0f}x numpy tofile); process {secs:.2f} s, "
                  f"peak RSS {peak:.2f} GB")
    results["usd_io"] = rows
    return rows


def bench_chess(results: dict) -> dict:
    scene = SHARED / "usd/OpenChessSet/chess_set.usda"
    with tempfile.TemporaryDirectory() as tmp:
        args = ["run", scene, "--env", SHARED / "hdr/quarry_01_1k.hdr", "--expand-instancers", "-o",
                Path(tmp) / "chess.ibl.usd"]  # the default output: usdc
        cold, peak, stages = _process(args + ["--no-cache"], ROOT)
        _process(args + ["--cache-dir", Path(tmp) / "c"], ROOT)
        warm, peak_warm, _ = _process(args + ["--cache-dir", Path(tmp) / "c"], ROOT)
    r = {"seconds": cold, "peak_rss_gb": peak, "stages_s": stages, "cached_seconds": warm,
         "cached_peak_rss_gb": peak_warm, "ratio_to_cached": cold / warm}
    results["run_openchessset_quarry"] = r
    print(f"run OpenChessSet (49 meshes, 714k normals, instancers expanded) + quarry, default usdc output, "
          f"no cache: {cold:.2f} s, "
          f"peak RSS {peak:.2f} GB  [floor <= 20 s]; {cold / warm:.2f}x the warm-cache run ({warm:.2f} s); "
          "stages " + ", ".join(f"{k} {v:.2f} s" for k, v in stages.items()))
    return r


def plot(path: Path, results: dict) -> Path:
    """bake growth (two slices), shade throughput and the USD rows in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stages.common.atomic import atomic_path

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), dpi=100)
    for ax, axis in zip(axes[:2], ("input", "output")):
        c = results["bake_growth"][axis]
        key = "in" if axis == "input" else "out"
        x = [r[key][0] * r[key][1] for r in c["rows"]]
        e = c["exponents"]
        ax.loglog(x, [r["fft_cold_s"] for r in c["rows"]], "o-", label=f"fft cold (^{e['fft_cold']:.2f})")
        ax.loglog(x, [r["fft_warm_s"] for r in c["rows"]], "o--", label=f"fft warm (^{e['fft_warm']:.2f})")
        ax.loglog(x, [r["sh8_s"] for r in c["rows"]], "s-", label=f"SH 8 (^{e['sh8']:.2f})")
        if c["brute"]:
            xb = [r[key][0] * r[key][1] for r in c["brute"]]
            ax.loglog(xb, [r["brute_s"] for r in c["brute"]], "^-", color="gray",
                      label=f"brute (^{e.get('brute', float('nan')):.2f})")
        fixed = c["rows"][0]["out" if axis == "input" else "in"]
        ax.set_xlabel(f"{axis} texels")
        ax.set_ylabel("seconds")
        ax.set_title(f"bake vs {axis} size (other side {fixed[0]}x{fixed[1]}; brute at a smaller one)", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    s = results["shade"]
    ax = axes[2]
    ax.loglog([r["normals"] for r in s], [r["compiled"]["per_second"] for r in s], "o-", label="shade, compiled kernel")
    ax.loglog([r["normals"] for r in s], [r["numpy"]["per_second"] for r in s], "s-", label="shade, float64 reference")
    ax.loglog([r["normals"] for r in s], [r["normals"] / r["copy_s"] for r in s], "k--",
              label="numpy copy of the normals")
    ax.axhline(20e6, color="tab:red", lw=0.8, ls=":", label="floor 20 M/s")
    ax.set_xlabel("normals per mesh")
    ax.set_ylabel("per second")
    ax.set_title("shade throughput (a run uses the compiled kernel)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(path)
