"""SH export stage: each dome's radiance -> its spherical-harmonic coefficients.

Products ``dome_sh`` (a list of :class:`stages.envmap.sh_json.DomeSH`, authored on the
domes of the layer for ``--method sh``) and ``sh_files`` (the ``--sh-json`` file).
"""

from __future__ import annotations

from stages.common.contract import Stage
from stages.common.options import BAKE, COLOR_SPACE, METHOD, SH_ORDER, SH_WINDOW, Option, options_class, path

SH_JSON = Option("sh_json", None, "also write the SH coefficients (--sh-order, --sh-window) as JSON", parse=path,
                 metavar="FILE", commands=("run", BAKE))

Options = options_class("ShExportOptions", SH_JSON, METHOD, SH_ORDER, SH_WINDOW, COLOR_SPACE)


def _run(inputs: dict, opts, ctx) -> dict:
    from stages.envmap.sh_json import dome_sh, write_sh_json

    entries = [dome_sh(d.path, d.map, d.scale[0], opts.sh_order, opts.sh_window) for d in inputs["radiance"]]
    files = [write_sh_json(opts.sh_json, entries, opts.color_space, ctx.tx)] if opts.sh_json is not None else []
    return {"dome_sh": entries, "sh_files": files}


def _describe(made: dict, opts) -> str:
    return f"{len(made['dome_sh'])} dome(s), order {opts.sh_order}" + (f", {opts.sh_json}" if opts.sh_json else "")


STAGE = Stage(
    name="sh_export", needs=("radiance",), makes=("dome_sh", "sh_files"), options=Options, run=_run,
    describe=_describe, destinations=lambda o: [o.sh_json] if o.sh_json is not None else [],
    absent="--sh-json FILE not given and the method is not sh", summary="radiance -> SH coefficients (JSON, dome attributes)",
)
