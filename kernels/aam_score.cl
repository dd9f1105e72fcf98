/*
 * aam_score.cl: the fused per-particle score (Hoffmann, Herbst, Hunter 2007, eqs. 3, 4, 16).
 *
 * For every particle: warp every texture pixel through its shape, sample bilinearly, normalise
 * photometrically (zero mean, unit variance over the N_PIXELS pixels), synthesise its model
 * texture g_model = g_bar + basis c (eq. 3) and return
 *     E   = sum_j (g_model_j - g_norm_j)^2                     (eq. 4)
 *     rho = log(1 + E / (2 sigma_s^2))                         (eq. 16)
 * and the number of samples whose position was off the image. The N x m texture matrix never
 * goes to memory; only five sums per particle are kept.
 *
 * Built with AAM_ROBUST=1, the error is instead the per-pixel robust one (Gross, Matthews and
 * Baker, "Active Appearance Models with Occlusion", 2006), with the Geman-McClure function
 *     E   = sum_j r_j^2 / (1 + r_j^2 / sigma_p^2),   r_j = g_norm_j - g_model_j
 * (about r^2 where a pixel fits, at most sigma_p^2 where it does not: an occluded pixel counts
 * as one outlier, not as its squared difference), rho as above. Its pixels need the exact
 * mean and sd first, so that build samples every pixel twice.
 *
 * Two variants compute the same function: aam_score_runs (one work-item per particle looping
 * over the pixels triangle by triangle in AAM_VEC-wide vectors, built where AAM_RUNS is 1: the
 * shape that wins on CPU devices) and aam_score_group (one work-group per particle with a local-memory reduction:
 * GPUs). Against float32 cancellation, both first estimate the texture's mean and sd from a
 * few of its samples, then sum the residuals q = sd_est g_model - (g - mean_est), which are
 * small for a good fit (aam_finish_E_est).
 */
#include "aam_common.h"

#ifndef AAM_MARGIN
#define AAM_MARGIN 0.01f   /* pixels: keeps the interior test clear of float32 rounding */
#endif
#ifndef AAM_PAIR_LOADS
#define AAM_PAIR_LOADS 1   /* aam_score_runs reads pixel pairs as 8-byte loads (0: 4-byte loads) */
#endif

/* Accumulate one scalar pixel j into the five sums of the group kernel (residual
 * q = sd_est g_model - (g - mean_est), as aam_run_vector). */
inline void aam_accumulate_pixel(__global const float *frame, const int w, const int h,
                                 __global const float *shape, __global const int *pix_vert,
                                 __global const float *pix_w, __global const float *mean_tex,
                                 __global const float *basis, const float *cc, const int j,
                                 const float mean_est, const float sd_est, float *acc, int *outside)
{
    const float2 pos = aam_warp(shape, pix_vert, pix_w, j);
    const float hv = aam_bilinear(frame, w, h, pos.x, pos.y, outside) - mean_est;
    float gm = mean_tex[j];
    for (int k = 0; k < N_MODES; ++k)
        gm = cc[k] * basis[k * N_PIXELS + j] + gm;
    const float q = sd_est * gm - hv;
    acc[0] += q;
    acc[1] = q * q + acc[1];
    acc[2] += gm;
    acc[3] = gm * gm + acc[3];
    acc[4] = q * gm + acc[4];
}

#if AAM_RUNS
/* Pixels per vector: fixed, since the lane macros below spell out 8 lanes. */
#define AAM_VEC 8
#ifndef N_TRIS
#define N_TRIS 1             /* triangles with at least one texture pixel */
#endif
#ifndef N_RUN_PIXELS
#define N_RUN_PIXELS AAM_VEC /* texture pixels in triangle runs, each run padded to AAM_VEC */
#endif
#define AAM_RUN_VECTORS (N_RUN_PIXELS / AAM_VEC)

