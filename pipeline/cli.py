"""``ibl-pipeline``: the command line. Imports nothing heavy until a command runs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.batch import BatchInterrupted
from stages.common.errors import IblError, Terminated, printable
from stages.common.options import BAKE, PROBES, RENDER, RUN, VALIDATE, Option, OptionError, problems, registry_names

#: CLI-only flags (what the process does, not what a run makes).
NO_CACHE = Option("no_cache", False, "neither read nor write the cache")
PROGRESS = Option("progress", None, "force progress bars (default: when stderr is a terminal)", const=True)
LAYOUT = Option("layout", "automatic", "texture layout (automatic: what the file declares, else 2:1 latlong or 3:4 "
                "cross)", choices=lambda: ("automatic", *registry_names("stages.envmap.layouts", "LAYOUTS")()),
                commands=(BAKE,))

#: Each command: its help, its operands (the CLI's own arguments) and where its options
#: are declared (each option names the commands that take it).
_OPERANDS = {
    RUN: [(("scenes",), {"type": Path, "nargs": "+", "metavar": "SCENE",
                             "help": "input .usda/.usdc/.usdz (never modified); several run as a batch"})],
    RENDER: [(("scene",), {"type": Path, "help": "input .usda/.usdc/.usdz"}),
             (("-o", "--output"), {"dest": "render", "type": Path, "required": True,
                                       "help": "PNG to write (an EXR beside it)"})],
    VALIDATE: [(("scene",), {"type": Path, "help": "input .usda/.usdc/.usdz"})],
    BAKE: [(("hdr",), {"type": Path, "help": "lat-long radiance map (USD dome orientation)"}),
           (("-o", "--output"), {"type": Path, "required": True, "help": "diffuse map EXR to write"})],
    PROBES: [(("scene",), {"type": Path, "help": "input .usda/.usdc/.usdz (never modified)"}),
             (("-o", "--out"), {"dest": "probe_dir", "type": Path, "required": True,
                                "help": "directory to write probe_NNNN.exr and probes.usda into"})],
}
_HELP = {
    RUN: "light a USD scene and write the output layer",
    RENDER: "render the lit scene with OpenGL (EGL, headless)",
    VALIDATE: "judge our per-vertex irradiance against Mitsuba 3 references",
    BAKE: "bake a lat-long HDR into a diffuse (irradiance) map EXR",
    PROBES: "capture light probes: path-trace lat-long panoramas of the scene at positions with Mitsuba 3",
}


def command_options(command: str) -> tuple[Option, ...]:
    """Every declared option ``command`` takes, in declaration order."""
    from pipeline.batch import BATCH_OPTIONS
    from pipeline.run import RunOptions

    if command == VALIDATE:
        from validation.options import ValidateOptions

        pool = ValidateOptions.__options__
    elif command == PROBES:
        from validation.options import CaptureOptions

        pool = CaptureOptions.__options__
    else:
        pool = (*RunOptions.__options__, *BATCH_OPTIONS, NO_CACHE, PROGRESS, LAYOUT)
    return tuple(o for o in pool if command in o.commands and o.cli_flags)


def _argparse_type(parse):
    def convert(text: str):
        try:
            return parse(text)
        except OptionError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    convert.__name__ = getattr(parse, "__name__", "value")
    return convert


def _add(p, o: Option) -> None:
    """One declared option as an argparse argument."""
    kw: dict = {"dest": o.name, "help": o.help_text().replace("%", "%%")}  # argparse formats help with %
    if o.repeat:
        kw.update(action="append", default=None, type=_argparse_type(o.parse) if o.parse else str)
        if o.metavar:
            kw["metavar"] = o.metavar
    elif isinstance(o.default, bool):
        kw["action"] = "store_false" if o.default else "store_true"
        kw["default"] = o.default
    elif o.const is not None and o.parse is None and o.choices is None:  # a switch with a third state
        kw.update(action="store_const", const=o.const, default=o.default)
    else:
        default = o.default
        if isinstance(default, tuple) and len(default) == 2 and all(isinstance(v, int) for v in default):
            default = "{}x{}".format(*default)  # shown as given, parsed like a given value
        kw["default"] = default
        if o.parse is not None:
            kw["type"] = _argparse_type(o.parse)
        choices = o.valid_choices()
        if choices is not None:
            kw["choices"] = choices
        if o.metavar:
            kw["metavar"] = o.metavar
        if o.const is not None:
            kw.update(nargs="?", const=o.const)
    p.add_argument(*o.cli_flags, **kw)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI's parser, derived from the option declarations. With ``command`` (the one
    the arguments name), only that subcommand's options are added (argparse's option
    objects and help formatting for the others are not built); None adds every one."""
    parser = argparse.ArgumentParser(
        prog="ibl-pipeline",
        description="Image-based lighting for USD scenes: bake diffuse maps from HDR dome lights "
                    "and write per-vertex irradiance primvars (Unger et al. 2003).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _OPERANDS:
        p = sub.add_parser(name, help=_HELP[name], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        if command is None or command == name:
            for flags, kw in _OPERANDS[name]:
                p.add_argument(*flags, **kw)
            for o in command_options(name):
                _add(p, o)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The subcommand ``argv`` names (its first word that is not an option), if it is one."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in _OPERANDS else None


def _options_of(cls, args, parser, **given):
    """``cls`` (RunOptions, ValidateOptions) from the parsed ``args``: each field from the
    argument of the same name, then ``given``; a usage error where a declaration's check fails."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(cls)}
    kw = {k: v for k, v in vars(args).items() if k in names}
    for o in cls.__options__:  # a repeatable flag: the tuple of the values given
        if o.repeat and o.name in kw:
            kw[o.name] = tuple(kw[o.name] or ())
    kw.update(given)
    opts = cls(**kw)
    for msg in problems(opts, cls.__options__):
        parser.error(msg)
    return opts


def options_markdown() -> str:
    """The flags of every command as Markdown tables (docs/cli.md holds this text; a test
    checks that it still does)."""
    out = []
    for name in _OPERANDS:
        out += [f"### `ibl-pipeline {name}`", "", _HELP[name] + ".", "", "| flag | default | what |", "|---|---|---|"]
        for flags, kw in _OPERANDS[name]:
            out.append(f"| `{' / '.join(flags) if flags[0].startswith('-') else flags[0].upper()}` | "
                       f"{'required' if kw.get('required') or not flags[0].startswith('-') else ''} | {kw['help']} |")
        for o in command_options(name):
            choices = o.valid_choices()
            default = o.default
            if isinstance(default, tuple) and len(default) == 2 and all(isinstance(v, int) for v in default):
                default = "{}x{}".format(*default)
            what = o.help_text().replace("|", "\\|") + (f" ({', '.join(map(str, choices))})" if choices else "")
            out.append(f"| `{' / '.join(o.cli_flags)}` | {'' if default in (None, False, ()) else f'`{default}`'} | "
                       f"{what} |")
        out.append("")
    return "\n".join(out)


def update_cli_doc(page: Path | None = None) -> Path:
    """Rewrite the generated part of docs/cli.md (between its markers) from the declarations:
    ``python -c "from pipeline.cli import update_cli_doc; update_cli_doc()"``."""
    page = Path(__file__).resolve().parents[1] / "docs" / "cli.md" if page is None else page
    text = page.read_text()
    start, end = "<!-- generated: options_markdown() -->\n", "<!-- end generated -->"
    a, b = text.index(start) + len(start), text.index(end)
    page.write_text(text[:a] + options_markdown() + text[b:])
    return page


def _check_names(args, parser) -> None:
    """A usage error for a path that is not valid UTF-8 (POSIX allows it; USD cannot name it)."""
    for value in vars(args).values():
        for p in value if isinstance(value, list) else [value]:
            if isinstance(p, Path):
                try:
                    str(p).encode("utf-8")
                except UnicodeEncodeError:
                    parser.error(f"{printable(p)}: the name is not valid UTF-8, which USD cannot take; rename it")


def _version() -> str:
    from stages.common import __version__

    return __version__


def _cmd_run(args, parser) -> int:
    from pipeline.cache import default_cache_dir
    from pipeline.run import RunOptions, run

    batch = len(args.scenes) > 1 or args.jobs > 1 or args.dask is not None or args.out_dir is not None
    if batch:
        for flag, value in (("-o", args.out), ("--render", args.render), ("--sh-json", args.sh_json),
                            ("--dry-run", args.dry_run or None)):
            if value is not None:
                parser.error(f"{flag} names one output; with several scenes use --out-dir DIR")
    opts = _options_of(RunOptions, args, parser, scene=args.scenes[0],
                       cache_dir=None if args.no_cache else (args.cache_dir or default_cache_dir()))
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
    lines = [f"wrote {result.output}: {result.lit} meshes lit"] if result.output else []
    lines += [f"wrote {f}" for f in result.files]
    lines += [f"note: {note}" for note in result.notes]
    lines += [f"instancer {path}: {what}" for path, what in result.scene_list("expanded")]
    lines += [f"gprim {path}: {what}" for path, what in result.scene_list("tessellated")]
    lines += [f"skipped {path}: {reason}" for path, reason in result.scene_list("skipped")]
    lines += [f"warning: {w}" for w in result.warnings]
    for line in lines:  # one line each, whatever the names hold
        print(printable(line))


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
    before = batch.output_stamps(opts_list)
    try:
        if args.dask is not None:
            results = batch.run_dask(opts_list, args.dask, args.jobs, sys.stderr, args.dask_timeout)
        else:
            results = batch.run_local(opts_list, args.jobs, sys.stderr)
    except batch.BatchInterrupted as exc:
        exc.written = batch.written_since(before, opts_list)
        raise
    print(batch.summary_table(results))
    for r in results:
        for w in r.warnings:
            print(f"warning: {Path(r.scene).name}: {w}")
    return 0 if all(r.ok for r in results) else 1


def _cmd_render(args, parser) -> int:
    from pipeline.cache import default_cache_dir
    from pipeline.run import RunOptions, run

    if args.render.suffix.lower() != ".png":
        parser.error(f"output must be a .png file, got {args.render}")
    opts = _options_of(RunOptions, args, parser, cache_dir=args.cache_dir or default_cache_dir(),
                       wants=frozenset({"images"}), why_absent={"layer": "ibl-pipeline render writes no layer"})
    _print_result(run(opts))
    return 0


def _cmd_validate(args, parser) -> int:
    from pipeline.cache import default_cache_dir
    from validation.validate import ValidateOptions, validate

    opts = _options_of(ValidateOptions, args, parser, cache_dir=args.cache_dir or default_cache_dir())
    rep, status = validate(opts)
    pct = lambda x: f"{100 * x:.3f}%"  # noqa: E731
    print(f"validated {rep['points']} of {rep['lit_elements']} lit vertices, {rep['spp']} spp, "
          f"Mitsuba {rep['mitsuba']['variant']}; bake {rep['method']}")
    m = rep["method_error"]
    if "total_error" in rep:
        t = rep["total_error"]
        if "total_error_direct_only" in rep:
            a, d = rep["all_bounce_reference"], rep["total_error_direct_only"]
            print(f"total error (--occlusion transfer, --bounces {a['bounces']} vs Mitsuba's all-bounce "
                  f"reference, path max_depth {a['max_depth']}): {pct(t['rms'])} RMS, {pct(t['max'])} max, bias "
                  f"{pct(a['bias'])} (reference noise {pct(t['reference_noise_rms'])}; indirect/direct "
                  f"{a['indirect_over_direct']:.3f})")
            print(f"total error vs the direct-only (occluded) reference: {pct(d['rms'])} RMS, {pct(d['max'])} max")
        else:
            print(f"total error (--occlusion {rep['occlusion']['model']} vs Mitsuba's occluded reference): "
                  f"{pct(t['rms'])} RMS, {pct(t['max'])} max (reference noise {pct(t['reference_noise_rms'])})")
            if "total_error_all_bounces" in rep:
                b = rep["total_error_all_bounces"]
                print(f"total error vs Mitsuba's all-bounce reference (what --bounces 0 leaves out): "
                      f"{pct(b['rms'])} RMS, {pct(b['max'])} max")
    print(f"method error (vs unoccluded reference): {pct(m['rms'])} RMS, {pct(m['max'])} max "
          f"(reference noise {pct(m['reference_noise_rms'])})")
    if "model_error" in rep:
        print(f"model error (vs occluded reference): {pct(rep['model_error']['rms'])} RMS, "
              f"{pct(rep['model_error']['max'])} max")
    if "probes" in rep:
        pr = rep["probes"]
        print(f"light probes ({pr['probes']}, {pr['layout']}, {pr['scheme']}): {pct(pr['total_error']['rms'])} RMS vs "
              f"Mitsuba path tracing of the whole scene (the single dome {pct(pr['single_dome_error']['rms'])}; "
              f"nearest probe {pct(pr['schemes']['nearest']['total_error'])}); interpolation error "
              f"{pct(pr['interpolation_error']['rms'])} (vs the static set alone)")
    g = rep["convention_gap"]
    print(f"convention gap (aligned vs Mitsuba's own texel convention): {pct(g['rms'])} RMS, {pct(g['max'])} max")
    if "image" in rep:
        im = rep["image"]
        print(f"image: {pct(im['rms'])} RMS over {im['pixels']} geometry pixels (robust {pct(im['rms_robust'])}), "
              f"median {pct(im['median_relative'])}, 95th percentile {pct(im['p95_relative'])}")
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


def _cmd_probes(args, parser) -> int:
    from pipeline.cache import default_cache_dir
    from validation.capture import capture
    from validation.options import CaptureOptions

    opts = _options_of(CaptureOptions, args, parser, cache_dir=args.cache_dir or default_cache_dir())
    rep = capture(opts)
    for line in rep["lines"]:
        print(line)
    return 0


#: Exit statuses (OpenUSD tools' convention, plus the shell's for signals).
EXIT_ERROR, EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 1, 2, 130, 143


def _raise_terminated(signum, frame):
    raise Terminated()


def _batch_interrupted(exc) -> int:
    """A batch stopped by a signal: which assets were written (they stay, complete), which
    were not; exit 130 (Ctrl-C) or 143 (SIGTERM)."""
    written = exc.written
    what = "terminated (SIGTERM)" if isinstance(exc.cause, Terminated) else "interrupted"
    names = ", ".join(printable(w) for w in written)
    print(f"ibl-pipeline: {what}: {len(written)} asset(s) had been written and stay (complete)"
          f"{': ' + names if names else ''}; the others were stopped and left nothing", file=sys.stderr)
    return EXIT_TERMINATED if isinstance(exc.cause, Terminated) else EXIT_INTERRUPTED


def _fail(text: str) -> int:
    print(f"ibl-pipeline: error: {printable(text)}", file=sys.stderr)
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


#: The least address space (``ulimit -v``, RLIMIT_AS) each command starts with, in GiB: below
#: these the libraries die of SIGSEGV while they load or reserve memory (usd-core's parser,
#: Embree's threads, llvmpipe, Mitsuba's LLVM JIT), with no message. Set from each
#: command's threshold on samples/sky_sun.usda with a margin (the figures are in the commit
#: that set them); a bigger scene needs more, and then gets the out-of-memory line.
MIN_ADDRESS_SPACE_GIB = {RUN: 2.0, RENDER: 3.0, VALIDATE: 4.0, BAKE: 1.5, PROBES: 4.0}
#: ``run`` with occlusion rays or a render: as much as ``render``.
MIN_ADDRESS_SPACE_GIB_HEAVY_RUN = 3.0


def check_address_space(args) -> None:
    """An IblError when the process's address-space limit is below what the command needs
    (:data:`MIN_ADDRESS_SPACE_GIB`), instead of a silent SIGSEGV inside a library."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return
    need = MIN_ADDRESS_SPACE_GIB[args.command]
    if args.command == RUN and (getattr(args, "occlusion", "none") != "none" or getattr(args, "render", None)):
        need = MIN_ADDRESS_SPACE_GIB_HEAVY_RUN
    if soft < need * 2**30:
        raise IblError(f"the address-space limit (ulimit -v) is {soft / 2**30:.2f} GiB; ibl-pipeline {args.command} needs "
                       f"at least {need:g} GiB of address space (its libraries reserve it as they load): raise the limit")


def _sweep_stale_temporaries(args) -> None:
    """Our temporaries left in the directories this command writes to by a killed process."""
    import tempfile

    from stages.common.atomic import sweep_stale, sweep_stale_trees

    paths = [getattr(args, name, None) for name in ("output", "out", "render", "sh_json")]
    dirs = [Path(p).parent for p in paths if p is not None]
    for name in ("out_dir", "write_maps", "out", "probe_dir"):
        d = getattr(args, name, None)
        if d is not None:
            dirs.append(Path(d))
    for scene in getattr(args, "scenes", None) or [getattr(args, "scene", None)]:
        if scene is not None:
            dirs.append(Path(scene).parent)
    sweep_stale(dirs)
    sweep_stale_trees(tempfile.gettempdir(), "usdz")  # USDZ extractions of killed runs


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 1 runtime error, 2 usage error, 130
    interrupted, 143 terminated). Every failure is one ``ibl-pipeline: error:`` line on
    stderr, and no output of a failed command remains."""
    import signal
    import threading

    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    _check_names(args, parser)
    commands = {"run": _cmd_run, "bake": _cmd_bake, "render": _cmd_render, "validate": _cmd_validate,
                "probes": _cmd_probes}
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if main_thread else None
    try:
        check_address_space(args)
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
    except BatchInterrupted as exc:
        return _batch_interrupted(exc)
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
    numpy's and USD's objects one by one (a noticeable part of a short run): stdout and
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
