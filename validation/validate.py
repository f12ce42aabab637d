"""``ibl-pipeline validate``: our per-vertex irradiance judged by Mitsuba 3 references.

Three references at the same lit vertices (position, shading normal), each Σ over domes:

* **unoccluded, aligned** — the envmap sees the texels as the cells our texel sums
  integrate (:func:`validation.reference.aligned_map`); ours minus this is the *method
  error* of the bake (approximation + map lookup), which should be within the bake's
  tolerance;
* **occluded, aligned** — every direction ray-tested against the scene's meshes; ours
  minus this is the *model error* of the paper's no-self-occlusion assumption;
* **unoccluded, Mitsuba's own convention** — the raw texels through Mitsuba's bilinear,
  align-corners envmap; aligned minus this is the *convention gap*, reported separately
  (docs/conventions.md, "Mitsuba") because no bake choice can remove it.

Errors are relative RMS over all vertices and channels, ``√mean|ours − ref|² / √mean ref²``,
and the worst vertex relative to the largest E. The reference's own noise is reported the
same way (its standard errors), so an error can be read against it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.common.atomic import Transaction, check_destinations, make_directory
from stages.common.errors import IblError
from validation.common import compare, dome_index, run_options, save_json  # noqa: F401  (re-exported)
from validation.options import ValidateOptions

#: Exit status of ``validate --against`` when a result is outside its tolerance.
EXIT_REGRESSION = 3


@dataclass
class LitPoints:
    """The vertices validated: world positions, unit normals, our E, and where they come from."""

    points: np.ndarray  # (n, 3)
    normals: np.ndarray  # (n, 3)
    E: np.ndarray  # (n, 3) ours, W·m⁻²
    mesh: np.ndarray  # (n,) index into the scene's meshes
    element: np.ndarray  # (n,) index of the primvar element within its mesh
    total: int  # lit elements before subsampling
    E_probes: np.ndarray | None = None  # under light probes: our (probe-lit) E; E is then the dome's


def lit_points(meshes, shadings, max_points: int, seed: int = 0) -> LitPoints:
    """One (position, normal, E) per irradiance element at the first output time.

    An element's position is the mean of the corners that use it (the point for
    vertex interpolation, the corner for faceVarying, the centroid for uniform), moved
    :data:`stages.geometry.mesh.INSET` into its faces, as the occlusion stages place it.
    Zero-length normals are left out. More than ``max_points`` elements are subsampled
    uniformly at random (``seed``), the same ones on every run of the same scene.
    """
    from stages.geometry.mesh import INSET, element_positions, world_normals

    P, N, E, M, X = [], [], [], [], []
    for i, (m, s) in enumerate(zip(meshes, shadings)):
        pos, count = element_positions(m, 0, INSET)  # where the occlusion stages measure it too
        nrm, bad = world_normals(m.local_normals[0], m.l2w[0])
        keep = (count > 0) & ~bad
        P.append(pos[keep])
        N.append(nrm[keep])
        E.append(np.asarray(s.irradiance[0], dtype=np.float64)[keep])
        M.append(np.full(int(keep.sum()), i))
        X.append(np.nonzero(keep)[0])
    P, N, E, M, X = (np.concatenate(a) if a else np.zeros((0, 3)) for a in (P, N, E, M, X))
    total = len(P)
    if total == 0:
        raise IblError("no lit vertices to validate")
    if total > max_points:
        pick = np.sort(np.random.default_rng(seed).choice(total, max_points, replace=False))
        P, N, E, M, X = P[pick], N[pick], E[pick], M[pick], X[pick]
    return LitPoints(P, N, E, M.astype(int), X.astype(int), total)


@dataclass
class References:
    """Σ-over-domes references at the validated points (each a validation.reference.Reference-like)."""

    unoccluded: object
    occluded: object | None
    mitsuba_convention: object
    seconds: dict = field(default_factory=dict)
    aligned_scenes: list = field(default_factory=list)  # one Mitsuba scene per dome, texel-aligned


class _Sum:
    def __init__(self, refs):
        self.E = sum(r.E for r in refs)
        self.stderr = np.sqrt(sum(r.stderr**2 for r in refs))
        self.spp = refs[0].spp
        self.seconds = sum(r.seconds for r in refs)


def mitsuba_scenes(mit, result, occluded: bool, aligned: bool = True):
    """One Mitsuba scene per dome at the validated time: its envmap (texels × scale) plus,
    for ray tests, the meshes."""
    from validation import convert, reference

    shapes = convert.scene_shapes(mit, result["scene"].meshes, result["vertex_values"], result["materials"],
                                  result.options.color_space) \
        if occluded else {}
    scenes = []
    for d in result["radiance"]:
        j = dome_index(d, result["scene"].meshes)
        scenes.append(reference.envmap_scene(mit, convert.dome_texels(d, j, aligned),
                                             convert.world_to_dome_to_world(d.world_to_dome[j]), shapes))
    return scenes


def references(mit, result, pts: LitPoints, spp: int, occluded: bool, seed: int = 0, progress=None) -> References:
    """The three references of this module's docstring at ``pts``.

    The unoccluded and occluded references share one set of texel-aligned scenes (the
    meshes are in them when occlusion is asked for; the unoccluded estimate simply casts
    no rays); Mitsuba's own convention gets scenes of the raw texels."""
    from validation import reference

    out = {}
    timings = {}
    aligned = None
    plans = [("unoccluded", True, False), ("mitsuba_convention", False, False)]
    if occluded:
        plans.insert(1, ("occluded", True, True))
    for name, is_aligned, occ in plans:
        t0 = time.perf_counter()
        if is_aligned:
            aligned = aligned or mitsuba_scenes(mit, result, occluded, aligned=True)
            scenes = aligned
        else:
            scenes = mitsuba_scenes(mit, result, False, aligned=False)
        out[name] = _Sum([reference.irradiance(mit, sc, pts.points, pts.normals, spp, occluded=occ, seed=seed)
                          for sc in scenes])
        timings[name] = time.perf_counter() - t0
        if progress is not None:
            progress.update(1)
    return References(out["unoccluded"], out.get("occluded"), out["mitsuba_convention"], timings, aligned)


