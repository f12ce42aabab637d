"""What every bench module shares: paths, the median-of-N timer and a unit dome."""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "data"


def timed(fn, repeat=3):
    """(median seconds of ``repeat`` calls of ``fn()``, every run's seconds)."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out), out


class UnitDome:
    """A ``DomeRadiance`` stand-in for timing the shade pass alone: one time, world frame,
    scale and diffuse factor 1 (pass the class itself, as shade_mesh's dome or probe)."""

    times = [None]
    world_to_dome = np.eye(3)[None]
    scale = np.ones((1, 3))
    diffuse = np.ones(1)
