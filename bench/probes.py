"""Light probes (docs/probes.md): the shade under probes against the single-dome shade, the
weights, and the capture.

* shade: a 1000 x 1000 grid (1M vertices) over a 3x3x3 probe grid (27 distinct maps of
  quarry_01_1k), E = Σ w_i E_i(N) with tetrahedral weights, against the single-dome shade of
  the same mesh in the same run (target <= 2x); the weights (cached by the probes stage)
  timed apart, with and without the visibility test against a wall;
* pixel frame: a 1280x720 pixel frame of the courtyard walk blending its 56 probes per
  fragment, against the same frame lit by its dome;
* run: the courtyard lit by its 56 probes against the same scene by its dome, fresh
  processes, cold and warm;
* capture: ``ibl-pipeline probes`` of 27 probes at 256x128 on the courtyard sample
  (target <= 60 s), against one probe in the same run.
"""

from __future__ import annotations

import time

import numpy as np

from bench.common import ROOT, SHARED, UnitDome, timed


def _grid_mesh(side: int):
    from stages.geometry.mesh import smooth_normals
    from stages.usd.scene import MeshData

    u, v = np.meshgrid(np.linspace(-1, 1, side), np.linspace(-1, 1, side))
    pts = np.stack([u.ravel(), 0.3 * np.sin(4 * u.ravel()) * np.cos(4 * v.ravel()), v.ravel()], axis=1)
    q = (np.arange(side - 1)[None, :] + side * np.arange(side - 1)[:, None]).ravel()
    indices = np.stack([q, q + side, q + side + 1, q + 1], axis=1).ravel()
    counts = np.full(len(q), 4)
    N = smooth_normals(pts, counts, indices)
    return MeshData(path="/grid", geometry_key="/grid", face_counts=counts, face_indices=indices, n_points=len(pts),
                    normals_interpolation="vertex", normal_indices=None, normals_source="computed",
                    times=[None], local_normals=[N], l2w=[np.eye(4)], local_points=[pts])


