"""The stage contract (stages/common/contract.py), the planner (pipeline/plan.py) and the
runner's loop (pipeline/run.py): declared stages are what runs, in order, with reasons."""

from __future__ import annotations

import dataclasses
import io
from dataclasses import dataclass

import numpy as np
import pytest

from pipeline.plan import STAGE_MODULES, check, plan, registered
from pipeline.run import RunOptions, run
from scenes import sphere_scene
from stages.common.contract import Codec, LocalContext, Stage


def test_every_stage_reads_only_run_options_of_the_same_name_and_default():
    fields = {f.name: f for f in dataclasses.fields(RunOptions)}
    for s in registered():
        for f in dataclasses.fields(s.options):
            assert f.name in fields, f"{s.name}.{f.name} is not a RunOptions field"
            run_default = fields[f.name].default
            if f.default is not dataclasses.MISSING and run_default is not dataclasses.MISSING:
                assert f.default == run_default, f"{s.name}.{f.name}: {f.default!r} != {run_default!r}"


def test_registry_is_a_valid_pipeline_order_and_check_refuses_bad_ones():
    stages = registered()
    assert len(stages) == len(STAGE_MODULES) and stages[0].name == "scene"
    check(stages)
    scene, radiance = stages[0], stages[1]
    with pytest.raises(ValueError, match="no earlier stage makes"):
        check((radiance, scene))
    with pytest.raises(ValueError, match="made by both"):
        check((scene, dataclasses.replace(radiance, name="other", makes=("scene",))))


def test_plan_follows_option_dependent_needs():
    runs = {d.stage.name: d.run for d in plan({"layer"}, RunOptions(scene="x.usda"))}
    assert not runs["sh_export"]
    runs = {d.stage.name: d.run for d in plan({"layer"}, RunOptions(scene="x.usda", method="sh"))}
    assert runs["sh_export"]


@dataclass(frozen=True)
class _CountOptions:
    color_space: str = "lin_rec709_scene"


def _count_stage(calls: list, cacheable: bool = False) -> Stage:
    """A stage a studio might add: the number of lit vertices per mesh, made from ``scene``."""

    def run_(inputs, opts, ctx):
        def compute():
            calls.append(1)
            return np.array([len(m.local_normals[0]) for m in inputs["scene"].meshes])
        key = {"meshes": [m.path for m in inputs["scene"].meshes]}
        codec = Codec(lambda a: ({"n": a}, {}), lambda arrays, meta: arrays["n"])
        return {"vertex_counts": ctx.cached(key, compute, codec) if cacheable else compute()}

    return Stage(name="count", needs=("scene",), makes=("vertex_counts",), options=_CountOptions, run=run_,
                 describe=lambda made, o: f"{int(made['vertex_counts'].sum())} vertices", cacheable=cacheable)


def test_a_stage_added_to_the_registry_runs_from_its_declaration_alone(tmp_path):
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)), n_lon=8, n_lat=4)
    calls: list = []
    stages = (*registered(), _count_stage(calls, cacheable=True))
    opts = RunOptions(scene=scene, wants=frozenset({"vertex_counts"}), cache_dir=tmp_path / "cache")
    err = io.StringIO()
    res = run(opts, stream=err, stages=stages)
    lines = err.getvalue().splitlines()
    assert [ln[1:12].strip() for ln in lines] == [s.name for s in stages]
    assert "ran" in lines[-1] and "needed for vertex_counts: no cached entry" in lines[-1]
    assert int(res["vertex_counts"][0]) == len(res["scene"].meshes[0].local_normals[0])
    bake = next(ln for ln in lines if ln[1:12].strip() == "bake")
    assert "skipped" in bake and "no requested output needs diffuse_maps" in bake  # not needed
    err2 = io.StringIO()
    run(opts, stream=err2, stages=stages)
    assert "cached: 1 entry(s)" in err2.getvalue().splitlines()[-1] and calls == [1]


def test_a_declining_stage_says_why_and_makes_none(tmp_path):
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)), n_lon=8, n_lat=4)
    stage = dataclasses.replace(_count_stage([]), decline=lambda inputs, o: "the scene is small")
    err = io.StringIO()
    res = run(RunOptions(scene=scene, wants=frozenset({"vertex_counts"}), cache_dir=None), stream=err,
              stages=(*registered(), stage))
    assert res["vertex_counts"] is None and "skipped" in err.getvalue().splitlines()[-1]
    assert "the scene is small" in err.getvalue().splitlines()[-1]


def test_a_failing_stage_leaves_no_output_of_earlier_stages(tmp_path):
    scene = sphere_scene(tmp_path, np.ones((8, 16, 3)), n_lon=8, n_lat=4)

    def boom(inputs, opts, ctx):
        raise RuntimeError("late failure")

    late = Stage(name="late", needs=("layer",), makes=("late",), options=_CountOptions, run=boom)
    out = tmp_path / "out.usda"
    with pytest.raises(RuntimeError):
        run(RunOptions(scene=scene, out=out, cache_dir=None, wants=frozenset({"layer", "late"})),
            stream=io.StringIO(), stages=(*registered(), late))
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_stage_runs_on_its_own_with_a_local_context(tmp_path):
    from stages import scene as scene_stage

    scene = sphere_scene(tmp_path, None, n_lon=8, n_lat=4)
    made = scene_stage.STAGE.run({}, scene_stage.Options(scene=scene), LocalContext())
    assert made["scene"].meshes[0].path == "/World/Sphere"