typedef float8 aam_floatv;
typedef int8 aam_intv;
#define AAM_LANES(F) (F(0), F(1), F(2), F(3), F(4), F(5), F(6), F(7))
#define AAM_EACH(F) F(0) F(1) F(2) F(3) F(4) F(5) F(6) F(7)
#define AAM_LANE_IDS ((int8)(0, 1, 2, 3, 4, 5, 6, 7))
inline float aam_hsum(const float8 v) { const float4 a = v.lo + v.hi; const float2 b = a.lo + a.hi; return b.x + b.y; }
inline int aam_hsumi(const int8 v) { const int4 a = v.lo + v.hi; const int2 b = a.lo + a.hi; return b.x + b.y; }

/* The sums of a particle (AAM_VEC lanes each) over its residuals q = sd_est g_model - h, where
 * h = g - mean_est (see aam_finish_E_est), and its count of samples off the image (negative:
 * vector compares give -1 for true). */
typedef struct {
    aam_floatv q, qq, m, mm, qm;
    aam_intv minus_outside;
} aam_sums;

/*
 * The samples of one vector of a triangle run, minus `shift`: AAM_VEC pixels at barycentric
 * (alpha, beta) of the triangle whose first vertex is at (ox, oy) and whose edge vectors are
 * (ux, uy) and (vx, vy). Lanes at or past `valid` are padding: they are 0 and not counted.
 * interior: the triangle lies inside the image, clear of its last row and column, so its
 * samples need no out-of-image rule; otherwise samples off the image are subtracted from
 * *minus_outside.
 *
 * Operators only, no builtins (mad, vload, select, clamp, isnan, floor): PoCL 3.0 calls each
 * builtin as a function here rather than inlining it, which made this loop 3-4 times slower.
 */
__attribute__((always_inline))
inline aam_floatv aam_run_samples(__global const float *frame, const int w, const int h,
                                  __global const aam_floatv *run_a, __global const aam_floatv *run_b,
                                  const int jv, const float ox, const float oy, const float ux,
                                  const float uy, const float vx, const float vy, const float shift,
                                  const bool interior, const bool masked, const int valid,
                                  aam_intv *minus_outside)
{
    const aam_floatv alpha = run_a[jv], beta = run_b[jv];
    const aam_floatv x = beta * vx + (alpha * ux + ox);
    const aam_floatv y = beta * vy + (alpha * uy + oy);
    const aam_intv keep = masked ? (AAM_LANE_IDS < valid) : (aam_intv)(-1);
    aam_floatv xc = x, yc = y;
    aam_intv x0, y0;
    if (interior) {
        x0 = convert_int8(x);  /* truncation is floor for x >= 0 */
        y0 = convert_int8(y);
    } else {
        /* the out-of-image rule of aam_bilinear, lane-wise */
        const float wm = (float)(w - 1), hm = (float)(h - 1);
        *minus_outside += ~((x >= 0.0f) & (x <= wm) & (y >= 0.0f) & (y <= hm)) & keep;
        /* clamp to the image; NaN fails both compares and lands at 0 */
        xc = (x > 0.0f) ? ((x < wm) ? x : (aam_floatv)wm) : (aam_floatv)0.0f;
        yc = (y > 0.0f) ? ((y < hm) ? y : (aam_floatv)hm) : (aam_floatv)0.0f;
        x0 = convert_int8(xc);
        y0 = convert_int8(yc);
        x0 = (x0 > w - 2) ? (aam_intv)(w - 2) : x0;
        y0 = (y0 > h - 2) ? (aam_intv)(h - 2) : y0;
    }
    const aam_floatv fx = xc - convert_float8(x0), fy = yc - convert_float8(y0);
    const aam_intv o = y0 * w + x0;
#if AAM_PAIR_LOADS
    /* each pixel with its right neighbour: one 8-byte load per row and lane */
#define AAM_GATHER(i) const aam_pair t##i = *(__global const aam_pair *)(frame + o.s##i), b##i = *(__global const aam_pair *)(frame + o.s##i + w);
#else
    /* four 4-byte loads per lane */
#define AAM_GATHER(i) const float2 t##i = (float2)(frame[o.s##i], frame[o.s##i + 1]), b##i = (float2)(frame[o.s##i + w], frame[o.s##i + w + 1]);
#endif
    AAM_EACH(AAM_GATHER)
#define AAM_TL(i) t##i.x
#define AAM_TR(i) t##i.y
#define AAM_BL(i) b##i.x
#define AAM_BR(i) b##i.y
    const aam_floatv tl = (aam_floatv)AAM_LANES(AAM_TL), tr = (aam_floatv)AAM_LANES(AAM_TR);
    const aam_floatv bl = (aam_floatv)AAM_LANES(AAM_BL), br = (aam_floatv)AAM_LANES(AAM_BR);
#undef AAM_GATHER
#undef AAM_TL
#undef AAM_TR
#undef AAM_BL
#undef AAM_BR
    const aam_floatv t = fx * (tr - tl) + tl, b = fx * (br - bl) + bl;
    const aam_floatv hv = fy * (b - t) + t - shift;
    return masked ? (keep ? hv : (aam_floatv)0.0f) : hv;
}

