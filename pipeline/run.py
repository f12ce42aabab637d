"""Run the planned stages for one scene, printing one line per stage with its reason.

The runner knows no stage: it plans from the declarations (:mod:`pipeline.plan`), checks
every destination before anything runs, executes each planned stage with its options and
the products it needs, keeps what it makes under the declared names, and commits every
output file at the end, as one transaction (docs/stages.md).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from pipeline.cache import Cache
from pipeline.plan import plan, registered
from stages.common import defaults
from stages.common.atomic import Transaction, check_destinations
from stages.common.errors import printable
from stages.common.options import PROBES, SCENE_COMMANDS, Option, merge, options_class, path
from stages.common.progress import progress as progress_bar

DEFAULT_RESOLUTION = defaults.RESOLUTION

MAPS_ONLY = Option("maps_only", False, "write no USD layer (use with --write-maps)",
                   check=lambda o: "--maps-only needs --write-maps DIR" if o.maps_only and o.write_maps is None else None)
CACHE_DIR = Option("cache_dir", None, "the cache of read maps, bakes, albedo and rays (the CLI's default: "
                   "$IBL_PIPELINE_CACHE or ~/.cache/ibl-pipeline; the API's: none)", parse=path, metavar="DIR",
                   commands=(*SCENE_COMMANDS, PROBES))
DRY_RUN = Option("dry_run", False, "print the plan and exit")
#: Not flags: what the API and the other commands ask of a run.
WANTS = Option("wants", None, "the products asked for (None: from the flags: RunOptions.requested)", flags=(),
               commands=())
WHY_ABSENT = Option("why_absent", None, "product -> why it was not asked for (the stage line's reason)", flags=(),
                    commands=())
#: The runner's own options (each stage declares the ones it reads).
RUN_OPTIONS = (MAPS_ONLY, CACHE_DIR, DRY_RUN, WANTS, WHY_ABSENT)


def _output(self) -> Path:
    from stages.usd.layer import output_for

    return output_for(self.scene, self.out)


def _requested(self) -> set[str]:
    """The products this run makes: ``wants``, else the layer (unless ``--maps-only``)
    and what ``--write-maps``, ``--render`` and ``--sh-json`` ask for."""
    if self.wants is not None:
        return set(self.wants)
    req = set() if self.maps_only else {"layer"}
    for product, flag in (("map_files", self.write_maps), ("images", self.render), ("sh_files", self.sh_json)):
        if flag is not None:
            req.add(product)
    return req


def _inputs(self) -> list[Path]:
    """The files this run reads that it knows of before reading the scene."""
    return [Path(p) for p in (self.scene, self.env) if p is not None]


#: Everything ``ibl-pipeline run`` can be asked to do: one field per declared option, the
#: runner's own and every registered stage's (each stage reads the fields it declares).
RunOptions = options_class(
    "RunOptions", *merge(*(s.options for s in registered()), RUN_OPTIONS), frozen=False,
    doc="Everything a run was asked to do: a field per declared option (the runner's and every stage's).",
    namespace={"output": property(_output), "requested": _requested, "inputs": _inputs})


@dataclass
class StageReport:
    name: str
    status: str  # ran / cached / skipped / would run
    reason: str
    seconds: float
    detail: str = ""
    hits: int = 0  # cache entries read
    misses: int = 0  # cache entries computed


@dataclass(eq=False)
class RunResult:
    """What a run made (products by name), its stage reports, notes and warnings."""

    products: dict[str, Any] = field(default_factory=dict)
    stages: list[StageReport] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    options: RunOptions | None = None

    def __getitem__(self, product: str) -> Any:
        return self.products[product]

    def get(self, product: str, default=None) -> Any:
        return self.products.get(product, default)

    @property
    def output(self) -> Path | None:
        layer = self.get("layer")
        return layer.path if layer is not None else None

    @property
    def lit(self) -> int:
        layer = self.get("layer")
        return layer.meshes if layer is not None else 0

    @property
    def files(self) -> list[Path]:
        """Every file written but the layer: maps, SH JSON, images."""
        return [*(self.get("map_files") or []), *(self.get("sh_files") or []), *(self.get("images") or [])]

    def scene_list(self, name: str) -> list:
        scene = self.get("scene")
        return list(getattr(scene, name)) if scene is not None else []

    @property
    def baked(self) -> int:
        maps = self.get("diffuse_maps")
        return maps.baked if maps is not None else 0

    @property
    def cached(self) -> int:
        maps = self.get("diffuse_maps")
        return maps.cached if maps is not None else 0


class _Context:
    """The :class:`stages.common.contract.Context` a run lends its stages."""

    def __init__(self, cache: Cache, result: RunResult, stream: TextIO, progress: bool | None):
        self.tx = Transaction()
        self.cache, self.result, self.stream, self.show_progress = cache, result, stream, progress
        self.stage, self.hits, self.misses = None, 0, 0
        self.inputs: list[Path] = []

    def reads(self, *paths) -> None:
        self.inputs.extend(Path(p) for p in paths if p)

    def begin(self, stage) -> None:
        self.stage, self.hits, self.misses = stage, 0, 0

    def cached(self, key: dict, compute, codec, what: str = ""):
        value, hit = self.cache.fetch(self.stage.name, self.stage.version, key, compute, codec, self.warn)
        self.hits += hit
        self.misses += not hit
        return value

    def file_digest(self, path) -> str:
        return self.cache.file_digest(path)

    def note(self, text: str) -> None:
        if text not in self.result.notes:
            self.result.notes.append(text)

    def warn(self, text: str) -> None:
        if text not in self.result.warnings:
            self.result.warnings.append(text)

    def progress(self, items, desc: str):
        return progress_bar(items, desc, self.stream, self.show_progress)


def _log(stream: TextIO, rep: StageReport) -> StageReport:
    secs = f"{rep.seconds:6.2f} s" if rep.status in ("ran", "cached") else " " * 8
    detail = f"  [{rep.detail}]" if rep.detail else ""
    print(printable(f"[{rep.name:<11}] {rep.status:<9} {secs}  {rep.reason}{detail}"), file=stream, flush=True)
    return rep


def _execute(decision, opts: RunOptions, products: dict, ctx: _Context) -> StageReport:
    """Run one planned stage (or say why not) and keep its products."""
    s = decision.stage
    if not decision.run:
        return StageReport(s.name, "skipped", decision.reason, 0.0)
    sopts = s.options_from(opts)
    inputs = {p: products.get(p) for p in s.needs + tuple(s.may_need)}
    declined = s.decline(inputs, sopts) if s.decline else None
    if declined:
        products.update(dict.fromkeys(s.makes))
        return StageReport(s.name, "skipped", declined, 0.0)
    ctx.begin(s)
    t0 = time.perf_counter()
    made = s.run(inputs, sopts, ctx)
    seconds = time.perf_counter() - t0
    products.update({p: made[p] for p in s.makes})
    status, reason = "ran", decision.reason
    if s.cacheable:
        unit, basis = s.cache_unit
        if ctx.hits and not ctx.misses:
            status, reason = "cached", f"cached: {ctx.hits} {unit}(s) with the same {basis} and code version"
        elif ctx.misses:  # (neither: nothing to cache this run, e.g. no textured mesh)
            reason += f": no cached {unit}" if ctx.cache.root is not None else ": cache disabled"
    return StageReport(s.name, status, reason, seconds, s.describe(made, sopts), ctx.hits, ctx.misses)


def run(opts: RunOptions, stream: TextIO | None = None, progress: bool | None = None,
        stages: tuple | None = None) -> RunResult:
    """Plan and run the stages for ``opts``; raises IblError on bad input (nothing written).

    Stage lines go to ``stream`` (default: stderr); ``stages`` replaces the registry
    (:func:`pipeline.plan.registered`), e.g. with an extra stage.
    """
    stream = sys.stderr if stream is None else stream
    decisions = plan(opts.requested(), opts, stages, why_absent=opts.why_absent)
    result = RunResult(options=opts)
    if opts.dry_run:
        for d in decisions:
            _log(stream, StageReport(d.stage.name, "would run" if d.run else "skipped", d.reason, 0.0))
        return result
    destinations = [p for d in decisions if d.run and d.stage.destinations
                    for p in d.stage.destinations(d.stage.options_from(opts))]
    check_destinations(destinations, opts.inputs())
    ctx = _Context(Cache(opts.cache_dir), result, stream, progress)
    with ctx.tx:
        for d in decisions:
            result.stages.append(_log(stream, _execute(d, opts, result.products, ctx)))
        check_destinations(ctx.tx.targets, opts.inputs() + ctx.inputs)  # the inputs the stages found
    return result
