"""Shared fixtures: a seeded rng, paths to ../shared data, and builders for test scenes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import schemas  # noqa: F401  (puts the IblLightProbe schema on USD's plugin path before pxr loads)

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SHARED = ROOT.parent / "shared" / "data"
HDRS = sorted((SHARED / "hdr").glob("*.hdr")) if SHARED.is_dir() else []


@pytest.fixture
def rng():
    return np.random.default_rng(20031104)


@pytest.fixture
def shared():
    if not SHARED.is_dir():
        pytest.skip("../shared/data is absent")
    return SHARED


@pytest.fixture
def run_cli(tmp_path, capsys):
    """Run ``ibl-pipeline`` in-process with a private cache; returns (status, stdout, stderr)."""
    from pipeline.cli import main

    def _run(*args):
        argv = [str(a) for a in args]
        if argv and argv[0] == "run" and "--cache-dir" not in argv and "--no-cache" not in argv:
            argv += ["--cache-dir", str(tmp_path / "cache")]
        code = main(argv)
        out, err = capsys.readouterr()
        return code, out, err

    return _run


def read_primvar(layer_path, prim_path, name="ibl:irradiance", time=None):
    """Composed primvar values (n, 3), flattened if indexed, and its interpolation."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(layer_path))
    pv = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(prim_path)).GetPrimvar(name)
    code = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
    return np.array(pv.ComputeFlattened(code), dtype=np.float64).reshape(-1, 3), str(pv.GetInterpolation())


def read_exr(path) -> np.ndarray:
    """The RGB channels of an EXR as float64 (H, W, 3), read with the OpenEXR bindings."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        return np.array(f.channels()["RGB"].pixels, dtype=np.float64)


def write_image(path, pixels, fmt="float", attrs=None):
    """Write (H, W, C) pixels with OpenImageIO in the format its extension names."""
    import OpenImageIO as oiio

    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    for k, v in (attrs or {}).items():
        spec.attribute(k, v)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec), oiio.geterror()
    assert out.write_image(np.ascontiguousarray(pixels))
    out.close()
    return path


def mitsuba_skip_reason() -> str | None:
    """Why the tests that need Mitsuba's vectorised variant cannot run here (None: they can)."""
    import importlib.util

    if importlib.util.find_spec("mitsuba") is None:
        return "mitsuba is not installed (pip install -e '.[test]')"
    from validation import mitsuba_env

    if mitsuba_env.find_libllvm() is None:
        return "no libLLVM >= 16 for Mitsuba's llvm_ad_rgb (apt-get install libllvm19); scalar_rgb is too slow here"
    return None


_MITSUBA_SKIP = mitsuba_skip_reason()
#: Marks a test that needs Mitsuba's llvm_ad_rgb variant.
needs_mitsuba = pytest.mark.skipif(_MITSUBA_SKIP is not None, reason=_MITSUBA_SKIP or "")
