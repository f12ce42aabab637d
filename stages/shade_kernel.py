"""The shade stage's hot loop: normals -> E, blocked so that it runs near memory speed.

One pass per dome over the normals, a block of 65,536 at a time so that every temporary
stays in cache, the blocks shared out over the cores (numpy releases the GIL): transform
by the inverse-transpose of the local-to-world matrix and the world-to-dome rotation (one
3x3 matrix), find (u, v) (docs/conventions.md, "Dome orientation") with a float32
polynomial ``atan2`` (numpy's costs 25-40 ns an element here, this one ~10), and look the
diffuse map up bilinearly with the same pole-closed rows and repeating longitude as
:meth:`stages.diffuse_map.DiffuseMap.lookup`, the float64 reference it is tested against,
one 64-byte gather per normal from a table of every cell's four corners. The arithmetic is
float32 (the primvars are float32): E agrees with the float64 path to ~5e-7 of max E.

This replaced a numba kernel that was faster per normal but cost 0.35 s to import in every
process that used it (so it was only used past 2M normals); this path has no load cost
(4.2M normals: 0.47 s in :func:`stages.shade.shade_mesh`, ~8x the numpy copy of its inputs
and outputs that ``bench --only fast`` times).
"""

from __future__ import annotations

import numpy as np

_BLOCK = 1 << 16  # normals per block: every temporary stays in cache (L2 and the shared L3)

#: atan(t) / t as a polynomial in t², t in [0, 1]: fitted (weighted least squares towards
#: minimax) for this module; 4e-8 rad in float64, 1.2e-7 rad (float32 rounding) in float32.
_ATAN = np.array([0.9999993356690404, -0.3332986110686612, 0.19946569225687516, -0.1390864737305813,
                  0.09642243139354381, -0.05591295654539469, 0.02186339739227111, -0.004054689466961567],
                 dtype=np.float32)


def atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``arctan2(y, x)`` for float32 arrays, to 1.2e-7 rad, in ~10 ns an element against
    numpy's 25-40 (a polynomial after reduction to [0, 1]; atan2(0, 0) = 0)."""
    ax, ay = np.abs(x), np.abs(y)
    t = np.minimum(ax, ay)
    t /= np.maximum(np.maximum(ax, ay), np.float32(1e-30))  # atan2(0, 0) = 0
    s = t * t
    p = np.full_like(s, _ATAN[-1])
    for c in _ATAN[-2::-1]:
        p *= s
        p += c
    p *= t
    # Octant by arithmetic (a ufunc's where= is ~10 ns an element here, these are ~0.3 each).
    swap = (ay > ax).astype(np.float32)  # atan(y/x) = π/2 - atan(x/y)
    p *= 1 - 2 * swap
    p += swap * np.float32(np.pi / 2)
    back = np.signbit(x).astype(np.float32)  # the left half-plane (and -0, as numpy): π - atan
    p *= 1 - 2 * back
    p += back * np.float32(np.pi)
    return np.copysign(p, y, out=p)


_TABLES: dict = {}  # id(map) -> (weak reference to it, its tables): built once per map, not per mesh


def _tables(dmap):
    """The lookup tables of one diffuse map, memoised while the map lives.

    ``cells``: the four corners of every bilinear cell in one 64-byte record, so that a
    cell is one gather: cell [r, j] = rows (r, r + 1) x columns (j - 1, j) mod W, RGB + pad
    each, for j = 0 .. W (column coordinates from -0.5 to W - 0.5 need no modulo).
    ``base``, ``inv``: the row segments: node 0 is the north pole (y = -0.5), nodes 1..H
    the row centres, node H + 1 the south pole (y = H - 0.5); segment r spans nodes r .. r + 1.
    """
    import weakref

    hit = _TABLES.get(id(dmap))
    if hit is not None and hit[0]() is dmap:
        return hit[1]
    H, W = dmap.E.shape[:2]
    rows = dmap.closed_rows().astype(np.float32)  # (H + 2, W, 3)
    left = np.concatenate([rows[:, -1:], rows], axis=1)  # columns -1 .. W - 1
    right = np.concatenate([rows, rows[:, :1]], axis=1)  # columns 0 .. W
    quad = np.zeros((H + 1, W + 1, 4, 4), dtype=np.float32)
    quad[:, :, 0, :3], quad[:, :, 1, :3] = left[:-1], right[:-1]
    quad[:, :, 2, :3], quad[:, :, 3, :3] = left[1:], right[1:]
    nodes = np.concatenate([[-0.5], np.arange(H, dtype=np.float64), [H - 0.5]])
    tables = (quad.reshape(-1, 16).view(np.dtype("V64")).reshape(-1), nodes[:-1].astype(np.float32),
              (1.0 / np.diff(nodes)).astype(np.float32))
    key = id(dmap)
    _TABLES[key] = (weakref.ref(dmap, lambda _, k=key: _TABLES.pop(k, None)), tables)
    return tables


