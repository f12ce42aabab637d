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
_MATERIALS: dict = {}  # id -> (F0 (3,), perceptual roughness, the split-sum table): what a BSDF instance reads


def register(mit) -> None:
    """Register ``ibl_surface`` with the active Mitsuba variant (once)."""
    if mit.variant in _REGISTERED:
        return
    mi, dr = mit.mi, mit.dr

    class IblSurface(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            self.base = props["base_color"]  # ρ per vertex (a mesh_attribute texture)
            f0, rough, table = _MATERIALS[int(props["material_id"])]  # table: the split sum's (n, n, 2)
            self.textured = "f0_texture" in props
            if self.textured:
                self.f0_tex, self.rough_tex = props["f0_texture"], props["roughness_texture"]
            self.f0, self.rough = mi.Color3f(*[float(x) for x in f0]), mi.Float(rough)
            self.alpha = float(max(rough * rough, 1e-4))
            self.n = len(table)
            self.A = mi.Float(np.ascontiguousarray(table[..., 0]).reshape(-1))
            self.B = mi.Float(np.ascontiguousarray(table[..., 1]).reshape(-1))
            self.distr = mi.MicrofacetDistribution(mi.MicrofacetType.GGX, self.alpha, True)
            self.m_components = [mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide,
                                 mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide]
            self.m_flags = self.m_components[0] | self.m_components[1]

        def _lobe(self, si):
            """(F0, the GGX distribution, the perceptual roughness) at ``si``: the material's
            constants, or its texture's texels (bilinear, as the renderer's)."""
            if not self.textured:
                return self.f0, self.distr, self.rough
            f0 = self.f0_tex.eval(si)
            r = dr.clip(self.rough_tex.eval_1(si), 0.0, 1.0)
            return f0, mi.MicrofacetDistribution(mi.MicrofacetType.GGX, dr.maximum(r * r, 1e-4), True), r

        def _ab(self, cos_v, r):
            """(A, B) of the split-sum table, bilinear at (n·v, roughness) and clamped to its cell
            centres: ladder.table_lookup in Dr.Jit."""
            n = self.n
            x = dr.clip(cos_v * n - 0.5, 0.0, n - 1.0)
            i0 = mi.UInt32(dr.minimum(dr.floor(x), n - 2))
            f = x - mi.Float(i0)
            y = dr.clip(r * n - 0.5, 0.0, n - 1.0)
            j0 = mi.UInt32(dr.minimum(dr.floor(y), n - 2))
            g = y - mi.Float(j0)

            def at(T, i, j):
                return dr.gather(mi.Float, T, i * n + j)

            out = []
            for T in (self.A, self.B):
                out.append(dr.lerp(dr.lerp(at(T, i0, j0), at(T, i0 + 1, j0), f),
                                   dr.lerp(at(T, i0, j0 + 1), at(T, i0 + 1, j0 + 1), f), g))
            return out[0], out[1]

        def _lambert_weight(self, si, cos_v, f0, r):
            A, B = self._ab(cos_v, r)
            fss_ess = f0 * A + B
            e_ms = 1.0 - (A + B)
            f_avg = f0 + (1.0 - f0) / 21.0
            f_ms = fss_ess * f_avg / (1.0 - e_ms * f_avg)
            rho = self.base.eval(si)
            return (f_ms * e_ms + rho * (1.0 - fss_ess - f_ms * e_ms)) * dr.inv_pi

        def _eval(self, si, wo):
            wi = si.wi
            f0, distr, r = self._lobe(si)
            cos_v, cos_l = mi.Frame3f.cos_theta(wi), mi.Frame3f.cos_theta(wo)
            h = dr.normalize(wi + wo)
            D = distr.eval(h)
            G = distr.G(wi, wo, h)
            F = f0 + (1.0 - f0) * dr.power(1.0 - dr.clip(dr.dot(wi, h), 0.0, 1.0), 5.0)
            spec = F * (D * G / (4.0 * dr.maximum(cos_v, 1e-6)))  # times cos_l / cos_l
            lam = self._lambert_weight(si, cos_v, f0, r) * cos_l
            ok = (cos_v > 0) & (cos_l > 0)
            return dr.select(ok, spec + lam, 0.0), ok

        def _pdf(self, si, wo):
            wi = si.wi
            cos_l = mi.Frame3f.cos_theta(wo)
            h = dr.normalize(wi + wo)
            p_spec = self._lobe(si)[1].pdf(wi, h) / (4.0 * dr.maximum(dr.dot(wo, h), 1e-6))
            p = 0.5 * p_spec + 0.5 * dr.maximum(cos_l, 0.0) * dr.inv_pi
            return dr.select((mi.Frame3f.cos_theta(wi) > 0) & (cos_l > 0), p, 0.0)

        def sample(self, ctx, si, sample1, sample2, active):
            m, _ = self._lobe(si)[1].sample(si.wi, sample2)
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


def bsdf_dict(mit, f0, roughness: float, table: np.ndarray, texture: np.ndarray | None = None) -> dict:
    """The ``ibl_surface`` dict of one material (its ρ from the mesh's ``vertex_color``): F0,
    α = roughness² and the split-sum table (n·v by roughness) it reads at its roughness; or,
    with ``texture`` (the look's (H, W, 4) F0 rgb + roughness texels, st (0, 0) at the lower
    left of the image, rows in image order), both per texel through Mitsuba ``bitmap`` textures
    (bilinear, repeating; the mesh's st as its UVs, t flipped)."""
    key = len(_MATERIALS)
    _MATERIALS[key] = (np.asarray(f0, float), float(roughness), np.asarray(table, float))
    out = {"type": "ibl_surface", "base_color": {"type": "mesh_attribute", "name": "vertex_color"},
           "material_id": key}
    if texture is not None:
        img = np.asarray(texture, np.float32)  # image order (row 0 at the top): as Mitsuba reads it with t flipped
        for name, part in (("f0_texture", img[..., :3]), ("roughness_texture", img[..., 3:4])):
            out[name] = {"type": "bitmap", "bitmap": mit.mi.Bitmap(np.ascontiguousarray(part)), "raw": True,
                         "filter_type": "bilinear", "wrap_mode": "repeat"}
    return out
