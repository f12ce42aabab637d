/* stages.kernels._native: the compiled inner loops of stages.kernels.native (see that module).
 *
 * Loops that numpy can only run as chains of whole-array passes, each a few lines of
 * arithmetic per element: the fan normals of a polygon mesh, the shade stage's bilinear
 * lookup of a diffuse map, the fft bake's per-frequency sum of kernel x spectrum and its
 * window counts, the window sums with their prefix sums, and the visibility rays' setup and
 * accumulation. Plain C99 on contiguous buffers; every index read from the caller is
 * checked; the GIL is released while they run (the callers split the work over threads).
 * Loading this module costs well under a millisecond: the point of it, against numba's
 * 0.35 s import.
 *
 * Bump ABI when an entry point's arguments or results change: stages.kernels.native checks it, so
 * a stale build left by an older checkout is an error that says to reinstall.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define ABI 13
#define PI 3.14159265358979323846

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__)
#define CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define CLONES
#endif

/* One argument as a C-contiguous buffer of the given item size and format letters. */
static int
arg(PyObject *o, Py_buffer *v, int writable, Py_ssize_t itemsize, const char *formats, const char *name)
{
    if (PyObject_GetBuffer(o, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    const char *f = v->format ? v->format : "B";
    if (*f == '<' || *f == '=' || *f == '@')
        f++;
    if (v->itemsize != itemsize || f[0] == 0 || f[1] != 0 || strchr(formats, f[0]) == NULL) {
        PyErr_Format(PyExc_TypeError, "%s: wrong element type (format %s, %zd bytes)", name,
                     v->format ? v->format : "B", v->itemsize);
        PyBuffer_Release(v);
        return -1;
    }
    return 0;
}

static Py_ssize_t
count(Py_buffer *v) { return v->len / v->itemsize; }

static void
release(Py_buffer *v, int n)
{
    for (int i = 0; i < n; i++)
        if (v[i].obj)
            PyBuffer_Release(&v[i]);
}

/* ---------------------------------------------------------------- fan normals */

#define FAN_BODY(CT, IT)                                                                  \
    {                                                                                     \
        const CT *cnt = (const CT *)vc.buf;                                               \
        const IT *idx = (const IT *)vi.buf;                                               \
        Py_ssize_t s = 0;                                                                 \
        for (Py_ssize_t f = 0; f < n_faces && !bad; f++) {                                \
            Py_ssize_t c = (Py_ssize_t)cnt[f];                                            \
            if (c < 0 || s + c > n_idx) { bad = 1; break; }                               \
            for (Py_ssize_t j = s; j < s + c; j++)                                        \
                if (idx[j] < 0 || (Py_ssize_t)idx[j] >= n_pts) { bad = 2; break; }        \
            if (bad) break;                                                               \
            if (c >= 3) { /* each vertex written once per face: its fan triangles summed here */ \
                const double *p0 = P + 3 * (Py_ssize_t)idx[s];                            \
                double t0 = 0, t1 = 0, t2 = 0, q0 = 0, q1 = 0, q2 = 0; /* total, previous */ \
                for (Py_ssize_t j = s + 1; j + 1 < s + c; j++) {                          \
                    const double *p1 = P + 3 * (Py_ssize_t)idx[j];                        \
                    const double *p2 = P + 3 * (Py_ssize_t)idx[j + 1];                    \
                    double a0 = p1[0] - p0[0], a1 = p1[1] - p0[1], a2 = p1[2] - p0[2];    \
                    double b0 = p2[0] - p0[0], b1 = p2[1] - p0[1], b2 = p2[2] - p0[2];    \
                    double x = a1 * b2 - a2 * b1, y = a2 * b0 - a0 * b2, z = a0 * b1 - a1 * b0; \
                    double *o1 = N + 3 * (Py_ssize_t)idx[j];                              \
                    o1[0] += q0 + x; o1[1] += q1 + y; o1[2] += q2 + z;                    \
                    q0 = x; q1 = y; q2 = z;                                               \
                    t0 += x; t1 += y; t2 += z;                                            \
                }                                                                         \
                double *ol = N + 3 * (Py_ssize_t)idx[s + c - 1], *o0 = N + 3 * (Py_ssize_t)idx[s]; \
                ol[0] += q0; ol[1] += q1; ol[2] += q2;                                    \
                o0[0] += t0; o0[1] += t1; o0[2] += t2;                                    \
            }                                                                             \
            s += c;                                                                       \
        }                                                                                 \
        if (!bad && s != n_idx) bad = 1;                                                  \
    }

PyDoc_STRVAR(fan_normals_doc,
"fan_normals(points, counts, indices, out)\n\n"
"Area-weighted unit vertex normals into out (n, 3) float64: each polygon fanned from its\n"
"first vertex, the cross products (p1 - p0) x (p2 - p0) summed onto the triangles' three\n"
"vertices, each sum scaled to unit length (zero, or not finite: 0). points (n, 3)\n"
"float64; counts and indices int32 or int64. ValueError when the counts do not add up\n"
"to the indices or an index is outside the points.");

static PyObject *
fan_normals(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[4] = {{0}};
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "fan_normals takes 4 arguments");
        return NULL;
    }
    if (arg(args[0], &v[0], 0, 8, "d", "points") < 0)
        goto fail;
    if (PyObject_GetBuffer(args[1], &v[1], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0 ||
        PyObject_GetBuffer(args[2], &v[2], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        goto fail;
    if ((v[1].itemsize != 4 && v[1].itemsize != 8) || (v[2].itemsize != 4 && v[2].itemsize != 8) ||
        !v[1].format || !strchr("ilq", v[1].format[strlen(v[1].format) - 1]) ||
        !v[2].format || !strchr("ilq", v[2].format[strlen(v[2].format) - 1])) {
        PyErr_SetString(PyExc_TypeError, "fan_normals: counts and indices must be int32 or int64");
        goto fail;
    }
    if (arg(args[3], &v[3], 1, 8, "d", "out") < 0)
        goto fail;
    if (v[3].len != v[0].len || count(&v[0]) % 3) {
        PyErr_SetString(PyExc_ValueError, "fan_normals: out must be (n, 3) like points");
        goto fail;
    }
    {
        const double *P = (const double *)v[0].buf;
        double *N = (double *)v[3].buf;
        Py_ssize_t n_pts = count(&v[0]) / 3, n_faces = count(&v[1]), n_idx = count(&v[2]);
        Py_buffer vc = v[1], vi = v[2];
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        memset(N, 0, (size_t)v[3].len);
        if (vc.itemsize == 4 && vi.itemsize == 4) FAN_BODY(int32_t, int32_t)
        else if (vc.itemsize == 4) FAN_BODY(int32_t, int64_t)
        else if (vi.itemsize == 4) FAN_BODY(int64_t, int32_t)
        else FAN_BODY(int64_t, int64_t)
        if (!bad) {
            for (Py_ssize_t i = 0; i < n_pts; i++) {
                double *o = N + 3 * i;
                double len = sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]);
                if (len > 0 && isfinite(len)) {
                    double r = 1.0 / len;
                    o[0] *= r; o[1] *= r; o[2] *= r;
                } else {
                    o[0] = o[1] = o[2] = 0.0;
                }
            }
        }
        Py_END_ALLOW_THREADS
        if (bad) {
            PyErr_SetString(PyExc_ValueError, bad == 1 ? "face vertex counts do not add up to the face vertex indices"
                                                       : "a face vertex index is outside the points");
            goto fail;
        }
    }
    release(v, 4);
    Py_RETURN_NONE;
fail:
    release(v, 4);
    return NULL;
}

/* ---------------------------------------------------------------- shade lookup */

/* atan(t)/t as a polynomial in t^2, t in [0, 1], fitted (weighted least squares towards
 * minimax) for this module: 4e-8 rad in float64; evaluated in float32 with the octant's
 * reflections, atan2 is within 3.5e-7 rad (a few float32 roundings; a 256-wide map's texel
 * is 2.5e-2 rad). */
static const float ATAN_C[8] = {0.9999993356690404f, -0.3332986110686612f, 0.19946569225687516f,
                                -0.1390864737305813f, 0.09642243139354381f, -0.05591295654539469f,
                                0.02186339739227111f, -0.004054689466961567f};

static inline float
atan2_poly(float y, float x)
{
    /* branch-free (selects), so that the loops calling it vectorise */
    float ax = fabsf(x), ay = fabsf(y);
    float mx = ax > ay ? ax : ay, mn = ax > ay ? ay : ax;
    float t = mn / (mx > 1e-30f ? mx : 1e-30f);
    float s = t * t, p = ATAN_C[7];
    for (int c = 6; c >= 0; c--) /* Horner (vectorised, so its latency is hidden) */
        p = p * s + ATAN_C[c];
    p *= t;
    p = ay > ax ? (float)(PI / 2) - p : p;
    p = copysignf(1.0f, x) < 0.0f ? (float)PI - p : p; /* the left half-plane, -0 included */
    return copysignf(p, y);
}

PyDoc_STRVAR(atan2_doc,
"atan2(y, x, out)\n\n"
"The shade lookup's float32 atan2 (a polynomial after reduction to [0, 1], 3.5e-7 rad;\n"
"atan2(0, 0) = 0) elementwise into out; y, x, out float32 of one size.");

CLONES static void
atan2_loop(const float *y, const float *x, float *o, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++)
        o[i] = atan2_poly(y[i], x[i]);
}

static PyObject *
atan2_f32(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[3] = {{0}};
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "atan2 takes 3 arguments");
        return NULL;
    }
    if (arg(args[0], &v[0], 0, 4, "f", "y") || arg(args[1], &v[1], 0, 4, "f", "x") ||
        arg(args[2], &v[2], 1, 4, "f", "out"))
        goto fail;
    if (v[0].len != v[1].len || v[0].len != v[2].len) {
        PyErr_SetString(PyExc_ValueError, "atan2: y, x and out differ in size");
        goto fail;
    }
    atan2_loop(v[0].buf, v[1].buf, v[2].buf, count(&v[0]));
    release(v, 3);
    Py_RETURN_NONE;
fail:
    release(v, 3);
    return NULL;
}

#define SB 256 /* normals per block: phase 1 (vectorised arithmetic) then phase 2 (reads) */

/* A normal (lx, ly, lz) through the 3x3 matrix M (row-major) into a lat-long map's texel
 * coordinates (shade_kernel): the column X0 and row node R0 of its bilinear cell, the row
 * coordinate Y and the column fraction FX, and OK (0 for a zero-length or non-finite
 * direction, or where VALID is 0). Branch-free, so that the loops using it vectorise. */
#define DIR_CELL(M, lx, ly, lz, VALID, H, W, xs, xo, ys, yo, X0, R0, Y, FX, OK) do {       \
        float dx_ = (M)[0] * (lx) + (M)[1] * (ly) + (M)[2] * (lz);                          \
        float dy_ = (M)[3] * (lx) + (M)[4] * (ly) + (M)[5] * (lz);                          \
        float dz_ = (M)[6] * (lx) + (M)[7] * (ly) + (M)[8] * (lz);                          \
        float h2_ = dx_ * dx_ + dz_ * dz_, len2_ = h2_ + dy_ * dy_;                         \
        float ok_ = ((VALID) && len2_ > 0.0f && len2_ <= 3.4e38f) ? 1.0f : 0.0f;            \
        dx_ = ok_ > 0.0f ? dx_ : 0.0f; dy_ = ok_ > 0.0f ? dy_ : 0.0f;                       \
        dz_ = ok_ > 0.0f ? dz_ : 1.0f; h2_ = ok_ > 0.0f ? h2_ : 1.0f;                       \
        float x_ = atan2_poly(dx_, dz_) * (xs) + (xo);                                      \
        float y_ = atan2_poly(dy_, sqrtf(h2_)) * (ys) + (yo);                               \
        float x0_ = floorf(x_), fx_ = x_ - x0_, y0_ = floorf(y_) + 1.0f;                    \
        x0_ += 1.0f;                                                                        \
        x0_ = x0_ < 0.0f ? 0.0f : (x0_ > (float)(W) ? (float)(W) : x0_);                    \
        y0_ = y0_ < 0.0f ? 0.0f : (y0_ > (float)(H) ? (float)(H) : y0_);                    \
        (X0) = (int)x0_; (R0) = (int)y0_; (Y) = y_; (FX) = fx_; (OK) = ok_;                 \
    } while (0)

/* A block of m normals Lb (T[3m]) through the 3x3 matrix A: each one's cell index into a
 * (H + 1) x (W + 1) table and its four bilinear weights wt[0..3] (zero for a zero-length or
 * non-finite normal, okv 0), in two vectorisable passes (the row segment of the second is
 * one small-table read each: base and inv, shade_kernel._tables). */
#define BLOCK_CELLS(Lb, m, A, base, inv, H, W, xs, xo, ys, yo, cell, wt, okv) do {          \
        for (int j = 0; j < (m); j++) {                                                     \
            float lx = (float)(Lb)[3 * j], ly = (float)(Lb)[3 * j + 1], lz = (float)(Lb)[3 * j + 2]; \
            int x0, r0;                                                                     \
            float y, fx, ok;                                                                \
            DIR_CELL(A, lx, ly, lz, 1, H, W, xs, xo, ys, yo, x0, r0, y, fx, ok);            \
            (cell)[j] = r0 * (int)((W) + 1) + x0;                                           \
            (wt)[0][j] = y; (wt)[1][j] = fx; (okv)[j] = ok;                                 \
        }                                                                                   \
        for (int j = 0; j < (m); j++) {                                                     \
            int r0 = (cell)[j] / (int)((W) + 1);                                            \
            float fy = ((wt)[0][j] - (base)[r0]) * (inv)[r0];                               \
            fy = fy < 0.0f ? 0.0f : (fy > 1.0f ? 1.0f : fy);                                \
            float fx = (wt)[1][j] * (okv)[j], gx = (1.0f - (wt)[1][j]) * (okv)[j], gy = 1.0f - fy; \
            (wt)[0][j] = gx * gy; (wt)[1][j] = fx * gy; (wt)[2][j] = gx * fy; (wt)[3][j] = fx * fy; \
        }                                                                                   \
    } while (0)

/* Per normal: the dome-frame direction, its texel coordinates, the bilinear cell and its
 * four weights (0 for a zero-length or non-finite normal); then E from the cell. */
#define SHADE_LOOP(NAME, T)                                                               \
    CLONES static void NAME(const T *L, const float *A, const float *cells, const float *base, \
        const float *inv, const float *scale, const float *sw, int first, float *E, float *Ed, char *bad, \
        Py_ssize_t H, Py_ssize_t W, float xs, float xo, float ys, float yo, Py_ssize_t start, Py_ssize_t stop) \
    {                                                                                     \
        float wt[4][SB], okv[SB];                                                          \
        int cell[SB];                                                                     \
        for (Py_ssize_t b0 = start; b0 < stop; b0 += SB) {                                \
            const int m = (int)(stop - b0 < SB ? stop - b0 : SB);                         \
            const T *Lb = L + 3 * b0;                                                     \
            BLOCK_CELLS(Lb, m, A, base, inv, H, W, xs, xo, ys, yo, cell, wt, okv);          \
            for (int j = 0; j < m; j++) {                                                 \
                const float *q = cells + 16 * (Py_ssize_t)cell[j];                        \
                const Py_ssize_t i = b0 + j;                                              \
                bad[i] = okv[j] == 0.0f;                                                  \
                for (int c = 0; c < 3; c++) {                                             \
                    float e = q[c] * wt[0][j] + q[4 + c] * wt[1][j] + q[8 + c] * wt[2][j] + q[12 + c] * wt[3][j]; \
                    if (first) {                                                          \
                        E[3 * i + c] = e * scale[c];                                      \
                        Ed[3 * i + c] = e * sw[c];                                        \
                    } else {                                                              \
                        E[3 * i + c] += e * scale[c];                                     \
                        Ed[3 * i + c] += e * sw[c];                                       \
                    }                                                                     \
                }                                                                         \
            }                                                                             \
        }                                                                                 \
    }

SHADE_LOOP(shade_f32, float)
SHADE_LOOP(shade_f64, double)

/* The normals operand of the shade loops: a C-contiguous float32 or float64 buffer (its
 * element size picks the loop); -1 with the error set otherwise. */
