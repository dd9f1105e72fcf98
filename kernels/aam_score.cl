/*
 * aam_score.cl: the fused per-particle score (Hoffmann, Herbst, Hunter 2007, eqs. 3, 4, 16).
 *
 * For every particle: warp every texture pixel through its shape, sample bilinearly, normalise
 * photometrically (zero mean, unit variance over the n_pixels pixels), synthesise its model
 * texture g_model = g_bar + basis c (eq. 3) and return
 *     E   = sum_j (g_model_j - g_norm_j)^2                     (eq. 4)
 *     rho = log(1 + E / (2 sigma_s^2))                         (eq. 16)
 * and the number of samples whose position was off the image. The N x m texture matrix never
 * goes to memory; only five sums per particle are kept.
 *
 * The kernels ending in _robust compute instead the per-pixel robust error (Gross, Matthews and
 * Baker, "Active Appearance Models with Occlusion", 2006), with the Geman-McClure function
 *     E   = sum_j r_j^2 / (1 + r_j^2 / sigma_p^2),   r_j = g_norm_j - g_model_j
 * (about r^2 where a pixel fits, at most sigma_p^2 where it does not: an occluded pixel counts
 * as one outlier, not as its squared difference), rho as above. Its pixels need the exact
 * mean and sd first, so that path samples every pixel twice. Both errors are kernels of one
 * program, and the table sizes are arguments: one build serves a model's every table and error.
 *
 * aam_residuals_runs returns a search's residuals of each shape instead, aam_search_runs does
 * a search's whole regression phase on the device and aam_jacobian_runs its Levenberg-Marquardt
 * steps' Jacobian (CPU devices).
 *
 * Two variants compute the same function: aam_score_runs (one work-item per particle looping
 * over the pixels triangle by triangle in AAM_VEC-wide vectors, built where AAM_RUNS is 1: the
 * shape that wins on CPU devices) and aam_score_group (one work-group per particle with a local-memory reduction:
 * GPUs). Against float32 cancellation, both first estimate the texture's mean and sd from a
 * few of its samples, then sum the residuals q = sd_est g_model - (g - mean_est), which are
 * small for a good fit (aam_finish_E_est).
 */
#include "aam_common.h"


/* Accumulate one scalar pixel j into the five sums of the group kernel (residual
 * q = sd_est g_model - (g - mean_est), as aam_run_vector). */
inline void aam_accumulate_pixel(__global const float *frame, const int w, const int h,
                                 __global const float *shape, __global const int *pix_vert,
                                 __global const float *pix_w, __global const float *mean_tex,
                                 __global const float *basis, const float *cc, const int j, const int m,
                                 const float mean_est, const float sd_est, float *acc, int *outside)
{
    const float2 pos = aam_warp(shape, pix_vert, pix_w, j, m);
    const float hv = aam_bilinear(frame, w, h, pos.x, pos.y, outside) - mean_est;
    float gm = mean_tex[j];
    for (int k = 0; k < N_MODES; ++k)
        gm = cc[k] * basis[k * m + j] + gm;
    const float q = sd_est * gm - hv;
    acc[0] += q;
    acc[1] = q * q + acc[1];
    acc[2] += gm;
    acc[3] = gm * gm + acc[3];
    acc[4] = q * gm + acc[4];
}

#if AAM_RUNS
#include "aam_runs.h"


/* One vector of a run into the sums: its samples, its model texture g_bar + basis c (0 in the
 * padding) and the residual q = sd_est g_model - (g - mean_est). */
__attribute__((always_inline))
inline void aam_run_vector(__global const float *frame, const int w, const int h,
                           __global const aam_floatv *run_a, __global const aam_floatv *run_b,
                           __global const aam_floatv *run_model, const float *cc, const int jv, const float ox, const float oy,
                           const float ux, const float uy, const float vx, const float vy,
                           const float mean_est, const float sd_est, const bool interior,
                           const bool masked, const int valid, aam_sums *s)
{
    const aam_floatv hv = aam_run_samples(frame, w, h, run_a, run_b, jv, ox, oy, ux, uy, vx, vy, mean_est,
                                          interior, masked, valid, &s->minus_outside);
    /* the vector's model: g_bar then the N_MODES basis vectors, side by side */
    __global const aam_floatv *mb = run_model + jv * (N_MODES + 1);
    aam_floatv gm = mb[0];
    /* unrolled: otherwise the loop's own bookkeeping outweighs its one FMA */
#pragma unroll
    for (int k = 0; k < N_MODES; ++k)
        gm = cc[k] * mb[k + 1] + gm;
    const aam_floatv q = sd_est * gm - hv;
    s->q += q;
    s->qq = q * q + s->qq;
    s->m += gm;
    s->mm = gm * gm + s->mm;
    s->qm = q * gm + s->qm;
}

/* One vector of a run for the robust error: its samples minus the exact mean, scaled by 1/sd,
 * minus the model texture (0 in the padding, where the samples are 0 too), then Geman-McClure. */
__attribute__((always_inline))
inline aam_floatv aam_run_robust(__global const float *frame, const int w, const int h,
                                 __global const aam_floatv *run_a, __global const aam_floatv *run_b,
                                 __global const aam_floatv *run_model, const float *cc, const int jv, const float ox, const float oy,
                                 const float ux, const float uy, const float vx, const float vy,
                                 const float mean, const float inv_sd, const float inv_sp2, const bool interior,
                                 const bool masked, const int valid, aam_intv *minus_outside)
{
    const aam_floatv hv = aam_run_samples(frame, w, h, run_a, run_b, jv, ox, oy, ux, uy, vx, vy, mean,
                                          interior, masked, valid, minus_outside);
    __global const aam_floatv *mb = run_model + jv * (N_MODES + 1);
    aam_floatv gm = mb[0];
#pragma unroll
    for (int k = 0; k < N_MODES; ++k)
        gm = cc[k] * mb[k + 1] + gm;
    const aam_floatv r = hv * inv_sd - gm;
    const aam_floatv rr = r * r;
    return rr / (rr * inv_sp2 + 1.0f);
}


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
 * Sizes: n particles of n_points landmarks; n_pixels texture pixels in n_tris runs of
 * run_vectors * AAM_VEC run pixels in all (each run padded to a multiple of AAM_VEC).
 * Buffers (all global):
 *   frame     [h][w] float, row-major, grey levels
 *   shapes    [n][n_points][2] float, (x, y) image pixels
 *   c         [n][N_MODES] float, appearance parameters
 *   tri_vert  [n_tris][3] int, the vertices of each run's triangle
 *   tri_run   [n_tris][2] int, (first pixel, pixel count) of each run; first is a multiple of AAM_VEC
 *   run_ab    [2][run_vectors * AAM_VEC] float, (alpha, beta): barycentric coordinates 1 and 2 (0 in padding)
 *   run_model [run_vectors][N_MODES + 1][AAM_VEC] float, per vector of run pixels g_bar (standardised
 *             texture space) then the N_MODES columns of Phi_g Phi_c,g (0 in padding): one stream,
 *             its offsets constants, where separate rows would be N_MODES + 1 streams
 *             run_vectors apart
 *   E, rho    [n] float, out;  n_outside [n] int, out
 * run_ab and run_model are read as float8: they must be 32-byte aligned.
 * inv_two_s2 = 1 / (2 sigma_s^2); inv_sp2 = 1 / sigma_p^2 (read only by aam_score_runs_robust).
 * est_runs: the runs (every ceil(n_tris / est_runs)-th) whose middle vector estimates a particle's
 * mean and sd for eq. 4's error, at least 1 (the robust error's pass 1 is exact and reads none).
 * Particle pid's work, robust: the robust error (a constant where it is inlined).
 */
