"""``validate``'s options: its own declarations, and the ones it shares with ``run``.

Light (no numpy): the CLI builds ``validate``'s flags from :data:`ValidateOptions`'
declarations (stages.common.options).
"""

from __future__ import annotations

from pathlib import Path

from stages.common import defaults
from stages.common.options import VALIDATE, Option, float_in, image_size, int_in, options_class, path


def _out_dir(self) -> Path:
    if self.out is not None:
        return Path(self.out)
    scene = Path(self.scene)
    return scene.with_name(scene.name.split(".")[0] + ".validate")


V = (VALIDATE,)
#: validate's own options (the scene, bake, occlusion and render options it shares with
#: ``run`` are the stages' declarations, taken by the commands they name).
VALIDATE_OPTIONS = (
    Option("out", None, "report directory (default: SCENE.validate/)", parse=path, flags=("-o", "--out"), commands=V),
    Option("spp", defaults.VALIDATE_SPP, "Mitsuba samples per vertex (each: envmap + cosine, MIS)",
           parse=int_in(1, defaults.MAX_SPP), commands=V),
    Option("max_points", defaults.VALIDATE_MAX_POINTS, "validate at most this many vertices (random subset)",
           parse=int_in(1, 10**7), commands=V),
    Option("occluded", True, "skip the occluded reference (the model error)", flags=("--no-occlusion",), commands=V),
    Option("seed", 0, "seed of the vertex subset and the sample sets", parse=int, commands=V),
    Option("image", False, "also compare an OpenGL render with a Mitsuba render of the same camera", commands=V),
    Option("image_size", (320, 180), "image size WxH for --image", parse=image_size, commands=V),
    Option("image_spp", 256, "Mitsuba samples per pixel for --image", parse=int_in(1, defaults.MAX_SPP), commands=V),
    Option("sweep", False, "time every bake method and setting and Mitsuba at 16..4096 spp: error_vs_time.png",
           commands=V),
    Option("against", None, "compare with a stored reference; exit 3 when outside its tolerances", parse=path,
           metavar="REFDIR", commands=V,
           check=lambda o: "--update-refs and --against name the same directory; give one of them"
           if o.against is not None and o.update_refs is not None
           and Path(o.against).resolve() == Path(o.update_refs).resolve() else None),
    Option("update_refs", None, "store this run's reference (refs.npz, refs.json) in REFDIR", parse=path,
           metavar="REFDIR", commands=V),
    Option("rms_tolerance", defaults.TOLERANCE, "--update-refs: largest relative RMS error",
           parse=float_in(0.0, 1.0), commands=V),
    Option("max_tolerance", 0.05, "--update-refs: largest max error (of max E)",
           parse=float_in(0.0, 1.0, open_hi=False), commands=V),
)


def _validate_options_class():
    from pipeline.run import RunOptions

    shared = [o for o in RunOptions.__options__ if VALIDATE in o.commands]
    return options_class("ValidateOptions", *shared, *VALIDATE_OPTIONS, frozen=False,
                         doc="What ``ibl-pipeline validate`` was asked to do (bake settings as for ``run``).",
                         namespace={"out_dir": property(_out_dir)})


#: What ``ibl-pipeline validate`` was asked to do: the declarations ``run`` shares with it
#: (scene, lighting, bake, occlusion, shading) and :data:`VALIDATE_OPTIONS`.
ValidateOptions = _validate_options_class()
