"""Rays against the scene's geometry: Intel Embree on every core.

What the occlusion stages share: the occluders (every lit mesh's world triangles at one
time, back faces blocking too, as Embree does by default), the receivers (one per
irradiance element: its position, shading normal and geometric normal), cosine-weighted
low-discrepancy ray sets around each receiver's shading normal, and batched occlusion
queries split over threads (the compiled caller of Embree's own library, or embreex, release
the GIL).

A receiver sits :data:`stages.geometry.mesh.INSET` of the way into its own faces (off any other
surface that meets its edge or corner), and each ray starts ``eps`` along the element's
geometric normal, ``eps = 1e-5 · (scene diagonal) + 2e-6 · |p|∞``: scaled to the scene, so
a flat floor and a curved sphere show no acne (origins clear their own surface), contacts
do not leak (the offset is far below any gap a model resolves), and never below float32's
resolution at ``p``.

The ray set of a receiver is a Fibonacci lattice of K points in the unit square,
``(u_k, v_k) = ((k + ½)/K, frac(k φ))``, shifted per receiver by the R2 sequence
(Cranley-Patterson rotation), mapped to the cosine-weighted hemisphere about N
(pdf cos θ / π) in the orthonormal frame of Duff et al. (2017). Deterministic: the same
scene gives the same rays, which the cache relies on.

References
----------
Wald et al., *Embree: A Kernel Framework for Efficient CPU Ray Tracing*, SIGGRAPH 2014;
Duff et al., *Building an Orthonormal Basis, Revisited*, JCGT 2017; Roberts, *The
Unreasonable Effectiveness of Quasirandom Sequences* (2018, the R2 sequence).
"""

from __future__ import annotations

import os

import numpy as np

from stages.common.digest import sha256
from stages.common.errors import IblError
from stages.common.memo import once_per_object
from stages.geometry.mesh import (
    INSET,
    column_bounds,
    element_frames,
    fan_triangles,
    row_abs_max,
    world_normals,
    world_points,
)

#: Rays per Embree call (per thread): large enough to amortise the Python call, small
#: enough that origins and directions stay in cache-friendly tens of megabytes.
RAYS_PER_CALL = 1 << 18
#: World coordinates beyond this are refused: float32 ray arithmetic cannot resolve
#: offsets there (the ulp at 1e15 is 1e8).
MAX_COORDINATE = 1e15
_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0
R2 = (0.7548776662466927, 0.5698402909980532)


def world_triangles(meshes, index_of) -> tuple[np.ndarray, np.ndarray]:
    """Every mesh's world triangles at its time index ``index_of(mesh)``: (vertices (V, 3)
    float32, triangles (F, 3) int32)."""
    verts, tris, base = [], [], 0
    for m in meshes:
        k = index_of(m)
        p = world_points(m, k)
        if p.size and np.abs(p).max() > MAX_COORDINATE:
            raise IblError(f"mesh {m.path}: coordinates up to {np.abs(p).max():.3g} are beyond what float32 ray "
                           f"tracing resolves (occlusion needs |coordinates| < {MAX_COORDINATE:g})")
        i0, i1, i2, _ = fan_triangles(m.face_counts, m.face_indices)
        verts.append(p.astype(np.float32))
        tris.append(np.stack([i0, i1, i2], axis=1) + base)
        base += len(p)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32)


def geometry_hash(verts: np.ndarray, tris: np.ndarray) -> str:
    """sha256 of world vertices and triangles: the occluders' identity for the cache."""
    h = sha256(np.ascontiguousarray(verts, np.float32).tobytes())
    h.update(np.ascontiguousarray(tris, np.int32).tobytes())
    return h.hexdigest()