__attribute__((always_inline))
inline void aam_score_runs_one(__global const float *frame, const int w, const int h,
                               __global const float *shapes, __global const float *c, const int n,
                               const int n_points, const int n_pixels, const int n_tris, const int run_vectors,
                               __global const int *tri_vert, __global const int *tri_run,
                               __global const float *run_ab, __global const float *run_model,
                               const float inv_two_s2, const float inv_sp2, const int est_runs,
                               __global float *E_out, __global float *rho_out, __global int *n_outside,
                               const int pid, const bool robust)
{
    __global const float *shape = shapes + (size_t)pid * 2 * n_points;
    float cc[N_MODES];
    for (int k = 0; k < N_MODES; ++k)
        cc[k] = c[(size_t)pid * N_MODES + k];
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    /* one test of the shape's landmarks, where most shapes lie inside: no test per run */
    const bool inside = aam_shape_inside(shape, n_points, wm, hm);
    __global const aam_floatv *ra = (__global const aam_floatv *)run_ab;
    __global const aam_floatv *rb = ra + run_vectors;
    __global const aam_floatv *rmod = (__global const aam_floatv *)run_model;
    float ox, oy, ux, uy, vx, vy;
    if (robust) {
        /* Pass 1: the exact mean and sd over every pixel (samples shifted by one of them against
         * cancellation; each run sums on its own, then into the totals). */
        int ignored = 0;
        const float shift = aam_bilinear(frame, w, h, shape[2 * tri_vert[0]], shape[2 * tri_vert[0] + 1], &ignored);
        float S1 = 0.0f, S2 = 0.0f;
        aam_intv no_count = 0;
        for (int t = 0; t < n_tris; ++t) {
            const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, inside, &ox, &oy, &ux, &uy, &vx, &vy);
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
        const float m1 = S1 / (float)n_pixels;
        const float var = S2 / (float)n_pixels - m1 * m1;
        const float sd = var > 0.0f ? sqrt(var) : 0.0f;
        const float mean = shift + m1, inv_sd = sd > AAM_FLAT_STD ? 1.0f / sd : 0.0f;  /* flat: g_norm = 0 */
        /* Pass 2: the robust error of every pixel. */
        float E = 0.0f;
        aam_intv minus_outside = 0;
        for (int t = 0; t < n_tris; ++t) {
            const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, inside, &ox, &oy, &ux, &uy, &vx, &vy);
            const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
            aam_floatv acc = 0.0f;
            for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC)
                acc += aam_run_robust(frame, w, h, ra, rb, rmod, cc, jv, ox, oy, ux, uy, vx, vy, mean,
                                      inv_sd, inv_sp2, interior, true, left, &minus_outside);
            E += aam_hsum(acc);
        }
        E_out[pid] = E;
        rho_out[pid] = log1p(E * inv_two_s2);
        n_outside[pid] = -aam_hsumi(minus_outside);
        return;
    }
    /* Pass 1: the texture's mean and sd estimated from one vector of up to est_runs runs
     * (samples shifted by one of them against cancellation). */
    int ignored = 0;
    const float shift = aam_bilinear(frame, w, h, shape[2 * tri_vert[0]], shape[2 * tri_vert[0] + 1], &ignored);
    aam_floatv e1 = 0.0f, e2 = 0.0f;
    aam_intv no_count = 0;
    int n_est = 0;
    const int est_stride = (n_tris + est_runs - 1) / est_runs;
    for (int t = 0; t < n_tris; t += est_stride) {
        const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, inside, &ox, &oy, &ux, &uy, &vx, &vy);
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
    for (int t = 0; t < n_tris; ++t) {
        const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, inside, &ox, &oy, &ux, &uy, &vx, &vy);
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        const int full_end = first + count / AAM_VEC, rest = count % AAM_VEC;
        aam_sums r;
        r.q = r.qq = r.m = r.mm = r.qm = 0.0f;
        r.minus_outside = 0;
        if (interior) {
            for (int jv = first; jv < full_end; ++jv)
                aam_run_vector(frame, w, h, ra, rb, rmod, cc, jv, ox, oy, ux, uy, vx, vy, mean_est, sd_est,
                               true, false, AAM_VEC, &r);
            if (rest)
                aam_run_vector(frame, w, h, ra, rb, rmod, cc, full_end, ox, oy, ux, uy, vx, vy, mean_est,
                               sd_est, true, true, rest, &r);
        } else {
            for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC)
                aam_run_vector(frame, w, h, ra, rb, rmod, cc, jv, ox, oy, ux, uy, vx, vy, mean_est, sd_est,
                               false, true, left, &r);
        }
        s.q += r.q;
        s.qq += r.qq;
        s.m += r.m;
        s.mm += r.mm;
        s.qm += r.qm;
        s.minus_outside += r.minus_outside;
    }
    const float E = aam_finish_E_est(aam_hsum(s.q), aam_hsum(s.qq), aam_hsum(s.m), aam_hsum(s.mm), aam_hsum(s.qm), sd_est,
                                     n_pixels);
    E_out[pid] = E;
    rho_out[pid] = log1p(E * inv_two_s2);
    n_outside[pid] = -aam_hsumi(s.minus_outside);
}

/* The two entry points of the runs score: eq. 4's error and the robust one. Two kernels of one
 * program rather than a run-time branch in one (that measured 5-8% slower for eq. 4's error),
 * and rather than two builds. */
__kernel void aam_score_runs(__global const float *frame, const int w, const int h,
                             __global const float *shapes, __global const float *c, const int n,
                             const int n_points, const int n_pixels, const int n_tris, const int run_vectors,
                             __global const int *tri_vert, __global const int *tri_run,
                             __global const float *run_ab, __global const float *run_model,
                             const float inv_two_s2, const float inv_sp2, const int est_runs,
                             __global float *E_out, __global float *rho_out, __global int *n_outside)
{
    const int pid = get_global_id(0);
    if (pid < n)
        aam_score_runs_one(frame, w, h, shapes, c, n, n_points, n_pixels, n_tris, run_vectors, tri_vert, tri_run, run_ab,
                           run_model, inv_two_s2, inv_sp2, est_runs, E_out, rho_out, n_outside, pid, false);
}

