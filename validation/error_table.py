"""Relative RMS error of E over the sphere for the approximate bakes, against the exact one.

``python -m validation.error_table [--resolution WxH] [--json FILE]`` prints, for the five
256x128 probes in ../shared/data/hdr and quarry_01_1k, the error of SH order 2, 4 and 8
(no window, Hann, Lanczos, auto) and of hybrid, against ``fft`` (the exact texel sum) on
the same grid. The RMS is solid-angle weighted over the diffuse-map texels, worst channel:
``sqrt(Σ Ω (E - E_exact)² / Σ Ω E_exact²)``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PROBES = ("ennis", "grace", "pisa", "uffizi", "wells", "quarry_01_1k")
SETTINGS = [("sh", 2, "none"), ("sh", 2, "hann"), ("sh", 2, "lanczos"), ("sh", 2, "auto"),
            ("sh", 4, "none"), ("sh", 4, "hann"), ("sh", 4, "auto"),
            ("sh", 8, "none"), ("sh", 8, "hann"), ("sh", 8, "auto"), ("hybrid", 8, "none")]


def relative_rms(E: np.ndarray, E_exact: np.ndarray) -> float:
    """Solid-angle weighted relative RMS over a lat-long grid, worst channel."""
    from stages.envmap import latlong

    H, W, _ = E.shape
    om = latlong.row_solid_angles(W, H)[:, None, None]
    num = (om * (E - E_exact) ** 2).sum(axis=(0, 1))
    den = (om * E_exact**2).sum(axis=(0, 1))
    return float(np.max(np.sqrt(num / np.maximum(den, 1e-300))))


def table(hdr_dir: Path, size=(128, 64)) -> list[dict]:
    """One row per (probe, setting): rms, max relative error and negative texels before clamping."""
    from stages.envmap.bake import bake
    from stages.envmap.radiance import read_texels

    rows = []
    for name in PROBES:
        L = read_texels(hdr_dir / f"{name}.hdr")
        exact = bake(L, size, "fft").E
        for method, order, win in SETTINGS:
            D = bake(L, size, method, order=order, window=win)
            rows.append({"probe": name, "method": method, "order": order, "window": D.info.get("window", win),
                         "rms": relative_rms(D.E, exact),
                         "max": float(np.abs(D.E - exact).max() / exact.max()),
                         "clamped": int(D.info.get("clamped_texels", 0))})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hdr-dir", type=Path, default=ROOT.parent / "shared/data/hdr")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if not args.hdr_dir.is_dir():
        print(f"{args.hdr_dir}: not found", file=sys.stderr)
        return 1
    rows = table(args.hdr_dir)
    labels = [f"{m} {o} {w}" if m == "sh" else "hybrid (sh 8 rest)" for m, o, w in SETTINGS]
    print("relative RMS error of E over the sphere vs the exact bake (128x64); worst channel")
    print(f"{'setting':<20}" + "".join(f"{p[:12]:>13}" for p in PROBES))
    for k, label in enumerate(labels):
        per = [rows[i * len(SETTINGS) + k] for i in range(len(PROBES))]
        print(f"{label:<20}" + "".join(f"{r['rms']:>12.3%} " for r in per))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
