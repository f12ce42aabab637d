"""``ibl-pipeline``: the command line. Imports nothing heavy until a command runs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


#: Linear working spaces (kept here so --help needs no import of the colour module).
_WORKING_SPACES = ("lin_rec709_scene", "lin_ap1_scene", "lin_ap0_scene", "lin_rec2020_scene",
                   "lin_p3d65_scene", "lin_adobergb_scene", "lin_ciexyzd65_scene")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ibl-pipeline",
        description="Image-based lighting for USD scenes: bake diffuse maps from HDR dome lights "
                    "and write per-vertex irradiance primvars (Unger et al. 2003).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = sub.add_parser("run", help="light a USD scene and write the output layer",
                         formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    run.add_argument("scene", type=Path, help="input .usda/.usdc/.usdz (never modified)")
    run.add_argument("-o", "--output", type=Path, default=None,
                     help="output layer (default: <scene stem>.ibl.usda beside the scene)")
    run.add_argument("--env", type=Path, default=None,
                     help="HDR lat-long file: lights a scene without a dome (authors a DomeLight_1) "
                          "or overrides every dome's texture")
    run.add_argument("--display-color", action="store_true",
                     help="also override primvars:displayColor with the radiance")
    run.add_argument("--resolution", type=_size, default="256x128", help="diffuse-map size WxH")
    run.add_argument("--method", default="fft", help="bake method: fft (exact, fast), window (exact, any grid) or brute (oracle)")
    run.add_argument("--write-maps", type=Path, default=None, metavar="DIR",
                     help="also write the diffuse maps as EXR into DIR")
    run.add_argument("--maps-only", action="store_true",
                     help="write no USD layer (use with --write-maps)")
    run.add_argument("--expand-instancers", action="store_true",
                     help="expand PointInstancers into per-instance meshes in the output layer "
                          "(otherwise they are listed as skipped)")
    run.add_argument("--sanitize", nargs="?", const="zero", default=None, choices=("zero", "mean"),
                     help="replace bad texels instead of failing: NaN/Inf by 0 (zero) or by the mean "
                          "of their good neighbours (mean); negatives by 0")
    run.add_argument("--color-space", default="lin_rec709_scene", choices=_WORKING_SPACES,
                     help="working colour space of the bake and of the primvars written")
    run.add_argument("--max-map-width", type=int, default=4096, metavar="PIXELS",
                     help="lat-long maps wider than this are reduced (power-preserving) while read")
    run.add_argument("--cache-dir", type=Path, default=None,
                     help="diffuse-map cache (default: $IBL_PIPELINE_CACHE or ~/.cache/ibl-pipeline)")
    run.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    run.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    run.add_argument("--progress", action="store_true", default=None, help="force progress bars")
    return parser


def _version() -> str:
    from pipeline import __version__

    return __version__


def _cmd_run(args, parser) -> int:
    from pipeline.cache import default_cache_dir
    from pipeline.run import RunOptions, run

    if args.maps_only and args.write_maps is None:
        parser.error("--maps-only needs --write-maps DIR")
    opts = RunOptions(
        scene=args.scene, out=args.output, env=args.env, display_color=args.display_color,
        resolution=args.resolution, method=args.method, write_maps=args.write_maps,
        maps_only=args.maps_only, sanitize=args.sanitize, color_space=args.color_space,
        max_map_width=args.max_map_width,
        cache_dir=None if args.no_cache else (args.cache_dir or default_cache_dir()),
        dry_run=args.dry_run, expand_instancers=args.expand_instancers,
    )
    result = run(opts, progress=args.progress)
    if args.dry_run:
        return 0
    if result.output:
        print(f"wrote {result.output}: {result.lit} meshes lit")
    for f in result.map_files:
        print(f"wrote {f}")
    for path, what in result.expanded:
        print(f"instancer {path}: {what}")
    for path, reason in result.skipped:
        print(f"skipped {path}: {reason}")
    for w in result.warnings:
        print(f"warning: {w}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 runtime error, 2 usage error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from pipeline.errors import IblError

    try:
        if args.command == "run":
            return _cmd_run(args, parser)
    except IblError as exc:
        print(f"ibl-pipeline: error: {exc}", file=sys.stderr)
        return 1
    return 2


if __name__ == "__main__":
    sys.exit(main())
