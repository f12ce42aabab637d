"""The GLSL of the OpenGL renderer (GLSL 3.30 core): the mesh pass (per-vertex colours, or
per-fragment diffuse-map and specular-ladder lookups: docs/rendering.md) and the
background pass (the dome seen through the camera).

The lat-long lookups follow the dome convention of docs/conventions.md exactly as
:mod:`stages.envmap.latlong` does on the CPU (tested: a render of a uniform dome equals π
times the albedo over π, and a mirror sphere reflects where geometry says).
"""

MESH_VS = """
#version 330
uniform mat4 view_proj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_st;
in vec3 in_ratio;
in float in_ao;
in vec3 in_ind;
in vec4 in_tangent;
in vec4 in_pid0;
in vec4 in_pid1;
in vec4 in_pw0;
in vec4 in_pw1;
flat out vec4 v_pid0;
flat out vec4 v_pid1;
out vec4 v_pw0;
out vec4 v_pw1;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_st;
out vec3 v_ratio;
out float v_ao;
out vec3 v_pos;
out vec3 v_ind;
out vec4 v_tangent;
void main() {
    gl_Position = view_proj * vec4(in_pos, 1.0);
    v_pos = in_pos;
    v_normal = in_normal;
    v_color = in_color;
    v_st = in_st;
    v_ratio = in_ratio;
    v_ao = in_ao;
    v_ind = in_ind;
    v_tangent = in_tangent;
    v_pid0 = in_pid0;
    v_pid1 = in_pid1;
    v_pw0 = in_pw0;
    v_pw1 = in_pw1;
}
"""

# The shadow maps' depth pass: the lit geometry through a cluster's orthographic light.
DEPTH_VS = """
#version 330
uniform mat4 light_vp;
in vec3 in_pos;
void main() { gl_Position = light_vp * vec4(in_pos, 1.0); }
"""

DEPTH_FS = """
#version 330
void main() {}
"""