static int
normals_arg(PyObject *o, Py_buffer *v, const char *fn)
{
    if (PyObject_GetBuffer(o, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    if (!v->format || (v->itemsize != 4 && v->itemsize != 8) || !strchr("fd", v->format[strlen(v->format) - 1])) {
        PyErr_Format(PyExc_TypeError, "%s: normals must be float32 or float64", fn);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(shade_rows_doc,
"shade_rows(local, At, cells, base, inv, scale, sw, first, E, Ed, bad, start, stop)\n\n"
"stages.kernels.shade.shade_dome's loop for normals start..stop: local (n, 3) float32 or\n"
"float64; At (3, 3) float32 (dome-frame direction = At @ normal); cells ((H + 1) (W + 1),\n"
"16) float32, base and inv (H + 1,) float32 (shade_kernel._tables); scale, sw (3,) float32;\n"
"E, Ed (n, 3) float32 and bad (n,) bool written (first) or added to.");

static PyObject *
shade_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[11] = {{0}};
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "shade_rows takes 13 arguments");
        return NULL;
    }
    int first = PyObject_IsTrue(args[7]);
    Py_ssize_t start = PyLong_AsSsize_t(args[11]), stop = PyLong_AsSsize_t(args[12]);
    if (first < 0 || PyErr_Occurred())
        return NULL;
    if (normals_arg(args[0], &v[0], "shade_rows"))
        goto fail;
    if (arg(args[1], &v[1], 0, 4, "f", "At") || arg(args[2], &v[2], 0, 4, "f", "cells") ||
        arg(args[3], &v[3], 0, 4, "f", "base") || arg(args[4], &v[4], 0, 4, "f", "inv") ||
        arg(args[5], &v[5], 0, 4, "f", "scale") || arg(args[6], &v[6], 0, 4, "f", "sw") ||
        arg(args[8], &v[7], 1, 4, "f", "E") || arg(args[9], &v[8], 1, 4, "f", "Ed") ||
        arg(args[10], &v[9], 1, 1, "?", "bad"))
        goto fail;
    {
        Py_ssize_t n = count(&v[0]) / 3, H = count(&v[3]) - 1;
        Py_ssize_t W = H >= 1 ? count(&v[2]) / 16 / (H + 1) - 1 : -1;
        if (count(&v[0]) % 3 || count(&v[1]) != 9 || H < 1 || W < 1 || count(&v[2]) != 16 * (H + 1) * (W + 1) ||
            count(&v[4]) != H + 1 || count(&v[5]) != 3 || count(&v[6]) != 3 || count(&v[7]) != 3 * n ||
            count(&v[8]) != 3 * n || count(&v[9]) != n || start < 0 || stop > n || start > stop) {
            PyErr_SetString(PyExc_ValueError, "shade_rows: inconsistent sizes");
            goto fail;
        }
        const float *A = v[1].buf, *cells = v[2].buf, *base = v[3].buf, *inv = v[4].buf;
        const float *scale = v[5].buf, *sw = v[6].buf;
        float *E = v[7].buf, *Ed = v[8].buf;
        char *bad = v[9].buf;
        /* u = 1/2 - lon / 2pi, v = 1/2 - lat / pi, as texel coordinates (shade_kernel) */
        const float xs = (float)(-(double)W / (2.0 * PI)), xo = (float)(0.5 * (double)W - 0.5);
        const float ys = (float)(-(double)H / PI), yo = (float)(0.5 * (double)H - 0.5);
        Py_BEGIN_ALLOW_THREADS
        if (v[0].itemsize == 4)
            shade_f32(v[0].buf, A, cells, base, inv, scale, sw, first, E, Ed, bad, H, W, xs, xo, ys, yo, start, stop);
        else
            shade_f64(v[0].buf, A, cells, base, inv, scale, sw, first, E, Ed, bad, H, W, xs, xo, ys, yo, start, stop);
        Py_END_ALLOW_THREADS
    }
    release(v, 11);
    Py_RETURN_NONE;
fail:
    release(v, 11);
    return NULL;
}

/* Light probes: per normal, K (probe, weight) slots; each slot's direction in its probe's frame
 * (A + 9 p), its cell in that probe's table (cells + p * ncell * 16), E += w e scale[p] and
 * Ed += w e sw[p]. Slots with p < 0 or w == 0 add nothing (the caller handles p < 0). */
#define PROBE_LOOP(NAME, T)                                                               \
    CLONES static void NAME(const T *L, const float *A, const float *cells, Py_ssize_t ncell,  \
        const float *base, const float *inv, const float *scale, const float *sw, const int *probe, \
        const float *weight, int K, int P, float *E, float *Ed, char *bad, Py_ssize_t H, Py_ssize_t W, \
        float xs, float xo, float ys, float yo, Py_ssize_t start, Py_ssize_t stop)        \
    {                                                                                     \
        float wt[4][SB], okv[SB], wgt[SB];                                                \
        Py_ssize_t cell[SB];                                                               \
        int pv[SB];                                                                       \
        for (Py_ssize_t b0 = start; b0 < stop; b0 += SB) {                                \
            const int m = (int)(stop - b0 < SB ? stop - b0 : SB);                         \
            const T *Lb = L + 3 * b0;                                                     \
            for (int j = 0; j < m; j++) {                                                 \
                const Py_ssize_t i = b0 + j;                                              \
                float lx = (float)Lb[3 * j], ly = (float)Lb[3 * j + 1], lz = (float)Lb[3 * j + 2]; \
                float l2 = lx * lx + ly * ly + lz * lz;                                   \
                bad[i] = !(l2 > 0.0f && l2 <= 3.4e38f);                                   \
                for (int c = 0; c < 3; c++) { E[3 * i + c] = 0.0f; Ed[3 * i + c] = 0.0f; } \
            }                                                                             \
            for (int k = 0; k < K; k++) {                                                 \
                for (int j = 0; j < m; j++) {                                             \
                    const Py_ssize_t i = b0 + j;                                          \
                    int p = probe[i * K + k];                                             \
                    float w = weight[i * K + k];                                          \
                    int use = p >= 0 && p < P && w != 0.0f && !bad[i];                    \
                    p = use ? p : 0;                                                      \
                    const float *a = A + 9 * p;                                           \
                    float lx = (float)Lb[3 * j], ly = (float)Lb[3 * j + 1], lz = (float)Lb[3 * j + 2]; \
                    int x0, r0;                                                           \
                    float y, fx, ok;                                                      \
                    DIR_CELL(a, lx, ly, lz, use, H, W, xs, xo, ys, yo, x0, r0, y, fx, ok); \
                    cell[j] = (Py_ssize_t)p * ncell + (Py_ssize_t)r0 * (W + 1) + (Py_ssize_t)x0; \
                    wt[0][j] = y; wt[1][j] = fx; okv[j] = ok; wgt[j] = w * ok; pv[j] = r0;  \
                }                                                                         \
                for (int j = 0; j < m; j++) {                                             \
                    int r0 = pv[j];                                                       \
                    float fy = (wt[0][j] - base[r0]) * inv[r0];                           \
                    fy = fy < 0.0f ? 0.0f : (fy > 1.0f ? 1.0f : fy);                      \
                    float fx = wt[1][j] * okv[j], gx = (1.0f - wt[1][j]) * okv[j], gy = 1.0f - fy; \
                    wt[0][j] = gx * gy; wt[1][j] = fx * gy; wt[2][j] = gx * fy; wt[3][j] = fx * fy; \
                }                                                                         \
                for (int j = 0; j < m; j++) {                                             \
                    if (wgt[j] == 0.0f) continue;                                         \
                    const Py_ssize_t i = b0 + j;                                          \
                    const int p = probe[i * K + k];                                       \
                    const float *q = cells + 16 * cell[j];                                \
                    for (int c = 0; c < 3; c++) {                                         \
                        float e = (q[c] * wt[0][j] + q[4 + c] * wt[1][j] + q[8 + c] * wt[2][j] + q[12 + c] * wt[3][j]) * wgt[j]; \
                        E[3 * i + c] += e * scale[3 * p + c];                             \
                        Ed[3 * i + c] += e * sw[3 * p + c];                               \
                    }                                                                     \
                }                                                                         \
            }                                                                             \
        }                                                                                 \
    }

PROBE_LOOP(probe_f32, float)
PROBE_LOOP(probe_f64, double)

/* The same when every probe has one orientation (captured probes: identity): the direction,
 * its cell and bilinear weights once per normal, then one 64-byte read per slot, blended as
 * four-lane vectors (the cell's four corners are four (r, g, b, 0) lanes each; GCC's vector
 * extension). s4 and d4: scale and sw padded to (P, 4). */
typedef float f4_t __attribute__((vector_size(16)));
#define PROBE_SHARED_LOOP(NAME, T, KFIX)                                                  \
    CLONES static void NAME(const T *L, const float *A, const float *cells, Py_ssize_t ncell,  \
        const float *base, const float *inv, const f4_t *s4, const f4_t *d4, const int *probe, \
        const float *weight, int K_, int P, float *E, float *Ed, char *bad, Py_ssize_t H, Py_ssize_t W, \
        float xs, float xo, float ys, float yo, Py_ssize_t start, Py_ssize_t stop)        \
    {                                                                                     \
        const int K = KFIX ? KFIX : K_; /* a constant 4 (tetrahedra) unrolls the slots */ \
        float wt[4][SB], okv[SB];                                                          \
        int cell[SB];                                                                     \
        for (Py_ssize_t b0 = start; b0 < stop; b0 += SB) {                                \
            const int m = (int)(stop - b0 < SB ? stop - b0 : SB);                         \
            const T *Lb = L + 3 * b0;                                                     \
            BLOCK_CELLS(Lb, m, A, base, inv, H, W, xs, xo, ys, yo, cell, wt, okv);          \
            for (int j = 0; j < m; j++) {                                                 \
                const Py_ssize_t i = b0 + j;                                              \
                f4_t e4 = {0}, dd4 = {0};                                                 \
                bad[i] = okv[j] == 0.0f;                                                  \
                const f4_t w0 = {wt[0][j], wt[0][j], wt[0][j], wt[0][j]};                 \
                const f4_t w1 = {wt[1][j], wt[1][j], wt[1][j], wt[1][j]};                 \
                const f4_t w2 = {wt[2][j], wt[2][j], wt[2][j], wt[2][j]};                 \
                const f4_t w3 = {wt[3][j], wt[3][j], wt[3][j], wt[3][j]};                 \
                for (int k = 0; k < K; k++) {                                             \
                    const int p0 = probe[i * K + k], use = p0 >= 0 && p0 < P; /* branch-free */ \
                    const int p = use ? p0 : 0;                                           \
                    const float w = use ? weight[i * K + k] : 0.0f;                       \
                    const float *q = cells + 16 * ((Py_ssize_t)p * ncell + cell[j]);      \
                    f4_t q0, q1, q2, q3;                                                  \
                    memcpy(&q0, q, 16), memcpy(&q1, q + 4, 16), memcpy(&q2, q + 8, 16), memcpy(&q3, q + 12, 16); \
                    const f4_t e = (q0 * w0 + q1 * w1 + q2 * w2 + q3 * w3) * w;         \
                    e4 += e * s4[p];                                                      \
                    dd4 += e * d4[p];                                                     \
                }                                                                         \
                for (int c = 0; c < 3; c++) { E[3 * i + c] = e4[c]; Ed[3 * i + c] = dd4[c]; } \
            }                                                                             \
        }                                                                                 \
    }

PROBE_SHARED_LOOP(probe_shared_f32, float, 0)
PROBE_SHARED_LOOP(probe_shared_f64, double, 0)
PROBE_SHARED_LOOP(probe_shared4_f32, float, 4)
PROBE_SHARED_LOOP(probe_shared4_f64, double, 4)

PyDoc_STRVAR(shade_probe_rows_doc,
"shade_probe_rows(local, A, cells, base, inv, scale, sw, probe, weight, E, Ed, bad, start, stop)\n\n"
"stages.kernels.shade.shade_probes' loop for normals start..stop: local (n, 3) float32 or\n"
"float64; A (P, 3, 3) float32 (probe-frame direction = A[p] @ normal); cells (P, (H + 1) (W + 1),\n"
"16) float32 (every probe's table, one size), base and inv (H + 1,) float32; scale, sw (P, 3)\n"
"float32; probe (n, K) int32 and weight (n, K) float32; E, Ed (n, 3) float32 and bad (n,)\n"
"bool written. Slots with probe < 0 or weight 0 add nothing.");

static PyObject *
shade_probe_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[12] = {{0}};
    if (nargs != 14) {
        PyErr_SetString(PyExc_TypeError, "shade_probe_rows takes 14 arguments");
        return NULL;
    }
    Py_ssize_t start = PyLong_AsSsize_t(args[12]), stop = PyLong_AsSsize_t(args[13]);
    if (PyErr_Occurred())
        return NULL;
    if (normals_arg(args[0], &v[0], "shade_probe_rows"))
        goto fail;
    if (arg(args[1], &v[1], 0, 4, "f", "A") || arg(args[2], &v[2], 0, 4, "f", "cells") ||
        arg(args[3], &v[3], 0, 4, "f", "base") || arg(args[4], &v[4], 0, 4, "f", "inv") ||
        arg(args[5], &v[5], 0, 4, "f", "scale") || arg(args[6], &v[6], 0, 4, "f", "sw") ||
        arg(args[7], &v[7], 0, 4, "i", "probe") || arg(args[8], &v[8], 0, 4, "f", "weight") ||
        arg(args[9], &v[9], 1, 4, "f", "E") || arg(args[10], &v[10], 1, 4, "f", "Ed") ||
        arg(args[11], &v[11], 1, 1, "?", "bad"))
        goto fail;
    {
        Py_ssize_t n = count(&v[0]) / 3, H = count(&v[3]) - 1, P = count(&v[1]) / 9;
        Py_ssize_t K = n > 0 ? count(&v[7]) / n : 0;
        Py_ssize_t ncell = P > 0 ? count(&v[2]) / 16 / P : 0;
        Py_ssize_t W = H >= 1 ? ncell / (H + 1) - 1 : -1;
        if (count(&v[0]) % 3 || count(&v[1]) % 9 || P < 1 || H < 1 || W < 1 || ncell != (H + 1) * (W + 1) ||
            count(&v[2]) != 16 * P * ncell || count(&v[4]) != H + 1 || count(&v[5]) != 3 * P ||
            count(&v[6]) != 3 * P || (n > 0 && count(&v[7]) != K * n) || count(&v[8]) != count(&v[7]) ||
            count(&v[9]) != 3 * n || count(&v[10]) != 3 * n || count(&v[11]) != n || start < 0 || stop > n ||
            start > stop || K > 1 << 20) {
            PyErr_SetString(PyExc_ValueError, "shade_probe_rows: inconsistent sizes");
            goto fail;
        }
        const float xs = (float)(-(double)W / (2.0 * PI)), xo = (float)(0.5 * (double)W - 0.5);
        const float ys = (float)(-(double)H / PI), yo = (float)(0.5 * (double)H - 0.5);
        const float *A = v[1].buf;
        int shared = 1;
        for (Py_ssize_t p = 1; p < P && shared; p++)
            for (int c = 0; c < 9; c++)
                shared &= A[9 * p + c] == A[c];
        f4_t *pad = shared ? malloc(sizeof(f4_t) * 2 * (size_t)P) : NULL;
        if (shared && !pad) {
            PyErr_NoMemory();
            goto fail;
        }
        if (pad) { /* scale and sw as (P, 4) lanes */
            const float *sc = v[5].buf, *swp = v[6].buf;
            for (Py_ssize_t p = 0; p < P; p++) {
                const f4_t a = {sc[3 * p], sc[3 * p + 1], sc[3 * p + 2], 0.0f};
                const f4_t b = {swp[3 * p], swp[3 * p + 1], swp[3 * p + 2], 0.0f};
                pad[p] = a, pad[P + p] = b;
            }
        }
        Py_BEGIN_ALLOW_THREADS
        if (shared && K == 4 && v[0].itemsize == 4)
            probe_shared4_f32(v[0].buf, v[1].buf, v[2].buf, ncell, v[3].buf, v[4].buf, pad, pad + P, v[7].buf,
                      v[8].buf, (int)K, (int)P, v[9].buf, v[10].buf, v[11].buf, H, W, xs, xo, ys, yo, start, stop);
        else if (shared && K == 4)
            probe_shared4_f64(v[0].buf, v[1].buf, v[2].buf, ncell, v[3].buf, v[4].buf, pad, pad + P, v[7].buf,
                      v[8].buf, (int)K, (int)P, v[9].buf, v[10].buf, v[11].buf, H, W, xs, xo, ys, yo, start, stop);
        else if (shared && v[0].itemsize == 4)
            probe_shared_f32(v[0].buf, v[1].buf, v[2].buf, ncell, v[3].buf, v[4].buf, pad, pad + P, v[7].buf,
                      v[8].buf, (int)K, (int)P, v[9].buf, v[10].buf, v[11].buf, H, W, xs, xo, ys, yo, start, stop);
        else if (shared)
            probe_shared_f64(v[0].buf, v[1].buf, v[2].buf, ncell, v[3].buf, v[4].buf, pad, pad + P, v[7].buf,
                      v[8].buf, (int)K, (int)P, v[9].buf, v[10].buf, v[11].buf, H, W, xs, xo, ys, yo, start, stop);
        else if (v[0].itemsize == 4)
            probe_f32(v[0].buf, v[1].buf, v[2].buf, ncell, v[3].buf, v[4].buf, v[5].buf, v[6].buf, v[7].buf,
                      v[8].buf, (int)K, (int)P, v[9].buf, v[10].buf, v[11].buf, H, W, xs, xo, ys, yo, start, stop);
        else
            probe_f64(v[0].buf, v[1].buf, v[2].buf, ncell, v[3].buf, v[4].buf, v[5].buf, v[6].buf, v[7].buf,
                      v[8].buf, (int)K, (int)P, v[9].buf, v[10].buf, v[11].buf, H, W, xs, xo, ys, yo, start, stop);
        Py_END_ALLOW_THREADS
        free(pad);
    }
    release(v, 12);
    Py_RETURN_NONE;
fail:
    release(v, 12);
    return NULL;
}

