"""Probe weights: layouts (grids, Delaunay, degenerate sets), the schemes of
:mod:`stages.lighting.probes` and the visibility rule, all vectorised over points."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from stages.common.errors import IblError
from stages.lighting.probes import DEFAULT_SCHEME, DELTA, EPSILON, FALLBACK_K, MERGE_TOLERANCE, NEAREST_K, SCHEMES


@dataclass(frozen=True, eq=False)
class ProbeLayout:
    """Probe positions (world, scene units) made ready for weights.

    ``nodes`` are the distinct positions (``node_of[i]`` is probe i's); ``dim`` the dimension
    of their affine span (0-3), ``origin`` and ``axes`` (dim, 3) a frame of it. A full
    axis-aligned lattice has ``grid``: per spanned world axis, (axis, sorted values), and
    ``lattice`` (the node of each lattice index, shape per axis); otherwise ``simplices``
    (S, dim + 1) and ``hull`` (faces (F, dim) of node indices) triangulate it.
    """

    positions: np.ndarray
    nodes: np.ndarray
    node_of: np.ndarray
    dim: int
    origin: np.ndarray
    axes: np.ndarray
    grid: tuple | None = None
    lattice: np.ndarray | None = None
    simplices: np.ndarray | None = None
    hull: np.ndarray | None = None
    delaunay: object = None

    @property
    def kind(self) -> str:
        """What the layout is, for the run's notes."""
        if self.dim == 0:
            return "one position"
        if self.grid is not None:
            return "grid " + "x".join(str(len(v)) for _, v in self.grid)
        return {1: "collinear", 2: "coplanar", 3: "scattered"}[self.dim] + f" ({len(self.nodes)} positions)"


def layout(positions: np.ndarray) -> ProbeLayout:
    """The :class:`ProbeLayout` of probe positions (P, 3); an IblError for none or for a
    non-finite position."""
    P = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if not len(P):
        raise IblError("no light probes")
    bad = ~np.isfinite(P).all(axis=1)
    if bad.any():
        raise IblError(f"light probe {int(np.argmax(bad))}: position {P[bad][0].tolist()} is not finite")
    extent = float(np.ptp(P, axis=0).max()) if len(P) > 1 else 0.0
    tol = MERGE_TOLERANCE * max(extent, 1e-300)
    key = np.round(P / tol) if extent > 0 else np.zeros_like(P)
    _, first, node_of = np.unique(key, axis=0, return_index=True, return_inverse=True)
    node_of = node_of.reshape(-1)
    nodes = P[first]
    origin = nodes.mean(axis=0)
    if len(nodes) == 1:
        return ProbeLayout(P, nodes, node_of, 0, nodes[0], np.zeros((0, 3)))
    grid = _axis_grid(nodes)
    if grid is not None:
        axes_used, lattice = grid
        axes = np.eye(3)[[a for a, _ in axes_used]]
        return ProbeLayout(P, nodes, node_of, len(axes_used), origin, axes, grid=axes_used, lattice=lattice)
    _, s, vt = np.linalg.svd(nodes - origin, full_matrices=False)
    dim = int((s > 1e-7 * s[0]).sum())
    axes = vt[:dim]
    local = (nodes - origin) @ axes.T
    if dim == 1:
        order = np.argsort(local[:, 0])
        simplices = np.stack([order[:-1], order[1:]], axis=1)
        hull = np.array([[order[0]], [order[-1]]])
        return ProbeLayout(P, nodes, node_of, 1, origin, axes, simplices=simplices, hull=hull)
    from scipy.spatial import Delaunay

    tri = Delaunay(local)
    return ProbeLayout(P, nodes, node_of, dim, origin, axes, simplices=tri.simplices.astype(np.int64),
                       hull=tri.convex_hull.astype(np.int64), delaunay=tri)


def _axis_grid(nodes: np.ndarray):
    """((axis, values) per spanned world axis, lattice of node indices) when the nodes are
    every point of an axis-aligned lattice; None otherwise."""
    extent = np.ptp(nodes, axis=0).max()
    tol = 1e-9 * extent
    axes, idx = [], []
    for a in range(3):
        v = np.unique(np.round(nodes[:, a] / tol) * tol)
        if len(v) > 1:
            axes.append((a, v))
            idx.append(np.clip(np.searchsorted(v, nodes[:, a] - tol / 2), 0, len(v) - 1))
    shape = tuple(len(v) for _, v in axes)
    if int(np.prod(shape)) != len(nodes) or any(s < 2 for s in shape):
        return None
    lattice = np.full(shape, -1, np.int64)
    lattice[tuple(idx)] = np.arange(len(nodes))
    if (lattice < 0).any():
        return None
    return axes, lattice


@dataclass(eq=False)
class Weights:
    """Per element, the probes that light it and their weights: ``probe`` (n, K) int32
    (probe indices into the layout's positions; any slot may be 0 with weight 0) and
    ``weight`` (n, K) float32 summing to 1 per row."""

    probe: np.ndarray
    weight: np.ndarray
    blocked: int = 0  # elements where visibility took weight away
    unseen: int = 0  # elements that see no probe at all: lit by the domes (probe index DOMES)

    @cached_property
    def dome_rows(self) -> np.ndarray:
        """The elements with a :data:`DOMES` slot (lit by the domes there)."""
        return np.flatnonzero((self.probe < 0).any(axis=1)) if self.unseen else np.zeros(0, np.int64)


def node_weights(lay: ProbeLayout, x: np.ndarray, scheme: str) -> tuple[np.ndarray, np.ndarray]:
    """Weights over the layout's nodes at points ``x`` (n, 3): (nodes (n, K) int64, w (n, K)
    float64), rows summing to 1, without visibility."""
    SCHEMES.lookup(scheme)
    x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    n = len(x)
    if lay.dim == 0:
        return np.zeros((n, 1), np.int64), np.ones((n, 1))
    if scheme == "nearest":
        return _nearest(lay, x, 1)[0], np.ones((n, 1))
    if scheme == "inverse-distance":
        return _inverse_distance(lay, x)
    if scheme == "trilinear":
        if lay.grid is None:
            raise IblError(f"--probe-scheme trilinear needs probes on a full axis-aligned grid; these are {lay.kind}")
        return _grid(lay, x, trilinear=True)
    if lay.grid is not None:
        return _grid(lay, x, trilinear=False)
    if lay.dim == 1:
        return _segments(lay, x)
    return _simplices(lay, x)


def _nearest(lay: ProbeLayout, x: np.ndarray, k: int):
    from scipy.spatial import cKDTree

    k = min(k, len(lay.nodes))
    d, i = cKDTree(lay.nodes).query(x, k=k)
    return i.reshape(len(x), k).astype(np.int64), d.reshape(len(x), k)


def _inverse_distance(lay: ProbeLayout, x: np.ndarray):
    i, d = _nearest(lay, x, NEAREST_K)
    w = 1.0 / np.maximum(d, 1e-12 * max(float(np.ptp(lay.nodes, axis=0).max()), 1e-300)) ** 2
    return i, w / w.sum(axis=1, keepdims=True)


def _grid(lay: ProbeLayout, x: np.ndarray, trilinear: bool):
    """Cell and fraction per spanned axis (x clamped to the box: the nearest point of the
    hull), then the Kuhn simplex's barycentrics (fractions sorted) or trilinear products."""
    d = len(lay.grid)
    n = len(x)
    cell = np.empty((n, d), np.int64)
    frac = np.empty((n, d))
    for j, (a, v) in enumerate(lay.grid):
        c = np.clip(x[:, a], v[0], v[-1])
        k = np.clip(np.searchsorted(v, c, side="right") - 1, 0, len(v) - 2)
        cell[:, j] = k
        frac[:, j] = np.clip((c - v[k]) / (v[k + 1] - v[k]), 0.0, 1.0)
    if trilinear:
        corners = np.array(np.meshgrid(*[[0, 1]] * d, indexing="ij")).reshape(d, -1).T  # (2^d, d)
        idx = cell[:, None, :] + corners[None]
        w = np.prod(np.where(corners[None] == 1, frac[:, None, :], 1.0 - frac[:, None, :]), axis=2)
    else:
        order = np.argsort(-frac, axis=1, kind="stable")
        f = np.take_along_axis(frac, order, axis=1)
        steps = np.zeros((n, d + 1, d), np.int64)
        for s in range(1, d + 1):
            steps[:, s] = steps[:, s - 1]
            np.put_along_axis(steps[:, s], order[:, s - 1:s], 1, axis=1)
        idx = cell[:, None, :] + steps
        bounds = np.concatenate([np.ones((n, 1)), f, np.zeros((n, 1))], axis=1)
        w = bounds[:, :-1] - bounds[:, 1:]
    nodes = lay.lattice[tuple(idx[..., j] for j in range(d))]
    return nodes, w


def _segments(lay: ProbeLayout, x: np.ndarray):
    t = (x - lay.origin) @ lay.axes[0]
    order = lay.simplices[:, 0].tolist() + [lay.simplices[-1, 1]]
    tv = ((lay.nodes[order] - lay.origin) @ lay.axes[0])
    c = np.clip(t, tv[0], tv[-1])
    k = np.clip(np.searchsorted(tv, c, side="right") - 1, 0, len(tv) - 2)
    f = np.clip((c - tv[k]) / (tv[k + 1] - tv[k]), 0.0, 1.0)
    order = np.asarray(order)
    return np.stack([order[k], order[k + 1]], axis=1), np.stack([1.0 - f, f], axis=1)


def _simplices(lay: ProbeLayout, x: np.ndarray):
    """Barycentrics in the Delaunay simplex holding x (in the layout's plane or space); x
    outside the hull moves to its nearest point on the hull faces first."""
    d = lay.dim
    q = (x - lay.origin) @ lay.axes.T
    tri = lay.delaunay
    s = tri.find_simplex(q)
    nodes = np.zeros((len(x), d + 1), np.int64)
    w = np.zeros((len(x), d + 1))
    inside = s >= 0
    if inside.any():
        T = tri.transform[s[inside]]
        b = np.einsum("nij,nj->ni", T[:, :d], q[inside] - T[:, d])
        w[inside, :d] = b
        w[inside, d] = 1.0 - b.sum(axis=1)
        nodes[inside] = tri.simplices[s[inside]]
    out = np.flatnonzero(~inside)
    if len(out):
        local = (lay.nodes - lay.origin) @ lay.axes.T
        face_nodes, face_w = _nearest_on_hull(local, lay.hull, q[out])
        nodes[out, :d] = face_nodes
        w[out, :d] = face_w
    np.clip(w, 0.0, None, out=w)
    w /= w.sum(axis=1, keepdims=True)
    return nodes, w


def _nearest_on_hull(local: np.ndarray, hull: np.ndarray, q: np.ndarray, chunk: int = 1 << 14):
    """For points q (m, d) outside a convex hull with faces ``hull`` (F, d) (edges in 2-D,
    triangles in 3-D) over ``local`` node coordinates: the nearest face's nodes and the
    barycentrics of the nearest point on it."""
    m, d = q.shape
    out_nodes = np.empty((m, d), np.int64)
    out_w = np.empty((m, d))
    for a in range(0, m, chunk):
        p = q[a:a + chunk]
        best = np.full(len(p), np.inf)
        for f in hull:
            w = _closest_barycentrics(local[f], p)
            dist = np.linalg.norm(w @ local[f] - p, axis=1)
            better = dist < best
            best[better] = dist[better]
            out_nodes[a:a + chunk][better] = f
            out_w[a:a + chunk][better] = w[better]
    return out_nodes, out_w


def _closest_barycentrics(corners: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Barycentrics (m, k) of the nearest point to each p on a segment (k = 2) or a
    triangle (k = 3) with ``corners`` (k, d)."""
    if len(corners) == 2:
        e = corners[1] - corners[0]
        t = np.clip((p - corners[0]) @ e / max(e @ e, 1e-300), 0.0, 1.0)
        return np.stack([1.0 - t, t], axis=1)
    a, b, c = corners
    ab, ac = b - a, c - a
    G = np.array([[ab @ ab, ab @ ac], [ab @ ac, ac @ ac]])
    rhs = np.stack([(p - a) @ ab, (p - a) @ ac], axis=1)
    try:
        uv = np.linalg.solve(G, rhs.T).T
    except np.linalg.LinAlgError:
        uv = np.full((len(p), 2), -1.0)
    w = np.stack([1.0 - uv.sum(axis=1), uv[:, 0], uv[:, 1]], axis=1)
    ok = (w >= 0).all(axis=1)
    best = np.where(ok, np.linalg.norm(w @ corners - p, axis=1), np.inf)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        t = _closest_barycentrics(corners[[i, j]], p)
        cand = np.zeros((len(p), 3))
        cand[:, i], cand[:, j] = t[:, 0], t[:, 1]
        dist = np.linalg.norm(cand @ corners - p, axis=1)
        better = dist < best
        best[better] = dist[better]
        w[better] = cand[better]
    return w


#: The slot value of "the scene's domes" (an element that sees no probe at all).
DOMES = -1


def to_probes(lay: ProbeLayout, nodes: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Node weights -> probe weights: a node's weight shared equally by the probes at it
    (:data:`DOMES` stays itself)."""
    domes = nodes == DOMES
    nodes = np.where(domes, 0, nodes)
    p, ww = _to_probes(lay, nodes, w)
    if domes.any():
        mult = p.shape[1] // nodes.shape[1]
        d = np.repeat(domes, mult, axis=1)
        p[d] = DOMES
        ww[d] = np.repeat(np.where(domes, w, 0.0), mult, axis=1)[d] / mult
    return p, ww


def _to_probes(lay: ProbeLayout, nodes: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    count = np.bincount(lay.node_of, minlength=len(lay.nodes))
    mult = int(count.max())
    if mult == 1:
        probe_of_node = np.empty(len(lay.nodes), np.int64)
        probe_of_node[lay.node_of] = np.arange(len(lay.node_of))
        return probe_of_node[nodes].astype(np.int32), w.astype(np.float32)
    table = np.zeros((len(lay.nodes), mult), np.int64)
    share = np.zeros((len(lay.nodes), mult))
    slot = np.zeros(len(lay.nodes), np.int64)
    for i, nd in enumerate(lay.node_of):
        table[nd, slot[nd]] = i
        share[nd, slot[nd]] = 1.0 / count[nd]
        slot[nd] += 1
    p = table[nodes].reshape(len(nodes), -1)
    ww = (w[:, :, None] * share[nodes]).reshape(len(nodes), -1)
    return p.astype(np.int32), ww.astype(np.float32)


def weights(lay: ProbeLayout, x: np.ndarray, scheme: str = DEFAULT_SCHEME, blocked=None) -> Weights:
    """Probe weights at points ``x`` (n, 3) by ``scheme``; for ``tetrahedral-visibility``,
    ``blocked(x_index, node_positions) -> (m,) bool`` answers whether the segment from each
    listed point to each listed node is blocked (None: nothing blocks)."""
    base = "tetrahedral" if scheme == "tetrahedral-visibility" else scheme
    nodes, w = node_weights(lay, x, base)
    n_blocked = unseen = 0
    if scheme == "tetrahedral-visibility" and blocked is not None and lay.dim > 0:
        nodes, w, n_blocked, unseen = _visible(lay, x, nodes, w, blocked)
    p, ww = to_probes(lay, nodes, w)
    return Weights(p, ww, n_blocked, unseen)


def _visible(lay: ProbeLayout, x: np.ndarray, nodes: np.ndarray, w: np.ndarray, blocked):
    """The visibility rule of the module docstring over each point's simplex, then the
    nearest visible probes where the whole simplex is blocked."""
    n, K = nodes.shape
    rows = np.repeat(np.arange(n), K)
    v = ~blocked(rows, lay.nodes[nodes.reshape(-1)]).reshape(n, K)
    some = ~v.all(axis=1)
    w = w.copy()
    ws = (w[some] + DELTA) * (v[some] + EPSILON * ~v[some])
    w[some] = ws / ws.sum(axis=1, keepdims=True)
    none = np.flatnonzero(~v.any(axis=1))
    unseen = 0
    if len(none):
        kn, dn = _nearest(lay, x[none], FALLBACK_K)
        r = np.repeat(none, kn.shape[1])
        vn = ~blocked(r, lay.nodes[kn.reshape(-1)]).reshape(kn.shape)
        seen = vn.any(axis=1)
        unseen = int((~seen).sum())
        lost = none[~seen]  # nothing visible: lit by the domes (slot -1), as without probes
        nodes[lost] = 0
        w[lost] = 0.0
        nodes[lost, 0] = DOMES
        w[lost, 0] = 1.0
        if seen.any():
            wn = np.where(vn, 1.0 / np.maximum(dn, 1e-12) ** 2, 0.0)[seen]
            wn /= wn.sum(axis=1, keepdims=True)
            k = kn.shape[1]
            if k > K:  # widen every row to k slots
                nodes = np.concatenate([nodes, np.zeros((n, k - K), np.int64)], axis=1)
                w = np.concatenate([w, np.zeros((n, k - K))], axis=1)
            sel = none[seen]
            nodes[sel] = 0
            w[sel] = 0.0
            nodes[sel, :k] = kn[seen]
            w[sel, :k] = wn
    return nodes, w, int(some.sum()), unseen


def segment_blocker(occl, origins: np.ndarray):
    """``blocked(rows, targets)`` for :func:`weights`: whether the segment from
    ``origins[rows]`` (world, float64) to each target hits a triangle of ``occl`` (a
    ``stages.geometry.rays.Occluders``: the static set)."""

    def blocked(rows: np.ndarray, targets: np.ndarray) -> np.ndarray:
        o = origins[rows]
        d = targets - o
        length = np.linalg.norm(d, axis=1)
        act = np.flatnonzero(length > 0)
        out = np.zeros(len(rows), bool)
        out[act] = occl.occluded(o[act], d[act] / length[act, None], length[act] * (1 - 1e-6))
        return out

    return blocked