def _unburied(pts: LitPoints, vis) -> int:
    """Leave out of ``pts`` (in place) the receivers the bounces found buried inside geometry
    (their E is filled from their neighbours; a reference there sees the inside of a solid);
    how many were left out."""
    if vis is None or not vis.gathers:
        return 0
    idx = vis.topology.element_offsets[pts.mesh] + pts.element
    keep = ~vis.gathers[0].buried[idx]
    for name in ("points", "normals", "E", "mesh", "element"):
        setattr(pts, name, getattr(pts, name)[keep])
    return int((~keep).sum())


def _all_bounces(mit, result, pts: LitPoints, refs: References, opts, rep: dict) -> None:
    """The all-bounce reference (the occluded MIS direct light plus Mitsuba ``path``'s
    indirect light at the same points, max_depth = bounces + 1, unlimited for ``auto``) and
    our total error against it, the direct-only comparison kept as
    ``total_error_direct_only``; for ``--bounces 0`` the direct reference stays the judge and
    the all-bounce one (unlimited) shows what the direct model leaves out."""
    from validation import reference

    bounces = "auto" if opts.bounces is None else opts.bounces  # transfer's default
    depth = -1 if bounces in ("auto", 0) else int(bounces) + 1
    t0 = time.perf_counter()
    parts = [reference.indirect(mit, sc, pts.points, pts.normals, opts.spp, depth, opts.seed)
             for sc in refs.aligned_scenes]
    if any(p is None for p in parts):
        rep["warnings"].append("the all-bounce reference needs a vectorised Mitsuba variant: left out")
        return
    ind = _Sum(parts)
    E = refs.occluded.E + ind.E
    se = np.sqrt(refs.occluded.stderr ** 2 + ind.stderr ** 2)
    if bounces == 0:  # the direct model: judged by the direct reference; what it leaves out, beside it
        rep["total_error_all_bounces"] = compare(pts.E, E, se)
    else:
        rep["total_error_direct_only"] = rep["total_error"]
        rep["total_error"] = compare(pts.E, E, se)
    rep["all_bounce_reference"] = {"bounces": str(bounces), "max_depth": depth, "spp": opts.spp,
                                   "indirect_over_direct": float(ind.E.sum() / max(refs.occluded.E.sum(), 1e-300)),
                                   "bias": float((pts.E.sum() - E.sum()) / max(E.sum(), 1e-300))}
    rep["seconds"]["reference_indirect"] = time.perf_counter() - t0


def _run_pipeline(opts: ValidateOptions, stream):
    """The pipeline's stages up to the per-vertex values; (their RunResult, seconds)."""
    from pipeline.run import run

    ropts = run_options(opts)
    t0 = time.perf_counter()
    result = run(ropts, stream=stream)
    return result, time.perf_counter() - t0


