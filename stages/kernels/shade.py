"""The shade stage's hot loop: normals -> E, one compiled pass per dome at memory speed.

Per normal (:func:`stages.kernels.native.shade_rows`, the normals shared out over the cores in
contiguous ranges): transform by the inverse-transpose of the local-to-world matrix and the
world-to-dome rotation (one 3x3 matrix), find (u, v) (docs/conventions.md, "Dome
orientation") with a float32 polynomial ``atan2`` (3.5e-7 rad), and look the diffuse map
up bilinearly with the same pole-closed rows and repeating longitude as
:meth:`stages.envmap.diffuse_map.DiffuseMap.lookup`, the float64 reference it is tested against,
one 64-byte read per normal from a table of every cell's four corners. The arithmetic is
float32 (the primvars are float32): E agrees with the float64 path to ~5e-7 of max E.

It replaced a numba kernel (whose import every process paid) and a blocked numpy pass;
the compiled pass loads in under a millisecond and runs within a few times a numpy copy
of its inputs and outputs (``bench --only fast``).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from stages.kernels import native

_MIN_PART = 1 << 15  # normals per thread at least (a thread's start costs more than a small part)


def atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The lookup's ``arctan2(y, x)`` for float32 arrays of one shape, to 3.5e-7 rad
    (atan2(0, 0) = 0): what :func:`shade_dome` computes per normal, for tests."""
    y = np.ascontiguousarray(y, dtype=np.float32)
    out = np.empty_like(y)
    native.atan2(y, np.ascontiguousarray(x, dtype=np.float32), out)
    return out


_TABLES: dict = {}  # id(map) -> (weak reference to it, its tables): built once per map, not per mesh