/* ---------------------------------------------------------------- fft bake: kernel x spectra */

#define KT 8 /* frequencies per tile of R copied pair-major: band x 4 pairs x 96 bytes, in L2 */

/* Two frequencies (k, k + 1) of one output row: 24 accumulators in six 4-wide vectors (the
 * registers hold them and the row's operands). T holds the texel rows of the widest band at
 * the two frequencies, 12 contiguous doubles each (6 at k, then 6 at k + 1), its first row
 * first: each vector of them is multiplied by K at k, K at k + 1, or K at k for its first two
 * lanes and K at k + 1 for its last two. Input row i pairs with the flipped map's row
 * h_in - 1 - i, both in the row's band lo .. h_in - lo (symmetric about the equator). D[4n + j]
 * is the Dirichlet table at window n and frequency k - 1 + j; n, pa, pb the row's windows and
 * factors by input row. out gets the map's 6 values then the flipped map's, at k and at k + 1.
 * SIMD is 4 doubles (AVX2 and FMA, where the CPU has them) or 2 (SSE2, every x86-64). */
#define SPECTRA_PAIR(NAME, ATTR, V, LOAD, SET1, SET2, FMA, STORE, W)                        \
    ATTR static void NAME(const double *D, const int64_t *n, const double *pa, const double *pb, \
                          const double *T, Py_ssize_t t_lo, Py_ssize_t h_in, Py_ssize_t lo, double *ok0, \
                          double *ok1)                                                    \
    {                                                                                     \
        V ax[12 / W], ay[12 / W];                                                         \
        for (int j = 0; j < 12 / W; j++) ax[j] = ay[j] = SET1(0.0);                      \
        const double *x = T + (lo - t_lo) * 12, *y = T + (h_in - 1 - lo - t_lo) * 12;    \
        for (Py_ssize_t i = lo; i < h_in - lo; i++, x += 12, y -= 12) {                   \
            const double *d = D + 4 * n[i]; /* one 32-byte read */                        \
            const double d0 = d[0], d1 = d[1], d2 = d[2], d3 = d[3];                      \
            const double K0 = pa[i] * (d0 + d2) + pb[i] * d1, K1 = pa[i] * (d1 + d3) + pb[i] * d2; \
            for (int j = 0; j < 12 / W; j++) {                                            \
                const int f0 = j * W < 6, f1 = j * W + W - 1 < 6; /* lanes at k or k + 1 */  \
                const V m = SET2(f0 ? K0 : K1, f1 ? K0 : K1);                             \
                ax[j] = FMA(m, LOAD(x + j * W), ax[j]);                                   \
                ay[j] = FMA(m, LOAD(y + j * W), ay[j]);                                   \
            }                                                                             \
        }                                                                                 \
        double t[2][12];                                                                  \
        for (int j = 0; j < 12 / W; j++) {                                                \
            STORE(t[0] + j * W, ax[j]);                                                   \
            STORE(t[1] + j * W, ay[j]);                                                   \
        }                                                                                 \
        memcpy(ok0, t[0], 6 * sizeof(double));                                           \
        memcpy(ok0 + 6, t[1], 6 * sizeof(double));                                       \
        memcpy(ok1, t[0] + 6, 6 * sizeof(double));                                        \
        memcpy(ok1 + 6, t[1] + 6, 6 * sizeof(double));                                    \
    }

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
/* (lo lanes = a, hi lanes = b): two lanes each for 4-wide, one each for 2-wide */
#define SET2_256(a, b) _mm256_set_pd((b), (b), (a), (a))
#define FMA_256(m, x, acc) _mm256_fmadd_pd((m), (x), (acc))
SPECTRA_PAIR(spectra_pair_avx2, __attribute__((target("avx2,fma"))), __m256d, _mm256_loadu_pd, _mm256_set1_pd,
             SET2_256, FMA_256, _mm256_storeu_pd, 4)
#define SET2_128(a, b) _mm_set_pd((b), (a))
#define FMA_128(m, x, acc) _mm_add_pd(_mm_mul_pd((m), (x)), (acc))
SPECTRA_PAIR(spectra_pair_sse2, , __m128d, _mm_loadu_pd, _mm_set1_pd, SET2_128, FMA_128, _mm_storeu_pd, 2)
typedef void (*pair_fn)(const double *, const int64_t *, const double *, const double *, const double *,
                        Py_ssize_t, Py_ssize_t, Py_ssize_t, double *, double *);
static pair_fn
spectra_pair_for_cpu(void)
{
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") ? spectra_pair_avx2 : spectra_pair_sse2;
}
#else
typedef double s1;
#define SET1_S(a) (a)
#define SET2_S(a, b) (a)
#define LOAD_S(p) (*(p))
#define STORE_S(p, v) (*(p) = (v))
#define FMA_S(m, x, acc) ((m) * (x) + (acc))
SPECTRA_PAIR(spectra_pair_c, , s1, LOAD_S, SET1_S, SET2_S, FMA_S, STORE_S, 1)
typedef void (*pair_fn)(const double *, const int64_t *, const double *, const double *, const double *,
                        Py_ssize_t, Py_ssize_t, Py_ssize_t, double *, double *);
static pair_fn
spectra_pair_for_cpu(void) { return spectra_pair_c; }
#endif

/* One frequency k of one row: the last frequency of an odd range. D: the table's row for
 * k - 1 (N columns); n, pa, pb: the row's windows and factors by input row; out: its 12 values. */
static void
spectra_one(const double *D, Py_ssize_t Nd, const int64_t *n, const double *pa, const double *pb,
            const double *R, Py_ssize_t F, Py_ssize_t h_in, Py_ssize_t lo, Py_ssize_t k, double *out)
{
    double acc[12] = {0};
    for (Py_ssize_t i = lo; i < h_in - lo; i++) {
        const double *d = D + n[i];
        const double K = pa[i] * (d[0] + d[2 * Nd]) + pb[i] * d[Nd];
        const double *x = R + (i * F + k) * 6, *y = R + ((h_in - 1 - i) * F + k) * 6;
        for (int c = 0; c < 6; c++) {
            acc[c] += K * x[c];
            acc[6 + c] += K * y[c];
        }
    }
    memcpy(out, acc, sizeof acc);
}

/* Rows k = kfirst .. kfirst + nrows - 1 of the Dirichlet table D[k, n] (N = w/2 + 3 columns):
 * for n = 0 .. w/2, sin(m πk / w) / sin(πk / w) with m = 2n + odd0 (the window's length; the
 * value at k = 0), from the table of sin(πj / w), j = 0 .. 2w - 1, at mk mod 2w (exact integer
 * reduction, stepped by 2k along n); column w/2 + 1 the empty window (0), w/2 + 2 the whole
 * circle (w at k = 0, else 0). */
static void
dirichlet_rows(const double *sines, Py_ssize_t w, Py_ssize_t odd0, Py_ssize_t kfirst, Py_ssize_t nrows, double *D)
{
    const Py_ssize_t half = w / 2, N = half + 3, w2 = 2 * w;
    for (Py_ssize_t r = 0; r < nrows; r++) {
        const Py_ssize_t k = kfirst + r, km = ((k % w2) + w2) % w2;
        double *row = D + r * N;
        row[half + 1] = 0.0;
        row[half + 2] = k == 0 ? (double)w : 0.0;
        if (k == 0) {
            for (Py_ssize_t n = 0; n <= half; n++)
                row[n] = (double)(2 * n + odd0);
            continue;
        }
        const double den = sines[km];
        const Py_ssize_t step = (2 * km) % w2;
        Py_ssize_t j = (odd0 * km) % w2;
        for (Py_ssize_t n = 0; n <= half; n++) {
            row[n] = sines[j] / den;
            j += step;
            if (j >= w2)
                j -= w2;
        }
    }
}

PyDoc_STRVAR(dirichlet_spectra_doc,
"dirichlet_spectra(w_in, on_column, lo, n, half_a, b, R, out, k0, k1)\n\n"
"stages.envmap.bake.fft._spectra's product for frequencies k0..k1, for a map w_in wide (even,\n"
">= 4) and output columns on input columns (on_column true) or half-way between: for each\n"
"output row o, out[k, o, :6] = sum_i K[k, o, i] R[i, k] and out[k, o, 6:] = the same with\n"
"R's row H_in - 1 - i (the map flipped), over the row's band i = lo[o] .. H_in - lo[o]\n"
"(symmetric about the equator; lo[o] >= H_in / 2: none, out 0), K[k, o, i] = half_a[o, i]\n"
"(D[k - 1, n] + D[k + 1, n]) + b[o, i] D[k, n], n = n[o, i], D the Dirichlet kernel of the\n"
"pair's window (stages.envmap.bake.fft; computed here a few frequencies at a time). lo (rows,)\n"
"int64; n (rows, H_in) int64 in 0 .. w_in/2 + 2 in the bands; half_a, b (rows, H_in) float64;\n"
"R (H_in, w_in/2 + 1, 6) float64 (re, im of RGB); out (w_in/2 + 1, rows, 12) float64.");

static PyObject *
dirichlet_spectra(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[6] = {{0}};
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "dirichlet_spectra takes 10 arguments");
        return NULL;
    }
    const Py_ssize_t w = PyLong_AsSsize_t(args[0]);
    const int on_column = PyObject_IsTrue(args[1]);
    const Py_ssize_t k0 = PyLong_AsSsize_t(args[8]), k1 = PyLong_AsSsize_t(args[9]);
    if (on_column < 0 || PyErr_Occurred())
        return NULL;
    if (arg(args[2], &v[0], 0, 8, "lq", "lo") || arg(args[3], &v[1], 0, 8, "lq", "n") ||
        arg(args[4], &v[2], 0, 8, "d", "half_a") || arg(args[5], &v[3], 0, 8, "d", "b") ||
        arg(args[6], &v[4], 0, 8, "d", "R") || arg(args[7], &v[5], 1, 8, "d", "out"))
        goto fail;
    if (v[4].ndim != 3 || v[5].ndim != 3) {
        PyErr_SetString(PyExc_ValueError, "dirichlet_spectra: R and out need their shapes");
        goto fail;
    }
    {
        const Py_ssize_t rows = count(&v[0]), h_in = v[4].shape[0], F = v[4].shape[1], N = w / 2 + 3;
        if (w < 4 || w % 2 || F != w / 2 + 1 || v[4].shape[2] != 6 || count(&v[1]) != rows * h_in ||
            count(&v[2]) != rows * h_in || count(&v[3]) != rows * h_in || v[5].shape[0] != F ||
            v[5].shape[1] != rows || v[5].shape[2] != 12 || k0 < 0 || k1 > F || k0 > k1) {
            PyErr_SetString(PyExc_ValueError, "dirichlet_spectra: inconsistent sizes");
            goto fail;
        }
        const int64_t *lo = v[0].buf, *nidx = v[1].buf;
        Py_ssize_t t_lo = h_in; /* the widest band's first row */
        for (Py_ssize_t o = 0; o < rows; o++) {
            if (lo[o] < 0) {
                PyErr_SetString(PyExc_ValueError, "dirichlet_spectra: a band starts before row 0");
                goto fail;
            }
            for (Py_ssize_t i = lo[o]; i < h_in - lo[o]; i++)
                if (nidx[o * h_in + i] < 0 || nidx[o * h_in + i] >= N) {
                    PyErr_SetString(PyExc_ValueError, "dirichlet_spectra: a window index is outside the table");
                    goto fail;
                }
            if (2 * lo[o] < h_in && lo[o] < t_lo)
                t_lo = lo[o];
        }
        const Py_ssize_t t_rows = t_lo < h_in ? h_in - 2 * t_lo : 0;
        const double *ha = v[2].buf, *hb = v[3].buf, *R = v[4].buf;
        double *out = v[5].buf;
        /* scratch: the tile of R (pair-major), the table's rows for the tile and their pairs
         * interleaved, the sines */
        double *T = malloc(((size_t)t_rows * KT * 6 + (size_t)(KT + 2) * N + 2 * (size_t)N * KT + 2 * (size_t)w) *
                           sizeof(double));
        if (!T) {
            PyErr_NoMemory();
            goto fail;
        }
        double *Dt = T + (size_t)t_rows * KT * 6, *Q = Dt + (size_t)(KT + 2) * N, *sines = Q + 2 * (size_t)N * KT;
        const pair_fn spectra_pair = spectra_pair_for_cpu();
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t j = 0; j < 2 * w; j++)
            sines[j] = sin(PI * (double)j / (double)w);
        for (Py_ssize_t t0 = k0; t0 < k1; t0 += KT) {
            const Py_ssize_t t1 = t0 + KT < k1 ? t0 + KT : k1, pairs = (t1 - t0) / 2;
            dirichlet_rows(sines, w, on_column ? 1 : 0, t0 - 1, t1 - t0 + 2, Dt); /* frequencies t0 - 1 .. t1 */
            for (Py_ssize_t p = 0; p < pairs; p++) /* a pair's four table rows interleaved: Q[p][n][j] */
                for (Py_ssize_t m = 0; m < N; m++)
                    for (int j = 0; j < 4; j++)
                        Q[(p * N + m) * 4 + j] = Dt[(2 * p + j) * N + m];
            for (Py_ssize_t i = 0; i < t_rows; i++) /* the tile, pair-major: T[p][i] = R[t_lo + i, t0 + 2p .. + 2] */
                for (Py_ssize_t p = 0; p < pairs; p++)
                    memcpy(T + (p * t_rows + i) * 12, R + ((t_lo + i) * F + t0 + 2 * p) * 6, 12 * sizeof(double));
            for (Py_ssize_t p = 0; p < pairs; p++) {
                const Py_ssize_t k = t0 + 2 * p;
                for (Py_ssize_t o = 0; o < rows; o++) {
                    double *ok0 = out + (k * rows + o) * 12, *ok1 = out + ((k + 1) * rows + o) * 12;
                    if (2 * lo[o] < h_in)
                        spectra_pair(Q + p * N * 4, nidx + o * h_in, ha + o * h_in, hb + o * h_in, T + p * t_rows * 12,
                                     t_lo, h_in, lo[o], ok0, ok1);
                    else /* no band: every pair of the row is in the harmonic part */
                        memset(ok0, 0, 12 * sizeof(double)), memset(ok1, 0, 12 * sizeof(double));
                }
            }
            if ((t1 - t0) % 2) /* the range's last frequency, alone */
                for (Py_ssize_t o = 0; o < rows; o++)
                    spectra_one(Dt + (t1 - 1 - t0) * N, N, nidx + o * h_in, ha + o * h_in, hb + o * h_in, R, F, h_in,
                                2 * lo[o] < h_in ? lo[o] : h_in, t1 - 1, out + ((t1 - 1) * rows + o) * 12);
        }
        Py_END_ALLOW_THREADS
        free(T);
    }
    release(v, 6);
    Py_RETURN_NONE;