__kernel void aam_score_runs_robust(__global const float *frame, const int w, const int h,
                                    __global const float *shapes, __global const float *c, const int n,
                                    const int n_points, const int n_pixels, const int n_tris, const int run_vectors,
                                    __global const int *tri_vert, __global const int *tri_run,
                                    __global const float *run_ab, __global const float *run_model,
                                    const float inv_two_s2, const float inv_sp2, const int est_runs,
                                    __global float *E_out, __global float *rho_out, __global int *n_outside)
{
    const int pid = get_global_id(0);
    if (pid < n)
        aam_score_runs_one(frame, w, h, shapes, c, n, n_points, n_pixels, n_tris, run_vectors, tri_vert, tri_run, run_ab,
                           run_model, inv_two_s2, inv_sp2, est_runs, E_out, rho_out, n_outside, pid, true);
}
/*
 * \brief A search's residuals of every shape, in triangle runs (CPU devices):
 *   r[i][j] = standardise(texture_i)_j - (g_bar_j + sum_k c[i][k] basis[k][j]),  E[i] = sum_j r[i][j]^2
 * (aamtrack.texture.residuals of the sampled textures and eq. 3's model textures), so that the
 * host receives what it multiplies by instead of standardising and subtracting on its side.
 *
 * Work-item i: shape i. Its samples stored where run_dst says (texture order) with their exact
 * mean and sd (pass 1, the samples shifted by one of them), then each read back, standardised,
 * the model texture subtracted and stored in its place (pass 2: no second sampling). A flat texture (sd at most
 * AAM_FLAT_STD) standardises to zeros. Buffers as aam_score_runs, and run_dst
 * [run_vectors * AAM_VEC] int (the texture pixel of each run pixel, any value in the padding),
 * r [n][n_pixels] float out, E [n] float out (the float32 residuals' squares, summed per run
 * and then in aam_real).
 */
/* The residuals of one shape (aam_residuals_runs' two passes), stored in texture order through
 * run_dst (texture_order) or in run order, AAM_VEC-aligned with 0 in the padding (a search's
 * own buffers: no scatter and gather); returns E (the float32 squares, summed per run and then
 * in aam_real) and counts the samples off the image into *outside. */
__attribute__((always_inline))
inline aam_real aam_shape_residuals(__global const float *frame, const int w, const int h,
                                    __global const float *shape, const float *cc, const int n_pixels,
                                    const int n_tris, const int run_vectors, __global const int *tri_vert,
                                    __global const int *tri_run, __global const float *run_ab,
                                    __global const float *run_model, __global const int *run_dst,
                                    __global float *out, const bool texture_order, int *outside)
{
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    __global const aam_floatv *ra = (__global const aam_floatv *)run_ab;
    __global const aam_floatv *rb = ra + run_vectors;
    __global const aam_floatv *rmod = (__global const aam_floatv *)run_model;
    __global const aam_intv *dst = (__global const aam_intv *)run_dst;
    __global aam_floatv *outv = (__global aam_floatv *)out;
    float ox, oy, ux, uy, vx, vy;
    /* Pass 1: the samples (minus one of them, against cancellation) stored, and their exact
     * mean and sd (each run sums on its own, then into the totals). */
    int ignored = 0;
    const float shift = aam_bilinear(frame, w, h, shape[2 * tri_vert[0]], shape[2 * tri_vert[0] + 1], &ignored);
    aam_real S1 = 0, S2 = 0;
    aam_intv minus_outside = 0;
    for (int t = 0; t < n_tris; ++t) {
        const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, false, &ox, &oy, &ux, &uy, &vx, &vy);
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        aam_floatv e1 = 0.0f, e2 = 0.0f;
        for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC) {
            const aam_floatv hv = aam_run_samples(frame, w, h, ra, rb, jv, ox, oy, ux, uy, vx, vy, shift, interior,
                                                  true, left, &minus_outside);
            e1 += hv;
            e2 = hv * hv + e2;
            if (texture_order) {
                const aam_intv d = dst[jv];
#define AAM_STORE(i) if (i < left) out[d.s##i] = hv.s##i;
                AAM_EACH(AAM_STORE)
#undef AAM_STORE
            } else {
                outv[jv] = hv;
            }
        }
        S1 += aam_hsum(e1);
        S2 += aam_hsum(e2);
    }
    const aam_real m1 = S1 / n_pixels, var = S2 / n_pixels - m1 * m1;
    const aam_real sd = var > 0 ? sqrt(var) : 0;
    const float mean = (float)m1, inv_sd = sd > (aam_real)AAM_FLAT_STD ? (float)(1 / sd) : 0.0f;
    /* Pass 2: every pixel's residual, from its stored sample (0 in the padding, where the
     * model texture is 0 too), stored in its place. */
    aam_real E = 0;
    for (int t = 0; t < n_tris; ++t) {
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        aam_floatv acc = 0.0f;
        for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC) {
            const aam_intv d = dst[jv];
            aam_floatv hv;
            if (texture_order) {
#define AAM_LOAD(i) (i < left ? out[d.s##i] : mean)
                hv = (aam_floatv)AAM_LANES(AAM_LOAD) - mean;
#undef AAM_LOAD
            } else {
                hv = outv[jv] - mean;
                hv = (AAM_LANE_IDS < left) ? hv : (aam_floatv)0.0f;
            }
            __global const aam_floatv *mb = rmod + jv * (N_MODES + 1);
            aam_floatv gm = mb[0];
#pragma unroll
            for (int k = 0; k < N_MODES; ++k)
                gm = cc[k] * mb[k + 1] + gm;
            const aam_floatv q = hv * inv_sd - gm;
            acc = q * q + acc;
            if (texture_order) {
#define AAM_STORE(i) if (i < left) out[d.s##i] = q.s##i;
                AAM_EACH(AAM_STORE)
#undef AAM_STORE
            } else {
                outv[jv] = q;
            }
        }
        E += aam_hsum(acc);
    }
    *outside -= aam_hsumi(minus_outside);
    return E;
}

__kernel void aam_residuals_runs(__global const float *frame, const int w, const int h,
                                 __global const float *shapes, __global const float *c, const int n,
                                 const int n_points, const int n_pixels, const int n_tris, const int run_vectors,
                                 __global const int *tri_vert, __global const int *tri_run,
                                 __global const float *run_ab, __global const float *run_model,
                                 __global const int *run_dst, __global float *r_out, __global float *E_out,
                                 __global int *n_outside)
{
    const int pid = get_global_id(0);
    if (pid >= n)
        return;
    float cc[N_MODES];
    for (int k = 0; k < N_MODES; ++k)
        cc[k] = c[(size_t)pid * N_MODES + k];
    int outside = 0;
    const aam_real E = aam_shape_residuals(frame, w, h, shapes + (size_t)pid * 2 * n_points, cc, n_pixels, n_tris,
                                           run_vectors, tri_vert, tri_run, run_ab, run_model, run_dst,
                                           r_out + (size_t)pid * n_pixels, true, &outside);
    E_out[pid] = (float)E;
    n_outside[pid] = outside;
}

/* Eq. 2 placed by a pose: shape[i] = A(p) (mean_shape[i] + sum_k c_k shape_basis[k][i]) + t,
 * A(p) = [[1 + p0, -p1], [p1, 1 + p0]], t = (p2, p3), written as (x, y) pairs. */
inline void aam_make_shape(const aam_real *p, const float *cc, __global const float *mean_shape,
                           __global const float *shape_basis, const int n_points, __global float *shape)
{
    const aam_real s = 1 + p[0], b = p[1];
    for (int i = 0; i < n_points; ++i) {
        aam_real x = mean_shape[2 * i], y = mean_shape[2 * i + 1];
        for (int k = 0; k < N_MODES; ++k) {
            x += (aam_real)cc[k] * shape_basis[(k * n_points + i) * 2];
            y += (aam_real)cc[k] * shape_basis[(k * n_points + i) * 2 + 1];
        }
        shape[2 * i] = (float)(s * x - b * y + p[2]);
        shape[2 * i + 1] = (float)(b * x + s * y + p[3]);
    }
}

