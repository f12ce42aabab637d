"""Validation reports: report.json, report.md, the scatter plot, stored references.

A stored reference (``--update-refs DIR``) is ``DIR/refs.npz`` (the validated points,
normals and Mitsuba's E with standard errors) plus ``DIR/refs.json`` (settings and the
numbers measured when it was stored). ``--against DIR`` recomputes our E at those same
points and fails when it is further from the stored reference than the tolerances.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stages.common.errors import IblError
from validation.image import ROBUST_TRIM


def per_mesh(meshes, pts, refs) -> list[dict]:
    """Method (and model) error of each mesh's validated vertices."""
    from validation.common import compare

    rows = []
    for i in np.unique(pts.mesh):
        sel = pts.mesh == i
        row = {"mesh": meshes[i].path, "points": int(sel.sum()),
               "method_rms": compare(pts.E[sel], refs.unoccluded.E[sel])["rms"]}
        if refs.occluded is not None:
            row["model_rms"] = compare(pts.E[sel], refs.occluded.E[sel])["rms"]
        rows.append(row)
    return rows


def scatter_plot(path: Path, pts, refs, tx=None) -> Path:
    """Ours against each reference, per vertex (luminance-like mean of RGB), log-log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stages.common.atomic import output_path

    ours = pts.E.mean(axis=1)
    fig, ax = plt.subplots(figsize=(5.5, 5), dpi=100)
    series = [("occluded (model error)", refs.occluded, "tab:red")] if refs.occluded is not None else []
    series.append(("unoccluded (method error)", refs.unoccluded, "tab:blue"))
    positive = ours[ours > 0]
    lo = max(positive.min() if positive.size else 1e-6, 1e-9)
    hi = max(ours.max(), max(r.E.max() for _, r, _ in series))
    for label, r, colour in series:
        ax.scatter(r.E.mean(axis=1), ours, s=4, alpha=0.5, label=label, color=colour)
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="ours = reference")
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("Mitsuba reference E (W/m², mean of RGB)")
    ax.set_ylabel("ours E (W/m²)")
    ax.set_title(f"{len(ours)} vertices, {refs.unoccluded.spp} spp")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    with output_path(path, tx) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(path)


def _pct(x) -> str:
    return f"{100 * x:.3f}%"


def markdown(rep: dict) -> str:
    """The human-readable report."""
    lines = [f"# Validation of {Path(rep['scene']).name}", "",
             f"- bake: `{rep['method']}` at {rep['resolution'][0]}x{rep['resolution'][1]}",
             f"- Mitsuba {rep['mitsuba']['variant']}" + (f" ({rep['mitsuba']['libllvm']})" if rep['mitsuba']['libllvm']
                                                          else "") + f", {rep['spp']} samples per vertex (MIS)",
             f"- {rep['points']} vertices validated of {rep['lit_elements']} lit", "",
             "| comparison | relative RMS | max (of max E) | reference noise (RMS) |", "|---|---|---|---|"]
    for key, label in (("method_error", "ours vs unoccluded reference (method error)"),
                       ("model_error", "ours vs occluded reference (model error: no self-occlusion)"),
                       ("convention_gap", "aligned vs Mitsuba's own texel convention (convention gap)")):
        if key in rep:
            r = rep[key]
            lines.append(f"| {label} | {_pct(r['rms'])} | {_pct(r['max'])} | {_pct(r.get('reference_noise_rms', 0))} |")
    lines += ["", "| mesh | vertices | method RMS | model RMS |", "|---|---|---|---|"]
    for row in rep["per_mesh"]:
        model = _pct(row["model_rms"]) if "model_rms" in row else "-"
        lines.append(f"| `{row['mesh']}` | {row['points']} | {_pct(row['method_rms'])} | {model} |")
    secs = ", ".join(f"{k} {v:.2f} s" for k, v in rep["seconds"].items())
    lines += ["", f"Seconds: {secs}.", "", "![ours against the references](validate.png)"]
    if "image" in rep:
        im = rep["image"]
        lines += ["", "## Image", "",
                  f"OpenGL ({im['shading']}) against Mitsuba `{im.get('integrator', 'direct')}` at {im['spp']} spp, "
                  f"{im['size'][0]}x{im['size'][1]}: "
                  f"relative RMS {_pct(im['rms'])} over {im['pixels']} geometry pixels (robust, the farthest "
                  f"{ROBUST_TRIM:.0%} left out: {_pct(im.get('rms_robust', im['rms']))}), median |error| "
                  f"{_pct(im['median_relative'])}, 95th percentile {_pct(im['p95_relative'])}; Mitsuba's own noise "
                  f"{_pct(im['reference_noise_rms'])}.", "", "![image comparison](image_compare.png)"]
    if "sweep" in rep:
        lines += ["", "## Error against run time", "", "| setting | seconds | relative RMS | Pareto |", "|---|---|---|---|"]
        for row in rep["sweep"]["points"]:
            lines.append(f"| {row['label']} | {row['seconds']:.4f} | {_pct(row['rms'])} | "
                         f"{'yes' if row['pareto'] else ''} |")
        lines += ["", "![error against run time](error_vs_time.png)"]
    if "regression" in rep:
        g = rep["regression"]
        lines += ["", "## Regression", "", f"Against `{g['refdir']}`: **{'passed' if g['passed'] else 'FAILED'}**", ""]
        lines += [f"- {c}" for c in g["checks"]]
    for w in rep.get("warnings", []):
        lines.append(f"\nwarning: {w}")
    return "\n".join(lines) + "\n"


def write_report(out_dir: Path, rep: dict, tx=None) -> list[Path]:
    from stages.common.atomic import output_path
    from validation.common import save_json

    out_dir = Path(out_dir)
    files = [save_json(out_dir / "report.json", rep, tx)]
    with output_path(out_dir / "report.md", tx) as tmp:
        Path(tmp).write_text(markdown(rep))
    return files + [out_dir / "report.md"]


def write_refs(refdir: Path, pts, refs, rep: dict, opts, tx=None) -> list[Path]:
    """Store the reference at the validated points (npz + json), atomically."""
    from stages.common.atomic import make_directory, output_path
    from validation.common import save_json

    refdir = make_directory(refdir, tx, "reference directory")
    with output_path(refdir / "refs.npz", tx) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, points=pts.points, normals=pts.normals, E_ref=refs.unoccluded.E,
                                stderr=refs.unoccluded.stderr, E_ours=pts.E)
    meta = {"scene": rep["scene"], "method": rep["method"], "spp": rep["spp"], "points": rep["points"],
            "rms_tolerance": opts.rms_tolerance, "max_tolerance": opts.max_tolerance,
            "method_error": rep["method_error"]}
    return [refdir / "refs.npz", save_json(refdir / "refs.json", meta, tx)]


def check_refs(refdir: Path, pts, rep: dict, opts) -> dict:
    """Compare our E now with a stored reference at the same points; the checks and a verdict."""
    from validation.common import compare

    refdir = Path(refdir)
    npz, meta_path = refdir / "refs.npz", refdir / "refs.json"
    if not npz.is_file() or not meta_path.is_file():
        raise IblError(f"{refdir}: no stored reference (refs.npz, refs.json); write one with --update-refs {refdir}")
    try:
        stored = np.load(npz)
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise IblError(f"{refdir}: cannot read the stored reference: {exc}") from None
    if stored["points"].shape != pts.points.shape or not np.allclose(stored["points"], pts.points, atol=1e-6) \
            or not np.allclose(stored["normals"], pts.normals, atol=1e-6):
        raise IblError(f"{refdir}: the scene's lit vertices differ from the stored ones; "
                       f"store a new reference with --update-refs")
    rms_tol = meta.get("rms_tolerance", opts.rms_tolerance)
    max_tol = meta.get("max_tolerance", opts.max_tolerance)
    err = compare(pts.E, stored["E_ref"], stored["stderr"])
    drift = compare(pts.E, stored["E_ours"])
    checks = [
        f"relative RMS against the stored Mitsuba reference {_pct(err['rms'])} <= {_pct(rms_tol)}: "
        f"{'ok' if err['rms'] <= rms_tol else 'FAIL'}",
        f"max error {_pct(err['max'])} <= {_pct(max_tol)}: {'ok' if err['max'] <= max_tol else 'FAIL'}",
        f"change from the stored run of ours: {_pct(drift['rms'])} RMS (stored method {meta.get('method')}, "
        f"now {rep['method']})",
    ]
    return {"refdir": str(refdir), "passed": bool(err["rms"] <= rms_tol and err["max"] <= max_tol),
            "against_reference": err, "drift": drift, "checks": checks}