fail:
    release(v, 6);
    return NULL;
}

PyDoc_STRVAR(window_index_doc,
"window_index(a, b, w_in, frac, out)\n\n"
"stages.envmap.bake.fft._window_index for (rows, cols) float64 a = cos_o cos_i and b = sin_o sin_i:\n"
"into out (int64, same size) the number n of samples either side of the centre with\n"
"a cos(d (m - frac)) + b > 0, d = 2 pi / w_in (m = 1, 2, ... for frac 0; m - 1/2 for frac\n"
"1/2), decided by the samples, not by acos's rounding; w_in/2 + 2 where b >= a (the whole\n"
"circle), w_in/2 + 1 where b <= -a (none).");

static PyObject *
window_index(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[3] = {{0}};
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "window_index takes 5 arguments");
        return NULL;
    }
    const Py_ssize_t w = PyLong_AsSsize_t(args[2]);
    const double frac = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred())
        return NULL;
    if (arg(args[0], &v[0], 0, 8, "d", "a") || arg(args[1], &v[1], 0, 8, "d", "b") ||
        arg(args[4], &v[2], 1, 8, "lq", "out"))
        goto fail;
    if (w < 2 || v[0].len != v[1].len || v[0].len != v[2].len) {
        PyErr_SetString(PyExc_ValueError, "window_index: a, b and out differ in size, or w_in < 2");
        goto fail;
    }
    {
        const double *A = v[0].buf, *B = v[1].buf, d = 2.0 * PI / (double)w;
        int64_t *out = v[2].buf;
        const Py_ssize_t half = w / 2;
        for (Py_ssize_t p = 0; p < count(&v[0]); p++) {
            const double a = A[p], b = B[p];
            if (b >= a) { out[p] = half + 2; continue; }
            if (b <= -a) { out[p] = half + 1; continue; }
            double t = a > 0 ? -b / a : 0.0;
            t = t < -1.0 ? -1.0 : (t > 1.0 ? 1.0 : t);
            Py_ssize_t n = (Py_ssize_t)ceil(acos(t) / d + frac) - 1; /* the positive part is |x| < acos(t) */
            n = n < 0 ? 0 : (n > half ? half : n);
            if (n > 0 && a * cos(d * ((double)n - frac)) + b <= 0)
                n -= 1;
            if (n < half && a * cos(d * ((double)(n + 1) - frac)) + b > 0)
                n += 1;
            out[p] = n;
        }
    }
    release(v, 3);
    Py_RETURN_NONE;
fail:
    release(v, 3);
    return NULL;
}

PyDoc_STRVAR(prefix_sums_doc,
"prefix_sums(L, omega, cos_lon, sin_lon, P)\n\n"
"stages.envmap.bake.window.prefix_sums into P (H_in, W_in + 1, 9) float64: P[i, k] = sum over columns\n"
"m < k of omega[i] L[i, m] (1, cos_lon[m], sin_lon[m]) per channel. L (H_in, W_in, 3) float32\n"
"or float64, C order.");

#define PREFIX_LOOP(NAME, T)                                                              \
    CLONES static void NAME(const T *L, const double *om, const double *cl, const double *sl, \
                            Py_ssize_t h, Py_ssize_t w, double *P)                        \
    {                                                                                     \
        for (Py_ssize_t i = 0; i < h; i++) {                                              \
            double acc[9] = {0}, *out = P + i * (w + 1) * 9;                              \
            const T *row = L + i * w * 3;                                                 \
            memcpy(out, acc, sizeof acc);                                                 \
            for (Py_ssize_t m = 0; m < w; m++) {                                          \
                for (int c = 0; c < 3; c++) {                                             \
                    const double v = om[i] * (double)row[3 * m + c];                      \
                    acc[c] += v;                                                          \
                    acc[3 + c] += v * cl[m];                                              \
                    acc[6 + c] += v * sl[m];                                              \
                }                                                                         \
                memcpy(out + (m + 1) * 9, acc, sizeof acc);                               \
            }                                                                             \
        }                                                                                 \
    }
PREFIX_LOOP(prefix_f32, float)
PREFIX_LOOP(prefix_f64, double)

static PyObject *
prefix_sums(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[5] = {{0}};
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "prefix_sums takes 5 arguments");
        return NULL;
    }
    if (PyObject_GetBuffer(args[0], &v[0], PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0)
        goto fail;
    if (!v[0].format || (v[0].itemsize != 4 && v[0].itemsize != 8) ||
        !strchr("fd", v[0].format[strlen(v[0].format) - 1]) || v[0].ndim != 3 || v[0].shape[2] != 3) {
        PyErr_SetString(PyExc_TypeError, "prefix_sums: L must be (H, W, 3) float32 or float64");
        goto fail;
    }
    if (arg(args[1], &v[1], 0, 8, "d", "omega") || arg(args[2], &v[2], 0, 8, "d", "cos_lon") ||
        arg(args[3], &v[3], 0, 8, "d", "sin_lon") || arg(args[4], &v[4], 1, 8, "d", "P"))
        goto fail;
    {
        const Py_ssize_t h = v[0].shape[0], w = v[0].shape[1];
        if (count(&v[1]) != h || count(&v[2]) != w || count(&v[3]) != w || count(&v[4]) != h * (w + 1) * 9) {
            PyErr_SetString(PyExc_ValueError, "prefix_sums: inconsistent sizes");
            goto fail;
        }
        Py_BEGIN_ALLOW_THREADS
        if (v[0].itemsize == 4)
            prefix_f32(v[0].buf, v[1].buf, v[2].buf, v[3].buf, h, w, v[4].buf);
        else
            prefix_f64(v[0].buf, v[1].buf, v[2].buf, v[3].buf, h, w, v[4].buf);
        Py_END_ALLOW_THREADS
    }
    release(v, 5);
    Py_RETURN_NONE;
fail:
    release(v, 5);
    return NULL;
}

PyDoc_STRVAR(window_rows_doc,
"window_rows(P, half_width, a, b, x, cos_o, sin_o, E, r0, r1)\n\n"
"stages.envmap.bake.window.irradiance_rows for output rows r0..r1: E[o, j] = sum_i a[o, i] (cos_o[j]\n"
"S[3:6] + sin_o[j] S[6:9]) + b[o, i] S[0:3], S the window sum of input row i's prefix sums P\n"
"over the columns lo .. lo + count (mod W_in), lo = floor(x[j] - hw) + 1, count = ceil(x[j] +\n"
"hw) - lo clipped to 0 .. W_in, hw = half_width[o, i] (texels). P (H_in, W_in + 1, 9) float64;\n"
"half_width, a, b (rows, H_in) float64; x, cos_o, sin_o (W_out,) float64; E (rows, W_out, 3)\n"
"float64, written.");

CLONES static void
window_loop(const double *P, Py_ssize_t h_in, Py_ssize_t w_in, const double *hw, const double *A, const double *B,
            const double *x, const double *co, const double *so, Py_ssize_t w_out, double *E, Py_ssize_t r0,
            Py_ssize_t r1)
{
    const Py_ssize_t stride = (w_in + 1) * 9;
    for (Py_ssize_t o = r0; o < r1; o++) {
        double *Eo = E + o * w_out * 3;
        for (Py_ssize_t j = 0; j < w_out * 3; j++)
            Eo[j] = 0.0;
        for (Py_ssize_t i = 0; i < h_in; i++) {
            const double h = hw[o * h_in + i], a = A[o * h_in + i], b = B[o * h_in + i];
            if (a == 0.0 && b == 0.0)
                continue;
            const double *Pi = P + i * stride;
            for (Py_ssize_t j = 0; j < w_out; j++) {
                Py_ssize_t lo = (Py_ssize_t)floor(x[j] - h) + 1;
                Py_ssize_t cnt = (Py_ssize_t)ceil(x[j] + h) - lo;
                cnt = cnt < 0 ? 0 : (cnt > w_in ? w_in : cnt);
                lo %= w_in;
                if (lo < 0)
                    lo += w_in;
                double S[9]; /* the window's sums: the row's tail plus its head where it wraps */
                const double *p0 = Pi + lo * 9;
                if (lo + cnt <= w_in) {
                    const double *p1 = Pi + (lo + cnt) * 9;
                    for (int c = 0; c < 9; c++)
                        S[c] = p1[c] - p0[c];
                } else {
                    const double *pw = Pi + w_in * 9, *p1 = Pi + (lo + cnt - w_in) * 9;
                    for (int c = 0; c < 9; c++)
                        S[c] = (pw[c] - p0[c]) + p1[c];
                }
                double *e = Eo + 3 * j;
                for (int c = 0; c < 3; c++)
                    e[c] += a * (co[j] * S[3 + c] + so[j] * S[6 + c]) + b * S[c];
            }
        }
        for (Py_ssize_t j = 0; j < w_out * 3; j++) /* rounding of prefix differences only: every term is >= 0 */
            Eo[j] = Eo[j] > 0.0 ? Eo[j] : 0.0;
    }
}

static PyObject *
window_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[8] = {{0}};
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "window_rows takes 10 arguments");
        return NULL;
    }
    const Py_ssize_t r0 = PyLong_AsSsize_t(args[8]), r1 = PyLong_AsSsize_t(args[9]);
    if (PyErr_Occurred())
        return NULL;
    if (arg(args[0], &v[0], 0, 8, "d", "P") || arg(args[1], &v[1], 0, 8, "d", "half_width") ||
        arg(args[2], &v[2], 0, 8, "d", "a") || arg(args[3], &v[3], 0, 8, "d", "b") ||
        arg(args[4], &v[4], 0, 8, "d", "x") || arg(args[5], &v[5], 0, 8, "d", "cos_o") ||
        arg(args[6], &v[6], 0, 8, "d", "sin_o") || arg(args[7], &v[7], 1, 8, "d", "E"))
        goto fail;
    if (v[0].ndim != 3 || v[0].shape[2] != 9 || v[0].shape[1] < 2) {
        PyErr_SetString(PyExc_ValueError, "window_rows: P must be (H_in, W_in + 1, 9)");
        goto fail;
    }
    {
        const Py_ssize_t h_in = v[0].shape[0], w_in = v[0].shape[1] - 1, w_out = count(&v[4]);
        const Py_ssize_t rows = h_in ? count(&v[1]) / h_in : 0;
        if (count(&v[1]) != rows * h_in || count(&v[2]) != rows * h_in || count(&v[3]) != rows * h_in ||
            count(&v[5]) != w_out || count(&v[6]) != w_out || count(&v[7]) != rows * w_out * 3 || r0 < 0 ||
            r1 > rows || r0 > r1) {
            PyErr_SetString(PyExc_ValueError, "window_rows: inconsistent sizes");
            goto fail;
        }
        const double *hw = v[1].buf, *x = v[4].buf;
        for (Py_ssize_t p = 0; p < rows * h_in; p++) /* finite half widths: the windows stay in the rows */
            if (!(hw[p] >= 0.0 && hw[p] <= (double)w_in)) {
                PyErr_SetString(PyExc_ValueError, "window_rows: a half width outside 0 .. W_in");
                goto fail;
            }
        for (Py_ssize_t j = 0; j < w_out; j++)
            if (!(fabs(x[j]) <= 4.0 * (double)w_in)) {
                PyErr_SetString(PyExc_ValueError, "window_rows: an output longitude far outside the map");
                goto fail;
            }
        Py_BEGIN_ALLOW_THREADS
        window_loop(v[0].buf, h_in, w_in, hw, v[2].buf, v[3].buf, x, v[5].buf, v[6].buf, w_out, v[7].buf, r0, r1);
        Py_END_ALLOW_THREADS
    }
    release(v, 8);
    Py_RETURN_NONE;
fail:
    release(v, 8);
    return NULL;
}

/* ---------------------------------------------------------------- visibility rays */

PyDoc_STRVAR(make_rays_doc,
"make_rays(P, N, G, eps, index, u0, v0, r2a, r2b, out_o, out_d, i0, i1)\n\n"
"stages.kernels.rays.make_rays for receivers i0..i1: receiver i's K cosine-weighted\n"
"directions (the lattice u0, v0 (K,) shifted by frac(index[i] (r2a, r2b)), about N[i] in the\n"
"branchless orthonormal frame of Duff et al. 2017) and its origin P[i] + eps[i] G[i], into\n"
"rows i K .. i K + K of out_d, out_o (m K, 3) float32. P, N, G (m, 3), eps, index (m,) float64.");

static PyObject *
make_rays(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[9] = {{0}};
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "make_rays takes 13 arguments");
        return NULL;
    }
    const double r2a = PyFloat_AsDouble(args[7]), r2b = PyFloat_AsDouble(args[8]);
    const Py_ssize_t i0 = PyLong_AsSsize_t(args[11]), i1 = PyLong_AsSsize_t(args[12]);
    if (PyErr_Occurred())
        return NULL;
    if (arg(args[0], &v[0], 0, 8, "d", "P") || arg(args[1], &v[1], 0, 8, "d", "N") ||
        arg(args[2], &v[2], 0, 8, "d", "G") || arg(args[3], &v[3], 0, 8, "d", "eps") ||
        arg(args[4], &v[4], 0, 8, "d", "index") || arg(args[5], &v[5], 0, 8, "d", "u0") ||
        arg(args[6], &v[6], 0, 8, "d", "v0") || arg(args[9], &v[7], 1, 4, "f", "out_o") ||
        arg(args[10], &v[8], 1, 4, "f", "out_d"))
        goto fail;
    {
        const Py_ssize_t m = count(&v[3]), K = count(&v[5]);
        if (count(&v[0]) != 3 * m || count(&v[1]) != 3 * m || count(&v[2]) != 3 * m || count(&v[4]) != m ||
            count(&v[6]) != K || count(&v[7]) != 3 * m * K || count(&v[8]) != 3 * m * K || i0 < 0 || i1 > m ||
            i0 > i1) {
            PyErr_SetString(PyExc_ValueError, "make_rays: inconsistent sizes");
            goto fail;
        }
        const double *P = v[0].buf, *N = v[1].buf, *G = v[2].buf, *eps = v[3].buf, *index = v[4].buf;
        const double *u0 = v[5].buf, *v0 = v[6].buf;
        float *oo = v[7].buf, *od = v[8].buf;
        /* cos, sin of 2 pi v0[k] once: a receiver's shift adds an angle (no trig per ray) */
        double *cs = malloc(sizeof(double) * 2 * (size_t)(K > 0 ? K : 1));
        if (!cs) {
            PyErr_NoMemory();
            goto fail;
        }
        for (Py_ssize_t k = 0; k < K; k++)
            cs[2 * k] = cos(2.0 * PI * v0[k]), cs[2 * k + 1] = sin(2.0 * PI * v0[k]);
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = i0; i < i1; i++) {
            const double nx = N[3 * i], ny = N[3 * i + 1], nz = N[3 * i + 2];
            const double sign = nz >= 0 ? 1.0 : -1.0, a = -1.0 / (sign + nz), b = nx * ny * a;
            const double tx = 1.0 + sign * nx * nx * a, ty = sign * b, tz = -sign * nx;
            const double bx = b, by = sign + ny * ny * a, bz = -ny;
            const double su = fmod(index[i] * r2a, 1.0), sv = fmod(index[i] * r2b, 1.0);
            const double cv = cos(2.0 * PI * sv), sn = sin(2.0 * PI * sv);
            const double ox = P[3 * i] + eps[i] * G[3 * i], oy = P[3 * i + 1] + eps[i] * G[3 * i + 1];
            const double oz = P[3 * i + 2] + eps[i] * G[3 * i + 2];
            for (Py_ssize_t k = 0; k < K; k++) {
                double u = u0[k] + su;
                u -= floor(u);
                const double r = sqrt(u), c = cs[2 * k] * cv - cs[2 * k + 1] * sn;
                const double x = r * c, y = r * (cs[2 * k + 1] * cv + cs[2 * k] * sn);
                const double z = sqrt(1.0 - u > 0.0 ? 1.0 - u : 0.0);
                const Py_ssize_t j = 3 * (i * K + k);
                od[j] = (float)(x * tx + y * bx + z * nx);
                od[j + 1] = (float)(x * ty + y * by + z * ny);
                od[j + 2] = (float)(x * tz + y * bz + z * nz);
                oo[j] = (float)ox, oo[j + 1] = (float)oy, oo[j + 2] = (float)oz;
            }
        }
        Py_END_ALLOW_THREADS
        free(cs);
    }
    release(v, 9);
    Py_RETURN_NONE;