/* A search takes an accepted candidate's state: its pose, appearance and the appearance's
 * float32 copy (the one the shapes and model textures are made of). */
inline void aam_take_state(aam_real *p, aam_real *c, float *cc, const aam_real *p_new, const aam_real *c_new,
                           const float *cc_new)
{
    for (int j = 0; j < 4; ++j)
        p[j] = p_new[j];
    for (int k = 0; k < N_MODES; ++k) {
        c[k] = c_new[k];
        cc[k] = cc_new[k];
    }
}

#define AAM_N_PARAMS (4 + N_MODES)
#define AAM_RECORD (AAM_N_PARAMS + 6)  /* a search record's fields before its history */
#define AAM_KP ((AAM_N_PARAMS + 3) / 4 * 4)  /* the Jacobian's rows in the scratch: K rounded up to 4 */

/* The affine map of triangle t of a shape: (first vertex, edge 1, edge 2) as
 * a[0..1], a[2..3], a[4..5] (x, y each). */
inline void aam_triangle_map(__global const float *shape, __global const int *tri_vert, const int t, float *a)
{
    const int i0 = 2 * tri_vert[3 * t], i1 = 2 * tri_vert[3 * t + 1], i2 = 2 * tri_vert[3 * t + 2];
    a[0] = shape[i0];
    a[1] = shape[i0 + 1];
    a[2] = shape[i1] - a[0];
    a[3] = shape[i1 + 1] - a[1];
    a[4] = shape[i2] - a[0];
    a[5] = shape[i2 + 1] - a[1];
}

/* Pass 1 of the gradient Jacobian of a state (aam_jacobian_runs): with its image shape in
 * `shape` and its reference shape (no pose) in `ref`, t0 (the texture minus one of its samples)
 * and the raw rows J_raw are stored per vector of run pixels in scr [run_vectors][stride][AAM_VEC]
 * (slot 0: t0, slots 1 to K: J_raw; 0 in the padding). Then the standardisation's constants:
 * the mean and 1 / sd of t0 (0 for a flat texture, which is returned as true), each row's mean
 * mj and its mean against the standardised t0, gj. s and b: the pose's 1 + p0 and p1. */
__attribute__((always_inline))
inline bool aam_jacobian_raw(__global const float *frame, const int w, const int h, __global const float *shape,
                             __global const float *ref, __global const float *shape_basis, const int n_points,
                             const int n_pixels, const int n_tris, const int run_vectors, __global const int *tri_vert,
                             __global const int *tri_run, __global const float *run_ab, const float s, const float b,
                             const float step, __global aam_floatv *scr, const int stride, float *mean, float *inv_sd,
                             float *mj, float *gj)
{
    const int K = AAM_N_PARAMS;
    const float inv_2step = 0.5f / step;
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    __global const aam_floatv *ra = (__global const aam_floatv *)run_ab;
    __global const aam_floatv *rb = ra + run_vectors;
    int ignored = 0;
    const float shift = aam_bilinear(frame, w, h, shape[2 * tri_vert[0]], shape[2 * tri_vert[0] + 1], &ignored);
    aam_intv unused = 0;
    aam_real S1 = 0, S2 = 0, SJ[AAM_N_PARAMS], TJ[AAM_N_PARAMS];
    for (int j = 0; j < K; ++j)
        SJ[j] = TJ[j] = 0;
    for (int t = 0; t < n_tris; ++t) {
        float a[6], r[6], md[N_MODES][6];
        aam_triangle_map(shape, tri_vert, t, a);
        aam_triangle_map(ref, tri_vert, t, r);
        for (int k = 0; k < N_MODES; ++k)
            aam_triangle_map(shape_basis + (size_t)k * 2 * n_points, tri_vert, t, md[k]);
        /* the fast path where the shifted triangles stay inside too */
        bool interior = true;
        for (int q = 0; q < 3; ++q) {
            const float px = shape[2 * tri_vert[3 * t + q]], py = shape[2 * tri_vert[3 * t + q] + 1];
            interior = interior && px >= step + AAM_MARGIN && px <= wm - step - AAM_MARGIN &&
                       py >= step + AAM_MARGIN && py <= hm - step - AAM_MARGIN;
        }
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        aam_floatv e1 = 0.0f, e2 = 0.0f, sj[AAM_N_PARAMS], tj[AAM_N_PARAMS];
        for (int j = 0; j < K; ++j)
            sj[j] = tj[j] = 0.0f;
        for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC) {
            const aam_floatv t0 = aam_run_samples(frame, w, h, ra, rb, jv, a[0], a[1], a[2], a[3], a[4], a[5], shift,
                                                  interior, true, left, &unused);
            const aam_floatv tx1 = aam_run_samples(frame, w, h, ra, rb, jv, a[0] + step, a[1], a[2], a[3], a[4], a[5],
                                                   0.0f, interior, true, left, &unused);
            const aam_floatv tx2 = aam_run_samples(frame, w, h, ra, rb, jv, a[0] - step, a[1], a[2], a[3], a[4], a[5],
                                                   0.0f, interior, true, left, &unused);
            const aam_floatv ty1 = aam_run_samples(frame, w, h, ra, rb, jv, a[0], a[1] + step, a[2], a[3], a[4], a[5],
                                                   0.0f, interior, true, left, &unused);
            const aam_floatv ty2 = aam_run_samples(frame, w, h, ra, rb, jv, a[0], a[1] - step, a[2], a[3], a[4], a[5],
                                                   0.0f, interior, true, left, &unused);
            const aam_floatv Ix = (tx1 - tx2) * inv_2step, Iy = (ty1 - ty2) * inv_2step;
            const aam_floatv gx = s * Ix + b * Iy, gy = s * Iy - b * Ix;
            const aam_floatv al = ra[jv], be = rb[jv];
            const aam_floatv rx = be * r[4] + (al * r[2] + r[0]), ry = be * r[5] + (al * r[3] + r[1]);
            __global aam_floatv *slot = scr + (size_t)jv * stride;
            aam_floatv J[AAM_N_PARAMS];
            J[0] = gx * rx + gy * ry;
            J[1] = gy * rx - gx * ry;
            J[2] = gx;
            J[3] = gy;
            for (int k = 0; k < N_MODES; ++k)
                J[4 + k] = gx * (be * md[k][4] + (al * md[k][2] + md[k][0])) + gy * (be * md[k][5] + (al * md[k][3] + md[k][1]));
            slot[0] = t0;
            e1 += t0;
            e2 = t0 * t0 + e2;
            for (int j = 0; j < K; ++j) {
                slot[1 + j] = J[j];
                sj[j] += J[j];
                tj[j] = J[j] * t0 + tj[j];
            }
        }
        S1 += aam_hsum(e1);
        S2 += aam_hsum(e2);
        for (int j = 0; j < K; ++j) {
            SJ[j] += aam_hsum(sj[j]);
            TJ[j] += aam_hsum(tj[j]);
        }
    }
    const aam_real m1 = S1 / n_pixels, var = S2 / n_pixels - m1 * m1;
    const aam_real sd = var > 0 ? sqrt(var) : 0;
    const bool flat = !(sd > (aam_real)AAM_FLAT_STD);
    *mean = (float)m1;
    *inv_sd = flat ? 0.0f : (float)(1 / sd);
    for (int j = 0; j < K; ++j) {
        mj[j] = (float)(SJ[j] / n_pixels);
        gj[j] = flat ? 0.0f : (float)((TJ[j] - m1 * SJ[j]) / (sd * n_pixels));
    }
    return flat;
}

