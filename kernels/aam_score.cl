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
 * aam_residuals_runs returns a search's residuals of each shape instead (CPU devices); the
 * search kernels, which share its tables, are aam_search.cl's.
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
 * q = sd_est g_model - (g - mean_est), as aam_run_vector); returns q, its model texture in *gm_out. */
inline float aam_accumulate_pixel(__global const float *frame, const int w, const int h,
                                  __global const float *shape, __global const int *pix_vert,
                                  __global const float *pix_w, __global const float *mean_tex,
                                  __global const float *basis, const float *cc, const int j, const int m,
                                  const float mean_est, const float sd_est, float *acc, int *outside,
                                  float *gm_out)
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
    *gm_out = gm;
    return q;
}

#if AAM_RUNS
#include "aam_runs.h"
#include "aam_residuals.h"


/* One vector of a run into the sums: its samples, its model texture g_bar + basis c (0 in the
 * padding) and the residual q = sd_est g_model - (g - mean_est); returns q, the model texture in
 * *gm_out. */
__attribute__((always_inline))
inline aam_floatv aam_run_vector(__global const float *frame, const int w, const int h,
                                 __global const aam_floatv *run_a, __global const aam_floatv *run_b,
                                 __global const aam_floatv *run_model, const float *cc, const int jv, const float ox,
                                 const float oy, const float ux, const float uy, const float vx, const float vy,
                                 const float mean_est, const float sd_est, const bool interior,
                                 const bool masked, const int valid, aam_sums *s, aam_floatv *gm_out)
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
    *gm_out = gm;
    return q;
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


/* Pass 1 of the runs score: a particle's texture mean and sd estimated from the middle vector of
 * every ceil(n_tris / est_runs)-th run (the samples shifted by one of them against cancellation);
 * the estimates need only be close, not exact (aam_finish_E_est). */
