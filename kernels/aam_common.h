/*
 * aam_common.h: shared helpers of the aamtrack kernels.
 *
 * Provides the one out-of-image rule (aam_bilinear), the piecewise-affine warp of a texture
 * pixel (aam_warp), the unaligned pixel-pair type (aam_pair), the score's final combination
 * (aam_finish_E_est) and the compile-time constants with their defaults. The table sizes
 * (landmarks, texture pixels, triangles) are kernel arguments, so that one program serves every
 * table of a model (its pixel subset and pyramid levels too); the appearance modes N_MODES
 * stay a constant (a particle's parameters are a private array and the mode loops unroll).
 * Every name starts with aam_ or AAM_. float32 only.
 *
 * The out-of-image rule (mirrored exactly by aamtrack.backends.numpy_backend.bilinear): a sample
 * position (x, y) is clamped to [0, W-1] x [0, H-1] (replicate border) and sampled bilinearly
 * there; a position outside that box, or NaN, counts as outside (NaN is sampled at 0).
 */
#ifndef AAM_COMMON_H
#define AAM_COMMON_H

#ifndef N_MODES
#define N_MODES 5          /* appearance parameters k */
#endif
#ifndef LOCAL_SIZE
#define LOCAL_SIZE 64      /* work-items per work-group in the work-group-per-particle kernels */
#endif
#ifndef AAM_RUNS
#define AAM_RUNS 1         /* build aam_score_runs (CPU devices: 8-wide vectors, 32-byte aligned tables) */
#endif
#ifndef AAM_FIELD_SUMS
#define AAM_FIELD_SUMS 18  /* the host's FIELD_SUMS, passed by -D: a particle's record of the field score */
#endif
#ifndef AAM_FLAT_STD
#define AAM_FLAT_STD 1e-3f /* the host's FLAT_TEXTURE_STD, passed by -D: a texture whose std is at most this (grey levels) normalises to 0 */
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

/* Image position of texture pixel j of a shape: sum_k w_k * shape[v_k], shape as (x, y) pairs;
 * pix_vert and pix_w are [3][m]. */
inline float2 aam_warp(__global const float *shape, __global const int *pix_vert,
                       __global const float *pix_w, const int j, const int m)
{
    const int v0 = 2 * pix_vert[j], v1 = 2 * pix_vert[m + j], v2 = 2 * pix_vert[2 * m + j];
    const float w0 = pix_w[j], w1 = pix_w[m + j], w2 = pix_w[2 * m + j];
    return (float2)(w0 * shape[v0] + w1 * shape[v1] + w2 * shape[v2],
                    w0 * shape[v0 + 1] + w1 * shape[v1 + 1] + w2 * shape[v2 + 1]);
}

/* Where the device has double precision, a particle's final combination of its sums is done
 * in it (once per particle; the sums stay float32). */
#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double aam_real;
#else
typedef float aam_real;
#endif

/*
 * E from the sums over the residuals q_j = sd_est gm_j - (g_j - mean_est) of n_pixels pixels, with
 * mean = mean_est + delta and sd the texture's exact moments (gn = (g - mean) / sd):
 *   delta = (sd_est S_m - S_q) / m
 *   sd^2  = (sd_est^2 S_mm - 2 sd_est S_qm + S_qq) / m - delta^2
 *   E     = sum (gm - gn)^2 = (1 - r)^2 S_mm + 2 (1 - r)(S_qm + delta S_m) / sd
 *           + (S_qq + 2 delta S_q + m delta^2) / sd^2,   r = sd_est / sd
 * An identity for any estimates; with good ones q is small, so a good fit's E comes from small
 * terms instead of cancelling ones (S_mm - 2 S_mgn + m, each about m). Flat texture: E = S_mm.
 */
inline float aam_finish_E_est(const float s_q, const float s_qq, const float s_m, const float s_mm,
                              const float s_qm, const float sd_est, const int n_pixels)
{
    const aam_real m = (aam_real)n_pixels, se = (aam_real)sd_est;
    const aam_real delta = (se * s_m - s_q) / m;
    const aam_real var_raw = (se * se * s_mm - 2 * se * s_qm + s_qq) / m - delta * delta;
    const aam_real sd = sqrt(var_raw > 0 ? var_raw : 0);
    if (!(sd > (aam_real)AAM_FLAT_STD))
        return s_mm;
    const aam_real one_r = 1 - se / sd;
    const aam_real E = one_r * one_r * s_mm + 2 * one_r * (s_qm + delta * s_m) / sd
                       + (s_qq + 2 * delta * s_q + m * delta * delta) / (sd * sd);
    return E > 0 ? (float)E : 0.0f;
}

#endif /* AAM_COMMON_H */