# Pixel mode: E from the diffuse map at the renormalised normal (bilinear, longitude
# repeating), times rho/pi. A textured diffuseColor is sampled per fragment exactly as
# stages.looks.uv does on the CPU: texelFetch bilinear, st (0, 0) at the lower left,
# wrap modes repeat 0 / mirror 1 / clamp 2 / black 3, then scale and bias, then into the
# working space; alpha below opacityThreshold (opacity from the same texture's a) is cut out.
# With a specular lobe: the split sum of stages.envmap.ladder (the ladder blended between
# its two levels around alpha, the (A, B) table, Fdez-Aguera's multiple scattering, a
# clearcoat lobe on top), line for line as specular_maps.split_sum on the CPU.
# Sun shadows per pixel (sun_mode 1): E = ratio (E_map - sum_c E_c) + sum_c V_c E_c + indirect,
# the vertices' sky ratio and indirect E interpolated, each cluster's exact diffuse map E_c
# looked up per fragment and V_c from its shadow map (3x3 hardware-filtered compares, the
# position offset along the normal by 0.5 to 2 shadow texels, the more the more the light grazes).
# Normal maps (docs/specular.md, "Normal maps"): the interpolated normal turned by the
# texture's signed tangent-space normal in the frame (T, sign N x T, N) of the corners'
# tangents, for the diffuse and the specular lookups alike.
# Light probes (probe_mode 1, docs/probes.md, "Pixel renders"): E = ratio sum_s w_s scale_s
# E_s(R_s n), each probe's own diffuse map at the fragment's normal turned into its frame,
# over the probes the face's corners use (flat ids) with the corners' weights interpolated;
# the reflection is the dome's ladder times the probes' E over the dome's at that normal.
# Transmission (docs/specular.md, "Transmission"): mixed in by its weight, a dielectric whose
# reflection is the split sum's and whose transmission is the prefiltered dome along the
# refracted ray (thin wall: straight through; solid: in and out of a tangent sphere).
MESH_FS = """
#version 330
uniform int pixel_mode;
uniform sampler2D diffuse_map;
uniform mat3 world_to_dome;
uniform vec3 scale;
uniform int textured;
uniform sampler2D albedo_tex;
uniform ivec2 wrap;
uniform vec4 tex_scale;
uniform vec4 tex_bias;
uniform float opacity_threshold;
uniform mat3 tex_to_working;
uniform float diffuse_over_pi;
uniform int specular;            // 0: diffuse only; 1: constant F0 and roughness; 2: from spec_tex
uniform sampler2D spec_tex;      // F0 rgb, perceptual roughness a
uniform vec3 f0_const;
uniform float rough_const;
uniform float coat;
uniform float coat_rough;
uniform float transmission;      // standard_surface / open_pbr: the transmitted share of the base
uniform vec3 trans_color;
uniform int thin_walled;
uniform float ior_t;
uniform float specular_factor;   // the dome's inputs:specular
uniform int probe_mode;          // 1: lit by light probes, blended per fragment
uniform sampler2DArray probe_maps;  // the probes' diffuse maps, the dome's last
uniform sampler2D probe_table;   // per probe (row): its world -> probe rotation's rows, then its scale
flat in vec4 v_pid0;
flat in vec4 v_pid1;
in vec4 v_pw0;
in vec4 v_pw1;
uniform vec3 eye;
uniform sampler2D brdf_table;    // (A, B): x = roughness, y = n.v
uniform sampler2D level0;        // the ladder: level 0 is the dome itself
uniform sampler2D level1;
uniform sampler2D level2;
uniform sampler2D level3;
uniform sampler2D level4;
uniform sampler2D level5;
uniform sampler2D level6;
uniform sampler2D level7;
uniform float alphas[8];
uniform int sun_spec;            // 1: the first cluster's share of the ladder shadowed per fragment
uniform sampler2D sun_level0;    // that share's own ladder (docs/specular.md, "The sun's reflection")
uniform sampler2D sun_level1;
uniform sampler2D sun_level2;
uniform sampler2D sun_level3;
uniform sampler2D sun_level4;
uniform sampler2D sun_level5;
uniform sampler2D sun_level6;
uniform sampler2D sun_level7;
uniform int sun_mode;            // 1: the clusters shadowed per fragment (v_ratio: the sky's ratio)
uniform int sun_count;
uniform sampler2DArray sun_maps; // the clusters' exact diffuse maps
uniform sampler2DShadow shadow_atlas;  // one tile per cluster, side by side
uniform mat4 light_vp[8];
uniform float shadow_texel;      // world size of a shadow-map texel
uniform float alpha;             // the surface's opacity: blended over what lies behind (1: opaque)
uniform int normal_mapped;       // 1: the shading normal perturbed by normal_tex along v_tangent
uniform sampler2D normal_tex;    // signed tangent-space normals (x along s, y along t)
in vec4 v_tangent;
uniform vec3 sun_dir[8];         // world, towards each cluster
in vec3 v_ind;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_st;
in vec3 v_ratio;
in float v_ao;
in vec3 v_pos;
layout(location = 0) out vec4 frag;
// For the screen-space reflections pass (SSR_FS): what multiplies the reflected radiance
// (rgb) and the perceptual roughness (a); the reflected direction (world); the dome's
// reflected radiance as the split sum took it (rgb), which a reflection of the scene replaces.
layout(location = 1) out vec4 frag_w;
layout(location = 2) out vec4 frag_r;
layout(location = 3) out vec4 frag_p;
layout(location = 4) out vec4 frag_f;  // the reflection if nothing occludes it (the dome's, undimmed)
const float PI = 3.14159265358979;

int wrap_index(int i, int n, int mode, inout float inside) {
    if (mode == 2) return clamp(i, 0, n - 1);
    if (mode == 3) { if (i < 0 || i >= n) inside = 0.0; return clamp(i, 0, n - 1); }
    if (mode == 1) { int p = int(mod(float(i), float(2 * n))); return p < n ? p : 2 * n - 1 - p; }
    return int(mod(float(i), float(n)));
}

vec4 texel_at(sampler2D tex, ivec2 modes, vec2 st) {
    ivec2 n = textureSize(tex, 0);
    vec2 xy = vec2(st.x * float(n.x) - 0.5, (1.0 - st.y) * float(n.y) - 0.5);
    ivec2 i0 = ivec2(floor(xy));
    vec2 f = xy - vec2(i0);
    vec4 acc = vec4(0.0);
    for (int dx = 0; dx < 2; ++dx) {
        for (int dy = 0; dy < 2; ++dy) {
            float inside = 1.0;
            int i = wrap_index(i0.x + dx, n.x, modes.x, inside);
            int j = wrap_index(i0.y + dy, n.y, modes.y, inside);
            float w = (dx == 0 ? 1.0 - f.x : f.x) * (dy == 0 ? 1.0 - f.y : f.y) * inside;
            acc += w * texelFetch(tex, ivec2(i, j), 0);
        }
    }
    return acc;
}

vec2 latlong_uv(vec3 d) {
    return vec2(fract(0.5 - atan(d.x, d.z) / (2.0 * PI)), acos(clamp(d.y, -1.0, 1.0)) / PI);
}

vec3 level(int k, vec2 uv) {
    if (k == 0) return texture(level0, uv).rgb;
    if (k == 1) return texture(level1, uv).rgb;
    if (k == 2) return texture(level2, uv).rgb;
    if (k == 3) return texture(level3, uv).rgb;
    if (k == 4) return texture(level4, uv).rgb;
    if (k == 5) return texture(level5, uv).rgb;
    if (k == 6) return texture(level6, uv).rgb;
    return texture(level7, uv).rgb;
}

vec3 sun_level(int k, vec2 uv) {
    if (k == 0) return texture(sun_level0, uv).rgb;
    if (k == 1) return texture(sun_level1, uv).rgb;
    if (k == 2) return texture(sun_level2, uv).rgb;
    if (k == 3) return texture(sun_level3, uv).rgb;
    if (k == 4) return texture(sun_level4, uv).rgb;
    if (k == 5) return texture(sun_level5, uv).rgb;
    if (k == 6) return texture(sun_level6, uv).rgb;
    return texture(sun_level7, uv).rgb;
}

vec3 ladder_weights(float alpha) {  // specular_maps.level_weights: (lo, hi, the upper one's weight)
    alpha = clamp(alpha, 0.0, alphas[7]);
    int hi = 1;
    while (hi < 7 && alphas[hi] <= alpha) ++hi;
    int lo = hi - 1;
    float f = lo == 0 ? alpha / alphas[1] : log(max(alpha, 1e-12) / alphas[lo]) / log(alphas[hi] / alphas[lo]);
    return vec3(float(lo), float(hi), clamp(f, 0.0, 1.0));
}

vec3 prefiltered(vec3 d, float alpha) {   // the two levels around alpha blended
    vec2 uv = latlong_uv(d);
    vec3 w = ladder_weights(alpha);
    return mix(level(int(w.x), uv), level(int(w.y), uv), w.z);
}

vec3 sun_prefiltered(vec3 d, float alpha) {   // the same of the first cluster's own ladder
    vec2 uv = latlong_uv(d);
    vec3 w = ladder_weights(alpha);
    return mix(sun_level(int(w.x), uv), sun_level(int(w.y), uv), w.z);
}

vec2 octahedral(vec3 n) {  // a unit vector's octahedral map to [-1, 1]^2 (Cigolle et al. 2014)
    n /= abs(n.x) + abs(n.y) + abs(n.z);
    vec2 e = n.xy;
    if (n.z < 0.0) e = (1.0 - abs(n.yx)) * vec2(n.x >= 0.0 ? 1.0 : -1.0, n.y >= 0.0 ? 1.0 : -1.0);
    return e;
}

vec3 probe_term(float id, float w, vec3 n) {
    if (w <= 0.0) return vec3(0.0);
    int r = int(id + 0.5);
    mat3 m = mat3(texelFetch(probe_table, ivec2(0, r), 0).rgb, texelFetch(probe_table, ivec2(1, r), 0).rgb,
                  texelFetch(probe_table, ivec2(2, r), 0).rgb);
    return w * texelFetch(probe_table, ivec2(3, r), 0).rgb * texture(probe_maps, vec3(latlong_uv(m * n), id)).rgb;
}

vec3 probe_irradiance(vec3 n) {
    return probe_term(v_pid0.x, v_pw0.x, n) + probe_term(v_pid0.y, v_pw0.y, n) + probe_term(v_pid0.z, v_pw0.z, n) +
           probe_term(v_pid0.w, v_pw0.w, n) + probe_term(v_pid1.x, v_pw1.x, n) + probe_term(v_pid1.y, v_pw1.y, n) +
           probe_term(v_pid1.z, v_pw1.z, n) + probe_term(v_pid1.w, v_pw1.w, n);
}

float sun_visibility(int c, vec3 p, vec3 n) {
    float c_l = clamp(dot(n, sun_dir[c]), 0.0, 1.0);
    vec3 q = p + n * (shadow_texel * (0.5 + 1.5 * sqrt(1.0 - c_l * c_l)));  // more where the light grazes
    vec4 lp = light_vp[c] * vec4(q, 1.0);
    vec3 t = lp.xyz / lp.w * 0.5 + 0.5;
    if (t.x < 0.0 || t.x > 1.0 || t.y < 0.0 || t.y > 1.0 || t.z > 1.0) return 1.0;
    vec2 size = vec2(textureSize(shadow_atlas, 0));
    float du = 1.0 / size.x, dv = 1.0 / size.y;
    float lo = float(c) / float(sun_count) + 1.5 * du, hi = float(c + 1) / float(sun_count) - 1.5 * du;
    float u = (float(c) + t.x) / float(sun_count);
    float acc = 0.0;
    for (int dx = -1; dx <= 1; ++dx)
        for (int dy = -1; dy <= 1; ++dy)
            acc += texture(shadow_atlas, vec3(clamp(u + float(dx) * du, lo, hi), t.y + float(dy) * dv, t.z));
    return acc / 9.0;
}

void main() {
    frag_w = vec4(0.0);
    frag_r = vec4(0.0);
    frag_p = vec4(0.0);
    frag_f = vec4(0.0);
    if (pixel_mode == 0) { frag = vec4(v_color, alpha); return; }
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    if (normal_mapped == 1 && dot(v_tangent.xyz, v_tangent.xyz) > 1e-12) {
        vec3 t = normalize(v_tangent.xyz - n * dot(n, v_tangent.xyz));
        vec3 b = cross(n, t) * (v_tangent.w < 0.0 ? -1.0 : 1.0);
        vec3 m = texel_at(normal_tex, ivec2(0, 0), v_st).xyz;
        vec3 pn = t * m.x + b * m.y + n * m.z;
        if (dot(pn, pn) > 1e-12) n = normalize(pn);
    }
    vec2 uvd = latlong_uv(world_to_dome * n);
    vec3 E;
    vec3 pr = vec3(1.0);  // the reflection's factor: the probes' E over the dome's at this normal
    if (probe_mode == 1) {
        vec3 ep = probe_irradiance(n);
        vec3 ed = texture(diffuse_map, uvd).rgb * scale;
        pr = vec3(ed.r > 1e-30 ? ep.r / ed.r : 1.0, ed.g > 1e-30 ? ep.g / ed.g : 1.0, ed.b > 1e-30 ? ep.b / ed.b : 1.0);
        E = ep * v_ratio;  // occlusion: the vertices' occluded over unoccluded blend
    } else if (sun_mode == 1) {
        vec3 full = vec3(0.0), lit = vec3(0.0);
        for (int c = 0; c < sun_count; ++c) {
            vec3 ec = texture(sun_maps, vec3(uvd, float(c))).rgb;
            full += ec;
            if (ec.r + ec.g + ec.b > 0.0) lit += ec * sun_visibility(c, v_pos, n);
        }
        E = (v_ratio * max(texture(diffuse_map, uvd).rgb - full, vec3(0.0)) + lit) * scale + v_ind;
    } else {
        E = texture(diffuse_map, uvd).rgb * scale * v_ratio;  // occlusion: the vertices' ratio
    }
    vec3 rho_d = v_color;  // rho diffuse / pi per corner
    if (textured == 1) {
        vec4 t = texel_at(albedo_tex, wrap, v_st) * tex_scale + tex_bias;  // rgb: the albedo as stored; a: opacity
        if (t.a < opacity_threshold) discard;  // UsdPreviewSurface opacityThreshold cut-out
        rho_d = tex_to_working * t.rgb * diffuse_over_pi;
    }
    if (specular == 0) {
        vec2 on = octahedral(n);
        frag_r.w = on.x;
        frag_p.a = on.y;
        frag = vec4(rho_d * E, alpha);
        return;
    }
    vec4 sp = specular == 2 ? texel_at(spec_tex, ivec2(0, 0), v_st) : vec4(f0_const, rough_const);
    vec3 f0 = sp.rgb;
    float r = clamp(sp.a, 0.0, 1.0);
    vec3 V = normalize(eye - v_pos);
    float nv = dot(n, V);
    if (nv < 1e-4) { n = normalize(n + (1e-4 - nv) * V); nv = 1e-4; }  // a normal facing away: turned to the eye
    vec3 R = 2.0 * nv * n - V;
    vec2 ab = texture(brdf_table, vec2(r, nv)).rg;
    vec3 fss_ess = f0 * ab.x + ab.y;
    float e_ms = 1.0 - (ab.x + ab.y);
    vec3 f_avg = f0 + (1.0 - f0) / 21.0;
    vec3 f_ms = fss_ess * f_avg / (1.0 - e_ms * f_avg);
    // Specular occlusion from the vertices' visible fraction (Lagarde & de Rousiers 2014,
    // "Moving Frostbite to PBR", eq. 62, alpha = r^2): 1 where nothing occludes, the visible
    // fraction for a rough lobe, less for a sharp lobe seen at a grazing angle.
    float so = clamp(pow(nv + v_ao, exp2(-16.0 * r * r - 1.0)) - 1.0 + v_ao, 0.0, 1.0);
    // The occluded share of the lobe sees the occluders, not black: their mean radiance, the
    // bounces' indirect E over pi (1 - V) (V the visible fraction; docs/specular.md,
    // "Specular occlusion"); zero without bounces.
    vec3 occ_L = v_ind / (PI * max(1.0 - v_ao, 0.05)) * specular_factor;
    // The first cluster's (the sun's) share of the reflection: shadowed by its shadow map, not
    // by the visible fraction (a sun glint on a piece's rim is seen past the board; a glint on
    // the board in a piece's shadow is not).
    float sv = sun_spec == 1 ? sun_visibility(0, v_pos, n) : 0.0;
    vec3 Ps = sun_spec == 1 ? sun_prefiltered(world_to_dome * R, r * r) : vec3(0.0);
    vec3 Pr = prefiltered(world_to_dome * R, r * r) - Ps;
    vec3 P = (Pr * so + Ps * sv) * scale * specular_factor * pr;
    vec3 Lo = fss_ess * (P + (1.0 - so) * occ_L) + f_ms * e_ms * E / PI * specular_factor +
              rho_d * E * (1.0 - fss_ess - f_ms * e_ms);
    vec2 on = octahedral(n);  // the shading normal, for the reflections' front-face test
    frag_r.w = on.x;
    frag_p.a = on.y;
    if (transmission <= 0.0 && coat <= 0.0) {  // the reflection a scene's surfaces may replace
        // whole: where the reflected ray meets a surface on screen, that surface is what it
        // sees, already occluded (the visible fraction's dimming is for the dome alone)
        frag_w = vec4(fss_ess * specular_factor, r);
        frag_r.xyz = R;
        frag_p.rgb = (P + (1.0 - so) * occ_L) / max(specular_factor, 1e-20);
        frag_f.rgb = (Pr + Ps * sv) * scale * pr;
    }
    if (coat > 0.0) {
        vec2 cab = texture(brdf_table, vec2(coat_rough, nv)).rg;
        float fc = 0.04 * cab.x + cab.y;
        float so_c = clamp(pow(nv + v_ao, exp2(-16.0 * coat_rough * coat_rough - 1.0)) - 1.0 + v_ao, 0.0, 1.0);
        vec3 Psc = sun_spec == 1 ? sun_prefiltered(world_to_dome * R, coat_rough * coat_rough) : vec3(0.0);
        vec3 Pc = ((prefiltered(world_to_dome * R, coat_rough * coat_rough) - Psc) * so_c + Psc * sv) * scale *
                  specular_factor * pr + (1.0 - so_c) * occ_L;
        Lo = Lo * (1.0 - coat * fc) + coat * fc * Pc;
    }
    if (transmission > 0.0) {
        // A dielectric: the split sum's reflection, and the rest (1 - F0 A - B) transmitted,
        // tinted, looked up along the refracted ray in the same ladder: straight through a thin
        // wall; for a solid, refracted in and out of a sphere tangent at the fragment (the
        // chord's exit normal n - 2 (n.d) d; a ball lens, as the pawns' glass tops are).
        vec3 dt = -V;
        if (thin_walled == 0) {
            vec3 d1 = refract(-V, n, 1.0 / ior_t);
            vec3 n2 = n - 2.0 * dot(n, d1) * d1;
            vec3 d2 = refract(d1, -n2, ior_t);
            dt = dot(d2, d2) > 0.0 ? d2 : reflect(d1, -n2);  // total internal reflection: bounced inside
        }
        vec3 Pt = prefiltered(world_to_dome * dt, r * r) * scale * specular_factor * pr;
        vec3 glass = fss_ess * P + (vec3(1.0) - fss_ess) * trans_color * Pt;
        Lo = mix(Lo, glass, transmission);
    }
    frag = vec4(Lo, alpha);
}
"""