__attribute__((always_inline))
inline void aam_runs_estimate(__global const float *frame, const int w, const int h, __global const float *shape,
                              const int n_tris, __global const int *tri_vert, __global const int *tri_run,
                              __global const aam_floatv *ra, __global const aam_floatv *rb, const int est_runs,
                              const float wm, const float hm, const bool inside, float *mean_est, float *sd_est)
{
    float ox, oy, ux, uy, vx, vy;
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
    *mean_est = shift + m1;
    *sd_est = var_est > 0.0f ? sqrt(var_est) : 0.0f;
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
    /* Pass 1: the texture's mean and sd estimated from a few of its samples. */
    float mean_est, sd_est;
    aam_runs_estimate(frame, w, h, shape, n_tris, tri_vert, tri_run, ra, rb, est_runs, wm, hm, inside, &mean_est, &sd_est);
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
        aam_floatv gm;  /* not needed here */
        if (interior) {
            for (int jv = first; jv < full_end; ++jv)
                aam_run_vector(frame, w, h, ra, rb, rmod, cc, jv, ox, oy, ux, uy, vx, vy, mean_est, sd_est,
                               true, false, AAM_VEC, &r, &gm);
            if (rest)
                aam_run_vector(frame, w, h, ra, rb, rmod, cc, full_end, ox, oy, ux, uy, vx, vy, mean_est,
                               sd_est, true, true, rest, &r, &gm);
        } else {
            for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC)
                aam_run_vector(frame, w, h, ra, rb, rmod, cc, jv, ox, oy, ux, uy, vx, vy, mean_est, sd_est,
                               false, true, left, &r, &gm);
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
 * \brief Score with an illumination field's sums, one work-item per particle, in triangle runs.
 *
 * As aam_score_runs (E, rho, n_outside the same function), and the sums from which the host
 * fits each particle a smooth illumination field in closed form (aamtrack.illumination,
 * Hager and Belhumeur 1998) and finds the error it leaves. With q_j = sd_est gm_j - h_j the
 * residual of aam_finish_E_est (h = g - mean_est) and B_j the six monomials 1, u, v, u^2, uv,
 * v^2 of pixel j's field coordinates (u, v), particle pid's record field_out[pid][AAM_FIELD_SUMS]
 * is
 *   [0..4]   S_q, S_qq, S_m, S_mm, S_qm (aam_finish_E_est's sums),   [5] sd_est,
 *   [6..11]  sum_j q_j B_j,   [12..17] sum_j q_j gm_j B_j,
 * where the rest of the fit's normal equations (sums of gm and of gm^2 times products of B)
 * depend on the appearance alone and are the host's, once per model. Buffers as aam_score_runs,
 * and run_uv [2][run_vectors * AAM_VEC] float: (u, v) of each run pixel (0 in the padding), read
 * as float8 (32-byte aligned). Each run sums its vectors, then its lanes into the totals.
 */
/* The sums of one run for the field score: aam_score_runs' five and, per monomial B_i of the
 * field coordinates, sum q B_i and sum q g_model B_i (AAM_VEC lanes each). */
typedef struct {
    aam_sums s;
    aam_floatv fq[6], fqm[6];
} aam_field_run;

/* One vector of a run into the field score's sums, as aam_run_vector. */
__attribute__((always_inline))
inline void aam_run_vector_field(__global const float *frame, const int w, const int h,
                                 __global const aam_floatv *run_a, __global const aam_floatv *run_b,
                                 __global const aam_floatv *run_model, __global const aam_floatv *ru,
                                 __global const aam_floatv *rv, const float *cc, const int jv, const float ox,
                                 const float oy, const float ux, const float uy, const float vx, const float vy,
                                 const float mean_est, const float sd_est, const bool interior, const bool masked,
                                 const int valid, aam_field_run *r)
{
    aam_floatv gm;
    const aam_floatv q = aam_run_vector(frame, w, h, run_a, run_b, run_model, cc, jv, ox, oy, ux, uy, vx, vy, mean_est,
                                        sd_est, interior, masked, valid, &r->s, &gm);  /* q, gm: 0 in the padding */
    const aam_floatv u = ru[jv], v = rv[jv], qg = q * gm;
    const aam_floatv b[6] = {(aam_floatv)1.0f, u, v, u * u, u * v, v * v};
#pragma unroll
    for (int i = 0; i < 6; ++i) {
        r->fq[i] = q * b[i] + r->fq[i];
        r->fqm[i] = qg * b[i] + r->fqm[i];
    }
}

__kernel void aam_score_runs_field(__global const float *frame, const int w, const int h,
                                   __global const float *shapes, __global const float *c, const int n,
                                   const int n_points, const int n_pixels, const int n_tris, const int run_vectors,
                                   __global const int *tri_vert, __global const int *tri_run,
                                   __global const float *run_ab, __global const float *run_model,
                                   __global const float *run_uv, const float inv_two_s2, const int est_runs,
                                   __global float *E_out, __global float *rho_out, __global int *n_outside,
                                   __global float *field_out)
{
    const int pid = get_global_id(0);
    if (pid >= n)
        return;
    __global const float *shape = shapes + (size_t)pid * 2 * n_points;
    float cc[N_MODES];
    for (int k = 0; k < N_MODES; ++k)
        cc[k] = c[(size_t)pid * N_MODES + k];
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    const bool inside = aam_shape_inside(shape, n_points, wm, hm);
    __global const aam_floatv *ra = (__global const aam_floatv *)run_ab;
    __global const aam_floatv *rb = ra + run_vectors;
    __global const aam_floatv *rmod = (__global const aam_floatv *)run_model;
    __global const aam_floatv *ru = (__global const aam_floatv *)run_uv;
    __global const aam_floatv *rv = ru + run_vectors;
    float mean_est, sd_est;
    aam_runs_estimate(frame, w, h, shape, n_tris, tri_vert, tri_run, ra, rb, est_runs, wm, hm, inside, &mean_est, &sd_est);
    float tot[AAM_FIELD_SUMS];
    for (int i = 0; i < AAM_FIELD_SUMS; ++i)
        tot[i] = 0.0f;
    int outside = 0;
    float ox, oy, ux, uy, vx, vy;
    for (int t = 0; t < n_tris; ++t) {
        const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, inside, &ox, &oy, &ux, &uy, &vx, &vy);
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        const int full_end = first + count / AAM_VEC, rest = count % AAM_VEC;
        aam_field_run r;
        r.s.q = r.s.qq = r.s.m = r.s.mm = r.s.qm = 0.0f;
        r.s.minus_outside = 0;
#pragma unroll
        for (int i = 0; i < 6; ++i)
            r.fq[i] = r.fqm[i] = 0.0f;
        if (interior) {  /* as aam_score_runs: full vectors unmasked, the rest masked */
            for (int jv = first; jv < full_end; ++jv)
                aam_run_vector_field(frame, w, h, ra, rb, rmod, ru, rv, cc, jv, ox, oy, ux, uy, vx, vy, mean_est, sd_est,
                                     true, false, AAM_VEC, &r);
            if (rest)
                aam_run_vector_field(frame, w, h, ra, rb, rmod, ru, rv, cc, full_end, ox, oy, ux, uy, vx, vy, mean_est,
                                     sd_est, true, true, rest, &r);
        } else {
            for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC)
                aam_run_vector_field(frame, w, h, ra, rb, rmod, ru, rv, cc, jv, ox, oy, ux, uy, vx, vy, mean_est, sd_est,
                                     false, true, left, &r);
        }
        /* the run's lanes into the totals (two-level summation, as aam_score_runs) */
        tot[0] += aam_hsum(r.s.q);
        tot[1] += aam_hsum(r.s.qq);
        tot[2] += aam_hsum(r.s.m);
        tot[3] += aam_hsum(r.s.mm);
        tot[4] += aam_hsum(r.s.qm);
#pragma unroll
        for (int i = 0; i < 6; ++i) {
            tot[6 + i] += aam_hsum(r.fq[i]);
            tot[12 + i] += aam_hsum(r.fqm[i]);
        }
        outside -= aam_hsumi(r.s.minus_outside);
    }
    tot[5] = sd_est;
    const float E = aam_finish_E_est(tot[0], tot[1], tot[2], tot[3], tot[4], sd_est, n_pixels);
    E_out[pid] = E;
    rho_out[pid] = log1p(E * inv_two_s2);
    n_outside[pid] = outside;
    for (int i = 0; i < AAM_FIELD_SUMS; ++i)
        field_out[(size_t)pid * AAM_FIELD_SUMS + i] = tot[i];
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
    const aam_image im = AAM_IMAGE();
    const aam_runs_model rm = AAM_RUNS_MODEL();
    const aam_real E = aam_shape_residuals(im, rm, shapes + (size_t)pid * 2 * n_points, cc,
                                           r_out + (size_t)pid * n_pixels, true, &outside);
    E_out[pid] = (float)E;
    n_outside[pid] = outside;
}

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

