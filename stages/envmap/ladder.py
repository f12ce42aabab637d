"""Specular image-based lighting from the same dome: the GGX prefiltered ladder, the split-sum
BRDF table with multiple-scattering compensation, and the shading they give.

**Split sum** (Karis 2013). The specular radiance of a GGX microfacet surface under a dome,
``∫ L(l) f(l, v) (n·l) dl``, is approximated as the product of

* the dome prefiltered with the lobe taken at N = V = R, a zonal kernel around the mirror
  direction R: ``P(R, α) = Σ_t K_α(R·ω_t) L_t Ω_t / Σ_t K_α(R·ω_t) Ω_t`` with
  ``K_α(μ) = D_α(√((1+μ)/2)) · max(μ, 0)`` (``D`` the GGX distribution, ``μ = R·l``: the
  half vector of R and l makes angle θ_h with ``cos² θ_h = (1+μ)/2``) — computed here as
  that exact texel sum by :mod:`stages.envmap.zonal` (FFTs along longitude), not by importance
  sampling;
* the BRDF's directional albedo split by Fresnel–Schlick ``F = F0 + (1 − F0)(1 − v·h)^5``:
  ``∫ f (n·l) dl = F0 · A(n·v, α) + B(n·v, α)``, tabulated by deterministic quadrature
  (Gauss–Legendre in the GGX sample coordinate, uniform in azimuth) with Smith's
  *separable* masking–shadowing ``G = G1(v) G1(l)``, as Mitsuba's microfacet BSDFs use.

**Multiple scattering** (Fdez-Agüera 2019, *A Multiple-Scattering Microfacet Model for
Real-Time Image-based Lighting*, JCGT 8(1)): the energy a single-scattering lobe loses,
``E_ms = 1 − (A + B)``, comes back as diffuse-like light with the average Fresnel
``F_avg = F0 + (1 − F0)/21``:

    FssEss = F0 A + B,   Fms = FssEss F_avg / (1 − E_ms F_avg)
    L_o = FssEss · P(R, α) + (Fms E_ms + ρ (1 − FssEss − Fms E_ms)) · E/π

with ``E`` the diffuse (irradiance) map at N and ρ the diffuse albedo. Its bound: a white
furnace (L ≡ 1) gives exactly 1 for F0 = 1 and for ρ = 1 at any F0 (tested); a rough metal
does not darken as a single-scattering lobe does.

**Clearcoat** (UsdPreviewSurface ``clearcoat``, MaterialX ``coat``): a second, white lobe
(F0 = 0.04, its own roughness) on top; the layers below are scaled by ``1 − c · Fc`` with
``Fc = 0.04 A_c + B_c``.

**The ladder.** Level 0 is the dome itself (the mirror, α = 0); levels 1–7 are ``P`` at
α = 0.02, 0.04, 0.08, 0.16, 0.32, 0.64, 1 on lat-long grids of 512, 256, 128, 64, 32, 32
and 32 columns, each an exact texel sum over the dome's own texels (about two output
texels per lobe half-width). A lookup at α blends the two levels around it, linearly in α
below 0.02 and in log α above (α = roughness², roughness perceptual). The level at
α = 0.02 is what makes a smooth metal's sun highlight right: blending the mirror with
α = 0.04 for a roughness of 0.15 left a 56% error at the highlight (validate's prefilter
error), 9% with it.

References
----------
Karis, *Real Shading in Unreal Engine 4* (SIGGRAPH 2013); Walter et al., *Microfacet
Models for Refraction through Rough Surfaces* (EGSR 2007), GGX and Smith G1;
Fdez-Agüera (JCGT 2019); OpenUSD *UsdPreviewSurface Specification*; docs/conventions.md,
"Specular".
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from stages.envmap import zonal

#: GGX α of each prefiltered level after the mirror, and its lat-long width (height: half).
LADDER_ALPHAS = (0.02, 0.04, 0.08, 0.16, 0.32, 0.64, 1.0)
LADDER_WIDTHS = (512, 256, 128, 64, 32, 32, 32)
#: The BRDF table's size: n·v by perceptual roughness, sampled at cell centres.
LUT_SIZE = 32
#: Bump when the numbers of the ladder or the table change (part of their cache keys).
VERSION = 1
DIELECTRIC_F0 = 0.04  # ior 1.5


def ggx_kernel(alpha: float):
    """``K_α(μ) = D_α(√((1+μ)/2)) max(μ, 0)`` (sr⁻¹) as a kernel for :mod:`stages.envmap.zonal`:
    ``kernel(mu, scratch)`` overwrites ``mu`` with the values and returns it."""
    a2 = float(alpha) ** 2
    p, q, c = (a2 - 1.0) * 0.5, (a2 + 1.0) * 0.5, a2 / np.pi

    def kernel(mu, scratch):
        np.maximum(mu, 0.0, out=scratch)
        mu *= p
        mu += q  # cos²θ_h (α² − 1) + 1
        np.square(mu, out=mu)
        np.divide(scratch, mu, out=mu)
        mu *= c
        return mu

    return kernel


def level_widths(map_width: int) -> tuple[int, ...]:
    """Each level's width for a dome ``map_width`` texels wide: :data:`LADDER_WIDTHS`, or
    the largest width no wider that divides the map by 1 or an even factor."""
    out = []
    for w in LADDER_WIDTHS:
        w = min(w, map_width)
        while w > 1 and (map_width % w or (map_width // w != 1 and (map_width // w) % 2)):
            w -= 1
        out.append(max(w, 1))
    return tuple(out)


def prefilter(L, alpha: float, width: int) -> np.ndarray:
    """``P(R, α)`` on a ``width`` × ``width/2`` lat-long grid (module docstring), (H, W, C);
    ``L`` a map (H_in, W_in, C) or a :class:`stages.envmap.zonal.Convolver` of one."""
    conv = L if isinstance(L, zonal.Convolver) else zonal.Convolver(L)
    sums, weights = conv.convolve(width, max(1, width // 2), ggx_kernel(alpha), zero_below=0.0)
    return np.maximum(sums, 0.0) / weights[:, None, None]  # a non-negative sum, rounding aside


@dataclass(frozen=True, eq=False)
class Ladder:
    """A dome's prefiltered ladder: ``levels[k]`` (H_k, W_k, 3) at GGX ``alphas[k]``, level 0
    the dome's own radiance (α = 0, not copied)."""

    alphas: tuple
    levels: tuple

    def lookup(self, directions: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """``P`` at unit ``directions`` (n, 3) in the dome frame and per-direction ``alpha``
        (n,): bilinear within a level (longitude repeating), blended between levels as
        the renderer does. (n, 3) float64."""
        from stages.envmap.diffuse_map import DiffuseMap

        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        alpha = np.broadcast_to(np.asarray(alpha, dtype=np.float64), (len(directions),))
        lo, hi, f = level_weights(alpha, self.alphas)
        samples = np.stack([DiffuseMap(E=lvl, north=lvl[0].mean(axis=0), south=lvl[-1].mean(axis=0), method="ggx")
                            .lookup(directions) for lvl in self.levels])  # (levels, n, 3)
        idx = np.arange(len(directions))
        return samples[lo, idx] * (1 - f)[:, None] + samples[hi, idx] * f[:, None]


def level_weights(alpha: np.ndarray, alphas) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two levels around each α and the weight of the upper one: linear in α from the
    mirror to the first level, in log α between later ones, clamped at the last."""
    a = np.asarray(alphas, dtype=np.float64)
    alpha = np.clip(np.asarray(alpha, dtype=np.float64), 0.0, a[-1])
    hi = np.clip(np.searchsorted(a, alpha, side="right"), 1, len(a) - 1)
    lo = hi - 1
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(lo == 0, alpha / a[1],
                     np.log(np.maximum(alpha, 1e-12) / a[lo]) / np.log(a[hi] / np.maximum(a[lo], 1e-12)))
    return lo, hi, np.clip(np.nan_to_num(f), 0.0, 1.0)


def build_ladder(L: np.ndarray) -> Ladder:
    """The ladder of one dome's radiance ``L`` (H, W, 3): level 0 is ``L`` itself."""
    widths = level_widths(L.shape[1])
    conv = zonal.Convolver(L)  # the map's longitude spectra, shared by every level
    levels = [L] + [prefilter(conv, a, w) for a, w in zip(LADDER_ALPHAS, widths)]
    return Ladder((0.0, *LADDER_ALPHAS), tuple(levels))


# ---- the BRDF table ------------------------------------------------------------------------

def smith_g1(cos_theta: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """GGX Smith masking ``G1 = 2 / (1 + √(1 + α² tan²θ))`` (Walter et al. 2007)."""
    c2 = np.clip(cos_theta * cos_theta, 1e-12, 1.0)
    return 2.0 / (1.0 + np.sqrt(1.0 + alpha * alpha * (1.0 - c2) / c2))


def directional_albedo(n_dot_v: np.ndarray, alpha: np.ndarray, n_u: int = 64, n_phi: int = 32
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the split sum at each (n·v, α) (broadcast), by quadrature over the half
    vector: ``h`` from the GGX sample coordinate ``u`` (``tan² θ_h = α² u / (1 − u)``,
    Gauss–Legendre) and azimuth φ (midpoints over [0, π]: the integrand is even in φ),
    weights ``G (v·h) / ((n·v)(n·h))``, l below the horizon contributing 0. Against a
    512 × 256 quadrature: 2e-4 on average over the table, 5e-3 at most, in its most grazing
    row (n·v = 1/64, where the horizon cuts the lobe; tested)."""
    nv, al = np.broadcast_arrays(np.asarray(n_dot_v, float), np.asarray(alpha, float))
    x, w = np.polynomial.legendre.leggauss(n_u)
    u, wu = (x + 1) / 2, w / 2
    phi = (np.arange(n_phi) + 0.5) * np.pi / n_phi
    shape = nv.shape
    nv, al = nv.reshape(-1, 1, 1), al.reshape(-1, 1, 1)
    a2 = al * al
    cos_h = np.sqrt((1 - u[None, :, None]) / (1 - u[None, :, None] + a2 * u[None, :, None]))
    sin_h = np.sqrt(np.maximum(0.0, 1 - cos_h * cos_h))
    hx, hz = sin_h * np.cos(phi)[None, None, :], cos_h  # h in the frame of n, v in the x-z plane
    sv = np.sqrt(np.maximum(0.0, 1 - nv * nv))
    v_dot_h = sv * hx + nv * hz
    l_z = 2 * v_dot_h * hz - nv  # n·l for l = reflect(-v, h)
    ok = (l_z > 0) & (v_dot_h > 0)
    g = smith_g1(nv, al) * smith_g1(np.where(ok, l_z, 1.0), al)
    weight = np.where(ok, g * v_dot_h / (nv * hz), 0.0) * wu[None, :, None] / n_phi
    fc = (1 - np.clip(v_dot_h, 0, 1)) ** 5
    A = (weight * (1 - fc)).sum(axis=(1, 2))
    B = (weight * fc).sum(axis=(1, 2))
    return A.reshape(shape), B.reshape(shape)


@lru_cache(maxsize=1)
def brdf_table(size: int = LUT_SIZE) -> np.ndarray:
    """(size, size, 2) float64: (A, B) at n·v = (i + ½)/size (rows) and perceptual roughness
    (j + ½)/size (columns, α = roughness²)."""
    c = (np.arange(size) + 0.5) / size
    nv, r = np.meshgrid(c, c, indexing="ij")
    A, B = directional_albedo(nv, r * r)
    return np.stack([A, B], axis=-1)


def table_lookup(table: np.ndarray, n_dot_v: np.ndarray, roughness: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) bilinear in the table (clamped to its cell centres), as the renderer samples it."""
    n = table.shape[0]
    x = np.clip(np.asarray(n_dot_v, float) * n - 0.5, 0, n - 1)
    y = np.clip(np.asarray(roughness, float) * n - 0.5, 0, n - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), n - 2), np.minimum(np.floor(y).astype(int), n - 2)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    v = (table[x0, y0] * (1 - fx) * (1 - fy) + table[x0 + 1, y0] * fx * (1 - fy) + table[x0, y0 + 1] * (1 - fx) * fy
         + table[x0 + 1, y0 + 1] * fx * fy)
    return v[..., 0], v[..., 1]


# ---- the shading -----------------------------------------------------------------------------

def f0_from_ior(ior) -> np.ndarray:
    """Normal-incidence reflectance of a dielectric, ``((1 − ior)/(1 + ior))²``."""
    ior = np.asarray(ior, dtype=np.float64)
    return ((1 - ior) / (1 + ior)) ** 2


def split_sum(f0, rho, A, B, prefiltered, e_over_pi, clearcoat=0.0, coat_ab=None, coat_prefiltered=None):
    """Outgoing radiance (n, 3) from the split sum with Fdez-Agüera's compensation (module
    docstring): ``f0``, ``rho`` (n, 3) or (3,), ``A``, ``B`` (n,), ``prefiltered`` P(R, α) and
    ``e_over_pi`` E/π (n, 3); an optional clearcoat weight with its (A, B) and P."""
    f0, rho = np.asarray(f0, float), np.asarray(rho, float)
    A, B = np.asarray(A, float)[..., None], np.asarray(B, float)[..., None]
    fss_ess = f0 * A + B
    e_ms = 1.0 - (A + B)
    f_avg = f0 + (1.0 - f0) / 21.0
    f_ms = fss_ess * f_avg / (1.0 - e_ms * f_avg)
    k_d = rho * (1.0 - fss_ess - f_ms * e_ms)
    out = fss_ess * prefiltered + (f_ms * e_ms + k_d) * e_over_pi
    c = np.asarray(clearcoat, float)
    if coat_ab is not None and np.any(c > 0):
        c = c[..., None] if c.ndim else c
        fc = DIELECTRIC_F0 * coat_ab[0][..., None] + coat_ab[1][..., None]
        out = out * (1 - c * fc) + c * fc * coat_prefiltered
    return out


def mirror_directions(normals: np.ndarray, views: np.ndarray) -> np.ndarray:
    """R = 2 (n·v) n − v for unit normals and unit directions towards the eye, (n, 3)."""
    nv = np.einsum("ij,ij->i", normals, views)[:, None]
    return 2 * nv * normals - views


__all__ = ["LADDER_ALPHAS", "LADDER_WIDTHS", "Ladder", "brdf_table", "build_ladder", "directional_albedo",
           "f0_from_ior", "ggx_kernel", "level_weights", "prefilter", "split_sum", "table_lookup"]