/* The normal matrix JJ = J J^T of the K rows stored in scr [run_vectors][stride][AAM_VEC] from
 * slot 1 (rows K to AAM_KP - 1 zero), in blocks of 4 x 4 rows: 16 vector sums, each a float32 sum
 * per lane over the vectors. */
inline void aam_normal_matrix(__global const aam_floatv *scr, const int stride, const int run_vectors,
                              aam_real JJ[AAM_N_PARAMS][AAM_N_PARAMS])
{
    for (int a0 = 0; a0 < AAM_KP; a0 += 4)
        for (int b0 = a0; b0 < AAM_KP; b0 += 4) {
            aam_floatv acc[4][4];
            for (int i = 0; i < 4; ++i)
                for (int j = 0; j < 4; ++j)
                    acc[i][j] = 0.0f;
            for (int jv = 0; jv < run_vectors; ++jv) {
                __global const aam_floatv *slot = scr + (size_t)jv * stride + 1;
                const aam_floatv x0 = slot[a0], x1 = slot[a0 + 1], x2 = slot[a0 + 2], x3 = slot[a0 + 3];
#pragma unroll
                for (int j = 0; j < 4; ++j) {
                    const aam_floatv y = slot[b0 + j];
                    acc[0][j] = x0 * y + acc[0][j];
                    acc[1][j] = x1 * y + acc[1][j];
                    acc[2][j] = x2 * y + acc[2][j];
                    acc[3][j] = x3 * y + acc[3][j];
                }
            }
            for (int i = 0; i < 4; ++i)
                for (int j = 0; j < 4; ++j)
                    if (a0 + i < AAM_N_PARAMS && b0 + j < AAM_N_PARAMS)
                        JJ[a0 + i][b0 + j] = JJ[b0 + j][a0 + i] = aam_hsum(acc[i][j]);
        }
}

/* x = A^-1 y by Gaussian elimination with partial pivoting (A and y destroyed); false where a
 * pivot is exactly 0 (the matrix is singular, as LAPACK's dgesv reports it). */
inline bool aam_solve(aam_real A[AAM_N_PARAMS][AAM_N_PARAMS], aam_real *y, aam_real *x)
{
    const int K = AAM_N_PARAMS;
    for (int col = 0; col < K; ++col) {
        int piv = col;
        aam_real best = A[col][col] < 0 ? -A[col][col] : A[col][col];
        for (int row = col + 1; row < K; ++row) {
            const aam_real v = A[row][col] < 0 ? -A[row][col] : A[row][col];
            if (v > best) {
                best = v;
                piv = row;
            }
        }
        if (!(best != 0))
            return false;
        if (piv != col) {
            for (int j = 0; j < K; ++j) {
                const aam_real tmp = A[col][j];
                A[col][j] = A[piv][j];
                A[piv][j] = tmp;
            }
            const aam_real tmp = y[col];
            y[col] = y[piv];
            y[piv] = tmp;
        }
        for (int row = col + 1; row < K; ++row) {
            const aam_real f = A[row][col] / A[col][col];
            for (int j = col; j < K; ++j)
                A[row][j] -= f * A[col][j];
            y[row] -= f * y[col];
        }
    }
    for (int row = K - 1; row >= 0; --row) {
        aam_real v = y[row];
        for (int j = row + 1; j < K; ++j)
            v -= A[row][j] * x[j];
        x[row] = v / A[row][row];
    }
    return true;
}


/*
 * \brief An AAM search, one work-item per state (CPU devices): aamtrack.backends.base.
 * Backend._search on the device, with no host round trip per step.
 *
 * The regression phase: from state (p, c) (c already clipped), its residuals r
 * (aam_shape_residuals, run order), then per iteration the update delta = R r (eqs. 5, 6),
 * tried with damping[0], damping[1], ... in turn: the state p o (f delta_p), clip(c + f
 * delta_c) (limit[k] = |c_k| at most) is taken where its E (rounded to float, as the host
 * compares) is lower. It stops when no factor lowers E (converged), when the relative decrease
 * (E_old - E_new) / E_old is below tol (converged), or after max_iter iterations.
 *
 * Then up to lm_steps Levenberg-Marquardt steps: the gradient Jacobian J at the state
 * (aam_jacobian_raw, standardised in place), JJ = J J^T (aam_normal_matrix) and J r;
 * for each mu of lm_damping, (JJ + mu (diag(JJ) + 1e-12)) x = -J r (aam_solve; a singular
 * system is left out), the candidate p o x_p, clip(c + x_c); the one of lowest E is taken where
 * it lowers E, else (or where a candidate's E is NaN) the search ends. The state's arithmetic
 * is in aam_real.
 *
 * Global size: n rounded up to a multiple of the local size; any local size. Sizes and the
 * buffers frame, tri_vert, tri_run, run_ab, run_model, run_dst as aam_residuals_runs, and
 *   states [n][4 + N_MODES] float: the starting poses p and appearance parameters c
 *   mean_shape [n_points][2], shape_basis [N_MODES][n_points][2] float: eq. 2 (x, y)
 *   run_update [run_vectors][4 + N_MODES][AAM_VEC] float: per vector of run pixels the
 *             columns of R (0 in the padding), 32-byte aligned
 *   limit [N_MODES], damping [n_damping] float
 *   lm_damping [n_lm] float; step: the gradient's difference, pixels each side
 *   shape_scratch [n][2][n_points][2], r_scratch [n][3][run_vectors * AAM_VEC],
 *   jac_scratch [n][run_vectors][1 + AAM_KP][AAM_VEC] float: work space (32-byte aligned)
 *   r_out [n][n_pixels] float out: the final residuals (texture order)
 *   record [n][AAM_RECORD + max_iter + 1 + lm_steps] float out, one copy back for all of a
 *             state's results: the final p, c and E, then n_outside, the iteration the
 *             regression stopped at, its accepted steps, whether it converged and the accepted
 *             Levenberg-Marquardt steps (ints, their bits stored as floats: as_float), then E at
 *             the start and after each accepted step (the rest of the history left as it was).
 */