fail:
    release(v, 9);
    return NULL;
}

/* The recursion's coefficients for order n into C: diag[m] = sqrt((2m + 1) / 2m), sub[m] =
 * sqrt(2m + 3), and per (l, m) a, b; (n + 1)^2 * 2 + 2 (n + 1) doubles. */
static void
sh_coefficients(int n, double *C)
{
    const int w = n + 1;
    double *diag = C, *sub = C + w, *A = C + 2 * w, *B = A + w * w;
    for (int m = 0; m <= n; m++) {
        diag[m] = m ? sqrt((2.0 * m + 1) / (2.0 * m)) : 0.0;
        sub[m] = sqrt(2.0 * m + 3);
        for (int l = m + 2; l <= n; l++) {
            A[l * w + m] = sqrt((4.0 * l * l - 1) / ((double)l * l - (double)m * m));
            B[l * w + m] = sqrt(((double)(l - 1) * (l - 1) - (double)m * m) / (4.0 * (l - 1) * (l - 1) - 1));
        }
    }
}

/* SH lanes: occluded directions are summed into the transfer LANES at a time, each (l, m)
 * step of the Legendre recursion one vector operation over the lanes (GCC's vector
 * extension: float32 lanes, the sums per lane kept until the receiver is done, then added in
 * float64). */
#define LANES 8
typedef float lanes_t __attribute__((vector_size(4 * LANES), aligned(4 * LANES)));

/* Adds lane j's real SH basis of stages.envmap.sh to order n at the unit direction (x, y, z)[j]
 * to acc[c][j]: P̄_lm(cos θ), cos θ = y, by the orthonormal Legendre recursion (coefficients C
 * from sh_coefficients) started at P̄_00 = p00[j] (1 / sqrt(4 pi) for a direction; 0 pads a
 * lane, which then adds nothing: the recursion is linear in P̄_00), then Y_l0 = P̄_l0,
 * Y_l,±m = √2 P̄_lm {cos, sin}(m φ), φ = atan2(x, z), the multiples of φ by the angle-addition
 * recurrence. */
CLONES static void
sh_lanes(const float *x, const float *y, const float *z, const float *p00, int n, const double *C, lanes_t *acc)
{
    const int w = n + 1;
    const double *diag = C, *sub = C + w, *A = C + 2 * w, *B = A + w * w;
    lanes_t ct, st, c1, s1, pmm;
    for (int j = 0; j < LANES; j++) {
        const float c = y[j] < -1.0f ? -1.0f : (y[j] > 1.0f ? 1.0f : y[j]);
        ct[j] = c, st[j] = sqrtf(x[j] * x[j] + z[j] * z[j]), pmm[j] = p00[j];
    }
    /* sin θ = |(x, z)| for a unit direction; atan2(0, 0) = 0 */
    for (int j = 0; j < LANES; j++) {
        const float inv = st[j] > 0.0f ? 1.0f / st[j] : 0.0f;
        c1[j] = st[j] > 0.0f ? z[j] * inv : 1.0f, s1[j] = x[j] * inv;
    }
    const lanes_t zero = {0};
    lanes_t cm = zero + 1.0f, sm = zero;
    for (int m = 0; m <= n; m++) {
        lanes_t rc = cm, rs = sm;
        if (m) {
            const lanes_t c = cm * c1 - sm * s1, sn = sm * c1 + cm * s1;
            cm = c, sm = sn;
            pmm *= (float)diag[m] * st;
            rc = 1.41421356237309515f * c, rs = 1.41421356237309515f * sn;
        }
        /* l = m, then m + 1, then the recursion in l */
        lanes_t p1 = pmm, p2 = pmm;
        for (int l = m; l <= n; l++) {
            if (l == m + 1)
                p1 = (float)sub[m] * ct * pmm;
            else if (l > m + 1) {
                const lanes_t p = (float)A[l * w + m] * (ct * p1 - (float)B[l * w + m] * p2);
                p2 = p1, p1 = p;
            }
            if (m == 0)
                acc[l * l + l] += p1;
            else
                acc[l * l + l + m] += p1 * rc, acc[l * l + l - m] += p1 * rs;
        }
    }
}

PyDoc_STRVAR(accumulate_doc,
"accumulate(hit, D, N, K, order, out_vis, out_bent, out_t, i0, i1)\n\n"
"stages.kernels.rays.accumulate for receivers i0..i1: from Embree's hit (m K,) int32 (-1: the\n"
"ray is free) and the rays' directions D (m K, 3) float32, the visible fraction, the bent\n"
"normal (the hemisphere's expectation (2/3) K N less the occluded rays, normalised; N where\n"
"nothing is free) and the occluded transfer (pi / K) sum over occluded rays of Y_j(D) to SH\n"
"order ``order`` (out_t (m, nc), nc = 0 for none). N (m, 3) float64; outputs float32.");

static PyObject *
accumulate(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[6] = {{0}};
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "accumulate takes 10 arguments");
        return NULL;
    }
    const Py_ssize_t K = PyLong_AsSsize_t(args[3]), order = PyLong_AsSsize_t(args[4]);
    const Py_ssize_t i0 = PyLong_AsSsize_t(args[8]), i1 = PyLong_AsSsize_t(args[9]);
    if (PyErr_Occurred())
        return NULL;
    if (arg(args[0], &v[0], 0, 4, "i", "hit") || arg(args[1], &v[1], 0, 4, "f", "D") ||
        arg(args[2], &v[2], 0, 8, "d", "N") || arg(args[5], &v[3], 1, 4, "f", "out_vis") ||
        arg(args[6], &v[4], 1, 4, "f", "out_bent") || arg(args[7], &v[5], 1, 4, "f", "out_t"))
        goto fail;
    {
        const Py_ssize_t m = count(&v[3]), nc = m ? count(&v[5]) / m : 0;
        if (K < 1 || order < 0 || order > 64 || count(&v[0]) != m * K || count(&v[1]) != 3 * m * K ||
            count(&v[2]) != 3 * m || count(&v[4]) != 3 * m || count(&v[5]) != m * nc ||
            (nc && nc != (order + 1) * (order + 1)) || i0 < 0 || i1 > m || i0 > i1) {
            PyErr_SetString(PyExc_ValueError, "accumulate: inconsistent sizes");
            goto fail;
        }
        const int32_t *hit = v[0].buf;
        const float *D = v[1].buf;
        const double *N = v[2].buf;
        float *vis = v[3].buf, *bent = v[4].buf, *T = v[5].buf;
        const size_t w2 = (size_t)(order + 1) * (order + 1);
        double *C = malloc((2 * w2 + 2 * (size_t)(order + 1)) * sizeof(double)); /* sh_coefficients */
        lanes_t *lacc = NULL;
        float lx[4 * LANES]; /* the lanes' x, y, z and P00 */
        void *lacc_mem = nc ? malloc(sizeof(lanes_t) * ((size_t)nc + 1)) : NULL;
        if (!C || (nc && !lacc_mem)) {
            free(C), free(lacc_mem);
            PyErr_NoMemory();
            goto fail;
        }
        sh_coefficients((int)order, C);
        if (lacc_mem) /* the lanes' sums aligned to their vector size */
            lacc = (lanes_t *)(((uintptr_t)lacc_mem + sizeof(lanes_t) - 1) & ~(uintptr_t)(sizeof(lanes_t) - 1));
        const float y00 = (float)(1.0 / sqrt(4.0 * PI));
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = i0; i < i1; i++) {
            Py_ssize_t free_rays = 0;
            double bx = (2.0 / 3.0) * K * N[3 * i], by = (2.0 / 3.0) * K * N[3 * i + 1];
            double bz = (2.0 / 3.0) * K * N[3 * i + 2];
            int lanes = 0;
            if (nc)
                memset(lacc, 0, sizeof(lanes_t) * (size_t)nc);
            for (Py_ssize_t k = 0; k < K; k++) { /* branch-free but for a full set of lanes */
                const Py_ssize_t j = i * K + k;
                const int occ = hit[j] != -1;
                const float dx = D[3 * j], dy = D[3 * j + 1], dz = D[3 * j + 2], f = (float)occ;
                free_rays += !occ;
                bx -= f * dx, by -= f * dy, bz -= f * dz;
                if (nc) {
                    lx[lanes] = dx, lx[LANES + lanes] = dy, lx[2 * LANES + lanes] = dz, lx[3 * LANES + lanes] = y00;
                    lanes += occ;
                    if (lanes == LANES) {
                        sh_lanes(lx, lx + LANES, lx + 2 * LANES, lx + 3 * LANES, (int)order, C, lacc);
                        lanes = 0;
                    }
                }
            }
            if (lanes) { /* the last lanes padded with p00 = 0: they add nothing */
                for (int q = lanes; q < LANES; q++)
                    lx[q] = 0.0f, lx[LANES + q] = 1.0f, lx[2 * LANES + q] = 0.0f, lx[3 * LANES + q] = 0.0f;
                sh_lanes(lx, lx + LANES, lx + 2 * LANES, lx + 3 * LANES, (int)order, C, lacc);
            }
            vis[i] = (float)((double)free_rays / (double)K);
            const double len = sqrt(bx * bx + by * by + bz * bz);
            if (len > 0 && free_rays > 0)
                bent[3 * i] = (float)(bx / len), bent[3 * i + 1] = (float)(by / len), bent[3 * i + 2] = (float)(bz / len);
            else
                bent[3 * i] = (float)N[3 * i], bent[3 * i + 1] = (float)N[3 * i + 1], bent[3 * i + 2] = (float)N[3 * i + 2];
            for (Py_ssize_t c = 0; c < nc; c++) {
                double sum = 0.0;
                for (int q = 0; q < LANES; q++)
                    sum += lacc[c][q];
                T[i * nc + c] = (float)(sum * (PI / (double)K));
            }
        }
        Py_END_ALLOW_THREADS
        free(lacc_mem), free(C);
    }
    release(v, 6);
    Py_RETURN_NONE;
fail:
    release(v, 6);
    return NULL;
}

/* ---------------------------------------------------------------- bounces */

typedef struct { int32_t col; float w; } Entry;

PyDoc_STRVAR(gather_rows_doc,
"gather_rows(prim, u, v, D, K, tri_corners, tri_normal, tri_level, tri_sub, corner_ok, corner_element,\n"
"            n_corners, cols, weights, nnz, back, n_elements, ray_mask, i0, i1)\n\n"
"stages.lighting.bounce.gather_rows for receivers i0..i1 of a batch of m receivers' K rays each\n"
"(receiver-major): every ray that hit a triangle's front (D . tri_normal < 0) adds its\n"
"barycentrics (1 - u - v, u, v) / K to the triangle's three corners; receiver i's distinct\n"
"columns (the corners' elements < n_elements), in first-hit order, go to cols[i, :nnz[i]] (int32)\n"
"with their summed weights (float32), each\n"
"row of width 3 K; back[i] counts its rays that hit a back face. prim (m K,) int32 (-1: sky),\n"
"u, v (m K,) float32, D (m K, 3) float32, tri_corners (F, 3) int64 < n_corners, tri_normal\n"
"(F, 3) float32. A triangle of tri_level k > 1 (int32 (F,)) is read from its grid of bounce sources\n"
"instead (stages.lighting.refine): the sub-triangle the hit lands in, whose three corners start at\n"
"tri_sub[t] + 3 s (int64 (F,)), with the hit's barycentrics within it. A corner whose corner_ok (uint8\n"
"(n_corners,)) is 0 (buried inside geometry) gets no weight: the hit reads its other corners, or nothing;\n"
"so does corner j of ray k's hit where bit j of ray_mask[k] (uint8 (m K,), or None: all set) is 0.\n"
"The columns written are the corners' receiver elements, corner_element (int64 (n_corners,)).\n"
"ValueError for a triangle or corner index out of range.");

/* The corners a hit on triangle p at barycentrics (U, V) reads and their weights: the
   triangle's own corners, or for a triangle of grid level lv[p] > 1 (stages.lighting.refine)
   the sub-triangle of its grid of bounce sources the hit lands in, whose corners start at
   ts[p] + 3 s, with the hit's barycentrics within it. 1: a refined triangle without a grid. */
static inline int
hit_corners(int32_t p, float U, float V, const int64_t *tc, const int32_t *lv, const int64_t *ts, int64_t c[3],
            float w[3])
{
    float w0 = 1.0f - U - V, w1 = U, w2 = V;
    c[0] = tc[3 * (Py_ssize_t)p], c[1] = tc[3 * (Py_ssize_t)p + 1], c[2] = tc[3 * (Py_ssize_t)p + 2];
    const int32_t L = lv[p];
    if (L > 1) {
        const float a = U * (float)L, b = V * (float)L;
        int i = (int)floorf(a), j = (int)floorf(b);
        if (j < 0) j = 0;
        if (j > L - 1) j = L - 1;
        if (i < 0) i = 0;
        if (i > L - 1 - j) i = L - 1 - j;
        const float fa = a - (float)i, fb = b - (float)j;
        const int up = fa + fb > 1.0f && i + j <= L - 2;
        const int64_t s = 2 * (int64_t)j * L - (int64_t)j * j + 2 * (int64_t)i + up;
        if (up) { w0 = fa + fb - 1.0f; w1 = 1.0f - fa; w2 = 1.0f - fb; }
        else { w0 = 1.0f - fa - fb; w1 = fa; w2 = fb; }
        w0 = w0 < 0 ? 0 : w0; w1 = w1 < 0 ? 0 : w1; w2 = w2 < 0 ? 0 : w2;
        const float sum = w0 + w1 + w2;
        if (sum > 0) { w0 /= sum; w1 /= sum; w2 /= sum; }
        if (ts[p] < 0) return 1;
        c[0] = ts[p] + 3 * s; c[1] = c[0] + 1; c[2] = c[0] + 2;
    }
    w[0] = w0, w[1] = w1, w[2] = w2;
    return 0;
}

