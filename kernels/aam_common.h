/*
 * aam_common.h: shared helpers of the aamtrack kernels.
 *
 * Provides the one out-of-image rule (aam_bilinear), the piecewise-affine warp of a texture
 * pixel (aam_warp), the unaligned pixel-pair type (aam_pair) and the compile-time sizes with
 * their defaults. Every name starts with aam_ or AAM_. float32 only.
 *
 * The out-of-image rule (mirrored exactly by aamtrack.backends.numpy_backend.bilinear): a sample
 * position (x, y) is clamped to [0, W-1] x [0, H-1] (replicate border) and sampled bilinearly
 * there; a position outside that box, or NaN, counts as outside (NaN is sampled at 0).
 */
#ifndef AAM_COMMON_H
#define AAM_COMMON_H

#ifndef N_POINTS
#define N_POINTS 14        /* landmarks per shape */
#endif
#ifndef N_PIXELS
#define N_PIXELS 5000      /* texture pixels m */
#endif
#ifndef N_MODES
#define N_MODES 5          /* appearance parameters k */
#endif
#ifndef LOCAL_SIZE
#define LOCAL_SIZE 64      /* work-items per work-group in the work-group-per-particle kernels */
#endif
#ifndef AAM_VEC
#define AAM_VEC 8          /* pixels per vector of aam_score_runs: 8 (CPU devices), or 1 (not built) */
#endif
#ifndef AAM_FLAT_STD
#define AAM_FLAT_STD 1e-3f /* a texture whose std is at most this (grey levels) normalises to 0 */
#endif

typedef float2 __attribute__((aligned(4))) aam_pair;  /* a pixel and its right neighbour */

/* Bilinear sample of frame[h][w] (row-major) at (x, y); adds 1 to *outside when off the image.
 * Operators only, no builtins: PoCL 3.0 calls builtins as functions instead of inlining them. */
inline float aam_bilinear(__global const float *frame, const int w, const int h,
                          const float x, const float y, int *outside)
{
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    *outside += !(x >= 0.0f && x <= wm && y >= 0.0f && y <= hm);
    /* clamp to the image; NaN fails both compares and lands at 0 */
    const float xc = x > 0.0f ? (x < wm ? x : wm) : 0.0f;
    const float yc = y > 0.0f ? (y < hm ? y : hm) : 0.0f;
    int x0 = (int)xc, y0 = (int)yc;  /* truncation is floor for xc, yc >= 0 */
    x0 = x0 > w - 2 ? w - 2 : x0;
    y0 = y0 > h - 2 ? h - 2 : y0;
    const float fx = xc - (float)x0, fy = yc - (float)y0;
    /* Each pixel and its right neighbour: one 8-byte load per row. */
    const aam_pair top = *(__global const aam_pair *)(frame + (size_t)y0 * w + x0);
    const aam_pair bot = *(__global const aam_pair *)(frame + (size_t)(y0 + 1) * w + x0);
    const float t = fx * (top.y - top.x) + top.x;
    const float b = fx * (bot.y - bot.x) + bot.x;
    return fy * (b - t) + t;
}

/* Image position of texture pixel j of a shape: sum_k w_k * shape[v_k], shape as (x, y) pairs. */
inline float2 aam_warp(__global const float *shape, __global const int *pix_vert,
                       __global const float *pix_w, const int j)
{
    const int v0 = 2 * pix_vert[j], v1 = 2 * pix_vert[N_PIXELS + j], v2 = 2 * pix_vert[2 * N_PIXELS + j];
    const float w0 = pix_w[j], w1 = pix_w[N_PIXELS + j], w2 = pix_w[2 * N_PIXELS + j];
    return (float2)(w0 * shape[v0] + w1 * shape[v1] + w2 * shape[v2],
                    w0 * shape[v0 + 1] + w1 * shape[v1 + 1] + w2 * shape[v2 + 1]);
}

/* Finish a particle's score from its sums over the m pixels (shifted samples h = g - shift):
 * E = sum (g_model - (g - mu)/sd)^2 = S_mm - 2 (S_mh - mean_h S_m) / sd + m   (sd > flat)
 *   = S_mm                                                                  (flat texture).
 * For a good fit E is much smaller than m and the three terms cancel: where the device has
 * double precision, they are combined in it (once per particle; the sums stay float32). */
#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double aam_real;
#else
typedef float aam_real;
#endif
inline float aam_finish_E(const float s_h, const float s_hh, const float s_m, const float s_mm,
                          const float s_mh)
{
    const aam_real inv_m = (aam_real)1 / (aam_real)N_PIXELS;
    const aam_real mean_h = (aam_real)s_h * inv_m;
    const aam_real var_raw = (aam_real)s_hh * inv_m - mean_h * mean_h;
    const aam_real var = var_raw > 0 ? var_raw : 0;
    const aam_real sd = sqrt(var);
    if (!(sd > (aam_real)AAM_FLAT_STD))
        return s_mm;
    const aam_real E = (aam_real)s_mm - 2 * ((aam_real)s_mh - mean_h * (aam_real)s_m) / sd + (aam_real)N_PIXELS;
    return E > 0 ? (float)E : 0.0f;
}

#endif /* AAM_COMMON_H */
