"""Declared stages and the planner that picks the ones the requested outputs need.

In the manner of luigi's ``requires()/output()`` and pyblish's ordered plugins, each
stage names the artifacts it needs and the one it makes; :func:`plan` walks back from
the requested outputs and gives every stage a decision with a reason, so a run never
skips silently.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class StageSpec:
    """A stage's declaration: its name, the artifacts it needs and the one it makes."""

    name: str
    needs: tuple[str, ...]
    makes: str
    summary: str


STAGES: tuple[StageSpec, ...] = (
    StageSpec("scene", (), "scene", "USD -> meshes, domes, cameras, metadata"),
    StageSpec("radiance", ("scene",), "radiance", "dome textures -> linear lat-long radiance"),
    StageSpec("bake", ("radiance",), "diffuse_maps", "radiance -> diffuse (irradiance) maps"),
    StageSpec("export_maps", ("diffuse_maps",), "map_files", "diffuse maps -> EXR files"),
    StageSpec("shade", ("scene", "radiance", "diffuse_maps"), "vertex_values", "maps + meshes -> per-vertex E, Lo"),
    StageSpec("write", ("scene", "vertex_values"), "layer", "per-vertex values -> output USD layer"),
    StageSpec("render", ("scene", "radiance", "diffuse_maps", "vertex_values"), "images",
              "scene + values -> OpenGL render (EXR + PNG)"),
)

#: Why an output may be absent from a request, for the skip reasons.
OUTPUT_FLAGS = {"map_files": "--write-maps DIR not given", "layer": "--maps-only given",
                "images": "--render IMAGE not given"}


@dataclass(frozen=True)
class Decision:
    """Whether a stage runs, and why."""

    stage: StageSpec
    run: bool
    reason: str


def plan(requested: set[str], stages: tuple[StageSpec, ...] = STAGES,
         why_absent: dict[str, str] | None = None) -> list[Decision]:
    """Decide, in pipeline order, which stages run for the ``requested`` artifacts.

    ``why_absent`` overrides :data:`OUTPUT_FLAGS`, the reason an output was not asked for.

    >>> [d.stage.name for d in plan({"map_files"}) if d.run]
    ['scene', 'radiance', 'bake', 'export_maps']
    """
    by_output = {s.makes: s for s in stages}
    unknown = requested - set(by_output)
    if unknown:
        raise ValueError(f"unknown outputs {sorted(unknown)}; known: {sorted(by_output)}")
    needed_by: dict[str, set[str]] = {}
    todo = [(out, out) for out in requested]
    while todo:
        artifact, root = todo.pop()
        stage = by_output[artifact]
        if root in needed_by.setdefault(stage.name, set()):
            continue
        needed_by[stage.name].add(root)
        todo.extend((need, root) for need in stage.needs)
    decisions = []
    for s in stages:
        if s.name in needed_by:
            decisions.append(Decision(s, True, "needed for " + ", ".join(sorted(needed_by[s.name]))))
        else:
            why = {**OUTPUT_FLAGS, **(why_absent or {})}.get(s.makes, "not requested")
            decisions.append(Decision(s, False, f"no requested output needs {s.makes} ({why})"))
    return decisions