__kernel void aam_search_runs(__global const float *frame, const int w, const int h,
                              __global const float *states, const int n,
                              const int n_points, const int n_pixels, const int n_tris, const int run_vectors,
                              __global const int *tri_vert, __global const int *tri_run,
                              __global const float *run_ab, __global const float *run_model,
                              __global const int *run_dst, __global const float *mean_shape,
                              __global const float *shape_basis, __global const float *run_update,
                              __global const float *limit, __global const float *damping, const int n_damping,
                              const float tol, const int max_iter, const int lm_steps,
                              __global const float *lm_damping, const int n_lm, const float step,
                              __global float *shape_scratch, __global float *r_scratch, __global float *jac_scratch,
                              __global float *r_out, __global float *record)
{
    const int pid = get_global_id(0);
    if (pid >= n)
        return;
    const int run_pixels = run_vectors * AAM_VEC;
    __global float *shape = shape_scratch + (size_t)pid * 4 * n_points;
    __global float *ref = shape + 2 * n_points;
    __global float *r_cur = r_scratch + (size_t)pid * 3 * run_pixels;
    __global float *r_new = r_cur + run_pixels;
    __global float *r_best = r_new + run_pixels;
    __global float *rec = record + (size_t)pid * (AAM_RECORD + max_iter + 1 + lm_steps);
    __global float *hist = rec + AAM_RECORD;
    aam_real p[4], c[N_MODES];
    float cc[N_MODES];
    for (int j = 0; j < 4; ++j)
        p[j] = states[(size_t)pid * AAM_N_PARAMS + j];
    for (int k = 0; k < N_MODES; ++k) {
        c[k] = states[(size_t)pid * AAM_N_PARAMS + 4 + k];
        cc[k] = (float)c[k];
    }
    aam_make_shape(p, cc, mean_shape, shape_basis, n_points, shape);
    int outside = 0;
    aam_real E = (float)aam_shape_residuals(frame, w, h, shape, cc, n_pixels, n_tris, run_vectors, tri_vert, tri_run,
                                            run_ab, run_model, run_dst, r_cur, false, &outside);
    hist[0] = (float)E;
    int it = 0, n_steps = 0, done = 0;
    __global const aam_floatv *rupd = (__global const aam_floatv *)run_update;
    for (it = 1; it <= max_iter; ++it) {
        /* delta = R r, in float32 sums per lane */
        aam_floatv acc[AAM_N_PARAMS];
        for (int j = 0; j < AAM_N_PARAMS; ++j)
            acc[j] = 0.0f;
        __global const aam_floatv *rv = (__global const aam_floatv *)r_cur;
        for (int jv = 0; jv < run_vectors; ++jv) {
            const aam_floatv x = rv[jv];
            __global const aam_floatv *col = rupd + jv * AAM_N_PARAMS;
#pragma unroll
            for (int j = 0; j < AAM_N_PARAMS; ++j)
                acc[j] = col[j] * x + acc[j];
        }
        aam_real delta[AAM_N_PARAMS];
        for (int j = 0; j < AAM_N_PARAMS; ++j)
            delta[j] = aam_hsum(acc[j]);
        bool found = false;
        aam_real rel = 0;
        for (int d = 0; d < n_damping && !found; ++d) {
            const aam_real f = damping[d];
            /* p o (f delta_p) (aamtrack.shapes.compose_poses) and the clipped appearance */
            const aam_real s1 = 1 + p[0], b1 = p[1], s2 = 1 + f * delta[0], b2 = f * delta[1];
            const aam_real t2 = f * delta[2], t3 = f * delta[3];
            aam_real q[4] = {s1 * s2 - b1 * b2 - 1, b1 * s2 + s1 * b2, s1 * t2 - b1 * t3 + p[2], b1 * t2 + s1 * t3 + p[3]};
            aam_real cn[N_MODES];
            float cf[N_MODES];
            for (int k = 0; k < N_MODES; ++k) {
                const aam_real lim = limit[k], v = c[k] + f * delta[4 + k];
                cn[k] = v < -lim ? -lim : (v > lim ? lim : v);
                cf[k] = (float)cn[k];
            }
            aam_make_shape(q, cf, mean_shape, shape_basis, n_points, shape);
            int out_new = 0;
            const aam_real E_new = (float)aam_shape_residuals(frame, w, h, shape, cf, n_pixels, n_tris, run_vectors,
                                                              tri_vert, tri_run, run_ab, run_model, run_dst, r_new,
                                                              false, &out_new);
            if (E_new < E) {
                found = true;
                rel = (E - E_new) / (E > 1e-300 ? E : 1e-300);
                aam_take_state(p, c, cc, q, cn, cf);
                E = E_new;
                outside = out_new;
                __global float *tmp = r_cur;
                r_cur = r_new;
                r_new = tmp;
                hist[++n_steps] = (float)E;
            }
        }
        if (!found || rel < tol) {
            done = 1;
            break;
        }
    }
    if (it > max_iter)
        it = max_iter;
    /* The Levenberg-Marquardt steps */
    const int stride = 1 + AAM_KP;
    __global aam_floatv *jac = (__global aam_floatv *)jac_scratch + (size_t)pid * run_vectors * stride;
    __global const aam_floatv *rmod = (__global const aam_floatv *)run_model;
    const aam_real zero_pose[4] = {0, 0, 0, 0};
    int lm_taken = 0;
    for (; lm_taken < lm_steps; ++lm_taken) {
        aam_make_shape(p, cc, mean_shape, shape_basis, n_points, shape);
        aam_make_shape(zero_pose, cc, mean_shape, shape_basis, n_points, ref);
        float mean, inv_sd, mj[AAM_N_PARAMS], gj[AAM_N_PARAMS];
        const bool flat = aam_jacobian_raw(frame, w, h, shape, ref, shape_basis, n_points, n_pixels, n_tris, run_vectors,
                                           tri_vert, tri_run, run_ab, (float)(1 + p[0]), (float)p[1], step, jac, stride,
                                           &mean, &inv_sd, mj, gj);
        /* J standardised in place (0 in the padding), and J r */
        aam_real g[AAM_N_PARAMS];
        for (int j = 0; j < AAM_N_PARAMS; ++j)
            g[j] = 0;
        __global const aam_floatv *rv = (__global const aam_floatv *)r_cur;
        for (int t = 0; t < n_tris; ++t) {
            const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
            aam_floatv ga[AAM_N_PARAMS];
            for (int j = 0; j < AAM_N_PARAMS; ++j)
                ga[j] = 0.0f;
            for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC) {
                __global aam_floatv *slot = jac + (size_t)jv * stride;
                const aam_floatv tp = (slot[0] - mean) * inv_sd;
                const aam_intv keep = AAM_LANE_IDS < left;
                __global const aam_floatv *mb = rmod + jv * (N_MODES + 1);
                const aam_floatv x = rv[jv];
                for (int j = 0; j < AAM_N_PARAMS; ++j) {
                    aam_floatv v = flat ? (aam_floatv)0.0f : (slot[1 + j] - mj[j] - gj[j] * tp) * inv_sd;
                    if (j >= 4)
                        v -= mb[j - 3];
                    v = keep ? v : (aam_floatv)0.0f;
                    slot[1 + j] = v;
                    ga[j] = v * x + ga[j];
                }
                for (int j = AAM_N_PARAMS; j < AAM_KP; ++j)
                    slot[1 + j] = 0.0f;
            }
            for (int j = 0; j < AAM_N_PARAMS; ++j)
                g[j] += aam_hsum(ga[j]);
        }
        aam_real JJ[AAM_N_PARAMS][AAM_N_PARAMS];
        aam_normal_matrix(jac, stride, run_vectors, JJ);
        /* the candidates; the best one's residuals end in r_best */
        aam_real best_E = INFINITY, bp[4], bc[N_MODES];
        float bcf[N_MODES];
        int best_out = 0;
        bool any_nan = false;
        for (int d = 0; d < n_lm; ++d) {
            const aam_real mu = lm_damping[d];
            aam_real A[AAM_N_PARAMS][AAM_N_PARAMS], y[AAM_N_PARAMS], x[AAM_N_PARAMS];
            for (int i = 0; i < AAM_N_PARAMS; ++i) {
                for (int j = 0; j < AAM_N_PARAMS; ++j)
                    A[i][j] = JJ[i][j];
                A[i][i] += mu * (JJ[i][i] + 1e-12);
                y[i] = -g[i];
            }
            if (!aam_solve(A, y, x))
                continue;
            const aam_real s1 = 1 + p[0], b1 = p[1], s2 = 1 + x[0], b2 = x[1];
            aam_real q[4] = {s1 * s2 - b1 * b2 - 1, b1 * s2 + s1 * b2, s1 * x[2] - b1 * x[3] + p[2], b1 * x[2] + s1 * x[3] + p[3]};
            aam_real cn[N_MODES];
            float cf[N_MODES];
            for (int k = 0; k < N_MODES; ++k) {
                const aam_real lim = limit[k], v = c[k] + x[4 + k];
                cn[k] = v < -lim ? -lim : (v > lim ? lim : v);
                cf[k] = (float)cn[k];
            }
            aam_make_shape(q, cf, mean_shape, shape_basis, n_points, shape);
            int out_new = 0;
            const aam_real E_new = (float)aam_shape_residuals(frame, w, h, shape, cf, n_pixels, n_tris, run_vectors,
                                                              tri_vert, tri_run, run_ab, run_model, run_dst, r_new,
                                                              false, &out_new);
            any_nan = any_nan || !(E_new == E_new);
            if (E_new < best_E) {
                best_E = E_new;
                best_out = out_new;
                aam_take_state(bp, bc, bcf, q, cn, cf);
                __global float *tmp = r_best;
                r_best = r_new;
                r_new = tmp;
            }
        }
        if (any_nan || !(best_E < E))
            break;
        aam_take_state(p, c, cc, bp, bc, bcf);
        E = best_E;
        outside = best_out;
        __global float *tmp = r_cur;
        r_cur = r_best;
        r_best = tmp;
        hist[1 + n_steps + lm_taken] = (float)E;
    }
    for (int j = 0; j < 4; ++j)
        rec[j] = (float)p[j];
    for (int k = 0; k < N_MODES; ++k)
        rec[4 + k] = cc[k];
    /* the residuals in texture order */
    __global const aam_floatv *rv = (__global const aam_floatv *)r_cur;
    __global const aam_intv *dst = (__global const aam_intv *)run_dst;
    __global float *out = r_out + (size_t)pid * n_pixels;
    for (int t = 0; t < n_tris; ++t) {
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC) {
            const aam_floatv x = rv[jv];
            const aam_intv d = dst[jv];
#define AAM_STORE(i) if (i < left) out[d.s##i] = x.s##i;
            AAM_EACH(AAM_STORE)
#undef AAM_STORE
        }
    }
    rec[AAM_N_PARAMS] = (float)E;
    rec[AAM_N_PARAMS + 1] = as_float(outside);
    rec[AAM_N_PARAMS + 2] = as_float(it);
    rec[AAM_N_PARAMS + 3] = as_float(n_steps);
    rec[AAM_N_PARAMS + 4] = as_float(done);
    rec[AAM_N_PARAMS + 5] = as_float(lm_taken);
}
/*
 * \brief A search's Jacobian from the image gradient, one work-item per state (CPU devices):
 * aamtrack.backends.base.Backend._jacobian on the device, J^T [4 + N_MODES][n_pixels] per state.
 *
 * Pass 1, per vector of run pixels: the texture t0 at the state's shape and at the shape
 * shifted by +-step in x and in y; the gradient (Ix, Iy) = differences / (2 step) turned into
 * the reference frame, g = A(p)^T (Ix, Iy); the raw columns g . d(position)/d(state): the pose
 * terms A(p) ref and its rotation (ref: the pixel's position in the state's reference shape),
 * the translation g, and per appearance parameter g . (the pixel's position in its shape
 * mode); stored in run order with t0, their sums and their sums against t0 accumulated. Pass
 * 2: through the standardisation, J = (J_raw - mean(J_raw) - t' mean(t' J_raw)) / sd with t'
 * the standardised t0, and minus the texture basis for the appearance rows; a flat texture
 * (sd at most AAM_FLAT_STD) has no image part. Stored in texture order through run_dst.
 *
 * Global size: n rounded up to a multiple of the local size; any local size. Sizes and the
 * buffers frame, tri_vert, tri_run, run_ab, run_model, run_dst, states, mean_shape and
 * shape_basis as aam_search_runs, and
 *   shape_scratch [n][2][n_points][2], jac_scratch [n][run_vectors][5 + N_MODES][AAM_VEC] float:
 *             work space (jac_scratch 32-byte aligned)
 *   jt_out [n][4 + N_MODES][n_pixels] float out
 */
