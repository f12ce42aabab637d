"""The compiled inner loops (``stages/kernels/_native.c``), with the checks their callers rely on.

Loops that numpy runs only as chains of whole-array passes (or not at all), each a few
lines of arithmetic per element, so that memory traffic, not arithmetic, set their cost:
the fan normals of a mesh (:func:`stages.geometry.mesh.smooth_normals`), the shade stage's
bilinear lookup (:mod:`stages.kernels.shade`), the fft bake's kernel x spectrum sums and
window counts (:mod:`stages.envmap.bake.fft`), the window sums and their prefix sums
(:mod:`stages.envmap.bake.window`), the visibility stage's ray setup and hit accumulation
(:mod:`stages.kernels.rays`), the bounces' gather of hit records and sparse products
(:mod:`stages.lighting.bounce`), and the rays themselves: Embree's own library (the one
embreex ships) opened with ``dlopen`` and called per ray into the caller's arrays
(:class:`stages.geometry.rays.Occluders`). The extension is built by ``pip install`` with the machine's
C compiler and loads in well under a millisecond (numba, which compiled some of these
before, cost its import in every process that used it); it releases the GIL, and the
callers share the work out over the cores with :mod:`stages.common.threads`. Each loop is
tested against the numpy or float64 computation it replaces (tests/test_native.py and the
callers' tests).
"""

from __future__ import annotations

from stages.common.errors import IblError

#: The ABI this module's callers expect of the extension (``ABI`` in stages/kernels/_native.c).
ABI = 13

try:
    from stages.kernels import _native
except ImportError as e:  # pragma: no cover - a checkout that was never installed
    raise IblError(f"the compiled part of ibl-pipeline is missing ({e}); install it with `pip install -e .`") from None
if getattr(_native, "ABI", None) != ABI:  # pragma: no cover - an old build left in the checkout
    raise IblError(f"the compiled part of ibl-pipeline ({_native.__file__}) is from another version "
                   f"(ABI {getattr(_native, 'ABI', None)}, expected {ABI}); rebuild it with `pip install -e .`")

fan_normals = _native.fan_normals
shade_rows = _native.shade_rows
shade_probe_rows = _native.shade_probe_rows
atan2 = _native.atan2
dirichlet_spectra = _native.dirichlet_spectra
window_index = _native.window_index
window_rows = _native.window_rows
prefix_sums = _native.prefix_sums
make_rays = _native.make_rays
accumulate = _native.accumulate
gather_rows = _native.gather_rows
contact_rays = _native.contact_rays
contact_segments = _native.contact_segments
contact_finish = _native.contact_finish
csr_apply = _native.csr_apply
back_hits = _native.back_hits
tri_frames = _native.tri_frames
element_frames = _native.element_frames
embree_open = _native.embree_open
embree_scene = _native.embree_scene
embree_trace = _native.embree_trace