def shade_dome(local: np.ndarray, l2w: np.ndarray, w2d: np.ndarray, dmap, scale, weight, first: bool,
               E: np.ndarray, Ed: np.ndarray, bad: np.ndarray) -> None:
    """One dome's ``e = scale · E(N)`` into ``E`` and ``e · weight`` (per channel: the dome's
    diffuse factor, times ρ/π for a constant albedo) into ``Ed``, both (n, 3) float32 in
    place: written when ``first`` (the arrays may be uninitialised), else added. Local
    normals (n, 3) under ``l2w``; zero-length ones are flagged in ``bad`` and get 0.

    The direction into the dome frame is ``N_l · inverse(L2W)ᵀ · world_to_dome``, one
    matrix: normalising before or after the rotation gives the same (u, v).
    """
    from stages.common.threads import in_threads, split_among_cores

    m = np.asarray(l2w, dtype=np.float64)[:3, :3]
    At = np.ascontiguousarray((np.linalg.inv(m).T @ np.asarray(w2d, dtype=np.float64)).T, dtype=np.float32)
    H, W = dmap.E.shape[:2]
    cells, base, inv = _tables(dmap)
    scale = np.asarray(scale, dtype=np.float32)
    sw = scale * np.asarray(weight, dtype=np.float32)
    n = local.shape[0]
    f32 = np.float32

    def run(starts):
        for s in starts:
            t = slice(s, min(n, s + _BLOCK))
            dx, dy, dz = At @ np.asarray(local[t], dtype=np.float32).T  # dome frame, unnormalised
            h2 = dx * dx
            h2 += dz * dz
            len2 = h2 + dy * dy
            ok = (len2 > 0) & np.isfinite(len2)
            bad[t] = ~ok
            # u = 1/2 - lon / 2π with lon = atan2(x, z); v = 1/2 - lat / π with
            # lat = atan2(y, |(x, z)|), well conditioned at the poles (docs/conventions.md).
            x = atan2(dx, dz)
            x *= f32(-W / (2.0 * np.pi))
            x += f32(0.5 * W - 0.5)  # column coordinate: centres at (i + 0.5) / W, repeating
            y = atan2(dy, np.sqrt(h2, out=h2))
            y *= f32(-H / np.pi)
            y += f32(0.5 * H - 0.5)
            np.nan_to_num(x, copy=False)  # NaN normals (flagged, given no light) index cell 0
            np.nan_to_num(y, copy=False)
            x0 = np.floor(x)
            fx = x - x0
            i0 = x0.astype(np.int32)
            i0 += 1  # the quad table's column: x0 from -1 to W - 1
            r0 = np.floor(y).astype(np.int32)
            r0 += 1
            np.maximum(r0, 0, out=r0)
            np.minimum(r0, H, out=r0)
            fy = y - np.take(base, r0)
            fy *= np.take(inv, r0)
            np.maximum(fy, 0.0, out=fy)  # |lat| a rounding past 90 degrees: the pole itself
            np.minimum(fy, 1.0, out=fy)
            r0 *= W + 1
            r0 += i0
            okf = ok.astype(np.float32)  # zero-length normals get no light
            gx = (1 - fx) * okf
            fx *= okf
            gy = 1 - fy
            weights = (gx * gy, fx * gy, gx * fy, fx * fy)
            G = np.take(cells, r0).view(np.float32).reshape(-1, 16).T  # (16, k): corner-major RGB + pad
            for c in range(3):
                e = G[c] * weights[0]
                for q in (1, 2, 3):
                    e += G[4 * q + c] * weights[q]
                if first:
                    np.multiply(e, scale[c], out=E[t, c])
                    np.multiply(e, sw[c], out=Ed[t, c])
                else:
                    E[t, c] += e * scale[c]
                    Ed[t, c] += e * sw[c]

    in_threads(run, split_among_cores(list(range(0, n, _BLOCK))))
