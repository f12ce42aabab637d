"""Run ``ibl-pipeline`` in a child process and report that process's own peak memory.

The peak is the child's ``VmHWM`` from /proc (Linux), read just before it exits: unlike
``RUSAGE_CHILDREN``, it is not inflated when the parent was large at fork time.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

_CODE = ("import sys; from pipeline.cli import main; rc = main(sys.argv[1:]); "
         "print([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0], file=sys.stderr); "
         "from pipeline.cli import quick_exit; quick_exit(rc)")


def run_measuring_peak(args: list[str], cwd: str | Path) -> tuple[subprocess.CompletedProcess, int]:
    """(the finished process, its peak resident memory in kB; 0 if it failed before reporting)."""
    proc = subprocess.run([sys.executable, "-c", _CODE, *map(str, args)], capture_output=True, text=True, cwd=cwd)
    last = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else ""
    peak = int(last.split()[1]) if last.startswith("VmHWM") else 0
    return proc, peak
