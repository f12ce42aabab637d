"""Mitsuba 3, found not assumed: the newest libLLVM >= 16 for ``llvm_ad_rgb``, else ``scalar_rgb``.

Dr.Jit's LLVM backend crashes on Debian 12's default libLLVM 14/15 ("Cannot select
fminimum"); ``apt-get install libllvm19`` provides one that works (docs/conventions.md, "Mitsuba"). This
module finds the newest libLLVM of version >= 16 on the machine, points
``DRJIT_LIBLLVM_PATH`` at it *before* mitsuba is imported, and selects ``llvm_ad_rgb``;
without one it selects ``scalar_rgb`` and says why (about 250x slower per point). Nothing
here is imported by the pipeline unless validation is asked for.
"""

from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass
from functools import lru_cache

#: Oldest libLLVM major version Dr.Jit's LLVM backend works with here.
MIN_LLVM = 16

_SEARCH = ("/usr/lib/x86_64-linux-gnu/libLLVM*.so*", "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
           "/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/lib64/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*",
           "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib")


def llvm_version(path: str) -> int | None:
    """The major version in a libLLVM file name (``libLLVM-19.so`` -> 19, ``libLLVM.so.19.1`` -> 19).

    >>> llvm_version("/usr/lib/x86_64-linux-gnu/libLLVM-19.so"), llvm_version("/x/libLLVM.so.18.1")
    (19, 18)
    """
    name = os.path.basename(path)
    m = re.match(r"libLLVM-(\d+)", name) or re.match(r"libLLVM\.so\.(\d+)", name) \
        or re.search(r"llvm-(\d+)/", path)
    return int(m.group(1)) if m else None


def find_libllvm(patterns=None) -> str | None:
    """The newest libLLVM >= :data:`MIN_LLVM` matching ``patterns`` (default: the usual
    system library directories), or None."""
    found = []
    for pattern in _SEARCH if patterns is None else patterns:
        for path in glob.glob(pattern):
            v = llvm_version(path)
            if v is not None and v >= MIN_LLVM and os.path.isfile(path):
                found.append((v, path))
    return max(found)[1] if found else None


@dataclass(frozen=True)
class Mitsuba:
    """The imported modules, the variant chosen and, for the fallback, why."""

    mi: object
    dr: object
    variant: str
    libllvm: str | None
    warning: str | None

    @property
    def vectorized(self) -> bool:
        return not self.variant.startswith("scalar")


@lru_cache(maxsize=1)
def load() -> Mitsuba:
    """Import mitsuba with the best variant available (once per process)."""
    path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if path and (llvm_version(path) or 0) < MIN_LLVM:
        path = None
    path = path or find_libllvm()
    warning = None
    if path:
        os.environ["DRJIT_LIBLLVM_PATH"] = path
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as exc:
        from stages.common.errors import IblError

        raise IblError(f"validation needs Mitsuba 3 (pip install mitsuba): {exc}") from None
    variant = None
    if path:
        try:
            mi.set_variant("llvm_ad_rgb")
            variant = "llvm_ad_rgb"
        except Exception as exc:  # the library was found but Dr.Jit cannot use it
            warning = f"llvm_ad_rgb failed with {path} ({exc}); using scalar_rgb (about 250x slower)"
    else:
        warning = (f"no libLLVM >= {MIN_LLVM} found (apt-get install libllvm19); "
                   "using Mitsuba's scalar_rgb (about 250x slower)")
    if variant is None:
        mi.set_variant("scalar_rgb")
        variant = "scalar_rgb"
    return Mitsuba(mi, dr, variant, path if variant == "llvm_ad_rgb" else None, warning)
