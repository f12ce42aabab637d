"""The bright sources of a dome (a sun), split from the smooth rest, clustered, and their
exact irradiance.

The split is by radiance: ``tau`` is the larger of 10x the map's median radiance (per
channel, solid-angle weighted; the median, because a sun drags the mean up with it) and
the radiance above which lies 1% of the sphere's solid angle (so at most ~1% of the
texels become discrete sources). The excess ``max(L - tau, 0)`` — a sun — is a set of
discrete sources of power ``P_t = excess_t Ω_t`` (W·m⁻² at normal incidence) in texel
directions ``d_t``, whose irradiance is exactly ``E(N) = Σ_t P_t max(0, N·d_t)``; the
clipped map ``min(L, tau)`` is smooth enough for low-order spherical harmonics.

``hybrid`` bakes the sources exactly and the rest by SH; the occlusion stages cluster the
sources into a few directions (:func:`cluster`) so that one shadow ray per cluster gives a
sun its shadow.

References
----------
Unger et al. (2003) for the texel sum; Ramamoorthi & Hanrahan (2001) for the remainder;
the sun/sky split is common practice in production IBL (importance-sampled "sun +
environment" in path tracers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.envmap import latlong

MEDIAN_FACTOR = 10.0
TOP_SOLID_ANGLE = 1e-2  # fraction of 4π


def split(L: np.ndarray):
    """(tau (3,), excess (H, W, 3), clipped (H, W, 3)) — see the module docstring."""
    H, W, _ = L.shape
    omega = latlong.row_solid_angles(W, H)
    om = np.repeat(omega[:, None], W, axis=1).ravel()
    flat = L.reshape(-1, 3)
    tau = np.empty(3)
    for c in range(3):
        v = flat[:, c]
        median = value_at_weight(v, om, 0.5 * 4 * np.pi)
        top = value_at_weight(v, om, TOP_SOLID_ANGLE * 4 * np.pi)
        tau[c] = max(MEDIAN_FACTOR * median, top)
    excess = L - tau
    np.maximum(excess, 0.0, out=excess)
    return tau, excess, L - excess


def value_at_weight(v: np.ndarray, w: np.ndarray, target: float, sample: int = 64) -> float:
    """The value at which the weights of ``v`` taken in decreasing order first add up to
    ``target`` or more (the last value if they never do): a weighted quantile from the top,
    exactly as a full descending sort and cumulative sum give it, in O(n).

    A strided sample (every ``sample``-th value) brackets the answer; the bracket is
    checked against the whole array (the weight strictly above it must be below
    ``target``, the weight at or above its low end must reach it) and only the values
    inside it are sorted. A bracket that fails the check widens; the last resort is the
    full sort.

    >>> v, w = np.array([3.0, 1.0, 2.0, 5.0]), np.array([1.0, 1.0, 2.0, 1.0])
    >>> value_at_weight(v, w, 2.0), value_at_weight(v, w, 2.5), value_at_weight(v, w, 99.0)
    (3.0, 2.0, 1.0)
    """
    n = len(v)
    if n <= 4 * sample * sample:
        return _value_at_weight_sorted(v, w, target)
    sv, sw = v[::sample], w[::sample]
    order = np.argsort(sv)[::-1]
    cum = np.cumsum(sw[order]) * (n / len(sv))  # the sample's weights stand for the whole
    k = int(np.searchsorted(cum, target))
    for margin in (0.01, 0.05, 0.25):
        m = max(8, int(margin * len(sv)))
        hi = sv[order[k - m]] if k - m > 0 else np.inf  # open ends: past the sample's range
        lo = sv[order[k + m]] if k + m < len(sv) - 1 else -np.inf
        above = float(np.sum(w, where=v > hi))
        inside = (v >= lo) & (v <= hi)
        if above >= target or not inside.any():
            continue  # the answer lies above hi
        if lo > -np.inf and above + float(np.sum(w, where=inside)) < target:
            continue  # ... or below lo
        if lo == hi:
            return float(hi)  # quantised texels (RGBE's 8-bit mantissas): one value fills the bracket
        return _value_at_weight_sorted(v[inside], w[inside], target - above)
    return _value_at_weight_sorted(v, w, target)


def _value_at_weight_sorted(v: np.ndarray, w: np.ndarray, target: float) -> float:
    order = np.argsort(v)[::-1]
    cum = np.cumsum(w[order])
    return float(v[order[min(int(np.searchsorted(cum, target)), len(order) - 1)]])


def source_texels(excess: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The texels with an excess: (rows, columns, directions (K, 3), powers (K, 3) in W·m⁻²)."""
    H, W, _ = excess.shape
    j, i = np.nonzero((excess > 0).any(axis=-1))
    omega = latlong.row_solid_angles(W, H)
    return j, i, latlong.texel_directions(W, H)[j, i], excess[j, i] * omega[j][:, None]


