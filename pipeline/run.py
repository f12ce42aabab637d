"""Run the planned stages for one scene, printing one line per stage with its reason."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, TextIO

import numpy as np

import pipeline
from pipeline import defaults
from pipeline.cache import DiffuseMapCache, cache_key
from pipeline.errors import IblError
from pipeline.plan import plan

DEFAULT_RESOLUTION = defaults.RESOLUTION


@dataclass
class RunOptions:
    """Everything ``ibl-pipeline run`` was asked to do."""

    scene: Path
    out: Path | None = None
    env: Path | None = None
    display_color: bool = False
    resolution: tuple[int, int] = DEFAULT_RESOLUTION
    method: str = "auto"
    tolerance: float = defaults.TOLERANCE
    sh_order: int = 2
    sh_window: str = "none"
    sh_json: Path | None = None
    write_maps: Path | None = None
    maps_only: bool = False
    sanitize: str | None = None  # None (bad texels are an error), "zero" or "mean"
    color_space: str = "lin_rec709_scene"
    max_map_width: int = defaults.MAX_MAP_WIDTH
    cache_dir: Path | None = None
    dry_run: bool = False
    expand_instancers: bool = False
    render: Path | None = None  # PNG path; an EXR of the radiance is written beside it
    render_only: bool = False  # ibl-pipeline render: no layer
    values_only: bool = False  # ibl-pipeline validate: per-vertex values in memory, nothing written
    render_size: tuple[int, int] = (640, 360)
    shading: str = "vertex"
    exposure: float = 0.0
    camera: str | None = None
    frames: tuple[float, ...] = ()  # render these time codes as a numbered sequence
    turntable: int = 0  # render N frames with the camera turning once around the scene
    tone: str = "none"  # display tone curve for the PNG: none (clip) or filmic

    @property
    def output(self) -> Path:
        if self.out is not None:
            return Path(self.out)
        scene = Path(self.scene)
        return scene.with_name(scene.name.split(".")[0] + ".ibl.usda")

    def requested(self) -> set[str]:
        if self.values_only:
            return {"vertex_values"}
        req = set() if (self.maps_only or self.render_only) else {"layer"}
        if self.write_maps is not None:
            req.add("map_files")
        if self.render is not None:
            req.add("images")
        return req


@dataclass
class StageReport:
    name: str
    status: str  # ran / cached / skipped
    reason: str
    seconds: float
    detail: str = ""


@dataclass
class RunResult:
    """What a run did: stage reports, outputs, counts, warnings."""

    stages: list[StageReport] = field(default_factory=list)
    output: Path | None = None
    map_files: list[Path] = field(default_factory=list)
    lit: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    expanded: list[tuple[str, str]] = field(default_factory=list)
    tessellated: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    images: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    baked: int = 0  # diffuse maps this run baked (the rest came from the cache)
    cached: int = 0
    # What the stages computed, for callers that go on from here (validation, benches).
    scene: object = None
    domes: list = field(default_factory=list)
    maps: list = field(default_factory=list)  # the DiffuseMap of each dome
    shadings: list = field(default_factory=list)
    color_space: str = "lin_rec709_scene"  # the working space of everything above


class _Log:
    def __init__(self, stream: TextIO):
        self.stream = stream

    def stage(self, rep: StageReport) -> None:
        secs = f"{rep.seconds:6.2f} s" if rep.status in ("ran", "cached") else " " * 8
        detail = f"  [{rep.detail}]" if rep.detail else ""
        print(f"[{rep.name:<11}] {rep.status:<9} {secs}  {rep.reason}{detail}", file=self.stream, flush=True)


def _authored_dome(scene, env: Path):
    """DomeData for the DomeLight_1 that ``--env`` authors in a scene without a dome."""
    import schemas
    from stages.scene import DomeData

    times = [None] + sorted({t for m in scene.meshes for t in m.times if t is not None})
    n = len(times)
    return DomeData(
        path=schemas.AUTHORED_DOME_PATH, schema="DomeLight_1", texture=str(Path(env).resolve()),
        texture_format="latlong", pole_axis="Z" if scene.up_axis == "Z" else "Y", times=times,
        l2w=[np.eye(4)] * n, intensity=[1.0] * n, exposure=[0.0] * n, color=[np.ones(3)] * n,
        enable_color_temperature=[False] * n, color_temperature=[6500.0] * n, diffuse=[1.0] * n,
        authored_by_us=True,
    )


def run(opts: RunOptions, stream: TextIO | None = None, progress: bool | None = None) -> RunResult:
    """Plan and run the stages for ``opts``; raises IblError on bad input (nothing written).

    Stage lines go to ``stream`` (default: stderr).
    """
    from stages import bake as bake_stage
    from stages import radiance as radiance_stage
    from stages import scene as scene_stage

    stream = sys.stderr if stream is None else stream
    log = _Log(stream)
    result = RunResult()
    why = {"layer": "ibl-pipeline render writes no layer"} if opts.render_only else \
        {"layer": "ibl-pipeline validate writes no layer"} if opts.values_only else None
    decisions = {d.stage.name: d for d in plan(opts.requested(), why_absent=why)}
    if opts.dry_run:
        for d in decisions.values():
            log.stage(StageReport(d.stage.name, "would run" if d.run else "skipped", d.reason, 0.0))
        return result
    if opts.env is not None and not Path(opts.env).is_file():
        raise IblError(f"{opts.env}: --env file not found")
    if "layer" in opts.requested():
        from stages.write import check_output_path

        check_output_path(opts.output, [str(opts.scene)])

    def timed(name: str, fn: Callable, detail: Callable = lambda r: ""):
        t0 = time.perf_counter()
        out = fn()
        rep = StageReport(name, "ran", decisions[name].reason, time.perf_counter() - t0, detail(out))
        result.stages.append(rep)
        log.stage(rep)
        return out

    def skip(name: str):
        rep = StageReport(name, "skipped", decisions[name].reason, 0.0)
        result.stages.append(rep)
        log.stage(rep)

    # scene
    if opts.frames and opts.turntable:
        raise IblError("--frames and --turntable: give one of them")
    scene = timed("scene", lambda: scene_stage.read_scene(opts.scene, opts.expand_instancers, opts.frames),
                  lambda s: f"{len(s.meshes)} meshes, {len(s.domes)} domes, {len(s.skipped)} skipped"
                  + (f", {len(s.expanded)} instancers expanded" if s.expanded else ""))
    dome_edits = []
    from stages.write import DomeEdit

    if opts.env is not None:
        if scene.domes:
            for d in scene.domes:
                d.texture = str(Path(opts.env).resolve())
                d.texture_format = "latlong"
                dome_edits.append(DomeEdit(d.path, d.texture, define=False))
        else:
            scene.domes.append(_authored_dome(scene, opts.env))
            dome_edits.append(DomeEdit(scene.domes[0].path, scene.domes[0].texture, define=True))
    if not scene.domes:
        raise IblError(f"{opts.scene}: scene has no DomeLight or DomeLight_1; pass --env HDR to light it")
    needs_meshes = decisions["shade"].run
    if needs_meshes and not scene.meshes:
        raise IblError(f"{opts.scene}: no meshes to light" +
                       (f" ({len(scene.skipped)} prims skipped)" if scene.skipped else ""))
    result.skipped = list(scene.skipped)
    result.expanded = list(scene.expanded)
    result.tessellated = list(scene.tessellated)

    # radiance
    def do_radiance():
        maps, domes = {}, []
        for d in scene.domes:
            key = (d.texture, d.texture_format, d.texture_color_space)
            if key not in maps:
                maps[key] = radiance_stage.load_radiance_map(
                    d.texture, d.texture_format, opts.sanitize, opts.color_space,
                    d.texture_color_space, opts.max_map_width)
            domes.append(radiance_stage.dome_radiance(d, maps[key], opts.color_space))
        return domes

    domes = timed("radiance", do_radiance,
                  lambda ds: ", ".join(sorted({f"{Path(d.map.source).name or 'untextured'} "
                                               f"{d.map.L.shape[1]}x{d.map.L.shape[0]}" for d in ds})))
    for d in domes:
        result.warnings.extend(w for w in d.map.warnings if w not in result.warnings)

    # bake (content-addressed cache; each distinct texture baked once per run)
    cache = DiffuseMapCache(opts.cache_dir)
    version = bake_stage.BAKE_VERSION.get(opts.method)
    if version is None:
        raise IblError(f"unknown bake method {opts.method!r}; valid: {', '.join(sorted(bake_stage.BAKE_METHODS))}")
    params = bake_stage.option_params(opts.method, opts.tolerance, opts.sh_order, opts.sh_window)
    mkey = bake_stage.method_key(opts.method, params)
    t0 = time.perf_counter()
    maps_by_hash: dict = {}
    baked = hits = 0
    for d in domes:
        if d.map.content_hash in maps_by_hash:
            continue
        key = cache_key(d.map.content_hash, d.map.layout, mkey, opts.resolution, version)
        dmap = cache.get(key)
        if dmap is None:
            with cache.lock(key):  # another process baking the same map: wait for it, then read it
                dmap = cache.get(key)
                if dmap is None:
                    dmap = bake_stage.bake(d.map.L, opts.resolution, opts.method, **params)
                    baked += 1
                    try:
                        cache.put(key, dmap)
                    except OSError as exc:
                        result.warnings.append(f"cache {opts.cache_dir} not written: {exc.strerror}")
                else:
                    hits += 1
        else:
            hits += 1
        maps_by_hash[d.map.content_hash] = (d.map.source, dmap)
        if "reason" in dmap.info:
            result.notes.append(f"{Path(d.map.source).name or 'untextured dome'}: auto chose {dmap.info['reason']}")
        if dmap.info.get("sources"):
            result.notes.append(f"{Path(d.map.source).name}: hybrid took {dmap.info['sources']} texel(s) carrying "
                                f"{dmap.info['power_fraction']:.1%} of the power as exact sources")
        if dmap.info.get("clamped_texels"):
            result.notes.append(f"{Path(d.map.source).name}: SH went negative at {dmap.info['clamped_texels']} "
                                f"diffuse-map texel(s), clamped to 0")
    result.baked, result.cached = baked, hits
    dome_maps = [maps_by_hash[d.map.content_hash][1] for d in domes]  # the DiffuseMap of each dome
    size = f"{opts.resolution[0]}x{opts.resolution[1]} {mkey}"
    if baked:
        reason = decisions["bake"].reason + (": no cached map" if opts.cache_dir else ": cache disabled")
        rep = StageReport("bake", "ran", reason, time.perf_counter() - t0, f"{baked} baked, {hits} cached, {size}")
    else:
        rep = StageReport("bake", "cached", f"cached: {hits} map(s) with the same texels, method, size and code version",
                          time.perf_counter() - t0, size)
    result.stages.append(rep)
    log.stage(rep)
    dome_shs = []
    if opts.sh_json is not None or opts.method == "sh":
        from stages.sh_export import dome_sh, write_sh_json

        dome_shs = [dome_sh(d.path, d.map, d.scale[0], opts.sh_order, opts.sh_window) for d in domes]
        if opts.sh_json is not None:
            result.map_files.append(write_sh_json(opts.sh_json, dome_shs, opts.color_space))

    # export_maps
    if decisions["export_maps"].run:
        from stages.export_maps import export_maps

        files = timed("export_maps", lambda: export_maps(
            opts.write_maps, {(src, h): m for h, (src, m) in maps_by_hash.items()}), lambda f: f"{len(f)} EXR")
        result.map_files.extend(files)
    else:
        skip("export_maps")

    # shade
    if decisions["shade"].run:
        from stages.shade import shade_mesh
        from stages.shade_kernel import MIN_NORMALS

        # The compiled kernel pays for its load (~0.4 s) once the scene has enough normals.
        compiled = sum(len(m.local_normals[0]) * len(m.times) for m in scene.meshes) >= MIN_NORMALS

        def do_shade():
            out = []
            for m in _progress(scene.meshes, "shade", stream, progress):
                out.append(shade_mesh(m, domes, dome_maps, opts.color_space, compiled))
            return out

        shadings = timed("shade", do_shade, lambda s: f"{len(s)} meshes, {sum(x.irradiance[0].shape[0] for x in s)} values")
        degenerate = sum(s.degenerate_normals for s in shadings)
        if degenerate:
            result.warnings.append(f"{degenerate} zero-length normal(s) got E = 0")
    else:
        skip("shade")
        shadings = []

    # write
    if decisions["write"].run:
        from stages.write import Provenance, write_layer

        prov = Provenance(
            method=_provenance_method(mkey, dome_maps),
            map_size=opts.resolution,
            hdr_hashes=tuple(d.map.content_hash for d in domes), domes=tuple(d.path for d in domes),
            version=pipeline.__version__, color_space=opts.color_space,
        )
        writable = [s for s, m in zip(shadings, scene.meshes) if m.gprim is None]
        result.output = timed("write", lambda: write_layer(
            opts.output, str(opts.scene), scene.metadata, writable, prov, dome_edits, opts.display_color,
            scene.expansion_layer, dome_shs),
            lambda p: str(p))
        result.lit = len(writable)
    else:
        skip("write")

    result.scene, result.domes, result.maps, result.shadings = scene, domes, dome_maps, shadings
    result.color_space = opts.color_space
    if decisions["render"].run:
        result.images = timed("render", lambda: _render(opts, scene, domes, dome_maps, shadings, result),
                              lambda paths: ", ".join(str(p) for p in paths) if len(paths) <= 2
                              else f"{len(paths) // 2} frames: {paths[0]} ... {paths[-2]} (+ EXR)")
    else:
        skip("render")
    return result


def _render(opts, scene, domes, maps, shadings, result) -> list[Path]:
    """The render stage: cameras, OpenGL frames, EXR + PNG per frame written atomically.

    One frame at the first output time; with ``frames``, one per time code (``NAME.0001.png``
    for frame 1); with ``turntable`` N, N frames with the camera turned 360°/N each time.
    """
    from stages import render as render_stage
    from stages.export_maps import write_exr

    W, H = opts.render_size
    aspect = W / H
    times = list(opts.frames) or [render_stage.first_time(scene.meshes)] * max(opts.turntable, 1)
    camera_at, note = render_stage.scene_camera(scene, opts.camera, aspect, times)
    if note:
        result.notes.append(f"render: {note}")
    if opts.turntable:
        lo, hi = render_stage.scene_bounds(scene.meshes, times)
    png = Path(opts.render)
    sequence = len(times) > 1 or bool(opts.frames)
    written = []
    with render_stage.Renderer((W, H), domes, maps, opts.shading, opts.color_space) as renderer:
        for i, t in enumerate(_progress(times, "render", sys.stderr, None)):
            camera = camera_at(t)
            if opts.turntable:
                camera = render_stage.orbit(camera, (lo + hi) / 2, scene.up_axis, 2 * np.pi * i / opts.turntable)
            img = renderer.frame(scene.meshes, shadings, camera, t)
            number = i + 1 if opts.turntable or t is None or t != int(t) else int(t)
            out = png.with_name(f"{png.stem}.{number:04d}.png") if sequence else png
            write_exr(out.with_suffix(".exr"), img)
            render_stage.write_png(out, render_stage.to_display(img, opts.exposure, opts.tone))
            written += [out, out.with_suffix(".exr")]
    return written


def _provenance_method(mkey: str, maps) -> str:
    """The method for customData: for auto, what it chose (``auto -> hybrid``)."""
    chosen = sorted({m.info.get("chosen", "") for m in maps} - {""})
    return mkey + (" -> " + "/".join(chosen) if chosen else "")


def _progress(items, desc: str, stream: TextIO, enabled: bool | None):
    """Wrap ``items`` in a tqdm bar on ``stream`` when it is a terminal (or when asked)."""
    if enabled is None:
        enabled = hasattr(stream, "isatty") and stream.isatty() and len(items) > 1
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, file=stream, leave=False, unit="mesh")
