"""The shade stage's hot loop, compiled (numba), for meshes with many normals.

One fused pass per dome over the normals: transform by the inverse-transpose of the
local-to-world matrix, normalise (zero length: flagged, E = 0), rotate into the dome
frame, find (u, v) (docs/conventions.md, "Dome orientation"), and look the diffuse map up bilinearly with the same
pole-closed rows and repeating longitude as :meth:`stages.diffuse_map.DiffuseMap.lookup`, the
numpy reference it is tested against. The arithmetic is float32 (the primvars are
float32): E agrees with the float64 path to about 1e-7 of max E. Threads: numba's
``prange`` over the normals, as many as numba's default (the cores).

The numpy path needs about 16 temporary arrays per lookup; this kernel reads each normal
once and writes its E once, which is what moves shading from ~1 to > 20 million
normals per second on two cores (bench). numba is imported only when a mesh is large
enough (:data:`MIN_NORMALS` in the scene) for it to pay off: a small run never loads it.
"""

from __future__ import annotations

import numpy as np

#: Below this many normals (in a scene, for the run; in a mesh, by default) the numpy path
#: is used: numba's import and cached-kernel load cost about 0.3-0.4 s once per process,
#: which the kernel (25 vs 4 million normals/s) wins back only past ~1.7 million normals
#: (OpenChessSet's 714k shade in 0.18 s with numpy, 0.38 s with the kernel's load).
MIN_NORMALS = 2_000_000

_kernel = None


def _compile():
    global _kernel
    if _kernel is not None:
        return _kernel
    import numba

    f4 = np.float32

    @numba.njit(parallel=True, cache=True, fastmath=True)
    def shade_dome(local, A, rows, H, W, scale, weight, first, E, Ed, bad):  # pragma: no cover - compiled
        n = local.shape[0]
        inv2pi, invpi = f4(1.0 / (2.0 * np.pi)), f4(1.0 / np.pi)
        Wf, Hf = f4(W), f4(H)
        for i in numba.prange(n):
            a, b, c = f4(local[i, 0]), f4(local[i, 1]), f4(local[i, 2])
            dx = a * A[0, 0] + b * A[1, 0] + c * A[2, 0]
            dy = a * A[0, 1] + b * A[1, 1] + c * A[2, 1]
            dz = a * A[0, 2] + b * A[1, 2] + c * A[2, 2]
            length = np.sqrt(dx * dx + dy * dy + dz * dz)
            if not (length > f4(1e-30)) or not np.isfinite(length):
                bad[i] = True
                for ch in range(3):
                    if first:
                        E[i, ch] = 0
                        Ed[i, ch] = 0
                continue
            u = f4(0.5) - np.arctan2(dx, dz) * inv2pi
            u = u - np.floor(u)
            v = np.arccos(min(f4(1.0), max(f4(-1.0), dy / length))) * invpi
            # Columns: centres at (i + 0.5) / W, repeating.
            fxw = u * Wf - f4(0.5)
            x0 = np.floor(fxw)
            fx = fxw - x0
            i0 = int(x0) % W
            i1 = (i0 + 1) % W
            # Rows: node 0 is the north pole (y = -0.5), nodes 1..H the row centres,
            # node H + 1 the south pole (y = H - 0.5).
            fyh = v * Hf - f4(0.5)
            if fyh < 0:
                r0 = 0
                fy = (fyh + f4(0.5)) * f4(2.0)
            elif fyh >= Hf - 1:
                r0 = H
                fy = (fyh - (Hf - 1)) * f4(2.0)
            else:
                r0 = int(fyh) + 1
                fy = fyh - f4(r0 - 1)
            for ch in range(3):
                top = rows[r0, i0, ch] * (1 - fx) + rows[r0, i1, ch] * fx
                bottom = rows[r0 + 1, i0, ch] * (1 - fx) + rows[r0 + 1, i1, ch] * fx
                e = (top * (1 - fy) + bottom * fy) * scale[ch]
                if first:
                    E[i, ch] = e
                    Ed[i, ch] = e * weight[ch]
                else:
                    E[i, ch] += e
                    Ed[i, ch] += e * weight[ch]

    _kernel = shade_dome
    return _kernel


def shade_dome(local: np.ndarray, l2w: np.ndarray, w2d: np.ndarray, dmap, scale, weight, first: bool,
               E: np.ndarray, Ed: np.ndarray, bad: np.ndarray) -> None:
    """One dome's ``e = scale · E(N)`` into ``E`` and ``e · weight`` (per channel: the dome's
    diffuse factor, times ρ/π for a constant albedo) into ``Ed``, both (n, 3) float32 in
    place: written when ``first`` (the arrays may be uninitialised), else added. Local
    normals (n, 3) under ``l2w``; zero-length ones are flagged in ``bad`` and get 0.

    The direction into the dome frame is ``N_l · inverse(L2W)ᵀ · world_to_dome``, one
    matrix: normalising before or after the rotation gives the same (u, v).
    """
    kernel = _compile()
    m = np.asarray(l2w, dtype=np.float64)[:3, :3]
    A = np.ascontiguousarray(np.linalg.inv(m).T @ np.asarray(w2d, dtype=np.float64), dtype=np.float32)
    H, W = dmap.E.shape[:2]
    kernel(local, A, np.ascontiguousarray(dmap.closed_rows(), dtype=np.float32), H, W, np.asarray(scale, dtype=np.float32),
           np.asarray(weight, dtype=np.float32), bool(first), E, Ed, bad)