BG_VS = """
#version 330
in vec2 in_xy;
out vec2 v_xy;
void main() { v_xy = in_xy; gl_Position = vec4(in_xy, 1.0, 1.0); }
"""

BG_FS = """
#version 330
uniform mat4 inv_view_proj;
uniform sampler2D radiance;
uniform mat3 world_to_dome;
uniform vec3 scale;
in vec2 v_xy;
layout(location = 0) out vec4 frag;
layout(location = 1) out vec4 frag_w;
layout(location = 2) out vec4 frag_r;
layout(location = 3) out vec4 frag_p;
layout(location = 4) out vec4 frag_f;  // the reflection if nothing occludes it (the dome's, undimmed)
const float PI = 3.14159265358979;
void main() {
    frag_w = vec4(0.0);
    frag_r = vec4(0.0);
    frag_p = vec4(0.0);
    frag_f = vec4(0.0);
    vec4 a = inv_view_proj * vec4(v_xy, -1.0, 1.0);
    vec4 b = inv_view_proj * vec4(v_xy, 1.0, 1.0);
    vec3 w = normalize(b.xyz / b.w - a.xyz / a.w);
    vec3 d = world_to_dome * w;
    float u = fract(0.5 - atan(d.x, d.z) / (2.0 * PI));
    float v = acos(clamp(d.y, -1.0, 1.0)) / PI;
    frag = vec4(texture(radiance, vec2(u, v)).rgb * scale, 1.0);
}
"""