static int
gather_loop(const int32_t *prim, const float *U, const float *V, const float *D, Py_ssize_t K,
            const int64_t *tc, const float *tn, const int32_t *lv, const int64_t *ts, const uint8_t *ok,
            const int64_t *ce, int64_t n_elements, Py_ssize_t F, int64_t n_corners, int32_t *cols, float *wts,
            int32_t *nnz, int32_t *back, const uint8_t *mask, Py_ssize_t i0, Py_ssize_t i1)
{
    const Py_ssize_t width = 3 * K;
    Entry *buf = malloc(sizeof(Entry) * (size_t)(width > 0 ? width : 1));
    int32_t *slot = malloc(sizeof(int32_t) * (size_t)(n_elements > 0 ? n_elements : 1)); /* column -> its entry */
    if (!buf || !slot) {
        free(buf);
        free(slot);
        return -2;
    }
    for (int64_t j = 0; j < n_elements; j++)
        slot[j] = -1;
    const float inv = 1.0f / (float)K;
    int bad = 0;
    for (Py_ssize_t i = i0; i < i1 && !bad; i++) {
        Py_ssize_t n = 0;
        int32_t nb = 0;
        for (Py_ssize_t k = i * K; k < (i + 1) * K; k++) {
            const int32_t p = prim[k];
            if (p < 0)
                continue;
            if ((Py_ssize_t)p >= F) { bad = 1; break; }
            const float *d = D + 3 * k, *nn = tn + 3 * (Py_ssize_t)p;
            if (d[0] * nn[0] + d[1] * nn[1] + d[2] * nn[2] > 0.0f) { nb++; continue; }
            float w[3];
            int64_t c[3];
            if (hit_corners(p, U[k], V[k], tc, lv, ts, c, w)) { bad = 1; break; }
            float w0 = w[0], w1 = w[1], w2 = w[2];
            for (int j = 0; j < 3; j++)
                if (c[j] < 0 || c[j] >= n_corners) bad = 1;
            if (bad) break;
            /* corners buried inside geometry hold no light: the hit reads the others */
            w0 = ok[c[0]] ? w0 : 0.0f; w1 = ok[c[1]] ? w1 : 0.0f; w2 = ok[c[2]] ? w2 : 0.0f;
            if (mask) { /* near a contact: the corners the ray's origin cannot see read nothing */
                const uint8_t b = mask[k];
                w0 = b & 1 ? w0 : 0.0f; w1 = b & 2 ? w1 : 0.0f; w2 = b & 4 ? w2 : 0.0f;
            }
            const float wsum = w0 + w1 + w2;
            if (!(wsum > 0.0f))
                continue;
            w0 /= wsum; w1 /= wsum; w2 /= wsum;
            /* columns are the corners' receiver elements: neighbouring triangles share them */
            const int64_t e0 = ce[c[0]], e1 = ce[c[1]], e2 = ce[c[2]];
            if (e0 < 0 || e0 >= n_elements || e1 < 0 || e1 >= n_elements || e2 < 0 || e2 >= n_elements) { bad = 1; break; }
            buf[n].col = (int32_t)e0; buf[n++].w = w0 * inv;
            buf[n].col = (int32_t)e1; buf[n++].w = w1 * inv;
            buf[n].col = (int32_t)e2; buf[n++].w = w2 * inv;
        }
        if (bad) break;
        /* duplicates summed through a column -> slot table (linear, no sort; columns in
           first-hit order: CSR products do not need them ascending) */
        int32_t *oc = cols + i * width;
        float *ow = wts + i * width;
        Py_ssize_t m = 0;
        for (Py_ssize_t j = 0; j < n; j++) {
            const int32_t c = buf[j].col;
            if (slot[c] >= 0)
                ow[slot[c]] += buf[j].w;
            else { slot[c] = (int32_t)m; oc[m] = c; ow[m] = buf[j].w; m++; }
        }
        for (Py_ssize_t j = 0; j < m; j++)
            slot[oc[j]] = -1;
        nnz[i] = (int32_t)m;
        back[i] = nb;
    }
    free(buf);
    free(slot);
    return bad;
}

PyDoc_STRVAR(contact_rays_doc,
"contact_rays(prim, u, v, t, tri_corners, tri_level, tri_sub, corner_ok, tri_spacing, rays, corners,\n"
"             weights) -> n\n\n"
"The rays of a batch that hit near a contact: closer (t, float32 (m,)) than the spacing of the hit\n"
"triangle's grid of bounce sources (tri_spacing, float32 (F,)), in a (sub-)triangle with a corner\n"
"buried inside geometry (corner_ok 0), as gather_rows reads it. Their indices go to rays (int64\n"
"(m,)), the three corners they read to corners (int64 (m, 3)) and those corners' barycentric\n"
"weights to weights (float32 (m, 3)); returns how many.");

static PyObject *
contact_rays(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[12] = {{0}};
    if (nargs != 12) {
        PyErr_SetString(PyExc_TypeError, "contact_rays takes 12 arguments");
        return NULL;
    }
    if (arg(args[0], &v[0], 0, 4, "i", "prim") || arg(args[1], &v[1], 0, 4, "f", "u") ||
        arg(args[2], &v[2], 0, 4, "f", "v") || arg(args[3], &v[3], 0, 4, "f", "t") ||
        arg(args[4], &v[4], 0, 8, "lq", "tri_corners") || arg(args[5], &v[5], 0, 4, "i", "tri_level") ||
        arg(args[6], &v[6], 0, 8, "lq", "tri_sub") || arg(args[7], &v[7], 0, 1, "B?", "corner_ok") ||
        arg(args[8], &v[8], 0, 4, "f", "tri_spacing") || arg(args[9], &v[9], 1, 8, "lq", "rays") ||
        arg(args[10], &v[10], 1, 8, "lq", "corners") || arg(args[11], &v[11], 1, 4, "f", "weights"))
        goto fail;
    Py_ssize_t found = 0;
    {
        const Py_ssize_t m = count(&v[0]), F = count(&v[5]), C = count(&v[7]);
        if (count(&v[1]) != m || count(&v[2]) != m || count(&v[3]) != m || count(&v[4]) != 3 * F ||
            count(&v[6]) != F || count(&v[8]) != F || count(&v[9]) != m || count(&v[10]) != 3 * m ||
            count(&v[11]) != 3 * m) {
            PyErr_SetString(PyExc_ValueError, "contact_rays: inconsistent sizes");
            goto fail;
        }
        const int32_t *prim = v[0].buf;
        const float *U = v[1].buf, *V = v[2].buf, *T = v[3].buf, *sp = v[8].buf;
        const int64_t *tc = v[4].buf, *ts = v[6].buf;
        const int32_t *lv = v[5].buf;
        const uint8_t *ok = v[7].buf;
        int64_t *out_r = v[9].buf, *out_c = v[10].buf;
        float *out_w = v[11].buf;
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t k = 0; k < m; k++) {
            const int32_t p = prim[k];
            if (p < 0 || !(T[k] < sp[p < F ? p : 0]))
                continue;
            if ((Py_ssize_t)p >= F) { bad = 1; break; }
            int64_t c[3];
            float w[3];
            if (hit_corners(p, U[k], V[k], tc, lv, ts, c, w)) { bad = 1; break; }
            if (c[0] < 0 || c[0] >= C || c[1] < 0 || c[1] >= C || c[2] < 0 || c[2] >= C) { bad = 1; break; }
            if (ok[c[0]] && ok[c[1]] && ok[c[2]])
                continue;
            out_r[found] = k;
            out_c[3 * found] = c[0], out_c[3 * found + 1] = c[1], out_c[3 * found + 2] = c[2];
            out_w[3 * found] = w[0], out_w[3 * found + 1] = w[1], out_w[3 * found + 2] = w[2];
            found++;
        }
        Py_END_ALLOW_THREADS
        if (bad) {
            PyErr_SetString(PyExc_ValueError, "contact_rays: a triangle or corner index out of range");
            goto fail;
        }
    }
    release(v, 12);
    return PyLong_FromSsize_t(found);
fail:
    release(v, 12);
    return NULL;
}

PyDoc_STRVAR(contact_segments_doc,
"contact_segments(rays, corners, O, corner_element, position, normal, lift, seg_O, seg_D, seg_t, zero)\n\n"
"The segments from each contact ray's origin (O[rays], float32 (m, 3)) to the elements of the three\n"
"corners it reads (corners, int64 (n, 3); their elements corner_element, int64), lifted off their\n"
"surface by lift (float64 (R,): the occluders' epsilon at each element) along the element's normal\n"
"(position, normal float64 (R, 3)): unit directions to seg_D and origins to seg_O (float32 (3n, 3)),\n"
"0.999 of their lengths to seg_t (float32 (3n,)), and zero (uint8 (3n,)) 1 where a length is below\n"
"1e-12 (the corner is the origin's own element, seen). Computed in double as numpy would.");

static PyObject *
contact_segments(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[11] = {{0}};
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "contact_segments takes 11 arguments");
        return NULL;
    }
    if (arg(args[0], &v[0], 0, 8, "lq", "rays") || arg(args[1], &v[1], 0, 8, "lq", "corners") ||
        arg(args[2], &v[2], 0, 4, "f", "O") || arg(args[3], &v[3], 0, 8, "lq", "corner_element") ||
        arg(args[4], &v[4], 0, 8, "d", "position") || arg(args[5], &v[5], 0, 8, "d", "normal") ||
        arg(args[6], &v[10], 0, 8, "d", "lift") ||
        arg(args[7], &v[6], 1, 4, "f", "seg_O") || arg(args[8], &v[7], 1, 4, "f", "seg_D") ||
        arg(args[9], &v[8], 1, 4, "f", "seg_t") || arg(args[10], &v[9], 1, 1, "B?", "zero"))
        goto fail;
    {
        const Py_ssize_t n = count(&v[0]), m = count(&v[2]) / 3, C = count(&v[3]), R = count(&v[4]) / 3;
        if (count(&v[1]) != 3 * n || count(&v[2]) != 3 * m || count(&v[5]) != 3 * R || count(&v[10]) != R ||
            count(&v[6]) != 9 * n || count(&v[7]) != 9 * n || count(&v[8]) != 3 * n || count(&v[9]) != 3 * n) {
            PyErr_SetString(PyExc_ValueError, "contact_segments: inconsistent sizes");
            goto fail;
        }
        const int64_t *rk = v[0].buf, *rc = v[1].buf, *ce = v[3].buf;
        const float *O = v[2].buf;
        const double *pos = v[4].buf, *nrm = v[5].buf, *lift = v[10].buf;
        float *sO = v[6].buf, *sD = v[7].buf, *st = v[8].buf;
        uint8_t *zero = v[9].buf;
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n && !bad; i++) {
            const int64_t k = rk[i];
            if (k < 0 || k >= m) { bad = 1; break; }
            const double o[3] = {O[3 * k], O[3 * k + 1], O[3 * k + 2]};
            for (int j = 0; j < 3; j++) {
                const int64_t c = rc[3 * i + j];
                if (c < 0 || c >= C || ce[c] < 0 || ce[c] >= R) { bad = 1; break; }
                const double *p = pos + 3 * ce[c], *q = nrm + 3 * ce[c], eps = lift[ce[c]];
                double d[3];
                for (int a = 0; a < 3; a++)
                    d[a] = (p[a] + eps * q[a]) - o[a];
                const double len = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
                const double inv = len > 1e-30 ? len : 1e-30;
                const Py_ssize_t s = 3 * i + j;
                for (int a = 0; a < 3; a++)
                    sO[3 * s + a] = (float)o[a], sD[3 * s + a] = (float)(d[a] / inv);
                st[s] = (float)(len * 0.999);
                zero[s] = len < 1e-12;
            }
        }
        Py_END_ALLOW_THREADS
        if (bad) {
            PyErr_SetString(PyExc_ValueError, "contact_segments: a ray, corner or element index out of range");
            goto fail;
        }
    }
    release(v, 11);
    Py_RETURN_NONE;
fail:
    release(v, 11);
    return NULL;
}

PyDoc_STRVAR(contact_finish_doc,
"contact_finish(hit, zero, rays, corners, weights, corner_ok, O, D, t, prim, tri_normal, mask,\n"
"               out_ray, out_pos, out_normal, out_corners, out_weights) -> kept\n\n"
"From the traced contact_segments (hit int32 (3n,): -1 where free; zero uint8 (3n,)): mask (uint8\n"
"(m,)) 7 (every corner) for the batch's rays, the seen corners' bits (bit j: corner j) for the n\n"
"contact rays; and the contact rays that read a front face (D . tri_normal[prim] <= 0) with some\n"
"weight left (the barycentric weights of the seen, unburied corners), compacted: the ray's index\n"
"(int32), its hit point O + t D and its triangle's normal (float32 (n, 3)), its corners (int64) and\n"
"their weights normalised to sum 1 (float32). float32 arithmetic as numpy's; returns how many.");

static PyObject *
contact_finish(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[17] = {{0}};
    if (nargs != 17) {
        PyErr_SetString(PyExc_TypeError, "contact_finish takes 17 arguments");
        return NULL;
    }
    if (arg(args[0], &v[0], 0, 4, "i", "hit") || arg(args[1], &v[1], 0, 1, "B?", "zero") ||
        arg(args[2], &v[2], 0, 8, "lq", "rays") || arg(args[3], &v[3], 0, 8, "lq", "corners") ||
        arg(args[4], &v[4], 0, 4, "f", "weights") || arg(args[5], &v[5], 0, 1, "B?", "corner_ok") ||
        arg(args[6], &v[6], 0, 4, "f", "O") || arg(args[7], &v[7], 0, 4, "f", "D") ||
        arg(args[8], &v[8], 0, 4, "f", "t") || arg(args[9], &v[9], 0, 4, "i", "prim") ||
        arg(args[10], &v[10], 0, 4, "f", "tri_normal") || arg(args[11], &v[11], 1, 1, "B", "mask") ||
        arg(args[12], &v[12], 1, 4, "i", "out_ray") || arg(args[13], &v[13], 1, 4, "f", "out_pos") ||
        arg(args[14], &v[14], 1, 4, "f", "out_normal") || arg(args[15], &v[15], 1, 8, "lq", "out_corners") ||
        arg(args[16], &v[16], 1, 4, "f", "out_weights"))
        goto fail;
    Py_ssize_t kept = 0;
    {
        const Py_ssize_t n = count(&v[2]), m = count(&v[8]), C = count(&v[5]), F = count(&v[10]) / 3;
        if (count(&v[0]) != 3 * n || count(&v[1]) != 3 * n || count(&v[3]) != 3 * n || count(&v[4]) != 3 * n ||
            count(&v[6]) != 3 * m || count(&v[7]) != 3 * m || count(&v[9]) != m || count(&v[11]) != m ||
            count(&v[12]) < n || count(&v[13]) < 3 * n || count(&v[14]) < 3 * n || count(&v[15]) < 3 * n ||
            count(&v[16]) < 3 * n) {
            PyErr_SetString(PyExc_ValueError, "contact_finish: inconsistent sizes");
            goto fail;
        }
        const int32_t *hit = v[0].buf, *prim = v[9].buf;
        const uint8_t *zero = v[1].buf, *ok = v[5].buf;
        const int64_t *rk = v[2].buf, *rc = v[3].buf;
        const float *bw = v[4].buf, *O = v[6].buf, *D = v[7].buf, *T = v[8].buf, *tn = v[10].buf;
        uint8_t *mask = v[11].buf;
        int32_t *o_k = v[12].buf;
        float *o_p = v[13].buf, *o_n = v[14].buf, *o_w = v[16].buf;
        int64_t *o_c = v[15].buf;
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        memset(mask, 7, (size_t)m);
        for (Py_ssize_t i = 0; i < n; i++) {
            const int64_t k = rk[i];
            if (k < 0 || k >= m || prim[k] < 0 || prim[k] >= F) { bad = 1; break; }
            uint8_t bits = 0;
            float w[3];
            for (int j = 0; j < 3; j++) {
                const int64_t c = rc[3 * i + j];
                if (c < 0 || c >= C) { bad = 1; break; }
                const int seen = hit[3 * i + j] == -1 || zero[3 * i + j];
                bits |= (uint8_t)(seen << j);
                w[j] = (seen && ok[c]) ? bw[3 * i + j] : 0.0f;
            }
            if (bad)
                break;
            mask[k] = bits;
            const float *d = D + 3 * k, *q = tn + 3 * (Py_ssize_t)prim[k];
            const float dot = d[0] * q[0] + d[1] * q[1] + d[2] * q[2];
            const float sum = w[0] + w[1] + w[2];
            if (!(dot <= 0.0f) || !(sum > 0.0f))
                continue;
            o_k[kept] = (int32_t)k;
            for (int a = 0; a < 3; a++) {
                o_p[3 * kept + a] = O[3 * k + a] + T[k] * d[a];
                o_n[3 * kept + a] = q[a];
                o_c[3 * kept + a] = rc[3 * i + a];
                o_w[3 * kept + a] = w[a] / sum;
            }
            kept++;
        }
        Py_END_ALLOW_THREADS
        if (bad) {
            PyErr_SetString(PyExc_ValueError, "contact_finish: a ray, triangle or corner index out of range");
            goto fail;
        }
    }
    release(v, 17);
    return PyLong_FromSsize_t(kept);
fail:
    release(v, 17);
    return NULL;
}

