"""``ibl-pipeline``: the command line. Imports nothing heavy until a command runs."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from stages.common import defaults
from stages.common.errors import IblError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def _map_size(text: str) -> tuple[int, int]:
    """A diffuse-map size within :data:`defaults.MAX_RESOLUTION`."""
    w, h = _size(text)
    mw, mh = defaults.MAX_RESOLUTION
    if max(w, h) > mw or w * h > mw * mh:
        raise argparse.ArgumentTypeError(
            f"{text}: at most {mw}x{mh} ({mw * mh:,} texels: the bake would hold {w * h * 24 / 2**20:,.0f} MiB "
            f"of float64 irradiance plus its kernels)")
    return w, h


def _image_size(text: str) -> tuple[int, int]:
    """A render size within the OpenGL limits of :mod:`stages.common.defaults`."""
    w, h = _size(text)
    if max(w, h) > defaults.MAX_RENDER_SIDE or w * h > defaults.MAX_RENDER_PIXELS:
        raise argparse.ArgumentTypeError(
            f"{text}: at most {defaults.MAX_RENDER_SIDE} pixels a side and {defaults.MAX_RENDER_PIXELS:,} in all "
            f"({w * h * 16 / 2**30:.1f} GiB of float32 RGBA asked)")
    return w, h


def _int_in(lo: int, hi: int | None = None):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{v} is outside {lo}..{hi if hi is not None else ''}")
        return v
    return parse


def _float_in(lo: float | None = None, hi: float | None = None, open_lo: bool = True, open_hi: bool = True):
    """A finite float within (lo, hi) (ends open unless said otherwise; None: unbounded)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or (lo is not None and (v <= lo if open_lo else v < lo)) \
                or (hi is not None and (v >= hi if open_hi else v > hi)):
            span = f"{'(' if open_lo else '['}{lo if lo is not None else '-inf'}, " \
                   f"{hi if hi is not None else 'inf'}{')' if open_hi else ']'}"
            raise argparse.ArgumentTypeError(f"{text} is not a finite number in {span}")
        return v
    return parse


#: Schemes a Dask scheduler address may have (distributed's comm backends).
_DASK_SCHEMES = ("tcp", "tls", "ucx", "ws", "wss", "inproc")


def _dask_address(text: str) -> str:
    """``local``, or ``SCHEME://HOST[:PORT]`` (``tcp://scheduler:8786``)."""
    if text == "local":
        return text
    scheme, sep, rest = text.partition("://")
    host, _, port = rest.rpartition(":") if ":" in rest else (rest, "", "")
    if not sep or scheme not in _DASK_SCHEMES or not (host or rest) or (port and not port.isdigit()):
        raise argparse.ArgumentTypeError(
            f"expected 'local' or SCHEME://HOST[:PORT] with SCHEME one of {', '.join(_DASK_SCHEMES)}, got {text!r}")
    return text


