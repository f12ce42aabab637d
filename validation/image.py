"""Image references: our OpenGL render next to a Mitsuba render of the same camera.

Mitsuba renders with the ``direct`` integrator (one bounce of the dome onto diffuse
surfaces, with shadows: the full model the paper simplifies; ``path`` where the run added
bounces between surfaces), the same camera, a box
filter and float32 film, and the dome as the texel-aligned envmap. It is rendered twice
with different seeds, so its own noise is measured, not assumed. Errors are taken over
the pixels where Mitsuba sees geometry (its depth AOV), relative to the reference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Our image is rendered with up to this many samples a side per pixel and box-filtered, as
#: Mitsuba's film (box filter) integrates each pixel: one sample at the pixel's centre put
#: every silhouette pixel of a small piece at 50-100% error, and 4 x 4 still left edges and
#: glints a few percent off (:func:`supersample`).
SUPERSAMPLE = 12
#: ... as long as the supersampled frame stays within this many pixels a side.
SUPERSAMPLED_SIDE = 4096


#: The robust RMS leaves out this share of the geometry pixels, those farthest from the
#: reference (a sun glint a few pixels wide, a reference firefly).
ROBUST_TRIM = 0.01


def robust_rms(ours: np.ndarray, ref: np.ndarray) -> float:
    """The RMS of ``ours − ref`` (n, 3) over the pixels, the :data:`ROBUST_TRIM` share of them
    with the largest difference (by the norm of their three channels) left out."""
    d2 = ((np.asarray(ours, np.float64) - np.asarray(ref, np.float64)) ** 2).sum(axis=1)
    keep = np.sort(d2)[: max(1, int(np.ceil(len(d2) * (1.0 - ROBUST_TRIM))))]
    return float(np.sqrt(keep.mean() / 3.0))


def supersample(size: tuple[int, int]) -> int:
    """Samples a side per pixel for an image of ``size`` (W, H): :data:`SUPERSAMPLE`, fewer
    where the frame would pass :data:`SUPERSAMPLED_SIDE` pixels a side (at least 1)."""
    return max(1, min(SUPERSAMPLE, SUPERSAMPLED_SIDE // max(size)))


def _integrator(result) -> dict:
    """``direct`` (one bounce of the dome: the direct models), or ``path`` when the run's
    values include bounces between surfaces (max_depth = bounces + 2, the camera ray
    counted; unlimited for ``auto``)."""
    info = next((s.bounce_info for s in result["vertex_values"] if s.bounce_info is not None), None)
    if info is None:
        return {"type": "direct"}
    vis = result.get("visibility")
    depth = -1 if vis is None or vis.bounces == "auto" else int(vis.bounces) + 2
    return {"type": "path", "max_depth": depth}


def _mitsuba_scene(mit, result, sensor: dict, specular=None):
    """The Mitsuba scene of an image reference: the texel-aligned dome at the validated
    time, every mesh (with its material's specular lobe when ``specular``, the split-sum
    table or ``("principled", table)``: see convert.scene_shapes), ``sensor`` and the
    integrator matching the run (:func:`_integrator`)."""
    from validation import convert, reference
    from validation.common import dome_index

    d = result["radiance"][0]
    j = dome_index(d, result["scene"].meshes)
    objects = convert.scene_shapes(mit, result["scene"].meshes, result["vertex_values"], result["materials"],
                                  result.options.color_space, specular=specular,
                                  per_pixel=result.options.shading == "pixel")
    objects.update(sensor=sensor, integrator=_integrator(result))
    return reference.envmap_scene(mit, convert.dome_texels(d, j, aligned=True),
                                  convert.world_to_dome_to_world(d.world_to_dome[j]), objects)


def heat_map_figure(path: Path, ours: np.ndarray, ref: np.ndarray, rel: np.ndarray, exposure: float = 0.0,
                    tx=None, integrator: str = "direct") -> Path:
    """Ours | Mitsuba (its ``integrator`` named) | relative error (0 to 10%), as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stages.common.atomic import output_path
    from stages.images.display import to_display

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2), dpi=100)
    for ax, img, title in ((axes[0], ours, "ours (OpenGL)"), (axes[1], ref, f"Mitsuba {integrator}")):
        ax.imshow(to_display(img, exposure))
        ax.set_title(title)
        ax.axis("off")
    im = axes[2].imshow(np.where(np.isfinite(rel), rel * 100, np.nan), cmap="magma", vmin=0, vmax=10)
    axes[2].set_title("|ours − Mitsuba| / Mitsuba (%)")
    axes[2].axis("off")
    fig.colorbar(im, ax=axes[2], fraction=0.046, pad=0.04)
    fig.tight_layout()
    with output_path(path, tx) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(path)


