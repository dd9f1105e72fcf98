/*
 * aam_score.cl: the fused per-particle score (Hoffmann, Herbst, Hunter 2007, eqs. 3, 4, 16).
 *
 * For every particle: warp every texture pixel through its shape, sample bilinearly, normalise
 * photometrically (zero mean, unit variance over the N_PIXELS pixels), synthesise its model
 * texture g_model = g_bar + basis c (eq. 3) and return
 *     E   = sum_j (g_model_j - g_norm_j)^2                     (eq. 4)
 *     rho = log(1 + E / (2 sigma_s^2))                         (eq. 16)
 * and the number of samples whose position was off the image. One pass: the N x m texture
 * matrix never goes to memory; only five sums per particle are kept (of the samples shifted by
 * the particle's first sample, so that float32 does not cancel):
 *     S_h = sum h, S_hh = sum h^2, S_m = sum g_model, S_mm = sum g_model^2, S_mh = sum g_model h.
 *
 * Two variants compute the same function: aam_score_vec (one work-item per particle looping
 * over the pixels in AAM_VEC-wide vectors: the shape that wins on CPU devices) and
 * aam_score_group (one work-group per particle with a local-memory reduction: GPUs).
 *
 * Buffers (all global):
 *   frame    [h][w] float, row-major, grey levels
 *   shapes   [n][N_POINTS][2] float, (x, y) image pixels
 *   c        [n][N_MODES] float, appearance parameters
 *   pix_vert [3][N_PIXELS] int, vertex k of each pixel's triangle
 *   pix_w    [3][N_PIXELS] float, barycentric coordinate k of each pixel
 *   mean_tex [N_PIXELS] float, g_bar (standardised texture space)
 *   basis    [N_MODES][N_PIXELS] float, Phi_g Phi_c,g transposed
 *   pix_dense [N_POINTS][N_PIXELS] float, the warp as a dense matrix: pixel j's position is
 *            sum_i pix_dense[i][j] * shape[i] (three non-zeros per column); read by
 *            aam_score_vec only when AAM_DENSE_WARP is 1, else any buffer
 *   E, rho   [n] float, out;  n_outside [n] int, out
 * inv_two_s2 = 1 / (2 sigma_s^2).
 */
#include "aam_common.h"

#ifndef AAM_MARGIN
#define AAM_MARGIN 0.01f   /* pixels: keeps the interior test clear of float32 rounding */
#endif
#ifndef AAM_DENSE_WARP
#define AAM_DENSE_WARP 0   /* 1: aam_score_vec warps with pix_dense (no gathers; for few points) */
#endif

#if AAM_VEC == 8
typedef float8 aam_floatv;
typedef int8 aam_intv;
#define AAM_VLOADF vload8
#define AAM_VLOADI vload8
#define AAM_LANES(F) (F(0), F(1), F(2), F(3), F(4), F(5), F(6), F(7))
#define AAM_EACH(F) F(0) F(1) F(2) F(3) F(4) F(5) F(6) F(7)
#define AAM_CONVERT_INT convert_int8
#define AAM_CONVERT_FLOAT convert_float8
inline float aam_hsum(const float8 v) { const float4 a = v.lo + v.hi; const float2 b = a.lo + a.hi; return b.x + b.y; }
inline int aam_hsumi(const int8 v) { const int4 a = v.lo + v.hi; const int2 b = a.lo + a.hi; return b.x + b.y; }
#elif AAM_VEC == 4
typedef float4 aam_floatv;
typedef int4 aam_intv;
#define AAM_VLOADF vload4
#define AAM_VLOADI vload4
#define AAM_LANES(F) (F(0), F(1), F(2), F(3))
#define AAM_EACH(F) F(0) F(1) F(2) F(3)
#define AAM_CONVERT_INT convert_int4
#define AAM_CONVERT_FLOAT convert_float4
inline float aam_hsum(const float4 v) { const float2 b = v.lo + v.hi; return b.x + b.y; }
inline int aam_hsumi(const int4 v) { const int2 b = v.lo + v.hi; return b.x + b.y; }
#elif AAM_VEC != 1
#error "AAM_VEC must be 1, 4 or 8"
#endif

/* Accumulate one scalar pixel j into the five sums (shared by the tail loop and the group kernel). */
inline void aam_accumulate_pixel(__global const float *frame, const int w, const int h,
                                 __global const float *shape, __global const int *pix_vert,
                                 __global const float *pix_w, __global const float *mean_tex,
                                 __global const float *basis, const float *cc, const int j,
                                 const float shift, float *acc, int *outside)
{
    const float2 pos = aam_warp(shape, pix_vert, pix_w, j);
    const float hv = aam_bilinear(frame, w, h, pos.x, pos.y, outside) - shift;
    float gm = mean_tex[j];
    for (int k = 0; k < N_MODES; ++k)
        gm = mad(cc[k], basis[k * N_PIXELS + j], gm);
    acc[0] += hv;
    acc[1] = mad(hv, hv, acc[1]);
    acc[2] += gm;
    acc[3] = mad(gm, gm, acc[3]);
    acc[4] = mad(gm, hv, acc[4]);
}