#: Linear working spaces (kept here so --help needs no import of the colour module).
_WORKING_SPACES = ("lin_rec709_scene", "lin_ap1_scene", "lin_ap0_scene", "lin_rec2020_scene",
                   "lin_p3d65_scene", "lin_adobergb_scene", "lin_ciexyzd65_scene")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI's parser. With ``command`` (the one the arguments name), only that
    subcommand's options are added (argparse's option objects and help formatting: ~5 ms of
    a fresh process for the three it would not use); None adds every one."""
    parser = argparse.ArgumentParser(
        prog="ibl-pipeline",
        description="Image-based lighting for USD scenes: bake diffuse maps from HDR dome lights "
                    "and write per-vertex irradiance primvars (Unger et al. 2003).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, help_text, add_options in _COMMANDS:
        p = sub.add_parser(name, help=help_text, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        if command is None or command == name:
            add_options(p)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The subcommand ``argv`` names (its first word that is not an option), if it is one."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in {name for name, _, _ in _COMMANDS} else None


def _run_options(run) -> None:
    run.add_argument("scenes", type=Path, nargs="+", metavar="SCENE",
                     help="input .usda/.usdc/.usdz (never modified); several run as a batch")
    run.add_argument("-o", "--output", type=Path, default=None,
                     help="output layer (default: <scene stem>.ibl.usd beside the scene, binary usdc; "
                          "a .usda name writes text); one scene only")
    run.add_argument("--out-dir", type=Path, default=None, metavar="DIR",
                     help="batch: write each <scene stem>.ibl.usd into DIR (default: beside each scene)")
    run.add_argument("--jobs", type=_int_in(1, 1024), default=1, metavar="N",
                     help="batch: run N assets at once in worker processes (or N LocalCluster workers)")
    run.add_argument("--dask", type=_dask_address, default=None, metavar="ADDRESS",
                     help="batch: run the assets on a Dask cluster (tcp://host:8786), or 'local' for a "
                          "LocalCluster; --cache-dir must be storage every worker sees")
    run.add_argument("--dask-timeout", type=_float_in(0.0, 86400.0), default=20.0, metavar="SECONDS",
                     help="batch: how long to wait for the Dask scheduler")
    run.add_argument("--env", type=Path, default=None,
                     help="HDR lat-long file: lights a scene without a dome (authors a DomeLight_1) "
                          "or overrides every dome's texture")
    run.add_argument("--display-color", action="store_true",
                     help="also override primvars:displayColor with the radiance")
    _bake_options(run)
    _occlusion_options(run)
    run.add_argument("--write-transfer", action="store_true",
                     help="with --occlusion transfer: also write the transfer vectors (primvars:ibl:transfer)")
    run.add_argument("--write-maps", type=Path, default=None, metavar="DIR",
                     help="also write the diffuse maps as EXR into DIR")
    run.add_argument("--maps-only", action="store_true",
                     help="write no USD layer (use with --write-maps)")
    run.add_argument("--expand-instancers", action="store_true",
                     help="expand PointInstancers into per-instance meshes in the output layer "
                          "(otherwise they are listed as skipped)")
    _texel_options(run, "working colour space of the bake and of the primvars written")
    run.add_argument("--max-map-width", type=_int_in(defaults.MIN_MAP_WIDTH, defaults.MAX_MAP_WIDTH_LIMIT),
                     default=defaults.MAX_MAP_WIDTH, metavar="PIXELS",
                     help="lat-long maps wider than this are reduced (power-preserving) while read")
    run.add_argument("--cache-dir", type=Path, default=None,
                     help="diffuse-map cache (default: $IBL_PIPELINE_CACHE or ~/.cache/ibl-pipeline)")
    run.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    run.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    run.add_argument("--progress", action="store_true", default=None, help="force progress bars")
    _render_options(run, "--render")


def _render_command_options(render) -> None:
    _scene_options(render, "working colour space of the bake and of the EXR written")
    render.add_argument("-o", "--output", type=Path, required=True, help="PNG to write (an EXR beside it)")
    _render_options(render)


def _validate_options(val) -> None:
    _scene_options(val, "working colour space of the bake and the references")
    val.add_argument("-o", "--out", type=Path, default=None, help="report directory (default: SCENE.validate/)")
    val.add_argument("--spp", type=_int_in(1, defaults.MAX_SPP), default=defaults.VALIDATE_SPP,
                     help="Mitsuba samples per vertex (each: envmap + cosine, MIS)")
    val.add_argument("--max-points", type=_int_in(1, 10**7), default=defaults.VALIDATE_MAX_POINTS,
                     help="validate at most this many vertices (random subset)")
    val.add_argument("--no-occlusion", action="store_true", help="skip the occluded reference (the model error)")
    val.add_argument("--seed", type=int, default=0, help="seed of the vertex subset and the sample sets")
    val.add_argument("--image", action="store_true",
                     help="also compare an OpenGL render with a Mitsuba render of the same camera")
    val.add_argument("--image-size", type=_image_size, default="320x180", help="image size WxH for --image")
    val.add_argument("--image-spp", type=_int_in(1, defaults.MAX_SPP), default=256, help="Mitsuba samples per pixel for --image")
    val.add_argument("--shading", default="vertex", choices=("vertex", "pixel"), help="OpenGL shading for --image")
    val.add_argument("--specular", default="on", choices=("on", "off"),
                     help="--image with --shading pixel: the materials' specular lobes, against matching Mitsuba BSDFs")
    val.add_argument("--camera", default=None, help="camera prim path for --image (default: the first camera)")
    val.add_argument("--sweep", action="store_true",
                     help="time every bake method and setting and Mitsuba at 16..4096 spp: error_vs_time.png")
    val.add_argument("--against", type=Path, default=None, metavar="REFDIR",
                     help="compare with a stored reference; exit 3 when outside its tolerances")
    val.add_argument("--update-refs", type=Path, default=None, metavar="REFDIR",
                     help="store this run's reference (refs.npz, refs.json) in REFDIR")
    val.add_argument("--rms-tolerance", type=_float_in(0.0, 1.0), default=defaults.TOLERANCE,
                     help="--update-refs: largest relative RMS error")
    val.add_argument("--max-tolerance", type=_float_in(0.0, 1.0, open_hi=False), default=0.05,
                     help="--update-refs: largest max error (of max E)")


def _bake_command_options(bake) -> None:
    bake.add_argument("hdr", type=Path, help="lat-long radiance map (USD dome orientation)")
    bake.add_argument("-o", "--output", type=Path, required=True, help="diffuse map EXR to write")
    from stages.envmap.layouts import LAYOUTS

    bake.add_argument("--layout", default="automatic", choices=("automatic", *LAYOUTS.names),
                      help="texture layout (automatic: what the file declares, else 2:1 latlong or 3:4 cross)")
    _texel_options(bake, "working colour space of the map written")
    _bake_options(bake)


_COMMANDS = (
    ("run", "light a USD scene and write the output layer", _run_options),
    ("render", "render the lit scene with OpenGL (EGL, headless)", _render_command_options),
    ("validate", "judge our per-vertex irradiance against Mitsuba 3 references", _validate_options),
    ("bake", "bake a lat-long HDR into a diffuse (irradiance) map EXR", _bake_command_options),
)


def _occlusion_options(p) -> None:
    p.add_argument("--occlusion", default="none", choices=("none", "ao", "transfer"),
                   help="none: the paper's unoccluded lookup; ao: visible fraction x E(bent normal); "
                        "transfer: shadowed SH transfer plus shadow rays for the bright sources")
    p.add_argument("--occlusion-rays", type=_int_in(1, defaults.MAX_OCCLUSION_RAYS), default=defaults.OCCLUSION_RAYS,
                   metavar="K", help="rays per vertex for --occlusion")
    p.add_argument("--occlusion-order", type=_int_in(0, defaults.MAX_OCCLUSION_ORDER),
                   default=defaults.OCCLUSION_ORDER, metavar="N", help="SH order of --occlusion transfer")


def _scene_options(p, color_space_help: str) -> None:
    """The scene, its lighting and the bake: what render and validate read like run."""
    p.add_argument("scene", type=Path, help="input .usda/.usdc/.usdz")
    p.add_argument("--env", type=Path, default=None, help="HDR lat-long file to light a scene without a dome")
    p.add_argument("--expand-instancers", action="store_true",
                   help="expand PointInstancers into per-instance meshes (otherwise they are skipped)")
    _bake_options(p)
    _occlusion_options(p)
    _texel_options(p, color_space_help)
    p.add_argument("--cache-dir", type=Path, default=None, help="diffuse-map cache")


def _render_options(p, flag: str | None = None) -> None:
    if flag:
        p.add_argument(flag, type=Path, default=None, metavar="IMAGE.png",
                       help="also render with OpenGL into IMAGE.png (+ .exr), reusing this run's bake")
    p.add_argument("--camera", default=None, help="camera prim path (default: the first camera)")
    p.add_argument("--size", type=_image_size, default="640x360", help="image size WxH")
    p.add_argument("--shading", default="vertex", choices=("vertex", "pixel"),
                   help="vertex: the paper's per-vertex colours; pixel: diffuse-map lookup per fragment")
    p.add_argument("--specular", default="on", choices=("on", "off"),
                   help="pixel shading: the materials' specular lobes from the dome's prefiltered ladder (on), "
                        "or diffuse only (off)")
    p.add_argument("--exposure", type=_float_in(-64.0, 64.0), default=0.0, help="display exposure (EV) for the PNG")
    p.add_argument("--tone", default="none", choices=("none", "filmic"),
                   help="display tone curve after the exposure: none (clip at 1) or filmic (ACES fit)")
    p.add_argument("--frames", type=_frames, default=(), metavar="A:B[:STEP]",
                   help="render time codes A..B (inclusive) as a numbered sequence NAME.####.png")
    p.add_argument("--turntable", type=_int_in(0, 100_000), default=0, metavar="N",
                   help="render N frames with the camera turning once around the scene's up axis")


def _frames(text: str) -> tuple[float, ...]:
    """``A:B`` or ``A:B:STEP`` -> the time codes A, A+STEP, ..., B (inclusive)."""
    try:
        parts = [float(x) for x in text.split(":")]
    except ValueError:
        parts = []
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] <= 0) or parts[1] < parts[0]:
        raise argparse.ArgumentTypeError(f"expected A:B or A:B:STEP with A <= B and STEP > 0, got {text!r}")
    a, b, step = parts[0], parts[1], parts[2] if len(parts) == 3 else 1.0
    n = math.floor((b - a) / step + 1e-9) + 1
    return tuple(float(a + i * step) for i in range(n))


def _texel_options(p, color_space_help: str) -> None:
    p.add_argument("--sanitize", nargs="?", const="zero", default=None, choices=("zero", "mean"),
                   help="replace bad texels instead of failing: NaN/Inf by 0 (zero) or by the mean "
                        "of their good neighbours (mean); negatives by 0")
    p.add_argument("--color-space", default="lin_rec709_scene", choices=_WORKING_SPACES, help=color_space_help)


def _bake_options(p) -> None:
    p.add_argument("--resolution", type=_map_size, default="{}x{}".format(*defaults.RESOLUTION),
                   help="diffuse-map size WxH (at most {}x{})".format(*defaults.MAX_RESOLUTION))
    from stages.envmap.bake import BAKE_METHODS

    p.add_argument("--method", default="auto", choices=BAKE_METHODS.names,
                   help="bake method: " + "; ".join(f"{m.name}: {m.help}" for m in BAKE_METHODS.values()))
    p.add_argument("--tolerance", type=_float_in(0.0, 1.0), default=defaults.TOLERANCE,
                   help="auto: largest relative RMS (and max) error of E over the sphere")
    p.add_argument("--sh-order", type=_int_in(0, defaults.MAX_SH_ORDER), default=2,
                   help=f"sh: SH order, 0..{defaults.MAX_SH_ORDER} (2 = 9 coefficients)")
    p.add_argument("--sh-window", default="none", choices=("none", "hann", "lanczos", "auto"),
                   help="sh: window on the SH bands (auto: narrow until E >= 0)")
    p.add_argument("--sh-json", type=Path, default=None, metavar="FILE",
                   help="also write the SH coefficients (--sh-order, --sh-window) as JSON")


def _version() -> str:
    from stages.common import __version__

    return __version__


def _cmd_run(args, parser) -> int:
    from pipeline.cache import default_cache_dir
    from pipeline.run import RunOptions, run

    if args.maps_only and args.write_maps is None:
        parser.error("--maps-only needs --write-maps DIR")
    if args.write_transfer and args.occlusion != "transfer":
        parser.error("--write-transfer needs --occlusion transfer")
    batch = len(args.scenes) > 1 or args.jobs > 1 or args.dask is not None or args.out_dir is not None
    if batch:
        for flag, value in (("-o", args.output), ("--render", args.render), ("--sh-json", args.sh_json),
                            ("--dry-run", args.dry_run or None)):
            if value is not None:
                parser.error(f"{flag} names one output; with several scenes use --out-dir DIR")
        if args.jobs < 1:
            parser.error("--jobs must be at least 1")
    opts = RunOptions(
        scene=args.scenes[0], out=args.output, env=args.env, display_color=args.display_color,
        resolution=args.resolution, method=args.method, tolerance=args.tolerance, sh_order=args.sh_order,
        sh_window=args.sh_window, sh_json=args.sh_json, write_maps=args.write_maps,
        maps_only=args.maps_only, sanitize=args.sanitize, color_space=args.color_space,
        max_map_width=args.max_map_width,
        cache_dir=None if args.no_cache else (args.cache_dir or default_cache_dir()),
        dry_run=args.dry_run, expand_instancers=args.expand_instancers,
        render=args.render, render_size=args.size, shading=args.shading, specular=args.specular,
        exposure=args.exposure, camera=args.camera, frames=args.frames, turntable=args.turntable, tone=args.tone,
        occlusion=args.occlusion, occlusion_rays=args.occlusion_rays, occlusion_order=args.occlusion_order,
        write_transfer=args.write_transfer,
    )
    if batch:
        return _run_batch(args, opts)
    result = run(opts, progress=args.progress)
    if args.dry_run:
        return 0
    _print_result(result)
    return 0


def _print_result(result) -> None:
    """A run's results on stdout: what was written, notes, what was expanded, tessellated
    and skipped (with the reason), warnings."""
    if result.output:
        print(f"wrote {result.output}: {result.lit} meshes lit")
    for f in result.files:
        print(f"wrote {f}")
    for note in result.notes:
        print(f"note: {note}")
    for path, what in result.scene_list("expanded"):
        print(f"instancer {path}: {what}")
    for path, what in result.scene_list("tessellated"):
        print(f"gprim {path}: {what}")
    for path, reason in result.scene_list("skipped"):
        print(f"skipped {path}: {reason}")
    for w in result.warnings:
        print(f"warning: {w}")


def _run_batch(args, template) -> int:
    """``run`` over several scenes: exit 0 if every asset succeeded, 1 otherwise."""
    import dataclasses

    from pipeline import batch
    from stages.usd.layer import DEFAULT_SUFFIX

    if args.out_dir is not None:
        try:
            args.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise IblError(f"{args.out_dir}: cannot create the output directory: {exc.strerror}") from None
    opts_list = []
    for scene in args.scenes:
        out = args.out_dir / (scene.name.split(".")[0] + DEFAULT_SUFFIX) if args.out_dir is not None else None
        opts_list.append(dataclasses.replace(template, scene=scene, out=out))
    names = [o.output for o in opts_list]
    if len(set(names)) != len(names):
        raise IblError("two scenes would write the same output; give them different names or directories")
    if args.dask is not None:
        results = batch.run_dask(opts_list, args.dask, args.jobs, sys.stderr, args.dask_timeout)
    else:
        results = batch.run_local(opts_list, args.jobs, sys.stderr)
    print(batch.summary_table(results))
    for r in results:
        for w in r.warnings:
            print(f"warning: {Path(r.scene).name}: {w}")
    return 0 if all(r.ok for r in results) else 1


def _cmd_render(args, parser) -> int:
    from pipeline.cache import default_cache_dir
    from pipeline.run import RunOptions, run

    if args.output.suffix.lower() != ".png":
        parser.error(f"output must be a .png file, got {args.output}")
    opts = RunOptions(
        scene=args.scene, env=args.env, resolution=args.resolution, method=args.method, tolerance=args.tolerance,
        sh_order=args.sh_order, sh_window=args.sh_window, cache_dir=args.cache_dir or default_cache_dir(),
        render=args.output, wants=frozenset({"images"}), why_absent={"layer": "ibl-pipeline render writes no layer"},
        render_size=args.size, shading=args.shading, specular=args.specular,
        exposure=args.exposure, camera=args.camera, frames=args.frames, turntable=args.turntable, tone=args.tone,
        sanitize=args.sanitize, color_space=args.color_space, occlusion=args.occlusion,
        occlusion_rays=args.occlusion_rays, occlusion_order=args.occlusion_order,
        expand_instancers=args.expand_instancers,
    )
    _print_result(run(opts))
    return 0


def _cmd_validate(args, parser) -> int:
    from pipeline.cache import default_cache_dir
    from validation.validate import ValidateOptions, validate

    opts = ValidateOptions(
        scene=args.scene, out=args.out, env=args.env, resolution=args.resolution, method=args.method,
        tolerance=args.tolerance, sh_order=args.sh_order, sh_window=args.sh_window, sanitize=args.sanitize,
        color_space=args.color_space, cache_dir=args.cache_dir or default_cache_dir(), spp=args.spp,
        max_points=args.max_points, occluded=not args.no_occlusion, seed=args.seed, image=args.image,
        image_size=args.image_size, image_spp=args.image_spp, shading=args.shading, specular=args.specular,
        camera=args.camera,
        sweep=args.sweep, against=args.against, update_refs=args.update_refs,
        rms_tolerance=args.rms_tolerance, max_tolerance=args.max_tolerance, occlusion=args.occlusion,
        occlusion_rays=args.occlusion_rays, occlusion_order=args.occlusion_order,
        expand_instancers=args.expand_instancers,
    )
    rep, status = validate(opts)
    pct = lambda x: f"{100 * x:.3f}%"  # noqa: E731
    print(f"validated {rep['points']} of {rep['lit_elements']} lit vertices, {rep['spp']} spp, "
          f"Mitsuba {rep['mitsuba']['variant']}; bake {rep['method']}")
    m = rep["method_error"]
    if "total_error" in rep:
        t = rep["total_error"]
        print(f"total error (--occlusion {rep['occlusion']['model']} vs Mitsuba's occluded reference): "
              f"{pct(t['rms'])} RMS, {pct(t['max'])} max (reference noise {pct(t['reference_noise_rms'])})")
    print(f"method error (vs unoccluded reference): {pct(m['rms'])} RMS, {pct(m['max'])} max "
          f"(reference noise {pct(m['reference_noise_rms'])})")
    if "model_error" in rep:
        print(f"model error (vs occluded reference): {pct(rep['model_error']['rms'])} RMS, "
              f"{pct(rep['model_error']['max'])} max")
    g = rep["convention_gap"]
    print(f"convention gap (aligned vs Mitsuba's own texel convention): {pct(g['rms'])} RMS, {pct(g['max'])} max")
    if "image" in rep:
        print(f"image: {pct(rep['image']['rms'])} RMS over {rep['image']['pixels']} geometry pixels")
    if "regression" in rep:
        for c in rep["regression"]["checks"]:
            print(f"regression: {c}")
        print("regression: " + ("passed" if rep["regression"]["passed"] else "FAILED"))
    for f in rep["files"]:
        print(f"wrote {f}")
    for w in rep["warnings"]:
        print(f"warning: {w}")
    return status


def _cmd_bake(args, parser) -> int:
    import time

    from stages.common.atomic import Transaction, check_destinations
    from stages.envmap import bake as bake_stage
    from stages.envmap.radiance import load_radiance_map
    from stages.images.io import write_exr

    if args.output.suffix.lower() != ".exr":
        parser.error(f"output must be an .exr file, got {args.output}")
    if args.sh_json is not None and args.sh_json.suffix.lower() != ".json":
        parser.error(f"--sh-json must name a .json file, got {args.sh_json}")
    check_destinations([args.output] + ([args.sh_json] if args.sh_json is not None else []), [args.hdr])
    t0 = time.perf_counter()
    m = load_radiance_map(str(args.hdr), args.layout, args.sanitize, args.color_space)
    t1 = time.perf_counter()
    params = bake_stage.option_params(args.method, args.tolerance, args.sh_order, args.sh_window)
    dmap = bake_stage.bake(m.L, args.resolution, args.method, **params)
    t2 = time.perf_counter()
    lines = [f"warning: {w}" for w in m.warnings]
    lines.append("method: " + bake_stage.BAKE_METHODS[args.method].summary_line(dmap.info, m.L))
    with Transaction() as tx:
        write_exr(args.output, dmap.E, tx)
        if args.sh_json is not None:
            from stages.envmap.sh_json import dome_sh, write_sh_json

            write_sh_json(args.sh_json, [dome_sh("", m, [1.0, 1.0, 1.0], args.sh_order, args.sh_window)],
                          args.color_space, tx)
            lines.append(f"wrote {args.sh_json}")
    lines.append(f"wrote {args.output}: {args.resolution[0]}x{args.resolution[1]} from {m.L.shape[1]}x{m.L.shape[0]}; "
                 f"read {t1 - t0:.2f} s, bake {t2 - t1:.2f} s")
    print("\n".join(lines))
    return 0


#: Exit statuses (OpenUSD tools' convention, plus the shell's for signals).
EXIT_ERROR, EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 1, 2, 130, 143


class Terminated(BaseException):
    """SIGTERM (what ``timeout`` and schedulers send), raised in the main thread like Ctrl-C's
    KeyboardInterrupt so every transaction on the way out is aborted."""


def _raise_terminated(signum, frame):
    raise Terminated()


def _fail(text: str) -> int:
    print(f"ibl-pipeline: error: {text}", file=sys.stderr)
    return EXIT_ERROR


def one_line(exc: BaseException) -> str:
    """An exception from a library, as the one line a user sees (naming the file where the
    exception knows it)."""
    import zipfile

    from stages.usd.read import tf_message

    if isinstance(exc, MemoryError):
        return "out of memory (an image, mesh or map is too large for this machine)"
    if isinstance(exc, OSError):
        where = exc.filename or ""
        what = exc.strerror or str(exc) or type(exc).__name__
        return f"{where}: {what}" if where else what
    if type(exc).__module__.startswith("pxr"):
        return f"USD: {tf_message(exc)}"
    if isinstance(exc, zipfile.BadZipFile | EOFError):
        return f"corrupt archive: {exc}"
    return f"internal error ({type(exc).__name__}: {exc}); please report it with the command that caused it"


def _sweep_stale_temporaries(args) -> None:
    """Our temporaries left in the directories this command writes to by a killed process."""
    from stages.common.atomic import sweep_stale

    paths = [getattr(args, name, None) for name in ("output", "out", "render", "sh_json")]
    dirs = [Path(p).parent for p in paths if p is not None]
    for name in ("out_dir", "write_maps", "out"):
        d = getattr(args, name, None)
        if d is not None:
            dirs.append(Path(d))
    for scene in getattr(args, "scenes", None) or [getattr(args, "scene", None)]:
        if scene is not None:
            dirs.append(Path(scene).parent)
    sweep_stale(dirs)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 runtime error, 2 usage error, 130
    interrupted, 143 terminated). Every failure is one ``ibl-pipeline: error:`` line on
    stderr, and no output of a failed command remains."""
    import signal
    import threading

    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    if getattr(args, "frames", ()) and getattr(args, "turntable", 0):
        parser.error("--frames and --turntable: give one of them")
    commands = {"run": _cmd_run, "bake": _cmd_bake, "render": _cmd_render, "validate": _cmd_validate}
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    try:
        _sweep_stale_temporaries(args)
        return commands[args.command](args, parser)
    except IblError as exc:
        return _fail(str(exc))
    except KeyboardInterrupt:
        print("ibl-pipeline: interrupted; no output was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Terminated:
        print("ibl-pipeline: terminated (SIGTERM); no output was written", file=sys.stderr)
        return EXIT_TERMINATED
    except Exception as exc:  # a library's failure: one line, never a traceback
        import os

        if os.environ.get("IBL_PIPELINE_TRACEBACK"):
            raise
        return _fail(one_line(exc))
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


def entry() -> None:
    """The ``ibl-pipeline`` console script: :func:`main`, then :func:`quick_exit`."""
    quick_exit(main())


def quick_exit(code: int) -> None:
    """End the process with ``code`` without the interpreter's teardown, which frees
    numpy's and USD's objects one by one (35-45 ms of a 0.6 s run here): stdout and
    stderr are flushed and every ``atexit`` handler runs (the USDZ temporary directory,
    logging), then ``os._exit``. Where another thread is still alive, the normal exit
    (which joins it) is taken instead."""
    import atexit
    import os
    import threading

    if threading.active_count() > 1:
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach it
            pass
    atexit._run_exitfuncs()  # the handlers sys.exit would have run (CPython's own hook)
    os._exit(code)


if __name__ == "__main__":
    entry()