def embree_library() -> str | None:
    """The path of Embree 4's shared library that embreex ships beside itself (its wheel's
    ``embreex.libs/`` on Linux, ``.dylibs/`` on macOS), or None; embreex is not imported."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("embreex")
    if spec is None or not spec.submodule_search_locations:
        return None
    pkg = Path(next(iter(spec.submodule_search_locations)))
    for pattern in ("../embreex.libs/libembree4*.so*", ".dylibs/libembree4*.dylib", "libembree4*.so*"):
        found = sorted(pkg.glob(pattern))
        if found:
            return str(found[0].resolve())
    return None


_NATIVE_EMBREE: list = []  # [bool] once tried: whether the compiled caller could open Embree


def native_embree() -> bool:
    """Whether :mod:`stages.kernels.native` has Embree's library open (tried once per process;
    False where the library is not found or does not open, and then embreex answers)."""
    if not _NATIVE_EMBREE:
        from stages.kernels import native

        path = embree_library()
        try:
            if path is None:
                raise OSError("no libembree4 beside embreex")
            native.embree_open(path)
            _NATIVE_EMBREE.append(True)
        except OSError:
            _NATIVE_EMBREE.append(False)
    return _NATIVE_EMBREE[0]


class Occluders:
    """An Embree scene of triangles; :meth:`hits` and :func:`closest` answer batches of rays on
    every core. The rays are traced by the compiled extension calling Embree's own library
    (``rtcIntersect1`` / ``rtcOccluded1``, into the caller's arrays), or through embreex where
    that library cannot be opened or ``native=False`` (both build the same BVH: the robust
    flag, the default build quality, so their hits agree, tested)."""

    def __init__(self, verts: np.ndarray, tris: np.ndarray, native: bool | None = None):
        self.verts, self.tris = verts, tris
        lo, hi = column_bounds(verts) if len(verts) else (np.zeros(3), np.zeros(3))
        self.diagonal = float(np.linalg.norm(hi - lo))
        self.native = native_embree() if native is None else (native and native_embree())
        self._scene = None
        if len(tris):
            if self.native:
                from stages.kernels import native as kernels

                self._scene = kernels.embree_scene(np.ascontiguousarray(verts, np.float32),
                                                   np.ascontiguousarray(tris, np.int32))
            else:
                from embreex import rtcore_scene
                from embreex.mesh_construction import TriangleMesh

                self._scene = rtcore_scene.EmbreeScene()
                self._mesh = TriangleMesh(self._scene, np.ascontiguousarray(verts), np.ascontiguousarray(tris))
        self.rays = 0
        self.threads = max(1, os.cpu_count() or 1)

    def epsilon(self, P: np.ndarray) -> np.ndarray:
        """The origin offset at points ``P`` (n, 3) (module docstring)."""
        return 1e-5 * self.diagonal + 2e-6 * row_abs_max(P)

    def origins(self, P: np.ndarray, G: np.ndarray) -> np.ndarray:
        """Ray origins for receivers ``P`` with geometric normals ``G`` (each (n, 3)): ``P + eps G``."""
        return P + self.epsilon(P)[:, None] * G

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tfar: np.ndarray | None = None) -> np.ndarray:
        """Whether each ray (origin, unit direction, up to ``tfar``) hits a triangle: (n,) bool."""
        return self.hits(origins, dirs, tfar) != -1

    def hits(self, origins: np.ndarray, dirs: np.ndarray, tfar: np.ndarray | None = None) -> np.ndarray:
        """Embree's answer per ray: (n,) int32, -1 where the ray reaches the sky."""
        self.rays += len(origins)
        tf = None if tfar is None else np.ascontiguousarray(tfar, np.float32)
        parts = self._spread(len(origins), lambda a, b: self.hits_once(
            origins[a:b], dirs[a:b], None if tf is None else tf[a:b]))
        return np.concatenate(parts).astype(np.int32, copy=False) if parts else np.full(0, -1, np.int32)

    def hits_once(self, origins: np.ndarray, dirs: np.ndarray, tfar: np.ndarray | None = None,
                  out: np.ndarray | None = None, skip: tuple[int, int] | None = None) -> np.ndarray:
        """:meth:`hits` in one Embree call on this thread (not counted in :attr:`rays`), into
        ``out`` (n,) int32 if given; ``skip`` = (K, s) leaves the rays whose index modulo K is
        below s untraced (their entries of ``out`` as they were: traced before)."""
        n = len(origins)
        hit = np.empty(n, np.int32) if out is None else out
        K, s = skip if skip is not None else (1, 0)
        if s and not (self.native and n and len(self.tris)):  # the rest alone, through the one-call path
            rest = (np.arange(n) % K) >= s
            hit[rest] = self.hits_once(origins[rest], dirs[rest], None if tfar is None else np.asarray(tfar)[rest])
            return hit
        if n == 0 or not len(self.tris):
            hit[:] = -1
            return hit
        origins = np.ascontiguousarray(origins, np.float32)
        dirs = np.ascontiguousarray(dirs, np.float32)
        if self.native:
            from stages.kernels import native

            native.embree_trace(self._scene, origins, dirs, None if tfar is None else np.ascontiguousarray(tfar, np.float32),
                                hit, None, None, 0, n, K, s)
            return hit
        kw = {} if tfar is None else {"dists": np.array(tfar, np.float32)}
        hit[:] = self._scene.run(origins, dirs, query="OCCLUDED", **kw)
        return hit

    def closest_once(self, origins: np.ndarray, dirs: np.ndarray, scratch=None, distances: bool = False):
        """:func:`closest` in one Embree call on this thread (not counted in :attr:`rays`), into
        the arrays of a :class:`stages.common.threads.Scratch` if given (valid until its next use);
        with ``distances`` also each hit's distance t (n,) float32 (inf where free)."""
        from stages.common.threads import work_array

        n = len(origins)
        prim = work_array(scratch, "prim", (n,), np.int32)
        u, v = work_array(scratch, "u", (n,), np.float32), work_array(scratch, "v", (n,), np.float32)
        t = work_array(scratch, "t", (n,), np.float32) if distances else None
        if t is not None:
            t.fill(np.inf)
        out = (prim, u, v) if t is None else (prim, u, v, t)
        if n == 0 or not len(self.tris):
            prim[:], u[:], v[:] = -1, 0, 0
            return out
        origins = np.ascontiguousarray(origins, np.float32)
        dirs = np.ascontiguousarray(dirs, np.float32)
        if self.native:
            from stages.kernels import native

            native.embree_trace(self._scene, origins, dirs, t, prim, u, v, 0, n)
            return out
        r = self._scene.run(origins, dirs, query="INTERSECT", output=1)
        prim[:], u[:], v[:] = r["primID"], r["u"], r["v"]
        if t is not None:
            t[:] = np.where(prim >= 0, r["tfar"], np.inf)
        return out

    def _spread(self, n: int, one) -> list:
        """``one(a, b)`` for spans of ``[0, n)`` of at most :data:`RAYS_PER_CALL`, on
        :attr:`threads` threads (Embree releases the GIL), results in order."""
        step = max(1, min(RAYS_PER_CALL, -(-n // self.threads)))
        return _pooled(lambda s: one(*s), [(a, min(n, a + step)) for a in range(0, n, step)], self.threads)


class _Sized:
    """An iterator with a known length (what a progress bar counts)."""

    def __init__(self, it, n: int):
        self.it, self.n = it, n

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        return iter(self.it)


def _pooled(fn, items: list, threads: int, progress=None) -> list:
    """``[fn(item) for item in items]`` on a pool of at most ``threads`` threads (in this one
    for a single item), results in order; ``progress(sized iterable)`` (a stage's
    ``ctx.progress``) wraps the results as they come, for a bar."""
    if len(items) <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(threads, len(items))) as pool:
        results = pool.map(fn, items)
        return list(results if progress is None else progress(_Sized(results, len(items))))


def closest(occl: Occluders, origins: np.ndarray, dirs: np.ndarray):
    """Closest hits: (triangle (n,) int32, -1 where the ray reaches the sky; barycentrics u, v
    (n,) float32 of the hit, the point ``(1 - u - v) p0 + u p1 + v p2`` of the triangle's
    corners as :func:`world_triangles` lists them), on every core."""
    n = len(origins)
    occl.rays += n
    parts = occl._spread(n, lambda a, b: occl.closest_once(origins[a:b], dirs[a:b]))
    if not parts:
        return np.full(0, -1, np.int32), np.zeros(0, np.float32), np.zeros(0, np.float32)
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))


def in_parts(occl: Occluders, idx: np.ndarray, K: int, one, counted: int | None = None) -> list[tuple]:
    """``one(sel, scratch)`` for parts ``sel`` of the receiver indices ``idx`` (each one
    Embree call's worth of rays at ``K`` per receiver, at least one part per thread), shared
    out over :attr:`Occluders.threads` threads, each with its own
    :class:`stages.common.threads.Scratch`: rays made, traced and summed part by part, with no
    barrier between the steps and no batch-sized arrays joined on one thread. Returns
    ``(sel, one's result)`` per part, in order. ``counted``: the rays per receiver to count in
    :attr:`Occluders.rays` (``K`` by default; fewer where some were traced before)."""
    return [(sel, r) for _, sel, r in in_parts_over(occl, [idx], K, lambda g, sel, scratch: one(sel, scratch),
                                                        counted)]


def part_size(occl: Occluders, total: int, K: int) -> int:
    """Receivers per part of :func:`in_parts_over` for ``total`` receivers of ``K`` rays: one
    Embree call's worth of rays, and at least one part per thread."""
    return max(1, min(RAYS_PER_CALL // max(K, 1), -(-total // occl.threads)))


def in_parts_over(occl: Occluders, groups: list, K: int, one, counted: int | None = None,
                  per_part: int | None = None, progress=None) -> list[tuple]:
    """:func:`in_parts` over several meshes' receiver indices ``groups`` at once, on one pool
    (no barrier between the meshes, so small ones do not leave a core idle): ``one(g, sel,
    scratch)`` for the parts ``sel`` of ``groups[g]`` (of ``per_part`` receivers, by default
    :func:`part_size`); returns ``(g, sel, result)`` per part, in order.
    ``progress``: :func:`_pooled`'s, a bar over the parts."""
    import threading

    from stages.common.threads import Scratch

    total = sum(len(idx) for idx in groups)
    if per_part is None:
        per_part = part_size(occl, total, K)
    parts = [(g, idx[a:a + per_part]) for g, idx in enumerate(groups) for a in range(0, len(idx), per_part)]
    occl.rays += total * (K if counted is None else counted)
    local = threading.local()

    def run(part):
        if not hasattr(local, "scratch"):
            local.scratch = Scratch()
        g, sel = part
        return g, sel, one(g, sel, local.scratch)

    return _pooled(run, parts, occl.threads, progress)


@once_per_object  # the visibility stage (its rays), the shadows stage (its sun rays) and the probes ask
def receivers(mesh, k: int = 0):
    """Per irradiance element at time index ``k``: world position P (n, 3) (moved
    :data:`stages.geometry.mesh.INSET` into its faces), unit shading normal N, geometric normal
    G oriented to N's side, and whether it receives (used by a face, with a normal). Made once
    per mesh object and time, read-only arrays."""
    P, count, G = element_frames(mesh, k, INSET)
    N, bad = world_normals(mesh.local_normals[k], mesh.l2w[k])
    flat = (G[:, 0] == 0) & (G[:, 1] == 0) & (G[:, 2] == 0)  # (columns: no reduction over a short axis)
    G[flat] = N[flat]
    G[G[:, 0] * N[:, 0] + G[:, 1] * N[:, 1] + G[:, 2] * N[:, 2] < 0] *= -1.0
    return P, N, G, (count > 0) & ~bad


def lattice(K: int) -> tuple[np.ndarray, np.ndarray]:
    """The Fibonacci lattice of ``K`` points in [0, 1)²."""
    k = np.arange(K, dtype=np.float64)
    return (k + 0.5) / K, np.mod(k * _GOLDEN, 1.0)


def frames(N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (T, B) completing each unit normal to a right-handed frame
    (Duff et al. 2017, branch-free)."""
    x, y, z = N[:, 0], N[:, 1], N[:, 2]
    sign = np.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    T = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=1)
    B = np.stack([b, sign + y * y * a, -y], axis=1)
    return T, B


def cosine_directions(N: np.ndarray, index: np.ndarray, K: int) -> np.ndarray:
    """The K cosine-weighted directions of each receiver (``index``, the receivers' own
    indices, picks each one's shift): (n, K, 3) unit vectors."""
    u0, v0 = lattice(K)
    i = np.asarray(index, dtype=np.float64)[:, None]
    u = np.mod(u0[None, :] + np.mod(i * R2[0], 1.0), 1.0)
    v = np.mod(v0[None, :] + np.mod(i * R2[1], 1.0), 1.0)
    r, phi = np.sqrt(u), 2.0 * np.pi * v
    x, y, z = r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - u))
    T, B = frames(N)
    return x[..., None] * T[:, None] + y[..., None] * B[:, None] + z[..., None] * N[:, None]