__kernel void aam_jacobian_runs(__global const float *frame, const int w, const int h,
                                __global const float *states, const int n,
                                const int n_points, const int n_pixels, const int n_tris, const int run_vectors,
                                __global const int *tri_vert, __global const int *tri_run,
                                __global const float *run_ab, __global const float *run_model,
                                __global const int *run_dst, __global const float *mean_shape,
                                __global const float *shape_basis, const float step,
                                __global float *shape_scratch, __global float *jac_scratch, __global float *jt_out)
{
    const int pid = get_global_id(0);
    if (pid >= n)
        return;
    const int K = AAM_N_PARAMS, S = 1 + AAM_N_PARAMS;  /* rows of J; slots per vector in the scratch: t0, then J */
    __global float *shape = shape_scratch + (size_t)pid * 4 * n_points;
    __global float *ref = shape + 2 * n_points;
    __global aam_floatv *scr = (__global aam_floatv *)jac_scratch + (size_t)pid * run_vectors * S;
    __global const float *state = states + (size_t)pid * (4 + N_MODES);
    aam_real p[4] = {state[0], state[1], state[2], state[3]};
    float cc[N_MODES];
    for (int k = 0; k < N_MODES; ++k)
        cc[k] = state[4 + k];
    aam_make_shape(p, cc, mean_shape, shape_basis, n_points, shape);
    const aam_real zero_pose[4] = {0, 0, 0, 0};
    aam_make_shape(zero_pose, cc, mean_shape, shape_basis, n_points, ref);
    float mean, inv_sd, mj[AAM_N_PARAMS], gj[AAM_N_PARAMS];
    const bool flat = aam_jacobian_raw(frame, w, h, shape, ref, shape_basis, n_points, n_pixels, n_tris, run_vectors,
                                       tri_vert, tri_run, run_ab, (float)(1 + p[0]), (float)p[1], step, scr, S, &mean,
                                       &inv_sd, mj, gj);
    /* Pass 2 */
    __global const aam_floatv *rmod = (__global const aam_floatv *)run_model;
    __global const aam_intv *dst = (__global const aam_intv *)run_dst;
    __global float *out = jt_out + (size_t)pid * K * n_pixels;
    for (int t = 0; t < n_tris; ++t) {
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC) {
            __global const aam_floatv *slot = scr + (size_t)jv * S;
            const aam_floatv tp = (slot[0] - mean) * inv_sd;
            __global const aam_floatv *mb = rmod + jv * (N_MODES + 1);
            const aam_intv d = dst[jv];
            for (int j = 0; j < K; ++j) {
                aam_floatv v = flat ? (aam_floatv)0.0f : (slot[1 + j] - mj[j] - gj[j] * tp) * inv_sd;
                if (j >= 4)
                    v -= mb[j - 3];
                __global float *row = out + (size_t)j * n_pixels;
#define AAM_STORE(i) if (i < left) row[d.s##i] = v.s##i;
                AAM_EACH(AAM_STORE)
#undef AAM_STORE
            }
        }
    }
}
#undef AAM_N_PARAMS
#undef AAM_RECORD
#undef AAM_KP

