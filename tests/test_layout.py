"""The floor plan (docs/stages.md, "Layout"): a ``.py`` directly under ``stages/`` is a
stage, a folder is a library; stage files import nothing heavy; every option is declared
once; no import cycle anywhere, a package's own included."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.plan import STAGE_MODULES, registered

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "pxr", "mitsuba", "drjit", "moderngl", "embreex", "MaterialX", "OpenImageIO", "OpenEXR")


def test_every_file_under_stages_is_a_stage_and_every_folder_a_library():
    files = sorted(p.stem for p in (ROOT / "stages").glob("*.py") if p.stem != "__init__")
    assert sorted(m.split(".")[1] for m in STAGE_MODULES) == files
    assert [s.name for s in registered()] == [m.split(".")[1] for m in STAGE_MODULES]
    for folder in (p for p in (ROOT / "stages").iterdir() if p.is_dir() and (p / "__init__.py").exists()):
        text = "\n".join(f.read_text() for f in folder.rglob("*.py"))
        assert "STAGE = Stage(" not in text, f"stages/{folder.name} is a library but holds a stage"


def test_stage_files_and_the_cli_parser_import_nothing_heavy():
    code = ("import sys; import pipeline.plan as p; p.registered(); import pipeline.cli as c; c.build_parser(); "
            f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert out.strip() == "", f"loaded at import of the stages and the parser: {out.strip()}"


def _option_declarations() -> dict[str, list[str]]:
    """Every ``Option("name", ...)`` in the tree: name -> where."""
    where: dict[str, list[str]] = {}
    for path in [*ROOT.glob("stages/**/*.py"), *ROOT.glob("pipeline/*.py"), *ROOT.glob("validation/*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Option" and node.args \
                    and isinstance(node.args[0], ast.Constant):
                where.setdefault(node.args[0].value, []).append(str(path.relative_to(ROOT)))
    return where


def test_every_option_is_declared_once_and_every_field_comes_from_a_declaration():
    import dataclasses

    from pipeline.run import RunOptions
    from validation.options import CaptureOptions, ValidateOptions

    where = _option_declarations()
    twice = {n: w for n, w in where.items() if len(w) > 1 and n != "out"}
    assert not twice, twice
    assert where["out"] == ["stages/write.py", "validation/options.py"]  # the layer; validate's report directory
    for cls in (RunOptions, ValidateOptions, CaptureOptions, *(s.options for s in registered())):
        declared = {o.name for o in cls.__options__}
        assert {f.name for f in dataclasses.fields(cls)} == declared
        assert declared <= set(where)


@pytest.mark.parametrize("command", ["run", "render", "validate", "bake", "probes"])
def test_each_flag_parses_to_its_declared_default(command):
    """The parser is the declarations: every option of a command, parsed from no flags,
    is its declaration's default (sizes given as WxH text parse to the same tuple)."""
    from pipeline.cli import build_parser, command_options

    operands = {"run": ["s.usda"], "render": ["s.usda", "-o", "x.png"], "validate": ["s.usda"],
                "bake": ["h.hdr", "-o", "x.exr"], "probes": ["s.usda", "-o", "d"]}[command]
    args = build_parser(command).parse_args([command, *operands])
    for o in command_options(command):
        # a repeatable flag parses to None when absent (the options' tuple is then ())
        assert getattr(args, o.name) == (None if o.repeat else o.default), o.name


@pytest.mark.parametrize("command", ["run", "render", "validate", "bake", "probes"])
def test_each_command_s_help_formats(command, capsys):
    """--help formats every declared help text (argparse treats a bare % as a format)."""
    from pipeline.cli import main

    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0 and "--" in capsys.readouterr().out


def test_the_occlusion_options_are_read_in_one_stage_file():
    """--occlusion, --occlusion-rays, --occlusion-order: declared and read in
    stages/visibility.py; the other stages follow the visibility product (and name the
    option only in a may_need predicate)."""
    readers = set()
    for path in ROOT.glob("stages/**/*.py"):
        text = path.read_text()
        if "opts.occlusion" in text or "OCCLUSION_RAYS" in text or "OCCLUSION_ORDER =" in text:
            readers.add(str(path.relative_to(ROOT)))
    assert readers == {"stages/visibility.py"}


def test_no_import_cycle_anywhere_including_a_package_and_its_modules():
    grimp = pytest.importorskip("grimp")
    graph = grimp.build_graph("pipeline", "stages", "validation", "schemas", "bench")
    cycles = []
    for importer in sorted(graph.modules):
        for imported in graph.find_modules_directly_imported_by(importer):
            if graph.find_shortest_chain(importer=imported, imported=importer):
                cycles.append((importer, imported))
    assert not cycles, cycles[:5]


def test_docs_cli_holds_the_generated_flag_tables():
    from pipeline.cli import options_markdown

    text = (ROOT / "docs" / "cli.md").read_text()
    assert options_markdown() in text, "docs/cli.md is stale: run pipeline.cli.update_cli_doc()"


def test_readme_is_a_front_page_whose_first_lines_are_the_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 300
    commands = lines[lines.index("```bash") + 1:lines.index("```bash") + 3]
    assert commands[0].endswith("ibl-pipeline run samples/sky_sun.usda -o /tmp/sky_sun.ibl.usda")
    assert commands[1].endswith(".venv/bin/python -m pytest -q")
    for link in (ln.split("](", 1)[1].split(")", 1)[0] for ln in lines if "](docs/" in ln):
        assert (ROOT / link).exists(), link