inline float aam_first_sample(__global const float *frame, const int w, const int h,
                              __global const float *shape, __global const int *pix_vert,
                              __global const float *pix_w)
{
    int ignored = 0;
    const float2 pos = aam_warp(shape, pix_vert, pix_w, 0);
    return aam_bilinear(frame, w, h, pos.x, pos.y, &ignored);
}

#if AAM_VEC != 1
/*
 * \brief Score, one work-item per particle (CPU devices).
 *
 * Global size: n rounded up to a multiple of the local size; any local size. Work-items with
 * pid >= n return at once.
 */
__kernel void aam_score_vec(__global const float *frame, const int w, const int h,
                            __global const float *shapes, __global const float *c, const int n,
                            __global const int *pix_vert, __global const float *pix_w,
                            __global const float *mean_tex, __global const float *basis,
                            __global const float *pix_dense, const float inv_two_s2,
                            __global float *E_out, __global float *rho_out, __global int *n_outside)
{
    const int pid = get_global_id(0);
    if (pid >= n)
        return;
    __global const float *shape = shapes + (size_t)pid * 2 * N_POINTS;
    float cc[N_MODES];
    for (int k = 0; k < N_MODES; ++k)
        cc[k] = c[(size_t)pid * N_MODES + k];
#if AAM_DENSE_WARP
    float sx[N_POINTS], sy[N_POINTS];
    for (int i = 0; i < N_POINTS; ++i) {
        sx[i] = shape[2 * i];
        sy[i] = shape[2 * i + 1];
    }
#endif
    const float shift = aam_first_sample(frame, w, h, shape, pix_vert, pix_w);
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    /* Every texture position is a convex combination of three of the particle's points, so a
     * particle whose points all lie inside the image, clear of its last row and column (the
     * margin covers float32 rounding), samples only inside: its loop needs no clamp, no NaN
     * test, no neighbour guard and no out-of-image count, and computes the same values. */
    bool interior = true;
    for (int i = 0; i < N_POINTS; ++i) {
        const float px = shape[2 * i], py = shape[2 * i + 1];
        interior = interior && px >= AAM_MARGIN && px <= wm - AAM_MARGIN && py >= AAM_MARGIN && py <= hm - AAM_MARGIN;
    }
    aam_floatv s_h = 0.0f, s_hh = 0.0f, s_m = 0.0f, s_mm = 0.0f, s_mh = 0.0f;
    aam_intv n_in = 0;
    int j = 0;
    for (; j + AAM_VEC <= N_PIXELS; j += AAM_VEC) {
#if AAM_DENSE_WARP
        /* pixel positions as a dense product with the particle's points: no gathers */
        aam_floatv x = 0.0f, y = 0.0f;
        for (int i = 0; i < N_POINTS; ++i) {
            const aam_floatv a = AAM_VLOADF(0, pix_dense + i * N_PIXELS + j);
            x = mad(a, (aam_floatv)sx[i], x);
            y = mad(a, (aam_floatv)sy[i], y);
        }
#else
        const aam_intv v0 = 2 * AAM_VLOADI(0, pix_vert + j);
        const aam_intv v1 = 2 * AAM_VLOADI(0, pix_vert + N_PIXELS + j);
        const aam_intv v2 = 2 * AAM_VLOADI(0, pix_vert + 2 * N_PIXELS + j);
        const aam_floatv w0 = AAM_VLOADF(0, pix_w + j);
        const aam_floatv w1 = AAM_VLOADF(0, pix_w + N_PIXELS + j);
        const aam_floatv w2 = AAM_VLOADF(0, pix_w + 2 * N_PIXELS + j);
#define AAM_X0(i) shape[v0.s##i]
#define AAM_X1(i) shape[v1.s##i]
#define AAM_X2(i) shape[v2.s##i]
#define AAM_Y0(i) shape[v0.s##i + 1]
#define AAM_Y1(i) shape[v1.s##i + 1]
#define AAM_Y2(i) shape[v2.s##i + 1]
        const aam_floatv x = w0 * (aam_floatv)AAM_LANES(AAM_X0) + w1 * (aam_floatv)AAM_LANES(AAM_X1) + w2 * (aam_floatv)AAM_LANES(AAM_X2);
        const aam_floatv y = w0 * (aam_floatv)AAM_LANES(AAM_Y0) + w1 * (aam_floatv)AAM_LANES(AAM_Y1) + w2 * (aam_floatv)AAM_LANES(AAM_Y2);
#endif
        aam_floatv xc, yc;
        aam_intv x0, y0;
        if (interior) {
            xc = x;
            yc = y;
            x0 = AAM_CONVERT_INT(x);  /* truncation is floor for x >= 0 */
            y0 = AAM_CONVERT_INT(y);
        } else {
            /* the out-of-image rule of aam_bilinear, lane-wise */
            n_in -= isgreaterequal(x, 0.0f) & islessequal(x, wm) & isgreaterequal(y, 0.0f) & islessequal(y, hm);
            xc = select(clamp(x, 0.0f, wm), (aam_floatv)0.0f, isnan(x));
            yc = select(clamp(y, 0.0f, hm), (aam_floatv)0.0f, isnan(y));
            x0 = min(AAM_CONVERT_INT(floor(xc)), w - 2);
            y0 = min(AAM_CONVERT_INT(floor(yc)), h - 2);
        }
        const aam_floatv fx = xc - AAM_CONVERT_FLOAT(x0), fy = yc - AAM_CONVERT_FLOAT(y0);
        const aam_intv o = y0 * w + x0;
        /* each pixel with its right neighbour: one 8-byte load per row and lane */
#define AAM_PAIRS(i) const float2 pt##i = vload2(0, frame + o.s##i); const float2 pb##i = vload2(0, frame + o.s##i + w);
        AAM_EACH(AAM_PAIRS)
#define AAM_TL(i) pt##i.x
#define AAM_TR(i) pt##i.y
#define AAM_BL(i) pb##i.x
#define AAM_BR(i) pb##i.y
        const aam_floatv tl = (aam_floatv)AAM_LANES(AAM_TL), tr = (aam_floatv)AAM_LANES(AAM_TR);
        const aam_floatv bl = (aam_floatv)AAM_LANES(AAM_BL), br = (aam_floatv)AAM_LANES(AAM_BR);
        const aam_floatv t = mad(fx, tr - tl, tl), b = mad(fx, br - bl, bl);
        const aam_floatv hv = mad(fy, b - t, t) - shift;
        aam_floatv gm = AAM_VLOADF(0, mean_tex + j);
        for (int k = 0; k < N_MODES; ++k)
            gm = mad((aam_floatv)cc[k], AAM_VLOADF(0, basis + k * N_PIXELS + j), gm);
        s_h += hv;
        s_hh = mad(hv, hv, s_hh);
        s_m += gm;
        s_mm = mad(gm, gm, s_mm);
        s_mh = mad(gm, hv, s_mh);
    }
    float acc[5] = {aam_hsum(s_h), aam_hsum(s_hh), aam_hsum(s_m), aam_hsum(s_mm), aam_hsum(s_mh)};
    int outside = interior ? 0 : j - aam_hsumi(n_in);
    for (; j < N_PIXELS; ++j)
        aam_accumulate_pixel(frame, w, h, shape, pix_vert, pix_w, mean_tex, basis, cc, j, shift, acc, &outside);
    const float E = aam_finish_E(acc[0], acc[1], acc[2], acc[3], acc[4]);
    E_out[pid] = E;
    rho_out[pid] = log1p(E * inv_two_s2);
    n_outside[pid] = outside;
}
#endif