/* n_sums sums acc[0 .. n_sums-1] and a count, per work-item, summed over the work-group into
 * sums[q][0] and counts[0] (a tree in local memory); every work-item of the group must call it. */
__attribute__((always_inline))
inline void aam_group_reduce(__local float (*sums)[LOCAL_SIZE], __local int *counts, const int lid, const float *acc,
                             const int outside, const int n_sums)
{
    for (int q = 0; q < n_sums; ++q)
        sums[q][lid] = acc[q];
    counts[lid] = outside;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int s = LOCAL_SIZE / 2; s > 0; s >>= 1) {
        if (lid < s) {
            for (int q = 0; q < n_sums; ++q)
                sums[q][lid] += sums[q][lid + s];
            counts[lid] += counts[lid + s];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}

/* Pass 1 of the group score: the texture's mean and sd estimated from one pixel per work-item,
 * spread over the texture (the estimate only needs to be close, not exact); every work-item of
 * the group must call it, and sums may be reused when it returns. */
__attribute__((always_inline))
inline void aam_group_estimate(__global const float *frame, const int w, const int h, __global const float *shape,
                               const int n, const int n_pixels, __global const int *pix_vert,
                               __global const float *pix_w, __local float (*sums)[LOCAL_SIZE], float *mean_est,
                               float *sd_est)
{
    const int lid = get_local_id(0);
    float g_est = 0.0f;
    if (get_group_id(1) < n) {
        int ignored = 0;
        const float2 pe = aam_warp(shape, pix_vert, pix_w, (int)(((long)lid * n_pixels) / LOCAL_SIZE), n_pixels);
        g_est = aam_bilinear(frame, w, h, pe.x, pe.y, &ignored);
    }
    aam_group_sum2(sums, lid, g_est, g_est * g_est);
    const float m1 = sums[0][0] / (float)LOCAL_SIZE;
    const float var_est = sums[1][0] / (float)LOCAL_SIZE - m1 * m1;
    *mean_est = m1;
    *sd_est = var_est > 0.0f ? sqrt(var_est) : 0.0f;
    barrier(CLK_LOCAL_MEM_FENCE);  /* everyone has read the estimate before sums is reused */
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
        aam_group_reduce(sums, counts, lid, &acc, outside, 1);
        if (lid == 0 && pid < n) {
            E_out[pid] = sums[0][0];
            rho_out[pid] = log1p(sums[0][0] * inv_two_s2);
            n_outside[pid] = counts[0];
        }
        return;
    }
    /* Pass 1: the texture's mean and sd estimated from a few of its samples. */
    float mean_est, sd_est;
    aam_group_estimate(frame, w, h, shape, n, n_pixels, pix_vert, pix_w, sums, &mean_est, &sd_est);
    /* Pass 2: every pixel, the work-items striding over them. */
    float acc[5] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
    int outside = 0;
    if (pid < n) {
        float cc[N_MODES];
        for (int k = 0; k < N_MODES; ++k)
            cc[k] = c[(size_t)pid * N_MODES + k];
        float gm;  /* not needed here */
        for (int j = lid; j < n_pixels; j += LOCAL_SIZE)
            aam_accumulate_pixel(frame, w, h, shape, pix_vert, pix_w, mean_tex, basis, cc, j, n_pixels, mean_est, sd_est,
                                 acc, &outside, &gm);
    }
    aam_group_reduce(sums, counts, lid, acc, outside, 5);
    if (lid == 0 && pid < n) {
        const float E = aam_finish_E_est(sums[0][0], sums[1][0], sums[2][0], sums[3][0], sums[4][0], sd_est, n_pixels);
        E_out[pid] = E;
        rho_out[pid] = log1p(E * inv_two_s2);
        n_outside[pid] = counts[0];
    }
}