static PyObject *
gather_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[15] = {{0}};
    if (nargs != 20) {
        PyErr_SetString(PyExc_TypeError, "gather_rows takes 20 arguments");
        return NULL;
    }
    const Py_ssize_t K = PyLong_AsSsize_t(args[4]), i0 = PyLong_AsSsize_t(args[18]), i1 = PyLong_AsSsize_t(args[19]);
    const long long n_corners = PyLong_AsLongLong(args[11]), n_el = PyLong_AsLongLong(args[16]);
    if (PyErr_Occurred())
        return NULL;
    if (arg(args[0], &v[0], 0, 4, "i", "prim") || arg(args[1], &v[1], 0, 4, "f", "u") ||
        arg(args[2], &v[2], 0, 4, "f", "v") || arg(args[3], &v[3], 0, 4, "f", "D") ||
        arg(args[5], &v[4], 0, 8, "lq", "tri_corners") || arg(args[6], &v[5], 0, 4, "f", "tri_normal") ||
        arg(args[12], &v[6], 1, 4, "i", "cols") || arg(args[13], &v[7], 1, 4, "f", "weights") ||
        arg(args[14], &v[8], 1, 4, "i", "nnz") || arg(args[15], &v[9], 1, 4, "i", "back") ||
        arg(args[7], &v[10], 0, 4, "i", "tri_level") || arg(args[8], &v[11], 0, 8, "lq", "tri_sub") ||
        arg(args[9], &v[12], 0, 1, "B?", "corner_ok") || arg(args[10], &v[13], 0, 8, "lq", "corner_element") ||
        (args[17] != Py_None && arg(args[17], &v[14], 0, 1, "B?", "ray_mask")))
        goto fail;
    {
        const Py_ssize_t rays = count(&v[0]), F = count(&v[4]) / 3, m = K > 0 ? rays / K : 0;
        if (K < 1 || rays != m * K || count(&v[1]) != rays || count(&v[2]) != rays || count(&v[3]) != 3 * rays ||
            count(&v[4]) != 3 * F || count(&v[5]) != 3 * F || count(&v[6]) != m * 3 * K ||
            count(&v[7]) != m * 3 * K || count(&v[8]) != m || count(&v[9]) != m || count(&v[10]) != F ||
            count(&v[11]) != F || count(&v[12]) != n_corners || count(&v[13]) != n_corners || (v[14].obj && count(&v[14]) != rays) ||
            i0 < 0 || i1 > m ||
            i0 > i1 ||
            n_corners < 0 || n_corners > INT32_MAX || n_el < 0 || n_el > INT32_MAX) {
            PyErr_SetString(PyExc_ValueError, "gather_rows: inconsistent sizes");
            goto fail;
        }
        int bad;
        const int64_t n_elements = n_el;
        Py_BEGIN_ALLOW_THREADS
        bad = gather_loop(v[0].buf, v[1].buf, v[2].buf, v[3].buf, K, v[4].buf, v[5].buf, v[10].buf, v[11].buf,
                          v[12].buf, v[13].buf, n_elements, F, (int64_t)n_corners, v[6].buf, v[7].buf, v[8].buf,
                          v[9].buf, v[14].obj ? v[14].buf : NULL, i0, i1);
        Py_END_ALLOW_THREADS
        if (bad == -2) { PyErr_NoMemory(); goto fail; }
        if (bad) {
            PyErr_SetString(PyExc_ValueError, "gather_rows: a triangle or corner index out of range");
            goto fail;
        }
    }
    release(v, 15);
    Py_RETURN_NONE;
fail:
    release(v, 15);
    return NULL;
}

PyDoc_STRVAR(csr_apply_doc,
"csr_apply(indptr, indices, data, X, out, r0, r1)\n\n"
"out[r] = sum_j data[j] X[indices[j]] for rows r0..r1 of a CSR matrix (indptr (R + 1,) int64,\n"
"indices int32, data float32) and X (C, 3) float64 into out (R, 3) float64. ValueError for an\n"
"index outside X or a decreasing indptr.");

static PyObject *
csr_apply(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[5] = {{0}};
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "csr_apply takes 7 arguments");
        return NULL;
    }
    const Py_ssize_t r0 = PyLong_AsSsize_t(args[5]), r1 = PyLong_AsSsize_t(args[6]);
    if (PyErr_Occurred())
        return NULL;
    if (arg(args[0], &v[0], 0, 8, "lq", "indptr") || arg(args[1], &v[1], 0, 4, "i", "indices") ||
        arg(args[2], &v[2], 0, 4, "f", "data") || arg(args[3], &v[3], 0, 8, "d", "X") ||
        arg(args[4], &v[4], 1, 8, "d", "out"))
        goto fail;
    {
        const Py_ssize_t R = count(&v[0]) - 1, nnz = count(&v[1]), C = count(&v[3]) / 3;
        const int64_t *ip = v[0].buf;
        const int32_t *ix = v[1].buf;
        const float *dv = v[2].buf;
        const double *X = v[3].buf;
        double *out = v[4].buf;
        if (R < 0 || count(&v[2]) != nnz || count(&v[3]) != 3 * C || count(&v[4]) != 3 * R || r0 < 0 || r1 > R ||
            r0 > r1 || ip[0] < 0 || ip[R] > nnz) {
            PyErr_SetString(PyExc_ValueError, "csr_apply: inconsistent sizes");
            goto fail;
        }
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t r = r0; r < r1 && !bad; r++) {
            double a = 0, b = 0, c = 0;
            if (ip[r + 1] < ip[r]) { bad = 1; break; }
            for (int64_t j = ip[r]; j < ip[r + 1]; j++) {
                const int32_t col = ix[j];
                if (col < 0 || (Py_ssize_t)col >= C) { bad = 1; break; }
                const double w = (double)dv[j], *x = X + 3 * (Py_ssize_t)col;
                a += w * x[0]; b += w * x[1]; c += w * x[2];
            }
            out[3 * r] = a; out[3 * r + 1] = b; out[3 * r + 2] = c;
        }
        Py_END_ALLOW_THREADS
        if (bad) {
            PyErr_SetString(PyExc_ValueError, "csr_apply: a column index outside X, or a decreasing indptr");
            goto fail;
        }
    }
    release(v, 5);
    Py_RETURN_NONE;
fail:
    release(v, 5);
    return NULL;
}

PyDoc_STRVAR(back_hits_doc,
"back_hits(prim, D, tri_normal, K, out, i0, i1)\n\n"
"For receivers i0..i1 of a batch of m receivers' K rays each (receiver-major): how many of\n"
"receiver i's rays hit a triangle's back (D . tri_normal > 0) into out[i] (int32 (m,)). prim\n"
"(m K,) int32 (-1: sky), D (m K, 3) float32, tri_normal (F, 3) float32. ValueError for a\n"
"triangle index out of range.");

static PyObject *
back_hits(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[4] = {{0}};
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "back_hits takes 7 arguments");
        return NULL;
    }
    const Py_ssize_t K = PyLong_AsSsize_t(args[3]), i0 = PyLong_AsSsize_t(args[5]), i1 = PyLong_AsSsize_t(args[6]);
    if (PyErr_Occurred())
        return NULL;
    if (arg(args[0], &v[0], 0, 4, "i", "prim") || arg(args[1], &v[1], 0, 4, "f", "D") ||
        arg(args[2], &v[2], 0, 4, "f", "tri_normal") || arg(args[4], &v[3], 1, 4, "i", "out"))
        goto fail;
    {
        const Py_ssize_t m = count(&v[3]), F = count(&v[2]) / 3;
        if (K < 1 || count(&v[0]) != m * K || count(&v[1]) != 3 * m * K || count(&v[2]) != 3 * F || i0 < 0 ||
            i1 > m || i0 > i1) {
            PyErr_SetString(PyExc_ValueError, "back_hits: inconsistent sizes");
            goto fail;
        }
        const int32_t *prim = v[0].buf;
        const float *D = v[1].buf, *tn = v[2].buf;
        int32_t *out = v[3].buf;
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = i0; i < i1 && !bad; i++) {
            int32_t nb = 0;
            for (Py_ssize_t k = i * K; k < (i + 1) * K; k++) {
                const int32_t p = prim[k];
                if (p < 0)
                    continue;
                if ((Py_ssize_t)p >= F) { bad = 1; break; }
                const float *d = D + 3 * k, *n = tn + 3 * (Py_ssize_t)p;
                nb += d[0] * n[0] + d[1] * n[1] + d[2] * n[2] > 0.0f;
            }
            out[i] = nb;
        }
        Py_END_ALLOW_THREADS
        if (bad) {
            PyErr_SetString(PyExc_ValueError, "back_hits: a triangle index is out of range");
            goto fail;
        }
    }
    release(v, 4);
    Py_RETURN_NONE;
fail:
    release(v, 4);
    return NULL;
}

PyDoc_STRVAR(tri_frames_doc,
"tri_frames(verts, tris, tri_corners, corner_element, normals, tri_level, out_normal, out_spacing, i0, i1)\n\n"
"For occluder triangles i0..i1: the unit normal (out_normal, float32 (F, 3)) of triangle f of\n"
"verts (float32 (V, 3)) and tris (int32 (F, 3)), turned to the side the shading normals\n"
"(normals, float64 (R, 3)) of its corners' elements (corner_element[tri_corners[f]]) point\n"
"to, and its longest edge over its grid level (tri_level, int32 (F,), at least 1) into\n"
"out_spacing (float32 (F,)); computed in double. ValueError for an index out of range.");

static PyObject *
tri_frames(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[8] = {{0}};
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "tri_frames takes 10 arguments");
        return NULL;
    }
    const Py_ssize_t i0 = PyLong_AsSsize_t(args[8]), i1 = PyLong_AsSsize_t(args[9]);
    if (PyErr_Occurred())
        return NULL;
    if (arg(args[0], &v[0], 0, 4, "f", "verts") || arg(args[1], &v[1], 0, 4, "i", "tris") ||
        arg(args[2], &v[2], 0, 8, "lq", "tri_corners") || arg(args[3], &v[3], 0, 8, "lq", "corner_element") ||
        arg(args[4], &v[4], 0, 8, "d", "normals") || arg(args[5], &v[5], 0, 4, "i", "tri_level") ||
        arg(args[6], &v[6], 1, 4, "f", "out_normal") || arg(args[7], &v[7], 1, 4, "f", "out_spacing"))
        goto fail;
    {
        const Py_ssize_t V = count(&v[0]) / 3, F = count(&v[5]), C = count(&v[3]), R = count(&v[4]) / 3;
        if (count(&v[0]) != 3 * V || count(&v[1]) != 3 * F || count(&v[2]) != 3 * F || count(&v[4]) != 3 * R ||
            count(&v[6]) != 3 * F || count(&v[7]) != F || i0 < 0 || i1 > F || i0 > i1) {
            PyErr_SetString(PyExc_ValueError, "tri_frames: inconsistent sizes");
            goto fail;
        }
        const float *P = v[0].buf;
        const int32_t *T = v[1].buf, *lv = v[5].buf;
        const int64_t *tc = v[2].buf, *ce = v[3].buf;
        const double *N = v[4].buf;
        float *on = v[6].buf, *os = v[7].buf;
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t f = i0; f < i1; f++) {
            double p[3][3], side[3] = {0, 0, 0};
            for (int j = 0; j < 3; j++) {
                const int32_t t = T[3 * f + j];
                const int64_t c = tc[3 * f + j];
                if (t < 0 || t >= V || c < 0 || c >= C || ce[c] < 0 || ce[c] >= R) { bad = 1; break; }
                for (int a = 0; a < 3; a++) {
                    p[j][a] = P[3 * (Py_ssize_t)t + a];
                    side[a] += N[3 * ce[c] + a];
                }
            }
            if (bad)
                break;
            const double a0 = p[1][0] - p[0][0], a1 = p[1][1] - p[0][1], a2 = p[1][2] - p[0][2];
            const double b0 = p[2][0] - p[0][0], b1 = p[2][1] - p[0][1], b2 = p[2][2] - p[0][2];
            double x = a1 * b2 - a2 * b1, y = a2 * b0 - a0 * b2, z = a0 * b1 - a1 * b0;
            const double s = (x * side[0] + y * side[1] + z * side[2] < 0) ? -1.0 : 1.0;
            double len = sqrt(x * x + y * y + z * z);
            len = s / (len > 1e-300 ? len : 1e-300);
            on[3 * f] = (float)(x * len), on[3 * f + 1] = (float)(y * len), on[3 * f + 2] = (float)(z * len);
            double e = 0;
            for (int j = 0; j < 3; j++) {
                const double *q = p[j], *r = p[(j + 1) % 3];
                const double d = (q[0] - r[0]) * (q[0] - r[0]) + (q[1] - r[1]) * (q[1] - r[1]) +
                                 (q[2] - r[2]) * (q[2] - r[2]);
                e = d > e ? d : e;
            }
            os[f] = (float)(sqrt(e) / (lv[f] > 1 ? lv[f] : 1));
        }
        Py_END_ALLOW_THREADS
        if (bad) {
            PyErr_SetString(PyExc_ValueError, "tri_frames: a vertex, corner or element index is out of range");
            goto fail;
        }
    }
    release(v, 8);
    Py_RETURN_NONE;
fail:
    release(v, 8);
    return NULL;
}

PyDoc_STRVAR(element_frames_doc,
"element_frames(points, face_counts, face_indices, emap, inset, pos, count, area)\n\n"
"Per normal element of a polygon mesh (stages.geometry.mesh.element_positions and\n"
"element_geometric_normals): the mean of the corners using it (points float64 (V, 3) at\n"
"face_indices int64 (C,), element emap int64 (C,)) moved inset of the way to the mean\n"
"centroid of its faces (to its first face's first corner where it is that centroid already),\n"
"into pos (float64 (n, 3)); how many corners use it into count (int64 (n,)); the sum over its\n"
"corners of their face's fan cross products (p1 - p0) x (p2 - p0) into area (float64 (n, 3)).\n"
"ValueError for bad sizes or an index out of range.");

static PyObject *
element_frames(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[7] = {{0}};
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "element_frames takes 8 arguments");
        return NULL;
    }
    const double inset = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred())
        return NULL;
    if (arg(args[0], &v[0], 0, 8, "d", "points") || arg(args[1], &v[1], 0, 8, "lq", "face_counts") ||
        arg(args[2], &v[2], 0, 8, "lq", "face_indices") || arg(args[3], &v[3], 0, 8, "lq", "emap") ||
        arg(args[5], &v[4], 1, 8, "d", "pos") || arg(args[6], &v[5], 1, 8, "lq", "count") ||
        arg(args[7], &v[6], 1, 8, "d", "area"))
        goto fail;
    {
        const Py_ssize_t V = count(&v[0]) / 3, F = count(&v[1]), C = count(&v[2]), n = count(&v[5]);
        if (count(&v[0]) != 3 * V || count(&v[3]) != C || count(&v[4]) != 3 * n || count(&v[6]) != 3 * n) {
            PyErr_SetString(PyExc_ValueError, "element_frames: inconsistent sizes");
            goto fail;
        }
        const double *P = v[0].buf;
        const int64_t *fc = v[1].buf, *fi = v[2].buf, *em = v[3].buf;
        double *pos = v[4].buf, *area = v[6].buf;
        int64_t *cnt = v[5].buf;
        double *meanc = calloc(3 * (size_t)n + 1, sizeof(double)), *reach = calloc((size_t)n + 1, sizeof(double));
        int64_t *first = malloc(((size_t)n + 1) * sizeof(int64_t));
        if (!meanc || !reach || !first) {
            free(meanc), free(reach), free(first);
            PyErr_NoMemory();
            goto fail;
        }
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        memset(pos, 0, 3 * (size_t)n * sizeof(double));
        memset(area, 0, 3 * (size_t)n * sizeof(double));
        memset(cnt, 0, (size_t)n * sizeof(int64_t));
        for (Py_ssize_t e = 0; e < n; e++)
            first[e] = -1;
        Py_ssize_t s = 0;
        for (Py_ssize_t f = 0; f < F && !bad; f++) {
            const Py_ssize_t c = (Py_ssize_t)fc[f];
            if (c < 0 || s + c > C) { bad = 1; break; }
            double cen[3] = {0, 0, 0}, a[3] = {0, 0, 0};
            for (Py_ssize_t j = s; j < s + c; j++) {
                if (fi[j] < 0 || fi[j] >= V || em[j] < 0 || em[j] >= n) { bad = 1; break; }
                const double *p = P + 3 * fi[j];
                cen[0] += p[0], cen[1] += p[1], cen[2] += p[2];
            }
            if (bad || c == 0) { s += c; continue; }
            cen[0] /= (double)c, cen[1] /= (double)c, cen[2] /= (double)c;
            const double *p0 = P + 3 * fi[s];
            for (Py_ssize_t j = s + 1; j + 1 < s + c; j++) {
                const double *p1 = P + 3 * fi[j], *p2 = P + 3 * fi[j + 1];
                const double a0 = p1[0] - p0[0], a1 = p1[1] - p0[1], a2 = p1[2] - p0[2];
                const double b0 = p2[0] - p0[0], b1 = p2[1] - p0[1], b2 = p2[2] - p0[2];
                a[0] += a1 * b2 - a2 * b1, a[1] += a2 * b0 - a0 * b2, a[2] += a0 * b1 - a1 * b0;
            }
            for (Py_ssize_t j = s; j < s + c; j++) {
                const int64_t e = em[j];
                const double *p = P + 3 * fi[j];
                cnt[e]++;
                double d2 = 0;
                for (int k = 0; k < 3; k++) {
                    pos[3 * e + k] += p[k], meanc[3 * e + k] += cen[k], area[3 * e + k] += a[k];
                    d2 += (p[k] - cen[k]) * (p[k] - cen[k]);
                }
                const double d = sqrt(d2);
                reach[e] = d > reach[e] ? d : reach[e];
            }
            if (first[em[s]] < 0)
                first[em[s]] = s;
            s += c;
        }
        if (!bad && s != C)
            bad = 1;
        for (Py_ssize_t e = 0; e < n && !bad; e++) {
            const double w = 1.0 / (double)(cnt[e] > 1 ? cnt[e] : 1);
            double *q = pos + 3 * e, *m = meanc + 3 * e;
            double d2 = 0;
            for (int k = 0; k < 3; k++) {
                q[k] *= w, m[k] *= w;
                d2 += (m[k] - q[k]) * (m[k] - q[k]);
            }
            if (inset == 0.0)
                continue;
            const double *t = m;
            if (sqrt(d2) <= 1e-6 * (reach[e] > 1e-300 ? reach[e] : 1e-300) && first[e] >= 0)
                t = P + 3 * fi[first[e]];
            for (int k = 0; k < 3; k++)
                q[k] += inset * (t[k] - q[k]);
        }
        Py_END_ALLOW_THREADS
        free(meanc), free(reach), free(first);
        if (bad) {
            PyErr_SetString(PyExc_ValueError, "element_frames: a face count, point or element index is out of range");
            goto fail;
        }
    }
    release(v, 7);
    Py_RETURN_NONE;
