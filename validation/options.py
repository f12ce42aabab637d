"""``validate``'s options: its own declarations, and the ones it shares with ``run``.

Light (no numpy): the CLI builds ``validate``'s flags from :data:`ValidateOptions`'
declarations (stages.common.options).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from stages.common import defaults
from stages.common.options import (
    PROBES,
    SCENE,
    VALIDATE,
    Option,
    float_in,
    grid,
    image_size,
    int_in,
    options_class,
    path,
    point,
    size,
)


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
    Option("seed", 0, "seed of the vertex subset and the sample sets", parse=int, commands=(VALIDATE, PROBES)),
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


def _panorama_size(text: str) -> tuple[int, int]:
    w, h = size(text)
    if w != 2 * h or not 8 <= w <= 8192:
        from stages.common.options import OptionError

        raise OptionError(f"{text}: a lat-long panorama is 2:1, 8x4 .. 8192x4096")
    return w, h


C = (PROBES,)
#: ``probes``' own options (docs/probes.md, "Capture").
CAPTURE_OPTIONS = (
    Option("grid", None, "probes on a grid: corners X0,Y0,Z0 and X1,Y1,Z1 (world units), NX x NY x NZ probes",
           parse=grid, metavar="X0,Y0,Z0:X1,Y1,Z1:NX,NY,NZ", commands=C,
           check=lambda o: "give --grid or --at (where to capture)" if o.grid is None and not o.at else
           ("give --grid or --at, not both" if o.grid is not None and o.at else None)),
    Option("at", (), "a probe at X,Y,Z (world units); repeat for more", parse=point, metavar="X,Y,Z", commands=C,
           repeat=True),
    Option("panorama_size", (128, 64), "panorama size WxH (2:1 lat-long)", parse=_panorama_size,
           flags=("--resolution",), metavar="WxH", commands=C),
    Option("capture_spp", 16, "Mitsuba path samples per panorama texel", parse=int_in(1, defaults.MAX_SPP),
           flags=("--spp",), metavar="N", commands=C),
    Option("exclude", (), "leave the meshes at or under PATH out of the capture (the actors); repeat for more",
           metavar="PATH", commands=C, repeat=True),
    Option("time", None, "the time code to capture the scene at (default: its default time)",
           parse=float_in(), metavar="T", commands=C),
)


def _capture_options_class():
    from pipeline.run import RunOptions

    shared = [o for o in RunOptions.__options__ if PROBES in o.commands and o is not SCENE]
    seed = next(o for o in VALIDATE_OPTIONS if o.name == "seed")
    probe_dir = Option("probe_dir", dataclasses.MISSING, "the directory to write", flags=(), commands=())
    return options_class("CaptureOptions", SCENE, probe_dir, *shared, *CAPTURE_OPTIONS, seed, frozen=True,
                         doc="What ``ibl-pipeline probes`` was asked to do.")


#: What ``ibl-pipeline probes`` was asked to do.
CaptureOptions = _capture_options_class()