/* One vector of a run into the sums: its samples, its model texture g_bar + basis c (0 in the
 * padding) and the residual q = sd_est g_model - (g - mean_est). */
__attribute__((always_inline))
inline void aam_run_vector(__global const float *frame, const int w, const int h,
                           __global const aam_floatv *run_a, __global const aam_floatv *run_b,
                           __global const aam_floatv *run_mean, __global const aam_floatv *run_basis,
                           const float *cc, const int jv, const float ox, const float oy,
                           const float ux, const float uy, const float vx, const float vy,
                           const float mean_est, const float sd_est, const bool interior,
                           const bool masked, const int valid, aam_sums *s)
{
    const aam_floatv hv = aam_run_samples(frame, w, h, run_a, run_b, jv, ox, oy, ux, uy, vx, vy, mean_est,
                                          interior, masked, valid, &s->minus_outside);
    aam_floatv gm = run_mean[jv];
    /* unrolled: otherwise the loop's own bookkeeping outweighs its one FMA */
#pragma unroll
    for (int k = 0; k < N_MODES; ++k)
        gm = cc[k] * run_basis[k * AAM_RUN_VECTORS + jv] + gm;
    const aam_floatv q = sd_est * gm - hv;
    s->q += q;
    s->qq = q * q + s->qq;
    s->m += gm;
    s->mm = gm * gm + s->mm;
    s->qm = q * gm + s->qm;
}

#if AAM_ROBUST
/* One vector of a run for the robust error: its samples minus the exact mean, scaled by 1/sd,
 * minus the model texture (0 in the padding, where the samples are 0 too), then Geman-McClure. */
__attribute__((always_inline))
inline aam_floatv aam_run_robust(__global const float *frame, const int w, const int h,
                                 __global const aam_floatv *run_a, __global const aam_floatv *run_b,
                                 __global const aam_floatv *run_mean, __global const aam_floatv *run_basis,
                                 const float *cc, const int jv, const float ox, const float oy,
                                 const float ux, const float uy, const float vx, const float vy,
                                 const float mean, const float inv_sd, const float inv_sp2, const bool interior,
                                 const bool masked, const int valid, aam_intv *minus_outside)
{
    const aam_floatv hv = aam_run_samples(frame, w, h, run_a, run_b, jv, ox, oy, ux, uy, vx, vy, mean,
                                          interior, masked, valid, minus_outside);
    aam_floatv gm = run_mean[jv];
#pragma unroll
    for (int k = 0; k < N_MODES; ++k)
        gm = cc[k] * run_basis[k * AAM_RUN_VECTORS + jv] + gm;
    const aam_floatv r = hv * inv_sd - gm;
    const aam_floatv rr = r * r;
    return rr / (rr * inv_sp2 + 1.0f);
}
#endif

/* The affine map of triangle t of a shape (first vertex, edge vectors) and whether its three
 * vertices lie inside the image, clear of its last row and column: every position in the
 * triangle is a convex combination of them, so then every sample is inside (the margin covers
 * float32 rounding). */
