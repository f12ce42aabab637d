"""What the validation modules share: the error measure, the validated time, JSON output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def compare(ours: np.ndarray, ref: np.ndarray, stderr: np.ndarray | None = None) -> dict:
    """Relative RMS and max error of ``ours`` against ``ref`` (same shape), and the
    reference's own relative RMS noise.

    >>> compare(np.array([[1.0, 1, 1]]), np.array([[1.0, 1, 1]]))["rms"]
    0.0
    """
    ours, ref = np.asarray(ours, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    scale = np.sqrt(np.mean(ref**2))
    out = {"rms": float(np.sqrt(np.mean((ours - ref) ** 2)) / scale) if scale > 0 else 0.0,
           "max": float(np.abs(ours - ref).max() / np.abs(ref).max()) if np.abs(ref).max() > 0 else 0.0}
    if stderr is not None:
        out["reference_noise_rms"] = float(np.sqrt(np.mean(np.asarray(stderr) ** 2)) / scale) if scale > 0 else 0.0
    return out


def dome_index(dome, meshes) -> int:
    """Index into ``dome``'s per-time values at the meshes' first output time
    (:func:`stages.geometry.mesh.first_time`): the time our values at index 0 were shaded at."""
    from stages.geometry.mesh import first_time, time_index

    return time_index(dome.times, first_time(meshes))


def save_json(path: Path, data, tx=None) -> Path:
    """Write ``data`` as indented JSON, atomically."""
    from stages.common.atomic import output_path

    with output_path(Path(path), tx) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2, default=float) + "\n")
    return Path(path)


def run_options(opts, **overrides):
    """The ``pipeline.run.RunOptions`` that give validation (a ``ValidateOptions``) its
    per-vertex values, with ``overrides``."""
    import dataclasses

    from pipeline.run import RunOptions

    wants = {"vertex_values"}
    if getattr(opts, "image", False) and opts.shading == "pixel" and opts.specular == "on":
        wants.add("specular_maps")  # the image comparison renders the lobes
    run_fields = {o.name: o for o in RunOptions.__options__}
    shared = {o.name: getattr(opts, o.name) for o in getattr(opts, "__options__", ())
              if run_fields.get(o.name) is o}  # the same declaration: not validate's own -o (its report)
    ropts = RunOptions(**shared, wants=frozenset(wants))
    return dataclasses.replace(ropts, **overrides)