/* The lane macros are this block's own. */
#undef AAM_LANES
#undef AAM_EACH
#undef AAM_LANE_IDS
#undef AAM_VEC
#endif /* AAM_RUNS */

/*
 * \brief Score, one work-group per particle (GPU devices).
 *
 * Global size (LOCAL_SIZE, n), local size (LOCAL_SIZE, 1); LOCAL_SIZE a power of two. The
 * work-items estimate the texture's mean and sd from one pixel each, then stride over the
 * pixels and combine their sums pairwise in local memory.
 *
 * Sizes and the buffers frame, shapes, c, E, rho, n_outside as aam_score_runs (all global),
 * and
 *   pix_vert [3][n_pixels] int, vertex k of each pixel's triangle
 *   pix_w    [3][n_pixels] float, barycentric coordinate k of each pixel
 *   mean_tex [n_pixels] float, g_bar (standardised texture space)
 *   basis    [N_MODES][n_pixels] float, Phi_g Phi_c,g transposed
 * (aam_score_group_robust: the robust error; the same path for every work-item, so the
 * barriers of either are reached by all.)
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

/* A work-group's particle; sums and counts: the kernel's local memory; robust: the robust
 * error (a constant where it is inlined). */
__attribute__((always_inline))
inline void aam_score_group_one(__global const float *frame, const int w, const int h,
                                __global const float *shapes, __global const float *c, const int n,
                                const int n_points, const int n_pixels,
                                __global const int *pix_vert, __global const float *pix_w,
                                __global const float *mean_tex, __global const float *basis,
                                const float inv_two_s2, const float inv_sp2,
                                __global float *E_out, __global float *rho_out, __global int *n_outside,
                                __local float (*sums)[LOCAL_SIZE], __local int *counts, const bool robust)
{
    const int lid = get_local_id(0);
    const int pid = get_group_id(1);
    __global const float *shape = shapes + (size_t)(pid < n ? pid : 0) * 2 * n_points;
    if (robust) {
        /* Pass 1: the exact mean and sd, the work-items striding over every pixel (samples shifted
         * by pixel 0's, which every work-item reads alike). */
        float a1 = 0.0f, a2 = 0.0f;
        int ignored = 0;
        const float2 p0 = aam_warp(shape, pix_vert, pix_w, 0, n_pixels);
        const float shift = aam_bilinear(frame, w, h, p0.x, p0.y, &ignored);
        if (pid < n) {
            for (int j = lid; j < n_pixels; j += LOCAL_SIZE) {
                const float2 pos = aam_warp(shape, pix_vert, pix_w, j, n_pixels);
                const float hv = aam_bilinear(frame, w, h, pos.x, pos.y, &ignored) - shift;
                a1 += hv;
                a2 = hv * hv + a2;
            }
        }
        aam_group_sum2(sums, lid, a1, a2);
        const float m1 = sums[0][0] / (float)n_pixels;
        const float var = sums[1][0] / (float)n_pixels - m1 * m1;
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
            for (int j = lid; j < n_pixels; j += LOCAL_SIZE) {
                const float2 pos = aam_warp(shape, pix_vert, pix_w, j, n_pixels);
                const float hv = aam_bilinear(frame, w, h, pos.x, pos.y, &outside) - mean;
                float gm = mean_tex[j];
                for (int k = 0; k < N_MODES; ++k)
                    gm = cc[k] * basis[k * n_pixels + j] + gm;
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
        return;
    }
    /* Pass 1: the texture's mean and sd estimated from one pixel per work-item, spread over the
     * texture (the estimate only needs to be close, not exact). */
    float g_est = 0.0f;
    if (pid < n) {
        int ignored = 0;
        const float2 pe = aam_warp(shape, pix_vert, pix_w, (int)(((long)lid * n_pixels) / LOCAL_SIZE), n_pixels);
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
        for (int j = lid; j < n_pixels; j += LOCAL_SIZE)
            aam_accumulate_pixel(frame, w, h, shape, pix_vert, pix_w, mean_tex, basis, cc, j, n_pixels, mean_est, sd_est,
                                 acc, &outside);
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
        const float E = aam_finish_E_est(sums[0][0], sums[1][0], sums[2][0], sums[3][0], sums[4][0], sd_est, n_pixels);
        E_out[pid] = E;
        rho_out[pid] = log1p(E * inv_two_s2);
        n_outside[pid] = counts[0];
    }
}

/* The group score's two entry points, as aam_score_runs and aam_score_runs_robust. */
__kernel __attribute__((reqd_work_group_size(LOCAL_SIZE, 1, 1)))
void aam_score_group(__global const float *frame, const int w, const int h,
                     __global const float *shapes, __global const float *c, const int n,
                     const int n_points, const int n_pixels,
                     __global const int *pix_vert, __global const float *pix_w,
                     __global const float *mean_tex, __global const float *basis,
                     const float inv_two_s2, const float inv_sp2,
                     __global float *E_out, __global float *rho_out, __global int *n_outside)
{
    __local float sums[5][LOCAL_SIZE];
    __local int counts[LOCAL_SIZE];
    aam_score_group_one(frame, w, h, shapes, c, n, n_points, n_pixels, pix_vert, pix_w, mean_tex, basis, inv_two_s2,
                        inv_sp2, E_out, rho_out, n_outside, sums, counts, false);
}

__kernel __attribute__((reqd_work_group_size(LOCAL_SIZE, 1, 1)))
void aam_score_group_robust(__global const float *frame, const int w, const int h,
                            __global const float *shapes, __global const float *c, const int n,
                            const int n_points, const int n_pixels,
                            __global const int *pix_vert, __global const float *pix_w,
                            __global const float *mean_tex, __global const float *basis,
                            const float inv_two_s2, const float inv_sp2,
                            __global float *E_out, __global float *rho_out, __global int *n_outside)
{
    __local float sums[5][LOCAL_SIZE];
    __local int counts[LOCAL_SIZE];
    aam_score_group_one(frame, w, h, shapes, c, n, n_points, n_pixels, pix_vert, pix_w, mean_tex, basis, inv_two_s2,
                        inv_sp2, E_out, rho_out, n_outside, sums, counts, true);
}