def exact_irradiance(d: np.ndarray, P: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``Σ_t P_t max(0, N·d_t)`` (W·m⁻²) for unit ``normals`` (M, 3), sources ``d`` (K, 3)
    and powers ``P`` (K, 3): through one cosine block of ~16 MB reused in place (fresh pages
    would cost more than the arithmetic)."""
    out = np.empty((len(normals), 3))
    if len(d) == 0:
        out[:] = 0.0
        return out
    rows = max(64, (1 << 21) // max(len(d), 1))
    buf = np.empty((rows, len(d)))
    dT = np.ascontiguousarray(d.T)
    for k0 in range(0, len(normals), rows):
        k1 = min(k0 + rows, len(normals))
        cos = np.matmul(normals[k0:k1], dT, out=buf[:k1 - k0])
        np.maximum(cos, 0.0, out=cos)
        out[k0:k1] = cos @ P
    return out


def exact_map(d: np.ndarray, P: np.ndarray, width: int, height: int):
    """The exact irradiance of sources ``(d, P)`` on a lat-long grid of normals plus the two
    poles: ((height, width, 3), north (3,), south (3,))."""
    dirs = np.concatenate([latlong.texel_directions(width, height).reshape(-1, 3), [[0, 1.0, 0], [0, -1.0, 0]]])
    E = exact_irradiance(d, P, dirs)
    return E[:-2].reshape(height, width, 3), E[-2], E[-1]


@dataclass(frozen=True, eq=False)
class Cluster:
    """Sources lumped for shadowing: their power-weighted mean direction (dome frame), the
    texels they hold and their total power (W·m⁻²)."""

    direction: np.ndarray
    directions: np.ndarray
    powers: np.ndarray
    index: np.ndarray | None = None  # the texels it holds, as positions in the list clustered

    @property
    def power(self) -> np.ndarray:
        return self.powers.sum(axis=0)


#: Sources within this angle of a cluster's brightest texel join it (radians).
CLUSTER_RADIUS = np.radians(4.0)
#: At most this many clusters (shadow rays per receiver and dome)...
MAX_CLUSTERS = 8
#: ...holding at least this share of the sources' power; the rest goes back to the smooth part.
KEPT_POWER = 0.99


def cluster(d: np.ndarray, P: np.ndarray, radius: float = CLUSTER_RADIUS, max_clusters: int = MAX_CLUSTERS,
            kept: float = KEPT_POWER) -> tuple[list[Cluster], np.ndarray]:
    """Greedy angular clustering of sources by power: the brightest unassigned texel seeds a
    cluster that takes every unassigned texel within ``radius``; repeat. The brightest
    clusters holding ``kept`` of the power (at most ``max_clusters``) are kept. Returns the
    clusters and the mask of the sources they do not hold (to be returned to the smooth
    remainder).

    >>> d = np.array([[0, 1.0, 0], [0, 0.9999, 0.0141], [1.0, 0, 0]])
    >>> cs, rest = cluster(d, np.array([[5.0] * 3, [1.0] * 3, [0.001] * 3]))
    >>> len(cs), rest.tolist()
    (1, [False, False, True])
    """
    n = len(d)
    if n == 0:
        return [], np.zeros(0, bool)
    weight = P.sum(axis=1)
    order = np.argsort(weight)[::-1]
    label = np.full(n, -1)
    seeds = []
    cos_r = np.cos(radius)
    for i in order:
        if label[i] >= 0:
            continue
        free = label < 0
        near = free & (d @ d[i] >= cos_r)
        label[near] = len(seeds)
        seeds.append(i)
    power = np.bincount(label, weights=weight, minlength=len(seeds))
    ranked = np.argsort(power)[::-1]
    share = np.cumsum(power[ranked]) / max(power.sum(), 1e-300)
    keep = ranked[: min(max_clusters, int(np.searchsorted(share, kept)) + 1)]
    clusters = []
    for c in keep:
        sel = label == c
        mean = (d[sel] * weight[sel][:, None]).sum(axis=0)
        clusters.append(Cluster(mean / np.linalg.norm(mean), d[sel], P[sel], np.nonzero(sel)[0]))
    rest = ~np.isin(label, keep)
    return clusters, rest
