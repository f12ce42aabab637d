"""Benchmarks: ``python -m bench.run [--json FILE]``.

Every result is a ratio against a baseline timed in the same process (these machines are
noisy), plus the absolute seconds for the record:

* bake: brute / fft time on quarry_01_1k at 64x32 and 128x64 output (floor: fft >= 100x),
  and at 63x31, whose columns fall between input columns (fft uses window sums there);
  fft is reported cold (first call in the process) and warm (as on every later map
  of the same size in a run or a farm worker);
* end to end: ``ibl-pipeline run`` of McUsd lit by quarry_01_1k, no cache (floor < 5 s),
  against the same run with a warm cache;
* a 16384x8192 float dome: whole-process peak RSS (floor < 3 GB) and seconds;
* reference: Mitsuba's MIS irradiance at 1,000 vertices x 4,096 samples (target <= 1 s warm),
  its noise, against our exact bake + lookup at the same vertices;
* scale (bench/scale.py): bake growth curves with fitted exponents, shade throughput from
  1e3 to 1e7 normals against a numpy copy, usdc read/write of 1M and 4M points, OpenChessSet
  end to end with peak RSS; plots in OUT/scale.png;
* render: seconds per 1280x720 frame for McUsd and OpenChessSet, vertex and pixel shading,
  against a background-only frame in the same GL context;
* materials (bench/materials.py): OpenChessSet's MaterialX looks read, their textures
  decoded and sampled, in fresh processes, against the whole run;
* specular (bench/specular.py): the prefiltered ladder in fresh processes, and a pixel
  frame with specular lobes against the diffuse-only frame;
* fast (bench/fast.py): the exact bake in fresh processes against the HDR read, the
  default auto against fft on every shared HDR, shade on a 4M-vertex grid against a
  numpy copy, and McUsd / OpenChessSet whole processes against an import-only process;
* probes (bench/probes.py): shade under 27 light probes against the single-dome shade at 1M
  vertices, the weights, a pixel frame of the courtyard by its probes against its dome, the
  courtyard run by its probes against its dome (cold and warm
  fresh processes), and the capture of 27 probes at 256x128.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import ROOT, SHARED, timed


def bench_bake(results):
    from stages.envmap.bake import bake, fft
    from stages.envmap.radiance import read_texels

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
    """Seconds per 1280x720 frame on this machine's GL (llvmpipe here), per shading mode, for
    McUsd and OpenChessSet lit by quarry_01_1k, against a background-only frame of the same
    size in the same context (clear, dome, read back: the fixed cost of any frame).

    The first frame uploads the meshes; later frames reuse the buffers (static scenes), so
    both are reported. EXR/PNG writing is not included (see the run's render stage)."""
    import io

    from pipeline.run import RunOptions, run
    from stages.gl.camera import frame_bounds, scene_bounds
    from stages.gl.render import Renderer

    env = SHARED / "hdr/quarry_01_1k.hdr"
    scenes = {"McUsd": SHARED / "usd/McUsd/McUsd.usda", "OpenChessSet": SHARED / "usd/OpenChessSet/chess_set.usda"}
    for name, path in scenes.items():
        res = run(RunOptions(scene=path, env=env, wants=frozenset({"vertex_values"}), method="fft", cache_dir=None),
                  stream=io.StringIO())
        scene, shadings, ws = res["scene"], res["vertex_values"], res.options.color_space
        camera = frame_bounds(*scene_bounds(scene.meshes), 1280 / 720, scene.up_axis)
        ntri = sum(int((x.face_counts - 2).sum()) for x in scene.meshes)
        for mode in ("vertex", "pixel"):
            with Renderer((1280, 720), res["radiance"], res["diffuse_maps"].by_dome, mode, ws) as r:
                r.frame([], [], camera, {})
                base, _ = timed(lambda: r.frame([], [], camera, {}), repeat=5)
                t0 = time.perf_counter()
                r.frame(scene.meshes, shadings, camera, res["materials"])
                first = time.perf_counter() - t0
                steady, runs = timed(lambda: r.frame(scene.meshes, shadings, camera, res["materials"]), repeat=5)
            results[f"render_{name}_{mode}_1280x720"] = {
                "seconds": steady, "first_frame_seconds": first, "background_frame_seconds": base,
                "ratio_to_background": steady / base, "triangles": ntri, "runs": runs}
            print(f"render {name} ({ntri} triangles) 1280x720 {mode}: {steady * 1e3:.0f} ms per frame "
                  f"= {steady / base:.1f}x a background-only frame ({base * 1e3:.0f} ms); "
                  f"first frame with upload {first * 1e3:.0f} ms")


def bench_pixel_look(results):
    """OpenChessSet (pawns expanded) under quarry_01_1k, ``--occlusion transfer``, pixel
    shading with its lobes at 1280x720: a frame with every per-pixel feature (the clusters'
    shadow maps, normal maps, transmission, screen-space reflections) against the same frame
    without them (the pixel frame before they were added: no shadows argument, no normal map,
    no transmission, no reflections of the scene), in
    one context each, steady frames (target <= 2x)."""
    import dataclasses
    import io

    from pipeline.run import RunOptions, run
    from stages.gl.camera import frame_bounds, scene_bounds
    from stages.gl.render import Renderer

    res = run(RunOptions(scene=SHARED / "usd/OpenChessSet/chess_set.usda", env=SHARED / "hdr/quarry_01_1k.hdr",
                         expand_instancers=True, occlusion="transfer", shading="pixel", cache_dir=None,
                         wants=frozenset({"vertex_values", "specular_maps", "shadows"})), stream=io.StringIO())
    scene, shadings, ws = res["scene"], res["vertex_values"], res.options.color_space
    camera = frame_bounds(*scene_bounds(scene.meshes), 1280 / 720, scene.up_axis)
    plain = {}
    for path, mat in res["materials"].items():
        spec = mat.specular
        lobe = None if spec is None else dataclasses.replace(spec, transmission=0.0)
        plain[path] = dataclasses.replace(mat, normal_fn=None, _normal=None, specular_fn=(lambda s=lobe: s),
                                          _specular=None)
    times = {}
    for name, mats, shadows in (("plain", plain, None), ("all", res["materials"], res.products.get("shadows"))):
        with Renderer((1280, 720), res["radiance"], res["diffuse_maps"].by_dome, "pixel", ws, res["specular_maps"],
                      shadows, ssr=name == "all") as r:
            r.frame(scene.meshes, shadings, camera, mats)
            times[name], _ = timed(lambda: r.frame(scene.meshes, shadings, camera, mats), repeat=3)
    results["render_pixel_look_1280x720"] = {"all_seconds": times["all"], "plain_seconds": times["plain"],
                                            "ratio": times["all"] / times["plain"]}
    print(f"render OpenChessSet 1280x720 pixel with shadow maps, normal maps, transmission and screen-space "
          f"reflections: {times['all'] * 1e3:.0f} "
          f"ms per frame = {times['all'] / times['plain']:.2f}x the same frame without them "
          f"({times['plain'] * 1e3:.0f} ms) [target <= 2x]")


def bench_reference(results):
    """Mitsuba reference cost: 1,000 vertices x 4,096 MIS samples on quarry_01_1k (target:
    <= 1 s warm with LLVM), its noise, and the ratio to our exact bake + lookup at the same
    vertices, timed in this process."""
    from stages.envmap import bake
    from stages.envmap.radiance import load_radiance_map
    from validation import mitsuba_env, reference

    mit = mitsuba_env.load()
    if mit.warning:
        print(f"reference: {mit.warning}")
    m = load_radiance_map(str(SHARED / "hdr/quarry_01_1k.hdr"), "latlong", None, "lin_rec709_scene")
    rng = np.random.default_rng(0)
    N = rng.normal(size=(1000, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    scene = reference.envmap_scene(mit, reference.aligned_map(m.L))
    cold = reference.irradiance(mit, scene, np.zeros_like(N), N, spp=4096)
    warm = [reference.irradiance(mit, scene, np.zeros_like(N), N, spp=4096, seed=s) for s in (1, 2, 3)]
    secs = statistics.median(r.seconds for r in warm)
    noise = float(np.median(warm[0].stderr[:, 0] / warm[0].E[:, 0]))
    ours, _ = timed(lambda: bake.bake(m.L, (256, 128), "fft").lookup(N))
    results["reference_1000x4096"] = {"seconds_warm": secs, "seconds_cold": cold.seconds, "variant": mit.variant,
                                      "median_relative_stderr": noise, "ours_seconds": ours,
                                      "ratio_to_ours": secs / ours}
    print(f"reference 1000 vertices x 4096 spp ({mit.variant}): {secs:.2f} s warm [target <= 1 s], "
          f"{cold.seconds:.2f} s cold (JIT); median relative standard error {noise:.2e}; "
          f"{secs / ours:.0f}x our fft bake + lookup at the same vertices ({ours:.3f} s)")


def _module(name: str, results: dict, *functions: str) -> None:
    import importlib

    mod = importlib.import_module(f"bench.{name}")
    for f in functions:
        getattr(mod, f)(results)


def _scale(results: dict, out: Path) -> None:
    from bench import scale

    scale.bench_bake_growth(results)
    scale.bench_shade(results)
    scale.bench_usd(results)
    scale.bench_chess(results)
    print(f"wrote {scale.plot(out / 'scale.png', results)}")


@contextlib.contextmanager
def _tee():
    """Everything printed inside, to stdout as usual and into the yielded list of lines."""
    lines: list[str] = []

    class Tee(io.TextIOBase):
        def write(self, s):
            sys.__stdout__.write(s)
            lines.extend(x for x in s.splitlines() if x.strip())
            return len(s)

        def flush(self):
            sys.__stdout__.flush()

    with contextlib.redirect_stdout(Tee()):
        yield lines


def machine() -> str:
    """This machine in one line: CPU model, cores, memory, OS, Python."""
    import os
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem = float("nan")
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, {platform.platform()}, Python {platform.python_version()}"


def commit() -> str:
    import subprocess

    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + (" (with uncommitted changes)" if dirty else "")


PAGE_HEAD = """# Benchmarks: the measured figures

Written by `python -m bench.run` (needs `../shared/data`): each section is replaced by the
run that last ran it, with its date, machine and commit; every figure is printed beside the
baseline it was timed against in the same run (these machines are noisy: compare ratios,
and only numbers from one run). What each section measures: `bench/run.py`'s docstring;
what makes it fast: [performance.md](performance.md).
"""


def write_page(page: Path, printed: dict[str, list[str]]) -> Path:
    """Replace ``printed``'s sections of the Markdown ``page`` (kept in SECTIONS order)."""
    import datetime

    old = page.read_text() if page.is_file() else ""
    sections = {}
    for chunk in old.split("\n## ")[1:]:
        name = chunk.split("\n", 1)[0].strip()
        if name in SECTIONS:
            sections[name] = "## " + chunk.rstrip() + "\n"
    stamp = f"{datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z}, commit {commit()}, {machine()}"
    for name, lines in printed.items():
        body = "\n".join(f"    {ln}" for ln in lines if not ln.startswith("wrote "))
        sections[name] = f"## {name}\n\n{stamp}\n\n{body}\n"
    text = PAGE_HEAD + "".join("\n" + sections[n] for n in SECTIONS if n in sections)
    page.parent.mkdir(parents=True, exist_ok=True)
    tmp = page.with_name(page.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(page)
    return page


SECTIONS = ("bake", "e2e", "huge", "render", "reference", "scale", "occlusion", "materials", "specular", "fast",
            "probes")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results",
                    help="directory for results.json and the plots")
    ap.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    ap.add_argument("--page", type=Path, default=ROOT / "docs" / "bench.md",
                    help="the Markdown page of results whose sections this run replaces (the date, machine and commit "
                         "of each); '-' for none")
    ap.add_argument("--only", default=",".join(SECTIONS),
                    help=f"comma-separated sections to run, of: {', '.join(SECTIONS)}")
    args = ap.parse_args(argv)
    if str(args.page) == "-":
        args.page = None
    if not SHARED.is_dir():
        print("bench needs ../shared/data", file=sys.stderr)
        return 1
    only = set(args.only.split(","))
    unknown = only - set(SECTIONS)
    if unknown:
        ap.error(f"unknown sections {sorted(unknown)}")
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    runners = {
        "bake": lambda: bench_bake(results),
        "e2e": lambda: bench_end_to_end(results),
        "huge": lambda: bench_huge_map(results),
        "render": lambda: (bench_render(results), bench_pixel_look(results)),
        "reference": lambda: bench_reference(results),
        "occlusion": lambda: _module("occlusion", results, "bench_chess", "bench_growth", "bench_throughput"),
        "materials": lambda: _module("materials", results, "bench_chess"),
        "specular": lambda: _module("specular", results, "bench_ladder", "bench_frames"),
        "fast": lambda: _module("fast", results, "bench_fresh_bake", "bench_upsampled", "bench_auto", "bench_shade",
                                "bench_processes"),
        "scale": lambda: _scale(results, args.out),
        "probes": lambda: _module("probes", results, "bench_shade", "bench_pixel_frame", "bench_run", "bench_capture"),
    }
    printed = {}
    for name in SECTIONS:
        if name in only:
            with _tee() as lines:
                runners[name]()
            printed[name] = lines
    if args.page is not None:
        print(f"wrote {write_page(args.page, printed)}")
    text = json.dumps(results, indent=2, default=lambda o: list(o) if isinstance(o, tuple) else float(o))
    (args.out / "results.json").write_text(text)
    print(f"wrote {args.out / 'results.json'}")
    if args.json:
        args.json.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