# Screen-space reflections (docs/rendering.md, "Reflections of the scene"): per pixel with a
# reflection weight of at least 0.02, the reflected ray marched through the depth buffer (32
# world steps growing geometrically to the scene's size, then halved 6 times about the first
# crossing); a hit
# closer behind the depth than the thickness replaces the dome's reflected radiance by the
# first pass's radiance there (if the ray meets that surface's front: its normal, octahedral,
# in the spare channels), blurred by the roughness (the colour's mip level) and faded
# out for rough lobes and at the screen's edges (McGuire & Mara 2014; Stachowiak 2015).
SSR_FS = """
#version 330
uniform sampler2D color_tex;
uniform sampler2D depth_tex;
uniform sampler2D w_tex;
uniform sampler2D r_tex;
uniform sampler2D p_tex;
uniform sampler2D f_tex;
uniform mat4 view_proj;
uniform mat4 inv_view_proj;
uniform vec3 eye;
uniform float reach;       // the scene's diagonal: the farthest a reflected ray is followed
uniform float thickness;   // how far behind the depth a hit may lie (world)
in vec2 v_xy;
out vec4 frag;

vec3 from_octahedral(vec2 e) {
    vec3 n = vec3(e, 1.0 - abs(e.x) - abs(e.y));
    if (n.z < 0.0) n.xy = (1.0 - abs(n.yx)) * vec2(n.x >= 0.0 ? 1.0 : -1.0, n.y >= 0.0 ? 1.0 : -1.0);
    return normalize(n);
}

vec3 world_at(vec2 uv, float depth) {
    vec4 w = inv_view_proj * vec4(uv * 2.0 - 1.0, depth * 2.0 - 1.0, 1.0);
    return w.xyz / w.w;
}

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    vec4 c = texelFetch(color_tex, px, 0);
    vec4 w = texelFetch(w_tex, px, 0);
    frag = c;
    if (max(w.r, max(w.g, w.b)) < 0.02 || w.a > 0.8) return;  // a faint or rough reflection: the dome's
    vec2 size = vec2(textureSize(color_tex, 0));
    vec2 uv = (vec2(px) + 0.5) / size;
    float d0 = texelFetch(depth_tex, px, 0).r;
    if (d0 >= 1.0) return;
    vec3 P = world_at(uv, d0);
    vec3 R = texelFetch(r_tex, px, 0).xyz;
    if (dot(R, R) < 1e-12) return;
    R = normalize(R);
    float t = 0.002 * reach, t_prev = 0.0;
    bool hit = false, crossed = false, off = false, sky = false;
    vec2 huv = vec2(0.0);
    for (int i = 0; i < 32 && t < reach; ++i) {
        vec3 Q = P + R * t;
        vec4 q = view_proj * vec4(Q, 1.0);
        if (q.w <= 0.0) { off = true; break; }
        vec3 s = q.xyz / q.w * 0.5 + 0.5;
        if (s.x < 0.0 || s.x > 1.0 || s.y < 0.0 || s.y > 1.0 || s.z > 1.0) { off = true; break; }
        float ds = texture(depth_tex, s.xy).r;
        sky = ds >= 1.0;
        if (ds < 1.0 && s.z > ds) {  // crossed behind the depth: halve about the crossing
            float a = t_prev, b = t;
            for (int j = 0; j < 6; ++j) {
                float m = 0.5 * (a + b);
                vec4 qm = view_proj * vec4(P + R * m, 1.0);
                vec3 sm = qm.xyz / qm.w * 0.5 + 0.5;
                if (sm.z > texture(depth_tex, sm.xy).r) b = m; else a = m;
            }
            vec3 Qb = P + R * b;
            vec4 qb = view_proj * vec4(Qb, 1.0);
            huv = qb.xy / qb.w * 0.5 + 0.5;
            float db = texture(depth_tex, huv).r;
            // a surface only if the ray ends within the thickness behind it (not passing behind an object)
            ivec2 hp = ivec2(huv * size);
            vec3 nh = from_octahedral(vec2(texelFetch(r_tex, hp, 0).w, texelFetch(p_tex, hp, 0).a));
            hit = db < 1.0 && distance(Qb, eye) - distance(world_at(huv, db), eye) < thickness &&
                  dot(nh, R) < 0.0;  // and the ray meets its front
            crossed = !hit;  // or it passes behind an object on screen
            break;
        }
        t_prev = t;
        t *= 1.25;
    }
    if (!hit) {
        // never meeting a surface on screen, to the scene's reach or out of the frame through
        // the background: the ray is free, and the dome's reflection is not dimmed. Where it
        // passed behind an object on screen, whether the object reaches back far enough to
        // block it is not known: the mean of the two guesses (free, and the visible
        // fraction's). Out of the frame through geometry, the visible fraction's guess stays.
        if (!off || sky) {
            vec3 Pf = texelFetch(f_tex, px, 0).rgb;
            vec3 Pd = texelFetch(p_tex, px, 0).rgb;
            frag = vec4(c.rgb + w.rgb * (Pf - Pd) * (1.0 - smoothstep(0.5, 0.8, w.a)) *
                        (crossed ? 0.5 : 1.0), c.a);
        }
        return;
    }
    vec2 edge = min(huv, 1.0 - huv);
    float fade = clamp(min(edge.x, edge.y) * 20.0, 0.0, 1.0) * (1.0 - smoothstep(0.5, 0.8, w.a));
    float footprint = distance(P, P + R * t) * w.a * w.a * size.y / max(distance(P, eye), 1e-6);
    vec3 L = textureLod(color_tex, huv, log2(max(footprint, 1.0))).rgb;
    vec3 Pd = texelFetch(p_tex, px, 0).rgb;
    frag = vec4(c.rgb + w.rgb * (L - Pd) * fade, c.a);
}
"""
