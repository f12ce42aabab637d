"""Materials benchmark (``python -m bench.run --only materials``).

OpenChessSet lit by quarry_01_1k, ``ibl-pipeline run`` in fresh processes (the cache off,
the layer written as usdc): the materials stage's seconds — reading the seven MaterialX
looks, decoding the 2048² JPEGs their albedo needs and sampling them at 1.35 M
face-varying texture coordinates — against the whole run's, as the median of three runs
(floor: the stage <= 0.5 s). The same with the pawns expanded (33 textured meshes).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import ROOT, SHARED
from bench.occlusion import _stage_seconds


def bench_chess(results, repeats: int = 3):
    scene = SHARED / "usd/OpenChessSet/chess_set.usda"
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, extra in (("chess", []), ("chess_expanded", ["--expand-instancers"])):
            stage_s, total_s = [], []
            for _ in range(repeats):
                cmd = [sys.executable, "-m", "pipeline.cli", "run", str(scene), "--env",
                       str(SHARED / "hdr/quarry_01_1k.hdr"), "--no-cache", "-o", str(Path(tmp) / "out.usdc"), *extra]
                t0 = time.perf_counter()
                proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
                total_s.append(time.perf_counter() - t0)
                if proc.returncode != 0:
                    raise SystemExit(f"materials bench: {proc.stderr.strip().splitlines()[-1]}")
                stage_s.append(_stage_seconds(proc.stderr)["materials"])
            r = {"materials_s": statistics.median(stage_s), "run_s": statistics.median(total_s),
                 "materials_runs": stage_s, "run_runs": total_s}
            r["share"] = r["materials_s"] / r["run_s"]
            rows[label] = r
            print(f"materials {label}: stage {r['materials_s']:.2f} s of a {r['run_s']:.2f} s fresh run "
                  f"({100 * r['share']:.0f}%; runs {', '.join(f'{x:.2f}' for x in stage_s)})"
                  + ("  [floor <= 0.5 s]" if label == "chess" else ""))
    results["materials"] = rows
    return rows
