"""The stage registry and the planner that picks the stages the requested products need.

In the manner of luigi's ``requires()/output()``: every stage module exports one
``STAGE`` (:class:`stages.common.contract.Stage`) naming the products it needs and makes;
:data:`STAGE_MODULES` lists the modules in pipeline order, and :func:`plan` walks back
from the requested products and gives every stage a decision with a reason, so a run
never skips silently. Adding a stage is its module plus its line here (docs/stages.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

from stages.common.contract import Stage

#: Every stage, in the order the runner executes them (each stage's needs are made by an
#: earlier one; :func:`registered` checks it).
STAGE_MODULES = (
    "stages.scene",
    "stages.materials",
    "stages.radiance",
    "stages.bake",
    "stages.specular",
    "stages.sh_export",
    "stages.export_maps",
    "stages.probes",
    "stages.visibility",
    "stages.shadows",
    "stages.shade",
    "stages.write",
    "stages.render",
)


@lru_cache(maxsize=1)
def registered() -> tuple[Stage, ...]:
    """The stages of :data:`STAGE_MODULES`, checked: unique names, each product made by one
    stage, every need (and possible need) made by an earlier stage."""
    import importlib

    stages = tuple(importlib.import_module(m).STAGE for m in STAGE_MODULES)
    check(stages)
    return stages


def check(stages: tuple[Stage, ...]) -> None:
    """Raise ValueError when ``stages`` is not a valid pipeline order."""
    made: dict[str, str] = {}
    names = set()
    for s in stages:
        if s.name in names:
            raise ValueError(f"two stages are called {s.name!r}")
        names.add(s.name)
        for need in s.needs + tuple(s.may_need):
            if need not in made:
                raise ValueError(f"stage {s.name!r} needs {need!r}, which no earlier stage makes")
        for product in s.makes:
            if product in made:
                raise ValueError(f"{product!r} is made by both {made[product]!r} and {s.name!r}")
            made[product] = s.name


@dataclass(frozen=True)
class Decision:
    """Whether a stage runs, and why."""

    stage: Stage
    run: bool
    reason: str


def plan(requested: set[str], options=None, stages: tuple[Stage, ...] | None = None,
         why_absent: dict[str, str] | None = None) -> list[Decision]:
    """Decide, in pipeline order, which stages run for the ``requested`` products.

    ``options`` (the run's options; None: only the stages' fixed needs) decides the
    products stages need only sometimes; ``why_absent`` overrides a stage's own reason
    for its products not being asked for.

    >>> [d.stage.name for d in plan({"map_files"}) if d.run]
    ['scene', 'radiance', 'bake', 'export_maps']
    """
    stages = registered() if stages is None else stages
    by_product = {p: s for s in stages for p in s.makes}
    unknown = set(requested) - set(by_product)
    if unknown:
        raise ValueError(f"unknown products {sorted(unknown)}; known: {sorted(by_product)}")
    needs = {s.name: s.needs_for(options) for s in stages}
    needed_by: dict[str, set[str]] = {}
    todo = [(p, p) for p in requested]
    while todo:
        product, root = todo.pop()
        stage = by_product[product]
        if root in needed_by.setdefault(stage.name, set()):
            continue
        needed_by[stage.name].add(root)
        todo.extend((need, root) for need in needs[stage.name])
    decisions = []
    for s in stages:
        if s.name in needed_by:
            decisions.append(Decision(s, True, "needed for " + ", ".join(sorted(needed_by[s.name]))))
        else:
            why = (why_absent or {}).get(s.makes[0], s.absent)
            decisions.append(Decision(s, False, f"no requested output needs {'/'.join(s.makes)} ({why})"))
    return decisions
