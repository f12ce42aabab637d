"""Light probes: which probes light a point, and how much (docs/probes.md).

A scene's ``IblLightProbe`` prims are panoramas captured at positions; a surface element
at x is lit by ``E(x, N) = Σ_i w_i(x) E_i(N)`` with the weights of one of :data:`SCHEMES`:

- ``tetrahedral`` (Cupisz, GDC 2012, Unity's light probe groups): the barycentric
  coordinates of x in a tetrahedralisation of the probe positions, so that a radiance field
  linear in position is reproduced exactly. A full axis-aligned grid (what ``probes --grid``
  captures) is split cell by cell into the six tetrahedra of the Kuhn (Freudenthal)
  triangulation: Delaunay on co-spherical grid points gives thin or inconsistent tetrahedra
  (Bán & Valasek, EG 2021). Other sets use ``scipy.spatial.Delaunay``. Coplanar sets are
  triangulated in their plane, collinear ones split into segments, duplicate positions are
  one node (their probes share its weight) and a single position is that probe everywhere.
  **Outside the hull** x is moved to the nearest point of the hull (a box clamp for a grid),
  whose barycentrics on its face are the weights: continuous (the projection onto a convex
  set is 1-Lipschitz) and equal to the inside weights on the hull itself.
- ``tetrahedral-visibility`` (the default): the same, with the leaks taken out as DDGI does
  (Majercik et al. 2019): a probe whose segment to x is blocked by the static set loses its
  weight, ``w' = (w + δ)(v + ε(1 − v))`` renormalised (v = 1 when visible; the floors δ and ε
  keep the sum positive and a blocked probe's share below ε/δ). Where every probe of x's
  tetrahedron is blocked the nearest visible probes (inverse distance) light it instead,
  and where no probe at all is visible (a roof's top above every probe) the scene's domes
  light it, as without probes.
- ``trilinear`` (grids only; irradiance volumes, Greger et al. 1998), ``inverse-distance``
  (Shepard's 1/d² over the 8 nearest) and ``nearest``: the baselines ``validate --sweep``
  compares.

References
----------
Cupisz, *Light Probe Interpolation Using Tetrahedral Tessellations*, GDC 2012; Greger,
Shirley, Hubbard, Greenberg, *The Irradiance Volume*, IEEE CG&A 1998; Majercik, Guertin,
Nowrouzezahrai, McGuire, *Dynamic Diffuse Global Illumination with Ray-Traced Irradiance
Fields*, JCGT 2019; Bán, Valasek, *Automatic Probe Placement...*, Eurographics 2021 (grids).
"""

from __future__ import annotations

from stages.common.registry import Registry

#: Interpolation schemes by name: their one-line help (docs/probes.md has the comparison).
SCHEMES = Registry("probe scheme", {
    "tetrahedral-visibility": "tetrahedral weights, blocked probes (segment to the point hits the static set) dropped",
    "tetrahedral": "barycentric weights in a tetrahedralisation of the probes (grids: six tetrahedra a cell)",
    "trilinear": "trilinear weights of the grid cell (probes on a full axis-aligned grid only)",
    "inverse-distance": "Shepard's 1/d^2 over the 8 nearest probes",
    "nearest": "the nearest probe alone",
})
DEFAULT_SCHEME = "tetrahedral-visibility"
#: Probes nearer than this fraction of the set's extent are one node (duplicates).
MERGE_TOLERANCE = 1e-9
#: The visibility floors (module docstring): a visible probe keeps at least ``DELTA`` of
#: weight, a blocked one ``EPSILON`` of its weight: a blocked probe's share is below 0.1%.
DELTA = 1e-3
EPSILON = 1e-6
#: How many nearest probes inverse distance considers, and the visibility fallback.
NEAREST_K = 8
FALLBACK_K = 64