__attribute__((always_inline))
inline bool aam_run_triangle(__global const float *shape, __global const int *tri_vert, const int t,
                             const float wm, const float hm, float *ox, float *oy, float *ux,
                             float *uy, float *vx, float *vy)
{
    const int a = 2 * tri_vert[3 * t], b = 2 * tri_vert[3 * t + 1], d = 2 * tri_vert[3 * t + 2];
    *ox = shape[a];
    *oy = shape[a + 1];
    *ux = shape[b] - *ox;
    *uy = shape[b + 1] - *oy;
    *vx = shape[d] - *ox;
    *vy = shape[d + 1] - *oy;
    bool interior = true;
    for (int q = 0; q < 3; ++q) {
        const float px = shape[2 * tri_vert[3 * t + q]], py = shape[2 * tri_vert[3 * t + q] + 1];
        interior = interior && px >= AAM_MARGIN && px <= wm - AAM_MARGIN && py >= AAM_MARGIN && py <= hm - AAM_MARGIN;
    }
    return interior;
}

#ifndef AAM_EST_RUNS
#define AAM_EST_RUNS 16  /* runs whose middle vector estimates a particle's mean and sd */
#endif
#define AAM_EST_STRIDE ((N_TRIS + AAM_EST_RUNS - 1) / AAM_EST_RUNS)


/*
 * \brief Score, one work-item per particle, pixels in triangle runs (CPU devices).
 *
 * The texture pixels are grouped by triangle, each group (run) padded to a multiple of
 * AAM_VEC, so that every vector of pixels lies in one triangle: its positions are
 * origin + alpha * edge1 + beta * edge2 with the triangle's affine map broadcast (four vector
 * FMAs for AAM_VEC pixels, no gathers). A triangle whose three vertices lie inside the image
 * takes the fast path (no clamp, no NaN test, no out-of-image count); its samples are the
 * same. The sums run over the same pixels as the reference's, in another order.
 *
 * Global size: n rounded up to a multiple of the local size; any local size. Work-items with
 * pid >= n return at once.
 *
 * Buffers (all global):
 *   frame     [h][w] float, row-major, grey levels
 *   shapes    [n][N_POINTS][2] float, (x, y) image pixels
 *   c         [n][N_MODES] float, appearance parameters
 *   tri_vert  [N_TRIS][3] int, the vertices of each run's triangle
 *   tri_run   [N_TRIS][2] int, (first pixel, pixel count) of each run; first is a multiple of AAM_VEC
 *   run_ab    [2][N_RUN_PIXELS] float, (alpha, beta): barycentric coordinates 1 and 2 (0 in padding)
 *   run_mean  [N_RUN_PIXELS] float, g_bar per run pixel (standardised texture space; 0 in padding)
 *   run_basis [N_MODES][N_RUN_PIXELS] float, Phi_g Phi_c,g per run pixel (0 in padding)
 *   E, rho    [n] float, out;  n_outside [n] int, out
 * run_ab, run_mean and run_basis are read as float8: their rows must be 32-byte aligned.
 * inv_two_s2 = 1 / (2 sigma_s^2); inv_sp2 = 1 / sigma_p^2 (read only where AAM_ROBUST).
 */