def compare_render(mit, result, opts, out_dir: Path, tx=None) -> tuple[dict, list[Path]]:
    """Render ours and Mitsuba's at ``opts.image_size``; the summary and the files written."""
    from stages.geometry.mesh import first_time
    from stages.gl import render as render_stage
    from stages.images.io import write_exr
    from validation import convert

    if len(result["radiance"]) != 1:
        from stages.common.errors import IblError

        raise IblError(f"--image compares one dome; the scene has {len(result['radiance'])}")
    W, H = opts.image_size
    t = first_time(result["scene"].meshes)
    camera_at, _ = render_stage.scene_camera(result["scene"], opts.camera, W / H, (t,))
    camera = camera_at(t)
    spec_maps = result.products.get("specular_maps") if opts.shading == "pixel" and opts.specular == "on" else None
    ours = render_stage.render(result["scene"].meshes, result["vertex_values"], result["radiance"],
                               result["diffuse_maps"].by_dome, camera, (W, H), result["materials"],
                               opts.shading, result.options.color_space, time=t,
                               specular_maps=spec_maps, shadows=result.products.get("shadows"),
                               supersample=supersample((W, H)), probes=result.products.get("probe_lighting"),
                               reflections=opts.reflections == "scene").astype(np.float64)
    sensor = convert.sensor(mit, camera, (W, H))
    mi = mit.mi
    scene = _mitsuba_scene(mit, result, sensor, specular=spec_maps.table if spec_maps is not None else None)
    ref_a, ref_b = (np.array(mi.render(scene, spp=opts.image_spp, seed=s), dtype=np.float64) for s in (1, 2))
    depth_aov = mi.load_dict({"type": "aov", "aovs": "dd.y:depth"})
    depth = np.array(mi.render(scene, integrator=depth_aov, spp=1, seed=0), dtype=np.float64)[..., 0]
    ref = 0.5 * (ref_a + ref_b)
    geo = depth > 0
    lum = lambda x: x.mean(axis=-1)  # noqa: E731
    floor = 1e-3 * max(float(lum(ref)[geo].max()) if geo.any() else 1.0, 1e-12)
    rel = np.abs(lum(ours) - lum(ref)) / np.maximum(lum(ref), floor)
    rel = np.where(geo, rel, np.nan)
    scale = np.sqrt(np.mean(ref[geo] ** 2)) if geo.any() else 1.0
    summary = {
        "shading": opts.shading, "spp": opts.image_spp, "size": [W, H], "pixels": int(geo.sum()),
        "integrator": _integrator(result)["type"],
        "camera": camera.source,
        "rms": float(np.sqrt(np.mean((ours[geo] - ref[geo]) ** 2)) / scale) if geo.any() else 0.0,
        "rms_robust": robust_rms(ours[geo], ref[geo]) / scale if geo.any() else 0.0,
        "median_relative": float(np.nanmedian(rel)) if geo.any() else 0.0,
        "p95_relative": float(np.nanpercentile(rel, 95)) if geo.any() else 0.0,
        # The mean of two renders has half the variance of one: its RMS noise is |a − b| / 2.
        "reference_noise_rms": float(np.sqrt(np.mean((ref_a[geo] - ref_b[geo]) ** 2)) / 2 / scale) if geo.any()
        else 0.0,
    }
    if spec_maps is not None:
        from validation.specular import split_sum_check

        summary["specular"] = split_sum_check(result, camera, seed=opts.seed)
        # Mitsuba's own principled BSDF, for scale: a different model (Disney diffuse, single scattering)
        pscene = _mitsuba_scene(mit, result, sensor, specular=("principled", spec_maps.table))
        pref = np.array(mi.render(pscene, spp=opts.image_spp, seed=3), dtype=np.float64)
        summary["specular"]["principled_rms"] = float(np.sqrt(np.mean((ours[geo] - pref[geo]) ** 2)) / scale) \
            if geo.any() else 0.0
    files = [write_exr(out_dir / "image_ours.exr", ours.astype(np.float32), tx),
             write_exr(out_dir / "image_mitsuba.exr", ref.astype(np.float32), tx),
             heat_map_figure(out_dir / "image_compare.png", ours, ref, rel, tx=tx,
                             integrator=_integrator(result)["type"])]
    return summary, files