def bench_shade(results: dict, side: int = 1000) -> dict:
    from stages.envmap.bake import DomeMaps, bake
    from stages.envmap.radiance import read_texels
    from stages.geometry.rays import Occluders
    from stages.lighting.probes import weights as pw
    from stages.lighting.probes.light import ProbeLighting
    from stages.lighting.shade import shade_mesh

    L = read_texels(SHARED / "hdr/quarry_01_1k.hdr")
    base = bake(L, (256, 128), "fft")
    maps = [type(base)(E=base.E * (0.5 + k / 27), north=base.north, south=base.south, method=base.method)
            for k in range(27)]  # 27 distinct map objects (each its own lookup tables)
    probes = [UnitDome] * 27
    pos = np.stack(np.meshgrid(*[np.linspace(-1.2, 1.2, 3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    mesh = _grid_mesh(side)
    lay = pw.layout(pos)
    P = mesh.local_points[0]
    t_w, _ = timed(lambda: pw.weights(lay, P, "tetrahedral"), 3)
    W = pw.weights(lay, P, "tetrahedral")
    wall = np.array([[0.0, -2, -2], [0.0, 2, -2], [0.0, 2, 2], [0.0, -2, 2]], np.float32)
    occl = Occluders(wall, np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    t_wv, _ = timed(lambda: pw.weights(lay, P, "tetrahedral-visibility",
                                       pw.segment_blocker(occl, P + np.array([0, 1e-4, 0]))), 1)
    pl = ProbeLighting(probes, DomeMaps(maps, "fft", (256, 128)), "tetrahedral", meshes={"/grid": [W]})
    single = lambda: shade_mesh(mesh, [UnitDome], [base])  # noqa: E731
    under = lambda: shade_mesh(mesh, [], [], probes=(pl, [W]))  # noqa: E731
    single()
    under()
    # interleaved, so that the machine's drift falls on both alike; medians of 9 each
    rounds = [(timed(single, 1)[0], timed(under, 1)[0]) for _ in range(9)]
    t_single = float(np.median([a for a, _ in rounds]))
    t_probes = float(np.median([b for _, b in rounds]))
    row = {"points": mesh.n_points, "probes": 27, "single_dome_s": t_single, "probes_s": t_probes,
           "ratio": t_probes / t_single, "weights_s": t_w, "weights_visibility_s": t_wv}
    print(f"shade {mesh.n_points / 1e6:.1f}M vertices under 27 probes (tetrahedral): {t_probes:.3f} s = "
          f"{t_probes / t_single:.2f}x the single-dome shade ({t_single:.3f} s) [target <= 2x]; weights {t_w:.2f} s, "
          f"with the visibility test {t_wv:.2f} s (cached by the probes stage)")
    results["probes_shade"] = row
    return row


def bench_capture(results: dict) -> dict:
    import io
    import tempfile
    from contextlib import redirect_stdout
    from pathlib import Path

    from pipeline.cli import main

    scene = ROOT / "samples/courtyard.usda"
    with tempfile.TemporaryDirectory() as tmp:
        def capture(grid: str, out: str) -> float:
            t0 = time.perf_counter()
            with redirect_stdout(io.StringIO()):
                code = main(["probes", str(scene), f"--grid={grid}", "--exclude", "/World/Actor", "--resolution",
                             "256x128", "--cache-dir", str(Path(tmp) / "cache"), "-o", str(Path(tmp) / out)])
            if code:
                raise SystemExit(f"probes failed ({code})")
            return time.perf_counter() - t0

        t_one = capture("0,1,0:0,1,0:1,1,1", "one")
        t_27 = capture("-5,0.5,-2:5,2.5,2:3,3,3", "many")
    row = {"probes": 27, "size": [256, 128], "seconds": t_27, "one_probe_s": t_one, "per_probe_s": (t_27 - t_one) / 26}
    print(f"capture 27 probes at 256x128, 16 spp (the default), courtyard: {t_27:.1f} s [target <= 60 s] "
          f"(one probe: {t_one:.1f} s, each further probe {(t_27 - t_one) / 26:.2f} s)")
    results["probes_capture"] = row
    return row


def bench_run(results: dict, repeat: int = 3) -> dict:
    """``ibl-pipeline run`` of the courtyard lit by its 56 probes against the same scene lit by
    its dome, fresh processes, cold (an empty cache: every probe read and baked, every weight
    traced) and warm."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    def once(scene: str, cache: Path) -> float:
        cache.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "from pipeline.cli import entry; entry()", "run", str(ROOT / scene),
                        "-o", str(cache.parent / "out.usd"), "--cache-dir", str(cache)], cwd=ROOT, check=True,
                       capture_output=True)
        return time.perf_counter() - t0

    row = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, scene in (("dome", "samples/courtyard.usda"), ("probes", "samples/courtyard_lit.usda")):
            cold = []
            for k in range(repeat):
                cold.append(once(scene, Path(tmp) / f"{name}{k}" / "cache"))
            warm = [once(scene, Path(tmp) / f"{name}0" / "cache") for _ in range(repeat)]
            row[name] = {"cold_s": sorted(cold)[repeat // 2], "warm_s": sorted(warm)[repeat // 2]}
    print(f"run courtyard, fresh processes: by its 56 probes {row['probes']['cold_s']:.2f} s cold, "
          f"{row['probes']['warm_s']:.2f} s warm = {row['probes']['cold_s'] / row['dome']['cold_s']:.1f}x / "
          f"{row['probes']['warm_s'] / row['dome']['warm_s']:.1f}x the dome's ({row['dome']['cold_s']:.2f} / "
          f"{row['dome']['warm_s']:.2f} s)")
    results["probes_run"] = row
    return row


def bench_pixel_frame(results: dict, size=(1280, 720)) -> dict:
    """A 1280x720 pixel frame (lobes on) of the courtyard at its middle frame: lit by its 56
    probes (each fragment blends the probes its face uses) against the same scene lit by
    its dome, steady frames in one context each, interleaved rounds."""
    import io

    from pipeline.run import RunOptions, run
    from stages.gl.render import Renderer, scene_camera

    rows = {}
    for name, scene in (("dome", "samples/courtyard.usda"), ("probes", "samples/courtyard_lit.usda")):
        res = run(RunOptions(scene=ROOT / scene, shading="pixel", cache_dir=None,
                             wants=frozenset({"vertex_values", "specular_maps"})), stream=io.StringIO())
        rows[name] = res
    t = 12.0
    ctxs = {}
    for name, res in rows.items():
        cam, _ = scene_camera(res["scene"], None, size[0] / size[1], (t,))
        r = Renderer(size, res["radiance"], res["diffuse_maps"].by_dome, "pixel", res.options.color_space,
                     res["specular_maps"], probes=res.products.get("probe_lighting"))
        ctxs[name] = (r, cam(t), res)
    # The actor moves: its buffers are made every frame in both, as a render of the walk does.
    frame = {n: (lambda r=r, c=c, res=res: r.frame(res["scene"].meshes, res["vertex_values"], c, res["materials"], t))
             for n, (r, c, res) in ctxs.items()}
    for f in frame.values():
        f()
    times = {n: [] for n in frame}
    for _ in range(5):
        for n, f in frame.items():
            times[n].append(timed(f, repeat=1)[0])
    for r, _, _ in ctxs.values():
        r.ctx.release()
    med = {n: sorted(v)[len(v) // 2] for n, v in times.items()}
    row = {"dome_s": med["dome"], "probes_s": med["probes"], "ratio": med["probes"] / med["dome"],
           "size": list(size)}
    print(f"pixel frame {size[0]}x{size[1]} of the courtyard walk: by its 56 probes {med['probes'] * 1e3:.0f} ms = "
          f"{row['ratio']:.2f}x the dome's ({med['dome'] * 1e3:.0f} ms)")
    results["probes_pixel_frame"] = row
    return row