__kernel void aam_score_runs(__global const float *frame, const int w, const int h,
                             __global const float *shapes, __global const float *c, const int n,
                             __global const int *tri_vert, __global const int *tri_run,
                             __global const float *run_ab, __global const float *run_mean,
                             __global const float *run_basis, const float inv_two_s2, const float inv_sp2,
                             __global float *E_out, __global float *rho_out, __global int *n_outside)
{
    const int pid = get_global_id(0);
    if (pid >= n)
        return;
    __global const float *shape = shapes + (size_t)pid * 2 * N_POINTS;
    float cc[N_MODES];
    for (int k = 0; k < N_MODES; ++k)
        cc[k] = c[(size_t)pid * N_MODES + k];
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    __global const aam_floatv *ra = (__global const aam_floatv *)run_ab;
    __global const aam_floatv *rb = ra + AAM_RUN_VECTORS;
    __global const aam_floatv *rm = (__global const aam_floatv *)run_mean;
    __global const aam_floatv *rB = (__global const aam_floatv *)run_basis;
    float ox, oy, ux, uy, vx, vy;
#if AAM_ROBUST
    /* Pass 1: the exact mean and sd over every pixel (samples shifted by one of them against
     * cancellation; each run sums on its own, then into the totals). */
    int ignored = 0;
    const float shift = aam_bilinear(frame, w, h, shape[2 * tri_vert[0]], shape[2 * tri_vert[0] + 1], &ignored);
    float S1 = 0.0f, S2 = 0.0f;
    aam_intv no_count = 0;
    for (int t = 0; t < N_TRIS; ++t) {
        const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, &ox, &oy, &ux, &uy, &vx, &vy);
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        aam_floatv e1 = 0.0f, e2 = 0.0f;
        for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC) {
            const aam_floatv hv = aam_run_samples(frame, w, h, ra, rb, jv, ox, oy, ux, uy, vx, vy, shift, interior,
                                                  true, left, &no_count);
            e1 += hv;
            e2 = hv * hv + e2;
        }
        S1 += aam_hsum(e1);
        S2 += aam_hsum(e2);
    }
    const float m1 = S1 / (float)N_PIXELS;
    const float var = S2 / (float)N_PIXELS - m1 * m1;
    const float sd = var > 0.0f ? sqrt(var) : 0.0f;
    const float mean = shift + m1, inv_sd = sd > AAM_FLAT_STD ? 1.0f / sd : 0.0f;  /* flat: g_norm = 0 */
    /* Pass 2: the robust error of every pixel. */
    float E = 0.0f;
    aam_intv minus_outside = 0;
    for (int t = 0; t < N_TRIS; ++t) {
        const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, &ox, &oy, &ux, &uy, &vx, &vy);
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        aam_floatv acc = 0.0f;
        for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC)
            acc += aam_run_robust(frame, w, h, ra, rb, rm, rB, cc, jv, ox, oy, ux, uy, vx, vy, mean, inv_sd, inv_sp2,
                                  interior, true, left, &minus_outside);
        E += aam_hsum(acc);
    }
    E_out[pid] = E;
    rho_out[pid] = log1p(E * inv_two_s2);
    n_outside[pid] = -aam_hsumi(minus_outside);
#else
    /* Pass 1: the texture's mean and sd estimated from one vector of up to AAM_EST_RUNS runs
     * (samples shifted by one of them against cancellation). */
    int ignored = 0;
    const float shift = aam_bilinear(frame, w, h, shape[2 * tri_vert[0]], shape[2 * tri_vert[0] + 1], &ignored);
    aam_floatv e1 = 0.0f, e2 = 0.0f;
    aam_intv no_count = 0;
    int n_est = 0;
    for (int t = 0; t < N_TRIS; t += AAM_EST_STRIDE) {
        const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, &ox, &oy, &ux, &uy, &vx, &vy);
        /* the run's middle vector: nearer the triangle's centre than its first */
        const int count = tri_run[2 * t + 1], mid = (count - 1) / AAM_VEC / 2, valid = count - mid * AAM_VEC;
        const aam_floatv hv = aam_run_samples(frame, w, h, ra, rb, tri_run[2 * t] / AAM_VEC + mid, ox, oy, ux, uy, vx,
                                              vy, shift, interior, true, valid, &no_count);
        e1 += hv;
        e2 = hv * hv + e2;
        n_est += valid < AAM_VEC ? valid : AAM_VEC;
    }
    const float m1 = aam_hsum(e1) / (float)n_est;
    const float var_est = aam_hsum(e2) / (float)n_est - m1 * m1;
    const float mean_est = shift + m1, sd_est = var_est > 0.0f ? sqrt(var_est) : 0.0f;
    /* Pass 2: every pixel. Each run sums on its own, then into the totals (two-level
     * summation keeps float32 rounding over thousands of pixels small). */
    aam_sums s;
    s.q = s.qq = s.m = s.mm = s.qm = 0.0f;
    s.minus_outside = 0;
    for (int t = 0; t < N_TRIS; ++t) {
        const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, &ox, &oy, &ux, &uy, &vx, &vy);
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        const int full_end = first + count / AAM_VEC, rest = count % AAM_VEC;
        aam_sums r;
        r.q = r.qq = r.m = r.mm = r.qm = 0.0f;
        r.minus_outside = 0;
        if (interior) {
            for (int jv = first; jv < full_end; ++jv)
                aam_run_vector(frame, w, h, ra, rb, rm, rB, cc, jv, ox, oy, ux, uy, vx, vy, mean_est, sd_est, true, false, AAM_VEC, &r);
            if (rest)
                aam_run_vector(frame, w, h, ra, rb, rm, rB, cc, full_end, ox, oy, ux, uy, vx, vy, mean_est, sd_est, true, true, rest, &r);
        } else {
            for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC)
                aam_run_vector(frame, w, h, ra, rb, rm, rB, cc, jv, ox, oy, ux, uy, vx, vy, mean_est, sd_est, false, true, left, &r);
        }
        s.q += r.q;
        s.qq += r.qq;
        s.m += r.m;
        s.mm += r.mm;
        s.qm += r.qm;
        s.minus_outside += r.minus_outside;
    }
    const float E = aam_finish_E_est(aam_hsum(s.q), aam_hsum(s.qq), aam_hsum(s.m), aam_hsum(s.mm), aam_hsum(s.qm), sd_est);
    E_out[pid] = E;
    rho_out[pid] = log1p(E * inv_two_s2);
    n_outside[pid] = -aam_hsumi(s.minus_outside);