def _tables(dmap):
    """The lookup tables of one diffuse map, memoised while the map lives.

    ``cells``: the four corners of every bilinear cell in one 64-byte row of 16 float32, so
    that a cell is one read: cell [r, j] = rows (r, r + 1) x columns (j - 1, j) mod W, RGB + pad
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
    tables = (quad.reshape(-1, 16), nodes[:-1].astype(np.float32), (1.0 / np.diff(nodes)).astype(np.float32))
    key = id(dmap)
    _TABLES[key] = (weakref.ref(dmap, lambda _, k=key: _TABLES.pop(k, None)), tables)
    return tables


@lru_cache(maxsize=256)
def _normal_matrix(l2w3: bytes, w2d: bytes) -> np.ndarray:
    """``(inverse(L2W)ᵀ · world_to_dome)ᵀ`` as float32 (3, 3), from the two float64 3x3
    matrices' bytes: memoised, since most meshes of a scene share a few transforms and
    numpy's 3x3 inverse alone was a fifth of a small mesh's shade call."""
    m = np.frombuffer(l2w3, np.float64).reshape(3, 3)
    w = np.frombuffer(w2d, np.float64).reshape(3, 3)
    At = np.ascontiguousarray((np.linalg.inv(m).T @ w).T, dtype=np.float32)
    At.flags.writeable = False
    return At


def shade_dome(local: np.ndarray, l2w: np.ndarray, w2d: np.ndarray, dmap, scale, weight, first: bool,
               E: np.ndarray, Ed: np.ndarray, bad: np.ndarray) -> None:
    """One dome's ``e = scale · E(N)`` into ``E`` and ``e · weight`` (per channel: the dome's
    diffuse factor, times ρ/π for a constant albedo) into ``Ed``, both (n, 3) float32 in
    place: written when ``first`` (the arrays may be uninitialised), else added. Local
    normals (n, 3) under ``l2w``; zero-length ones are flagged in ``bad`` and get 0.

    The direction into the dome frame is ``N_l · inverse(L2W)ᵀ · world_to_dome``, one
    matrix: normalising before or after the rotation gives the same (u, v).
    """
    from stages.common.threads import in_threads, ranges

    At = _normal_matrix(np.asarray(l2w, dtype=np.float64)[:3, :3].tobytes(), np.asarray(w2d, dtype=np.float64).tobytes())
    cells, base, inv = _tables(dmap)
    s3 = np.empty(3, np.float32)
    s3[:] = scale  # a scalar or 3 values (a broadcast assignment: µs, where np.broadcast_to took 18)
    sw = np.empty(3, np.float32)
    sw[:] = weight
    sw *= s3
    scale = s3
    local = np.asarray(local)
    local = np.ascontiguousarray(local if local.dtype in (np.float32, np.float64) else local.astype(np.float64))
    n = local.shape[0]
    in_threads(lambda p: native.shade_rows(local, At, cells, base, inv, scale, sw, first, E, Ed, bad, *p),
               ranges(n, _MIN_PART))


_STACKS: dict = {}  # ids of a probe set's maps -> (weak references to them, their stacked cells)


def _stacked(maps) -> np.ndarray:
    """Every map's cell table (:func:`_tables`) in one (P, (H + 1)(W + 1), 16) float32 array,
    memoised while the maps live (one set per run)."""
    import weakref

    key = tuple(id(m) for m in maps)
    hit = _STACKS.get(key)
    if hit is not None and all(r() is m for r, m in zip(hit[0], maps)):
        return hit[1]
    rows = np.stack([m.closed_rows() for m in maps]).astype(np.float32)  # (P, H + 2, W, 3): _tables' cells, all at once
    P, H2, W = rows.shape[:3]
    left = np.concatenate([rows[:, :, -1:], rows], axis=2)
    right = np.concatenate([rows, rows[:, :, :1]], axis=2)
    quad = np.zeros((P, H2 - 1, W + 1, 4, 4), dtype=np.float32)
    quad[..., 0, :3], quad[..., 1, :3] = left[:, :-1], right[:, :-1]
    quad[..., 2, :3], quad[..., 3, :3] = left[:, 1:], right[:, 1:]
    cells = quad.reshape(P, -1, 16)
    _STACKS.clear()  # one probe set at a time is what a run holds
    _STACKS[key] = ([weakref.ref(m) for m in maps], cells)
    return cells


def shade_probes(local: np.ndarray, l2w: np.ndarray, w2d: np.ndarray, maps, scale: np.ndarray, sw: np.ndarray,
                 probe: np.ndarray, weight: np.ndarray, E: np.ndarray, Ed: np.ndarray, bad: np.ndarray) -> None:
    """Light probes per normal: ``E = Σ_k weight[k] · scale[p_k] · E_{p_k}(N)`` and the same with
    ``sw`` into ``Ed``, (n, 3) float32 written, for local normals (n, 3) under ``l2w``; ``w2d``
    (P, 3, 3) each probe's world -> probe rotation, ``maps`` their diffuse maps (one size),
    ``scale`` and ``sw`` (P, 3), ``probe`` (n, K) int32 indices (< 0: nothing) and ``weight``
    (n, K) float32. One compiled pass over the normals, shared out over the cores."""
    from stages.common.threads import in_threads, ranges

    l2w3 = np.asarray(l2w, dtype=np.float64)[:3, :3].tobytes()
    A = np.ascontiguousarray(np.stack([_normal_matrix(l2w3, np.asarray(m, np.float64).tobytes()) for m in w2d]))
    cells = _stacked(maps)
    _, base, inv = _tables(maps[0])
    local = np.asarray(local)
    local = np.ascontiguousarray(local if local.dtype in (np.float32, np.float64) else local.astype(np.float64))
    probe = np.ascontiguousarray(probe, np.int32)
    weight = np.ascontiguousarray(weight, np.float32)
    s = np.ascontiguousarray(scale, np.float32).reshape(-1, 3)
    d = np.ascontiguousarray(sw, np.float32).reshape(-1, 3)
    in_threads(lambda p: native.shade_probe_rows(local, A, cells, base, inv, s, d, probe, weight, E, Ed, bad, *p),
               ranges(local.shape[0], _MIN_PART))
