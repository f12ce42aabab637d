"""Benchmarks: ``python -m bench.run [--json FILE]``.

Every result is a ratio against a baseline timed in the same process (these machines are
noisy), plus the absolute seconds for the record:

* bake: brute / fft time on quarry_01_1k at 64x32 and 128x64 output (floor: fft >= 100x),
  and at 63x31, whose columns fall between input columns (fft uses window sums there);
  fft is reported cold (first call, kernel spectra built) and warm (kernel memoised,
  as on every later map of the same size in a run or a farm worker);
* end to end: ``ibl-pipeline run`` of McUsd lit by quarry_01_1k, no cache (floor < 5 s),
  against the same run with a warm cache;
* a 16384x8192 float dome: whole-process peak RSS (floor < 3 GB) and seconds;
* render: seconds per 1280x720 frame for McUsd and OpenChessSet, vertex and pixel shading.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "data"


def timed(fn, repeat=3):
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out), out


def bench_bake(results):
    from stages.bake import bake, fft
    from stages.radiance import read_texels

    L = read_texels(SHARED / "hdr/quarry_01_1k.hdr")
    for size in [(64, 32), (128, 64), (63, 31)]:  # 63x31: not commensurate, window-sum columns
        fft._plan.cache_clear()
        t0 = time.perf_counter()
        bake(L, size, "fft")
        cold = time.perf_counter() - t0
        warm, _ = timed(lambda: bake(L, size, "fft"), 9)
        brute, _ = timed(lambda: bake(L, size, "brute"), 1)
        r = {"brute_s": brute, "fft_cold_s": cold, "fft_warm_s": warm,
             "ratio_warm": brute / warm, "ratio_cold": brute / cold}
        results[f"bake_quarry_{size[0]}x{size[1]}"] = r
        print(f"bake quarry_01_1k -> {size[0]}x{size[1]}: brute {brute:.2f} s, fft cold {cold:.3f} s "
              f"({brute / cold:.0f}x), warm {warm:.3f} s ({brute / warm:.0f}x)"
              + ("  [floor 100x]" if size != (63, 31) else "  [no floor: incommensurate width]"))


def bench_end_to_end(results):
    import subprocess

    exe = [sys.executable, "-m", "pipeline.cli", "run", str(SHARED / "usd/McUsd/McUsd.usda"),
           "--env", str(SHARED / "hdr/quarry_01_1k.hdr")]
    with tempfile.TemporaryDirectory() as tmp:
        out = ["-o", str(Path(tmp) / "m.usda")]
        cold, _ = timed(lambda: subprocess.run(exe + out + ["--no-cache"], check=True, capture_output=True, cwd=ROOT), 3)
        subprocess.run(exe + out + ["--cache-dir", tmp], check=True, capture_output=True, cwd=ROOT)
        warm, _ = timed(lambda: subprocess.run(exe + out + ["--cache-dir", tmp], check=True, capture_output=True, cwd=ROOT), 3)
        help_s, _ = timed(lambda: subprocess.run([sys.executable, "-m", "pipeline.cli", "--help"], check=True,
                                                 capture_output=True, cwd=ROOT), 3)
    results["run_mcusd_quarry"] = {"no_cache_s": cold, "cached_s": warm, "ratio_cached": cold / warm,
                                   "help_s": help_s}
    print(f"run McUsd + quarry_01_1k (process, no cache): {cold:.2f} s  [floor < 5 s]; "
          f"with warm cache {warm:.2f} s ({cold / warm:.1f}x faster); --help {help_s:.2f} s")


def bench_huge_map(results):
    """A 16384x8192 float lat-long dome: whole-process peak memory (floor < 3 GB) and time."""
    from samples.make_samples import define_dome, define_mesh, new_stage, uv_sphere, write_huge_sky

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_huge_sky(tmp / "huge.exr")
        stage = new_stage(tmp / "huge.usda")
        define_mesh(stage, "/S", uv_sphere(64, 32))
        define_dome(stage, "/D", "./huge.exr")
        stage.GetRootLayer().Save()
        from pipeline.measure import run_measuring_peak

        t0 = time.perf_counter()
        proc, peak_kb = run_measuring_peak(["run", tmp / "huge.usda", "--no-cache"], ROOT)
        secs = time.perf_counter() - t0
        if proc.returncode:
            raise RuntimeError(proc.stderr)
        peak_gb = peak_kb / 2**20  # VmHWM of the run itself
    results["run_16384x8192_float_dome"] = {"seconds": secs, "peak_rss_gb": peak_gb}
    print(f"run with a 16384x8192 float dome (reduced to 4096x2048 in strips): {secs:.1f} s, "
          f"peak RSS {peak_gb:.2f} GB  [floor < 3 GB]")


def bench_render(results):
    """Render-stage seconds at 1280x720 on this machine's GL (llvmpipe here), per shading mode,
    for McUsd and OpenChessSet lit by quarry_01_1k; the bake comes from a warm cache."""
    import io

    from pipeline.run import RunOptions, run

    scenes = {"McUsd": SHARED / "usd/McUsd/McUsd.usda", "OpenChessSet": SHARED / "usd/OpenChessSet/chess_set.usda"}
    with tempfile.TemporaryDirectory() as tmp:
        for name, path in scenes.items():
            for mode in ("vertex", "pixel"):
                opts = RunOptions(scene=path, env=SHARED / "hdr/quarry_01_1k.hdr", cache_dir=Path(tmp),
                                  render=Path(tmp) / f"{name}_{mode}.png", render_only=True,
                                  render_size=(1280, 720), shading=mode)
                secs = []
                for _ in range(3):
                    res = run(opts, stream=io.StringIO())
                    secs.append(next(r.seconds for r in res.stages if r.name == "render"))
                best = statistics.median(secs)
                results[f"render_{name}_{mode}_1280x720"] = {"seconds": best, "runs": secs}
                print(f"render {name} 1280x720 {mode}: {best:.2f} s per frame (median of 3; context, "
                      f"upload, draw, read back, EXR + PNG)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    args = ap.parse_args(argv)
    if not SHARED.is_dir():
        print("bench needs ../shared/data", file=sys.stderr)
        return 1
    results = {}
    bench_bake(results)
    bench_end_to_end(results)
    bench_huge_map(results)
    bench_render(results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
