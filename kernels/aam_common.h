/*
 * aam_common.h: shared helpers of the aamtrack kernels.
 *
 * Provides the one out-of-image rule (aam_bilinear), the piecewise-affine warp of a texture
 * pixel (aam_warp) and the compile-time sizes with their defaults. Every name starts with aam_
 * or AAM_. float32 only.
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
#define AAM_VEC 8          /* pixels per vector in the work-item-per-particle kernel: 1, 4 or 8 */
#endif
#ifndef AAM_FLAT_STD
#define AAM_FLAT_STD 1e-3f /* a texture whose std is at most this (grey levels) normalises to 0 */
#endif

/* Bilinear sample of frame[h][w] (row-major) at (x, y); adds 1 to *outside when off the image. */
inline float aam_bilinear(__global const float *frame, const int w, const int h,
                          const float x, const float y, int *outside)
{
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    *outside += !(x >= 0.0f && x <= wm && y >= 0.0f && y <= hm);
    const float xc = isnan(x) ? 0.0f : clamp(x, 0.0f, wm);
    const float yc = isnan(y) ? 0.0f : clamp(y, 0.0f, hm);
    const int x0 = min((int)floor(xc), w - 2);
    const int y0 = min((int)floor(yc), h - 2);
    const float fx = xc - (float)x0, fy = yc - (float)y0;
    /* Each pixel and its right neighbour: one 8-byte load per row. */
    const float2 top = vload2(0, frame + (size_t)y0 * w + x0);
    const float2 bot = vload2(0, frame + (size_t)(y0 + 1) * w + x0);
    const float t = mad(fx, top.y - top.x, top.x);
    const float b = mad(fx, bot.y - bot.x, bot.x);
    return mad(fy, b - t, t);
}

/* Image position of texture pixel j of a shape: sum_k w_k * shape[v_k], shape as (x, y) pairs. */
inline float2 aam_warp(__global const float *shape, __global const int *pix_vert,
                       __global const float *pix_w, const int j)
{
    const int v0 = pix_vert[j], v1 = pix_vert[N_PIXELS + j], v2 = pix_vert[2 * N_PIXELS + j];
    const float w0 = pix_w[j], w1 = pix_w[N_PIXELS + j], w2 = pix_w[2 * N_PIXELS + j];
    const float2 p0 = vload2(v0, shape), p1 = vload2(v1, shape), p2 = vload2(v2, shape);
    return w0 * p0 + w1 * p1 + w2 * p2;
}

/* Finish a particle's score from its sums over the m pixels (shifted samples h = g - shift):
 * E = sum (g_model - (g - mu)/sd)^2 = S_mm - 2 (S_mh - mean_h S_m) / sd + m   (sd > flat)
 *   = S_mm                                                                  (flat texture). */
inline float aam_finish_E(const float s_h, const float s_hh, const float s_m, const float s_mm,
                          const float s_mh)
{
    const float inv_m = 1.0f / (float)N_PIXELS;
    const float mean_h = s_h * inv_m;
    const float var = fmax(s_hh * inv_m - mean_h * mean_h, 0.0f);
    const float sd = sqrt(var);
    if (!(sd > AAM_FLAT_STD))
        return s_mm;
    const float E = s_mm - 2.0f * (s_mh - mean_h * s_m) / sd + (float)N_PIXELS;
    return fmax(E, 0.0f);
}

#endif /* AAM_COMMON_H */
