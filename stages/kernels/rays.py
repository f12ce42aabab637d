"""The visibility stage's per-ray arithmetic, compiled (:mod:`stages.kernels.native`), the
receivers shared out over the cores.

Two kernels around each batch of Embree queries: :func:`make_rays` writes each
receiver's K cosine-weighted directions (the lattice and shift of
:func:`stages.geometry.rays.cosine_directions`, which it equals to float32 rounding, tested) and
its offset origin; :func:`accumulate` turns the batch's hits into each receiver's visible
fraction, bent normal and occluded transfer ``(π/K) Σ_{occluded} Y_j(ω_k)`` (the real SH
basis of :mod:`stages.envmap.sh`, evaluated per ray by the same orthonormal
Legendre recursion, tested against it). Numpy needed ~16 temporaries and a scatter-add
per batch, several times Embree's own time; a numba version cost its import in every
occlusion run.
"""

from __future__ import annotations

import numpy as np

_MIN_PART = 256  # receivers per thread at least


def make_rays(P, N, G, eps, index, u0, v0, r2, threads: bool = True, scratch=None):
    """(origins (m·K, 3), directions (m·K, 3)) float32 for receivers (P, N, G, eps, index);
    on every core, or this thread alone (``threads=False``, for a caller that shares its
    work out itself), into the arrays of a :class:`stages.common.threads.Scratch` if given
    (valid until its next use)."""
    from stages.common.threads import in_threads, ranges, work_array
    from stages.kernels import native

    m, K = len(P), len(u0)
    out_o = work_array(scratch, "origins", (m * K, 3), np.float32)
    out_d = work_array(scratch, "directions", (m * K, 3), np.float32)
    f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
    args = (f64(P), f64(N), f64(G), f64(eps), f64(index), f64(u0), f64(v0), float(r2[0]), float(r2[1]), out_o, out_d)
    in_threads(lambda p: native.make_rays(*args, *p), ranges(m, _MIN_PART) if threads else [(0, m)])
    return out_o, out_d


def accumulate(hit, D, N, K: int, order: int | None, threads: bool = True):
    """(visible fraction (m,), bent normal (m, 3), occluded transfer (m, nc)) float32 from a
    batch's Embree results ``hit`` (m·K,) int32, -1 where the ray is free (``threads`` as
    :func:`make_rays`)."""
    from stages.common.threads import in_threads, ranges
    from stages.kernels import native

    m = len(N)
    nc = 0 if order is None else (order + 1) ** 2
    vis = np.empty(m, np.float32)
    bent = np.empty((m, 3), np.float32)
    t = np.empty((m, nc), np.float32)
    args = (np.ascontiguousarray(hit, np.int32), np.ascontiguousarray(D, np.float32), np.ascontiguousarray(N, np.float64),
            int(K), 0 if order is None else int(order), vis, bent, t)
    in_threads(lambda p: native.accumulate(*args, *p), ranges(m, _MIN_PART) if threads else [(0, m)])
    return vis, bent, (t if order is not None else None)