/*
 * \brief Score with an illumination field's sums, one work-group per particle (GPU devices): as
 * aam_score_runs_field (the same record field_out[n][AAM_FIELD_SUMS]), with the buffers of
 * aam_score_group and pix_uv [2][n_pixels] float, the field coordinates (u, v) of each pixel.
 */
__kernel __attribute__((reqd_work_group_size(LOCAL_SIZE, 1, 1)))
void aam_score_group_field(__global const float *frame, const int w, const int h,
                           __global const float *shapes, __global const float *c, const int n,
                           const int n_points, const int n_pixels,
                           __global const int *pix_vert, __global const float *pix_w,
                           __global const float *mean_tex, __global const float *basis,
                           __global const float *pix_uv, const float inv_two_s2,
                           __global float *E_out, __global float *rho_out, __global int *n_outside,
                           __global float *field_out)
{
    __local float sums[AAM_FIELD_SUMS][LOCAL_SIZE];
    __local int counts[LOCAL_SIZE];
    const int lid = get_local_id(0);
    const int pid = get_group_id(1);
    __global const float *shape = shapes + (size_t)(pid < n ? pid : 0) * 2 * n_points;
    float mean_est, sd_est;
    aam_group_estimate(frame, w, h, shape, n, n_pixels, pix_vert, pix_w, sums, &mean_est, &sd_est);
    float acc[AAM_FIELD_SUMS];
    for (int i = 0; i < AAM_FIELD_SUMS; ++i)
        acc[i] = 0.0f;
    int outside = 0;
    if (pid < n) {
        float cc[N_MODES];
        for (int k = 0; k < N_MODES; ++k)
            cc[k] = c[(size_t)pid * N_MODES + k];
        for (int j = lid; j < n_pixels; j += LOCAL_SIZE) {
            float gm;
            const float q = aam_accumulate_pixel(frame, w, h, shape, pix_vert, pix_w, mean_tex, basis, cc, j, n_pixels,
                                                 mean_est, sd_est, acc, &outside, &gm);  /* acc[0..4] */
            const float u = pix_uv[j], v = pix_uv[n_pixels + j];
            const float b[6] = {1.0f, u, v, u * u, u * v, v * v};
            for (int i = 0; i < 6; ++i) {
                acc[6 + i] = q * b[i] + acc[6 + i];
                acc[12 + i] = (q * gm) * b[i] + acc[12 + i];
            }
        }
    }
    aam_group_reduce(sums, counts, lid, acc, outside, AAM_FIELD_SUMS);
    if (lid == 0 && pid < n) {
        const float E = aam_finish_E_est(sums[0][0], sums[1][0], sums[2][0], sums[3][0], sums[4][0], sd_est, n_pixels);
        E_out[pid] = E;
        rho_out[pid] = log1p(E * inv_two_s2);
        n_outside[pid] = counts[0];
        for (int q = 0; q < AAM_FIELD_SUMS; ++q)
            field_out[(size_t)pid * AAM_FIELD_SUMS + q] = q == 5 ? sd_est : sums[q][0];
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
