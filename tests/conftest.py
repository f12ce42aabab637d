"""Shared fixtures: a seeded rng, paths to ../shared data, and builders for test scenes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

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