#endif
}
/* The lane macros are this block's own. */
#undef AAM_LANES
#undef AAM_EACH
#undef AAM_LANE_IDS
#undef AAM_RUN_VECTORS
#undef AAM_EST_STRIDE
#undef AAM_VEC
#endif /* AAM_RUNS */

/*
 * \brief Score, one work-group per particle (GPU devices).
 *
 * Global size (LOCAL_SIZE, n), local size (LOCAL_SIZE, 1); LOCAL_SIZE a power of two. The
 * work-items estimate the texture's mean and sd from one pixel each, then stride over the
 * pixels and combine their sums pairwise in local memory.
 *
 * Buffers (all global): frame, shapes, c, E, rho, n_outside as aam_score_runs, and
 *   pix_vert [3][N_PIXELS] int, vertex k of each pixel's triangle
 *   pix_w    [3][N_PIXELS] float, barycentric coordinate k of each pixel
 *   mean_tex [N_PIXELS] float, g_bar (standardised texture space)
 *   basis    [N_MODES][N_PIXELS] float, Phi_g Phi_c,g transposed
 */
/* a and b summed over the work-group into sums[0][0] and sums[1][0] (a tree in local memory);
 * every work-item of the group must call it. */
inline void aam_group_sum2(__local float (*sums)[LOCAL_SIZE], const int lid, const float a, const float b)
{
    sums[0][lid] = a;
    sums[1][lid] = b;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int s = LOCAL_SIZE / 2; s > 0; s >>= 1) {
        if (lid < s) {
            sums[0][lid] += sums[0][lid + s];
            sums[1][lid] += sums[1][lid + s];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}

__kernel __attribute__((reqd_work_group_size(LOCAL_SIZE, 1, 1)))
void aam_score_group(__global const float *frame, const int w, const int h,
                     __global const float *shapes, __global const float *c, const int n,
                     __global const int *pix_vert, __global const float *pix_w,
                     __global const float *mean_tex, __global const float *basis,
                     const float inv_two_s2, const float inv_sp2,
                     __global float *E_out, __global float *rho_out, __global int *n_outside)
{
    const int lid = get_local_id(0);
    const int pid = get_group_id(1);
    __local float sums[5][LOCAL_SIZE];
    __local int counts[LOCAL_SIZE];
    __global const float *shape = shapes + (size_t)(pid < n ? pid : 0) * 2 * N_POINTS;
#if AAM_ROBUST
    /* Pass 1: the exact mean and sd, the work-items striding over every pixel (samples shifted
     * by pixel 0's, which every work-item reads alike). */
    float a1 = 0.0f, a2 = 0.0f;
    int ignored = 0;
    const float2 p0 = aam_warp(shape, pix_vert, pix_w, 0);
    const float shift = aam_bilinear(frame, w, h, p0.x, p0.y, &ignored);
    if (pid < n) {
        for (int j = lid; j < N_PIXELS; j += LOCAL_SIZE) {
            const float2 pos = aam_warp(shape, pix_vert, pix_w, j);
            const float hv = aam_bilinear(frame, w, h, pos.x, pos.y, &ignored) - shift;
            a1 += hv;
            a2 = hv * hv + a2;
        }
    }
    aam_group_sum2(sums, lid, a1, a2);
    const float m1 = sums[0][0] / (float)N_PIXELS;
    const float var = sums[1][0] / (float)N_PIXELS - m1 * m1;
    const float sd = var > 0.0f ? sqrt(var) : 0.0f;
    const float mean = shift + m1, inv_sd = sd > AAM_FLAT_STD ? 1.0f / sd : 0.0f;
    barrier(CLK_LOCAL_MEM_FENCE);
    /* Pass 2: the robust error of every pixel. */
    float acc = 0.0f;
    int outside = 0;
    if (pid < n) {
        float cc[N_MODES];
        for (int k = 0; k < N_MODES; ++k)
            cc[k] = c[(size_t)pid * N_MODES + k];
        for (int j = lid; j < N_PIXELS; j += LOCAL_SIZE) {
            const float2 pos = aam_warp(shape, pix_vert, pix_w, j);
            const float hv = aam_bilinear(frame, w, h, pos.x, pos.y, &outside) - mean;
            float gm = mean_tex[j];
            for (int k = 0; k < N_MODES; ++k)
                gm = cc[k] * basis[k * N_PIXELS + j] + gm;
            const float r = hv * inv_sd - gm, rr = r * r;
            acc += rr / (rr * inv_sp2 + 1.0f);
        }
    }
    sums[0][lid] = acc;
    counts[lid] = outside;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int s = LOCAL_SIZE / 2; s > 0; s >>= 1) {
        if (lid < s) {
            sums[0][lid] += sums[0][lid + s];
            counts[lid] += counts[lid + s];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0 && pid < n) {
        E_out[pid] = sums[0][0];
        rho_out[pid] = log1p(sums[0][0] * inv_two_s2);
        n_outside[pid] = counts[0];
    }
#else
    /* Pass 1: the texture's mean and sd estimated from one pixel per work-item, spread over the
     * texture (the estimate only needs to be close, not exact). */
    float g_est = 0.0f;
    if (pid < n) {
        int ignored = 0;
        const float2 pe = aam_warp(shape, pix_vert, pix_w, (int)(((long)lid * N_PIXELS) / LOCAL_SIZE));
        g_est = aam_bilinear(frame, w, h, pe.x, pe.y, &ignored);
    }
    aam_group_sum2(sums, lid, g_est, g_est * g_est);
    const float mean_est = sums[0][0] / (float)LOCAL_SIZE;
    const float var_est = sums[1][0] / (float)LOCAL_SIZE - mean_est * mean_est;
    const float sd_est = var_est > 0.0f ? sqrt(var_est) : 0.0f;
    barrier(CLK_LOCAL_MEM_FENCE);  /* everyone has read the estimate before sums is reused */
    /* Pass 2: every pixel, the work-items striding over them. */
    float acc[5] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
    int outside = 0;
    if (pid < n) {
        float cc[N_MODES];
        for (int k = 0; k < N_MODES; ++k)
            cc[k] = c[(size_t)pid * N_MODES + k];
        for (int j = lid; j < N_PIXELS; j += LOCAL_SIZE)
            aam_accumulate_pixel(frame, w, h, shape, pix_vert, pix_w, mean_tex, basis, cc, j, mean_est, sd_est, acc, &outside);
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
        const float E = aam_finish_E_est(sums[0][0], sums[1][0], sums[2][0], sums[3][0], sums[4][0], sd_est);
        E_out[pid] = E;
        rho_out[pid] = log1p(E * inv_two_s2);
        n_outside[pid] = counts[0];
    }
#endif
}
