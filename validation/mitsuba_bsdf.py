"""Our surface model as a Mitsuba 3 BSDF (a Python plugin, ``ibl_surface``): the reference
the pixel renderer's split sum is validated against.

The BRDF (docs/conventions.md, "Specular"), for the view direction ``v`` (Mitsuba's
``wi``) and the light direction ``l`` (``wo``):

    f(v, l) = D(h) G1(v) G1(l) F(v·h) / (4 (n·v)(n·l))                     the GGX lobe
            + [Fms Ems(n·v) + ρ (1 − FssEss(n·v) − Fms Ems(n·v))] / π      Lambertian lobes

with Schlick's ``F`` from F0, the separable Smith masking of GGX (Mitsuba's own
``MicrofacetDistribution``, α = roughness²), and the weights of Fdez-Agüera's compensation
from the same split-sum table the renderer samples (``FssEss = F0 A + B``, ``Ems = 1 − A − B``,
``Fms = FssEss F_avg / (1 − Ems F_avg)``). Integrated against the dome by Mitsuba's
``direct`` integrator (emitter and BSDF sampling with MIS, shadow rays), its image differs
from ours only by the split sum (the GGX lobe's integral taken as ``FssEss · P(R)``), the
prefiltered ladder's lookup, the tessellation and Mitsuba's noise. Sampling: GGX visible
normals or the cosine hemisphere, one half each.
"""

from __future__ import annotations

import numpy as np

_REGISTERED: set = set()
_MATERIALS: dict = {}  # id -> (F0 (3,), alpha, (A, B) table row): what a BSDF instance reads


def register(mit) -> None:
    """Register ``ibl_surface`` with the active Mitsuba variant (once)."""
    if mit.variant in _REGISTERED:
        return
    mi, dr = mit.mi, mit.dr

    class IblSurface(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.base = props["base_color"]  # ρ per vertex (a mesh_attribute texture)
            f0, self.alpha, table = _MATERIALS[int(props["material_id"])]  # table: (A, B) at n·v cell centres
            self.f0 = mi.Color3f(*[float(x) for x in f0])
            self.n = len(table)
            self.A, self.B = mi.Float(table[:, 0]), mi.Float(table[:, 1])
            self.distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, self.alpha, True)
            self.m_components = [mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide,
                                 mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide]
            self.m_flags = self.m_components[0] | self.m_components[1]

        def _ab(self, cos_v):
            x = dr.clip(cos_v * self.n - 0.5, 0.0, self.n - 1.0)
            i0 = mi.UInt32(dr.minimum(dr.floor(x), self.n - 2))
            f = x - mi.Float(i0)
            A = dr.lerp(dr.gather(mi.Float, self.A, i0), dr.gather(mi.Float, self.A, i0 + 1), f)
            B = dr.lerp(dr.gather(mi.Float, self.B, i0), dr.gather(mi.Float, self.B, i0 + 1), f)
            return A, B

        def _lambert_weight(self, si, cos_v):
            A, B = self._ab(cos_v)
            fss_ess = self.f0 * A + B
            e_ms = 1.0 - (A + B)
            f_avg = self.f0 + (1.0 - self.f0) / 21.0
            f_ms = fss_ess * f_avg / (1.0 - e_ms * f_avg)
            rho = self.base.eval(si)
            return (f_ms * e_ms + rho * (1.0 - fss_ess - f_ms * e_ms)) * dr.inv_pi

        def _eval(self, si, wo):
            wi = si.wi
            cos_v, cos_l = mi.Frame3f.cos_theta(wi), mi.Frame3f.cos_theta(wo)
            h = dr.normalize(wi + wo)
            D = self.distr.eval(h)
            G = self.distr.G(wi, wo, h)
            F = self.f0 + (1.0 - self.f0) * dr.power(1.0 - dr.clip(dr.dot(wi, h), 0.0, 1.0), 5.0)
            spec = F * (D * G / (4.0 * dr.maximum(cos_v, 1e-6)))  # times cos_l / cos_l
            lam = self._lambert_weight(si, cos_v) * cos_l
            ok = (cos_v > 0) & (cos_l > 0)
            return dr.select(ok, spec + lam, 0.0), ok

        def _pdf(self, si, wo):
            wi = si.wi
            cos_l = mi.Frame3f.cos_theta(wo)
            h = dr.normalize(wi + wo)
            p_spec = self.distr.pdf(wi, h) / (4.0 * dr.maximum(dr.dot(wo, h), 1e-6))
            p = 0.5 * p_spec + 0.5 * dr.maximum(cos_l, 0.0) * dr.inv_pi
            return dr.select((mi.Frame3f.cos_theta(wi) > 0) & (cos_l > 0), p, 0.0)

        def sample(self, ctx, si, sample1, sample2, active):
            m, _ = self.distr.sample(si.wi, sample2)
            wo_spec = mi.reflect(si.wi, m)
            wo_diff = mi.warp.square_to_cosine_hemisphere(sample2)
            spec = sample1 < 0.5
            bs = mi.BSDFSample3f()
            bs.wo = dr.select(spec, wo_spec, wo_diff)
            bs.eta = 1.0
            bs.sampled_component = dr.select(spec, mi.UInt32(0), mi.UInt32(1))
            bs.sampled_type = dr.select(spec, mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                        mi.UInt32(+mi.BSDFFlags.DiffuseReflection))
            value, ok = self._eval(si, bs.wo)
            bs.pdf = self._pdf(si, bs.wo)
            ok &= active & (bs.pdf > 0)
            return bs, dr.select(ok, value / dr.maximum(bs.pdf, 1e-12), 0.0)

        def eval(self, ctx, si, wo, active):
            value, ok = self._eval(si, wo)
            return dr.select(active & ok, value, 0.0)

        def pdf(self, ctx, si, wo, active):
            return dr.select(active, self._pdf(si, wo), 0.0)

        def eval_pdf(self, ctx, si, wo, active):
            value, ok = self._eval(si, wo)
            return dr.select(active & ok, value, 0.0), dr.select(active, self._pdf(si, wo), 0.0)

        def to_string(self):
            return f"IblSurface[alpha={self.alpha}]"

    mi.register_bsdf("ibl_surface", lambda props: IblSurface(props))
    _REGISTERED.add(mit.variant)


def bsdf_dict(f0, roughness: float, table: np.ndarray) -> dict:
    """The ``ibl_surface`` dict of one material (its ρ from the mesh's ``vertex_color``): F0,
    α = roughness² and its row of the split-sum table (n·v by the material's roughness)."""
    from stages.envmap.ladder import table_lookup

    n = table.shape[0]
    nv = (np.arange(n) + 0.5) / n
    A, B = table_lookup(table, nv, np.full(n, roughness))
    key = len(_MATERIALS)
    _MATERIALS[key] = (np.asarray(f0, float), float(max(roughness * roughness, 1e-4)), np.stack([A, B], axis=1))
    return {"type": "ibl_surface", "base_color": {"type": "mesh_attribute", "name": "vertex_color"},
            "material_id": key}
