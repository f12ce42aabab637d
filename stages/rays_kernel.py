"""The visibility stage's per-ray arithmetic, compiled (numba, one thread per core).

Two kernels around each batch of Embree queries: :func:`make_rays` writes each
receiver's K cosine-weighted directions (the lattice and shift of
:func:`stages.rays.cosine_directions`, which it equals to float32 rounding, tested) and
its offset origin; :func:`accumulate` turns the batch's hits into each receiver's visible
fraction, bent normal and occluded transfer ``(π/K) Σ_{occluded} Y_j(ω_k)`` (the real SH
basis of :mod:`stages.spherical_harmonics`, evaluated per ray by the same orthonormal
Legendre recursion). Numpy needed ~16 temporaries and a scatter-add per batch: 170 s for
OpenChessSet's 91M rays, of which Embree took 20.
"""

from __future__ import annotations

import math

import numpy as np

_kernels = None


def _compile():
    global _kernels
    if _kernels is not None:
        return _kernels
    import numba

    @numba.njit(parallel=True, cache=True, fastmath=False)
    def make_rays(P, N, G, eps, index, u0, v0, r2a, r2b, out_o, out_d):  # pragma: no cover - compiled
        m = P.shape[0]
        K = u0.shape[0]
        for i in numba.prange(m):
            nx, ny, nz = N[i, 0], N[i, 1], N[i, 2]
            sign = 1.0 if nz >= 0 else -1.0
            a = -1.0 / (sign + nz)
            b = nx * ny * a
            tx, ty, tz = 1.0 + sign * nx * nx * a, sign * b, -sign * nx
            bx, by, bz = b, sign + ny * ny * a, -ny
            su = (index[i] * r2a) % 1.0
            sv = (index[i] * r2b) % 1.0
            ox = P[i, 0] + eps[i] * G[i, 0]
            oy = P[i, 1] + eps[i] * G[i, 1]
            oz = P[i, 2] + eps[i] * G[i, 2]
            for k in range(K):
                u = (u0[k] + su) % 1.0
                v = (v0[k] + sv) % 1.0
                r = math.sqrt(u)
                phi = 2.0 * math.pi * v
                x, y = r * math.cos(phi), r * math.sin(phi)
                z = math.sqrt(max(0.0, 1.0 - u))
                j = i * K + k
                dx = x * tx + y * bx + z * nx
                dy = x * ty + y * by + z * ny
                dz = x * tz + y * bz + z * nz
                out_d[j, 0], out_d[j, 1], out_d[j, 2] = dx, dy, dz
                out_o[j, 0], out_o[j, 1], out_o[j, 2] = ox, oy, oz

    @numba.njit(cache=True)
    def sh_basis(x, y, z, n, norm, out):  # pragma: no cover - compiled
        # P̄_lm(cos θ) by the recursion of stages.spherical_harmonics.legendre, then
        # Y_l0 = P̄_l0, Y_l,±m = √2 P̄_lm {cos, sin}(m φ) with φ = atan2(x, z).
        ct = min(1.0, max(-1.0, y))
        st = math.sqrt(max(0.0, 1.0 - ct * ct))
        phi = math.atan2(x, z)
        P = norm  # scratch (n+1, n+1)
        P[0, 0] = 1.0 / math.sqrt(4.0 * math.pi)
        for m in range(1, n + 1):
            P[m, m] = math.sqrt((2 * m + 1) / (2 * m)) * st * P[m - 1, m - 1]
        for m in range(0, n):
            P[m + 1, m] = math.sqrt(2 * m + 3) * ct * P[m, m]
        for m in range(0, n + 1):
            for l in range(m + 2, n + 1):
                a = math.sqrt((4 * l * l - 1) / (l * l - m * m))
                b = math.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
                P[l, m] = a * (ct * P[l - 1, m] - b * P[l - 2, m])
        root2 = math.sqrt(2.0)
        for l in range(n + 1):
            out[l * l + l] = P[l, 0]
        for m in range(1, n + 1):
            c, s = root2 * math.cos(m * phi), root2 * math.sin(m * phi)
            for l in range(m, n + 1):
                out[l * l + l + m] = P[l, m] * c
                out[l * l + l - m] = P[l, m] * s

    @numba.njit(parallel=True, cache=True)
    def accumulate(hit, D, N, K, order, out_vis, out_bent, out_t):  # pragma: no cover - compiled
        m = N.shape[0]
        nc = out_t.shape[1]
        for i in numba.prange(m):
            scratch = np.empty((order + 1, order + 1))
            Y = np.empty(max(nc, 1))
            acc = np.zeros(max(nc, 1))
            free = 0
            # Bent normal: the mean visible direction, as its expectation over the whole
            # hemisphere ((2/3) N per cosine-weighted ray) less the occluded rays, so that an
            # unoccluded receiver's is N exactly.
            bx, by, bz = (2.0 / 3.0) * K * N[i, 0], (2.0 / 3.0) * K * N[i, 1], (2.0 / 3.0) * K * N[i, 2]
            for k in range(K):
                j = i * K + k
                if hit[j] == -1:
                    free += 1
                else:
                    bx -= D[j, 0]
                    by -= D[j, 1]
                    bz -= D[j, 2]
                    if nc > 0:
                        sh_basis(D[j, 0], D[j, 1], D[j, 2], order, scratch, Y)
                        for c in range(nc):
                            acc[c] += Y[c]
            out_vis[i] = free / K
            length = math.sqrt(bx * bx + by * by + bz * bz)
            if length > 0 and free > 0:
                out_bent[i, 0], out_bent[i, 1], out_bent[i, 2] = bx / length, by / length, bz / length
            else:
                out_bent[i, 0], out_bent[i, 1], out_bent[i, 2] = N[i, 0], N[i, 1], N[i, 2]
            for c in range(nc):
                out_t[i, c] = acc[c] * (math.pi / K)

    _kernels = (make_rays, accumulate)
    return _kernels


def make_rays(P, N, G, eps, index, u0, v0, r2):
    """(origins (m·K, 3), directions (m·K, 3)) float32 for receivers (P, N, G, eps, index)."""
    kernel = _compile()[0]
    m, K = len(P), len(u0)
    out_o = np.empty((m * K, 3), np.float32)
    out_d = np.empty((m * K, 3), np.float32)
    kernel(np.ascontiguousarray(P, np.float64), np.ascontiguousarray(N, np.float64),
           np.ascontiguousarray(G, np.float64), np.ascontiguousarray(eps, np.float64),
           np.ascontiguousarray(index, np.float64), u0, v0, r2[0], r2[1], out_o, out_d)
    return out_o, out_d


def accumulate(hit, D, N, K: int, order: int | None):
    """(visible fraction (m,), bent normal (m, 3), occluded transfer (m, nc)) float32 from a
    batch's Embree results ``hit`` (m·K,) int32, -1 where the ray is free."""
    kernel = _compile()[1]
    m = len(N)
    nc = 0 if order is None else (order + 1) ** 2
    vis = np.empty(m, np.float32)
    bent = np.empty((m, 3), np.float32)
    t = np.empty((m, nc), np.float32)
    kernel(np.ascontiguousarray(hit, np.int32), D, np.ascontiguousarray(N, np.float64), K,
           0 if order is None else order, vis, bent, t)
    return vis, bent, (t if order is not None else None)