def validate(opts: ValidateOptions, stream=None) -> tuple[dict, int]:
    """Run the pipeline for ``opts.scene``, the references, and the requested reports.

    Returns (the report, the exit status: 0, or :data:`EXIT_REGRESSION` when ``against``
    finds a result outside its tolerance). Everything is written under ``opts.out_dir``.
    """
    import sys

    stream = sys.stderr if stream is None else stream
    if opts.against is not None and opts.update_refs is not None:
        raise IblError("--against and --update-refs: give one of them")
    out_dir = opts.out_dir
    report_files = ["report.json", "report.md", "validate.png"]
    report_files += ["image_ours.exr", "image_mitsuba.exr", "image_compare.png"] if opts.image else []
    report_files += ["error_vs_time.png", "probes_sweep.png"] if opts.sweep else []
    inputs = [p for p in (opts.scene, opts.env) if p is not None]
    if out_dir.exists() and not out_dir.is_dir():
        raise IblError(f"{out_dir}: the report directory is a file")
    with Transaction() as tx:
        make_directory(out_dir, tx, "report directory")
        check_destinations([out_dir / f for f in report_files], inputs)
        return _validate(opts, stream, out_dir, tx)


def _validate(opts: ValidateOptions, stream, out_dir: Path, tx) -> tuple[dict, int]:
    import io

    from tqdm import tqdm

    from validation import mitsuba_env, report

    result, pipeline_seconds = _run_pipeline(opts, io.StringIO())
    mit = mitsuba_env.load()
    if mit.warning:
        print(f"warning: {mit.warning}", file=stream)
    vis = result.get("visibility")  # the occlusion stages light one element per position
    probes = result.get("probe_lighting")
    if vis is not None:
        meshes = vis.receivers
    elif probes is not None:  # probes light one element per position too
        from stages.geometry.mesh import per_position

        meshes = [per_position(m) for m in result["scene"].meshes]
    else:
        meshes = result["scene"].meshes
    pts = lit_points(meshes, result["vertex_values"], opts.max_points, opts.seed)
    buried = _unburied(pts, vis)
    if probes is not None:  # the bake's own checks judge the dome's E; the probes' E is judged apart
        from validation.probes import dome_irradiance

        pts.E_probes = pts.E
        pts.E = dome_irradiance(result, pts.normals)
    steps = 3 if opts.occluded else 2
    with tqdm(total=steps, desc="references", file=stream, leave=False, disable=None) as bar:
        refs = references(mit, result, pts, opts.spp, opts.occluded, opts.seed, bar)
    rep = {
        "scene": str(Path(opts.scene).resolve()),
        "mitsuba": {"variant": mit.variant, "libllvm": mit.libllvm, "warning": mit.warning},
        "method": result["diffuse_maps"].label, "resolution": list(opts.resolution),
        "points": int(len(pts.points)), "lit_elements": int(pts.total), "spp": opts.spp,
        "method_error": compare(pts.E, refs.unoccluded.E, refs.unoccluded.stderr),
        "convention_gap": compare(refs.unoccluded.E, refs.mitsuba_convention.E, refs.mitsuba_convention.stderr),
        "seconds": {"pipeline": pipeline_seconds, **{f"reference_{k}": v for k, v in refs.seconds.items()}},
        "warnings": list(result.warnings), "notes": list(result.notes), "buried_excluded": buried,
    }
    if refs.occluded is not None and probes is None:  # under probes the probes section judges our E
        key = "total_error" if opts.occlusion != "none" else "model_error"
        rep[key] = compare(pts.E, refs.occluded.E, refs.occluded.stderr)
        if opts.occlusion == "transfer":
            _all_bounces(mit, result, pts, refs, opts, rep)
    rep["occlusion"] = {"model": opts.occlusion, "rays": opts.occlusion_rays, "order": opts.occlusion_order,
                        "bounces": None if opts.occlusion != "transfer" else str(opts.bounces or "auto")}
    rep["per_mesh"] = report.per_mesh(meshes, pts, refs)
    files = [report.scatter_plot(out_dir / "validate.png", pts, refs, tx)]
    if probes is not None:
        from validation.probes import validate_probes

        files += validate_probes(mit, result, meshes, pts, opts, rep, out_dir, tx)
    if opts.image:
        from validation import image

        rep["image"], image_files = image.compare_render(mit, result, opts, out_dir, tx)
        files += image_files
    if opts.sweep:
        from validation import sweep

        rep["sweep"], sweep_files = sweep.sweep(mit, result, pts, refs.aligned_scenes, opts, out_dir, stream, tx)
        files += sweep_files
    status = 0
    if opts.update_refs is not None:
        files += report.write_refs(opts.update_refs, pts, refs, rep, opts, tx)
    if opts.against is not None:
        rep["regression"] = report.check_refs(opts.against, pts, rep, opts)
        status = 0 if rep["regression"]["passed"] else EXIT_REGRESSION
    files += report.write_report(out_dir, rep, tx)
    rep["files"] = [str(f) for f in files]
    return rep, status