fail:
    release(v, 7);
    return NULL;
}

/* ---------------------------------------------------------------- Embree */

/* Embree 4's own library, the one embreex ships (stages.geometry.rays finds it), called
 * directly: rays made, traced and answered here without embreex's per-call output arrays.
 * Opened with dlopen, so the extension builds without Embree's headers: the few entry points
 * and the ray layout are declared below as Embree 4's rtcore.h defines them. */
#include <dlfcn.h>

#define RTC_INVALID_ID 0xFFFFFFFFu
#define RTC_GEOMETRY_TYPE_TRIANGLE 0
#define RTC_BUFFER_TYPE_INDEX 0
#define RTC_BUFFER_TYPE_VERTEX 1
#define RTC_FORMAT_UINT3 0x5003
#define RTC_FORMAT_FLOAT3 0x9003
#define RTC_SCENE_FLAG_ROBUST (1 << 2)

typedef struct __attribute__((aligned(16))) {
    float org_x, org_y, org_z, tnear, dir_x, dir_y, dir_z, time, tfar;
    unsigned int mask, id, flags;
} ERay;
typedef struct __attribute__((aligned(16))) {
    float Ng_x, Ng_y, Ng_z, u, v;
    unsigned int primID, geomID, instID[1];
    unsigned int spare[12]; /* room for a build with more instance levels or instPrimID */
} EHit;
typedef struct __attribute__((aligned(16))) { ERay ray; EHit hit; } ERayHit;

static struct {
    void *lib;
    void *(*newDevice)(const char *);
    int (*getDeviceError)(void *);
    void *(*newScene)(void *);
    void (*setSceneFlags)(void *, int);
    void (*releaseScene)(void *);
    void *(*newGeometry)(void *, int);
    void *(*setNewGeometryBuffer)(void *, int, unsigned int, int, size_t, size_t);
    void (*commitGeometry)(void *);
    unsigned int (*attachGeometry)(void *, void *);
    void (*releaseGeometry)(void *);
    void (*commitScene)(void *);
    void (*intersect1)(void *, ERayHit *, void *);
    void (*occluded1)(void *, ERay *, void *);
    void *device;
} E;

PyDoc_STRVAR(embree_open_doc,
"embree_open(path)\n\n"
"Opens Embree 4's shared library at path (once per process; later calls return at once) and\n"
"its device. OSError naming what is missing.");

static PyObject *
embree_open(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 1 || !PyUnicode_Check(args[0])) {
        PyErr_SetString(PyExc_TypeError, "embree_open takes a path");
        return NULL;
    }
    if (E.device)
        Py_RETURN_NONE;
    const char *path = PyUnicode_AsUTF8(args[0]);
    if (!path)
        return NULL;
    void *lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        PyErr_Format(PyExc_OSError, "cannot open Embree: %s", dlerror());
        return NULL;
    }
#define SYM(field, name)                                                              \
    if (!(*(void **)&E.field = dlsym(lib, name))) {                                   \
        PyErr_Format(PyExc_OSError, "Embree at %s lacks %s", path, name);             \
        dlclose(lib);                                                                 \
        return NULL;                                                                  \
    }
    SYM(newDevice, "rtcNewDevice") SYM(getDeviceError, "rtcGetDeviceError") SYM(newScene, "rtcNewScene")
    SYM(setSceneFlags, "rtcSetSceneFlags")
    SYM(releaseScene, "rtcReleaseScene") SYM(newGeometry, "rtcNewGeometry")
    SYM(setNewGeometryBuffer, "rtcSetNewGeometryBuffer") SYM(commitGeometry, "rtcCommitGeometry")
    SYM(attachGeometry, "rtcAttachGeometry") SYM(releaseGeometry, "rtcReleaseGeometry")
    SYM(commitScene, "rtcCommitScene") SYM(intersect1, "rtcIntersect1") SYM(occluded1, "rtcOccluded1")
#undef SYM
    void *device = E.newDevice(NULL);
    if (!device) {
        PyErr_SetString(PyExc_OSError, "Embree could not make a device");
        dlclose(lib);
        return NULL;
    }
    E.lib = lib, E.device = device;
    Py_RETURN_NONE;
}

static void
scene_free(PyObject *capsule)
{
    void *scene = PyCapsule_GetPointer(capsule, "ibl.embree.scene");
    if (scene)
        E.releaseScene(scene);
}

PyDoc_STRVAR(embree_scene_doc,
"embree_scene(verts, tris)\n\n"
"An Embree scene (a capsule, released with it) of one triangle mesh: verts (V, 3) float32,\n"
"tris (F, 3) int32 indices < V (F > 0), copied into Embree's buffers; built at once (the robust\n"
"flag, watertight at edges, and the default build quality: as embreex builds it). ValueError for\n"
"an index out of range.");

static PyObject *
embree_scene(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[2] = {{0}};
    void *scene = NULL, *geom = NULL;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "embree_scene takes 2 arguments");
        return NULL;
    }
    if (!E.device) {
        PyErr_SetString(PyExc_RuntimeError, "embree_open first");
        return NULL;
    }
    if (arg(args[0], &v[0], 0, 4, "f", "verts") || arg(args[1], &v[1], 0, 4, "i", "tris"))
        goto fail;
    {
        const Py_ssize_t nv = count(&v[0]) / 3, nf = count(&v[1]) / 3;
        const int32_t *t = v[1].buf;
        if (count(&v[0]) != 3 * nv || count(&v[1]) != 3 * nf || nf < 1) {
            PyErr_SetString(PyExc_ValueError, "embree_scene: inconsistent sizes");
            goto fail;
        }
        for (Py_ssize_t i = 0; i < 3 * nf; i++)
            if (t[i] < 0 || t[i] >= nv) {
                PyErr_SetString(PyExc_ValueError, "embree_scene: a triangle index is out of range");
                goto fail;
            }
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        scene = E.newScene(E.device);
        if (scene)
            E.setSceneFlags(scene, RTC_SCENE_FLAG_ROBUST);
        geom = scene ? E.newGeometry(E.device, RTC_GEOMETRY_TYPE_TRIANGLE) : NULL;
        float *vb = geom ? E.setNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 12, (size_t)nv) : NULL;
        uint32_t *ib = vb ? E.setNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 12, (size_t)nf) : NULL;
        if (ib) {
            memcpy(vb, v[0].buf, (size_t)nv * 12);
            memcpy(ib, v[1].buf, (size_t)nf * 12);
            E.commitGeometry(geom);
            E.attachGeometry(scene, geom);
            E.releaseGeometry(geom);
            geom = NULL;
            E.commitScene(scene);
        }
        bad = !ib || E.getDeviceError(E.device) != 0;
        Py_END_ALLOW_THREADS
        if (bad) {
            PyErr_SetString(PyExc_MemoryError, "Embree could not build the scene");
            goto fail;
        }
    }
    release(v, 2);
    PyObject *capsule = PyCapsule_New(scene, "ibl.embree.scene", scene_free);
    if (!capsule)
        E.releaseScene(scene);
    return capsule;
fail:
    if (geom)
        E.releaseGeometry(geom);
    if (scene)
        E.releaseScene(scene);
    release(v, 2);
    return NULL;
}

PyDoc_STRVAR(embree_trace_doc,
"embree_trace(scene, O, D, tfar, prim, u, v, i0, i1, K=1, skip=0)\n\n"
"Rays i0..i1 (origins O, unit directions D (n, 3) float32, from t = 0 to tfar (n,) float32 or\n"
"None: unbounded) against an embree_scene. With u and v (n,) float32, closest hits: prim (n,)\n"
"int32 the triangle hit, -1 where the ray is free, (u, v) the hit's barycentrics, and a tfar given\n"
"its limit in and the hit's distance out (unchanged where free); with u, v\n"
"None, occlusion queries: prim 0 where blocked, -1 where free. Rays whose index modulo K is below\n"
"skip are left alone (their results untouched): a receiver's first rays traced before. The GIL\n"
"is released.");

static PyObject *
embree_trace(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer v[6] = {{0}};
    if (nargs != 9 && nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "embree_trace takes 9 or 11 arguments");
        return NULL;
    }
    void *scene = PyCapsule_GetPointer(args[0], "ibl.embree.scene");
    const Py_ssize_t i0 = PyLong_AsSsize_t(args[7]), i1 = PyLong_AsSsize_t(args[8]);
    const Py_ssize_t Ks = nargs == 11 ? PyLong_AsSsize_t(args[9]) : 1, skip = nargs == 11 ? PyLong_AsSsize_t(args[10]) : 0;
    if (!scene || PyErr_Occurred())
        return NULL;
    if (Ks < 1 || skip < 0) {
        PyErr_SetString(PyExc_ValueError, "embree_trace: K must be >= 1 and skip >= 0");
        return NULL;
    }
    const int closest = args[5] != Py_None;
    if (arg(args[1], &v[0], 0, 4, "f", "O") || arg(args[2], &v[1], 0, 4, "f", "D") ||
        (args[3] != Py_None && arg(args[3], &v[2], closest, 4, "f", "tfar")) ||
        arg(args[4], &v[3], 1, 4, "i", "prim") ||
        (closest && (arg(args[5], &v[4], 1, 4, "f", "u") || arg(args[6], &v[5], 1, 4, "f", "v"))))
        goto fail;
    {
        const Py_ssize_t n = count(&v[3]);
        if (count(&v[0]) != 3 * n || count(&v[1]) != 3 * n || (v[2].obj && count(&v[2]) != n) ||
            (closest && (count(&v[4]) != n || count(&v[5]) != n)) || i0 < 0 || i1 > n || i0 > i1) {
            PyErr_SetString(PyExc_ValueError, "embree_trace: inconsistent sizes");
            goto fail;
        }
        const float *O = v[0].buf, *D = v[1].buf;
        float *tf = v[2].obj ? v[2].buf : NULL;
        int32_t *prim = v[3].buf;
        float *U = closest ? v[4].buf : NULL, *V = closest ? v[5].buf : NULL;
        Py_BEGIN_ALLOW_THREADS
        ERayHit rh;
        memset(&rh, 0, sizeof rh);
        for (Py_ssize_t i = i0; i < i1; i++) {
            if (skip && i % Ks < skip)
                continue;
            rh.ray.org_x = O[3 * i], rh.ray.org_y = O[3 * i + 1], rh.ray.org_z = O[3 * i + 2];
            rh.ray.dir_x = D[3 * i], rh.ray.dir_y = D[3 * i + 1], rh.ray.dir_z = D[3 * i + 2];
            rh.ray.tnear = 0.0f, rh.ray.time = 0.0f, rh.ray.tfar = tf ? tf[i] : 1e37f;
            rh.ray.mask = 0xFFFFFFFFu, rh.ray.id = 0, rh.ray.flags = 0;
            if (closest) {
                rh.hit.geomID = rh.hit.primID = rh.hit.instID[0] = RTC_INVALID_ID;
                E.intersect1(scene, &rh, NULL);
                const int h = rh.hit.geomID != RTC_INVALID_ID;
                prim[i] = h ? (int32_t)rh.hit.primID : -1;
                U[i] = h ? rh.hit.u : 0.0f, V[i] = h ? rh.hit.v : 0.0f;
                if (tf && h)
                    tf[i] = rh.ray.tfar;
            } else {
                E.occluded1(scene, &rh.ray, NULL);
                prim[i] = rh.ray.tfar < 0.0f ? 0 : -1; /* Embree sets tfar = -inf on a hit */
            }
        }
        Py_END_ALLOW_THREADS
    }
    release(v, 6);
    Py_RETURN_NONE;
fail:
    release(v, 6);
    return NULL;
}

static PyMethodDef methods[] = {
    {"fan_normals", (PyCFunction)(void (*)(void))fan_normals, METH_FASTCALL, fan_normals_doc},
    {"gather_rows", (PyCFunction)(void (*)(void))gather_rows, METH_FASTCALL, gather_rows_doc},
    {"contact_rays", (PyCFunction)(void (*)(void))contact_rays, METH_FASTCALL, contact_rays_doc},
    {"contact_segments", (PyCFunction)(void (*)(void))contact_segments, METH_FASTCALL, contact_segments_doc},
    {"contact_finish", (PyCFunction)(void (*)(void))contact_finish, METH_FASTCALL, contact_finish_doc},
    {"csr_apply", (PyCFunction)(void (*)(void))csr_apply, METH_FASTCALL, csr_apply_doc},
    {"atan2", (PyCFunction)(void (*)(void))atan2_f32, METH_FASTCALL, atan2_doc},
    {"shade_rows", (PyCFunction)(void (*)(void))shade_rows, METH_FASTCALL, shade_rows_doc},
    {"shade_probe_rows", (PyCFunction)(void (*)(void))shade_probe_rows, METH_FASTCALL, shade_probe_rows_doc},
    {"make_rays", (PyCFunction)(void (*)(void))make_rays, METH_FASTCALL, make_rays_doc},
    {"accumulate", (PyCFunction)(void (*)(void))accumulate, METH_FASTCALL, accumulate_doc},
    {"prefix_sums", (PyCFunction)(void (*)(void))prefix_sums, METH_FASTCALL, prefix_sums_doc},
    {"window_rows", (PyCFunction)(void (*)(void))window_rows, METH_FASTCALL, window_rows_doc},
    {"window_index", (PyCFunction)(void (*)(void))window_index, METH_FASTCALL, window_index_doc},
    {"back_hits", (PyCFunction)(void (*)(void))back_hits, METH_FASTCALL, back_hits_doc},
    {"tri_frames", (PyCFunction)(void (*)(void))tri_frames, METH_FASTCALL, tri_frames_doc},
    {"element_frames", (PyCFunction)(void (*)(void))element_frames, METH_FASTCALL, element_frames_doc},
    {"embree_open", (PyCFunction)(void (*)(void))embree_open, METH_FASTCALL, embree_open_doc},
    {"embree_scene", (PyCFunction)(void (*)(void))embree_scene, METH_FASTCALL, embree_scene_doc},
    {"embree_trace", (PyCFunction)(void (*)(void))embree_trace, METH_FASTCALL, embree_trace_doc},
    {"dirichlet_spectra", (PyCFunction)(void (*)(void))dirichlet_spectra, METH_FASTCALL, dirichlet_spectra_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_native", "Compiled inner loops of stages.kernels.native.", -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__native(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m && PyModule_AddIntConstant(m, "ABI", ABI) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