/*
 * \brief Score, one work-group per particle (GPU devices).
 *
 * Global size (LOCAL_SIZE, n), local size (LOCAL_SIZE, 1); LOCAL_SIZE a power of two. The
 * work-items stride over the pixels and combine their sums pairwise in local memory.
 */
__kernel __attribute__((reqd_work_group_size(LOCAL_SIZE, 1, 1)))
void aam_score_group(__global const float *frame, const int w, const int h,
                     __global const float *shapes, __global const float *c, const int n,
                     __global const int *pix_vert, __global const float *pix_w,
                     __global const float *mean_tex, __global const float *basis,
                     __global const float *pix_dense, const float inv_two_s2,
                     __global float *E_out, __global float *rho_out, __global int *n_outside)
{
    const int lid = get_local_id(0);
    const int pid = get_group_id(1);
    __local float sums[5][LOCAL_SIZE];
    __local int counts[LOCAL_SIZE];
    float acc[5] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
    int outside = 0;
    if (pid < n) {
        __global const float *shape = shapes + (size_t)pid * 2 * N_POINTS;
        float cc[N_MODES];
        for (int k = 0; k < N_MODES; ++k)
            cc[k] = c[(size_t)pid * N_MODES + k];
        const float shift = aam_first_sample(frame, w, h, shape, pix_vert, pix_w);
        for (int j = lid; j < N_PIXELS; j += LOCAL_SIZE)
            aam_accumulate_pixel(frame, w, h, shape, pix_vert, pix_w, mean_tex, basis, cc, j, shift, acc, &outside);
    }
    for (int q = 0; q < 5; ++q)
        sums[q][lid] = acc[q];
    counts[lid] = outside;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int s = LOCAL_SIZE / 2; s > 0; s >>= 1) {
        if (lid < s) {
            for (int q = 0; q < 5; ++q)
                sums[q][lid] += sums[q][lid + s];
            counts[lid] += counts[lid + s];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0 && pid < n) {
        const float E = aam_finish_E(sums[0][0], sums[1][0], sums[2][0], sums[3][0], sums[4][0]);
        E_out[pid] = E;
        rho_out[pid] = log1p(E * inv_two_s2);
        n_outside[pid] = counts[0];
    }
}
