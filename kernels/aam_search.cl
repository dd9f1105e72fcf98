/*
 * aam_search.cl: the AAM search on the device (CPU devices): aam_search_runs does a search's
 * whole regression phase (eqs. 5, 6 with step damping) and its Levenberg-Marquardt steps in one
 * work-item per state, aam_jacobian_runs the steps' Jacobian from the image gradient. The
 * reference is aamtrack.backends.host_search.reference_search; the tables are the score kernel's
 * (aam_runs.h, aam_residuals.h), built with the same options.
 */
#include "aam_common.h"

#if AAM_RUNS
#include "aam_runs.h"
#include "aam_residuals.h"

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

/* A model's shape part as the search kernels take it (their arguments of these names; limit:
 * each appearance parameter's clip). */
typedef struct {
    int n_points;
    __global const float *mean_shape, *shape_basis, *limit;
} aam_shape_model;

/* A search's candidate: the state p o (f step_p) (aamtrack.shapes.compose_poses) and
 * clip(c + f step_c) into q, cn and cf (cn's float32 copy, what shapes and model textures are
 * made of), its image shape made in `shape` and its residuals in r (run order); returns its E
 * and counts its samples off the image into *outside. The regression's damped steps (f the
 * damping factor, step = R r) and the Levenberg-Marquardt steps (f = 1, step = x) alike. */
__attribute__((always_inline))
inline aam_real aam_candidate(const aam_image im, const aam_runs_model rm, const aam_shape_model sm, const aam_real *p,
                              const aam_real *c, const aam_real f, const aam_real *step, __global float *shape,
                              aam_real *q, aam_real *cn, float *cf, __global float *r, int *outside)
{
    const aam_real s1 = 1 + p[0], b1 = p[1], s2 = 1 + f * step[0], b2 = f * step[1];
    const aam_real t2 = f * step[2], t3 = f * step[3];
    q[0] = s1 * s2 - b1 * b2 - 1;
    q[1] = b1 * s2 + s1 * b2;
    q[2] = s1 * t2 - b1 * t3 + p[2];
    q[3] = b1 * t2 + s1 * t3 + p[3];
    for (int k = 0; k < N_MODES; ++k) {
        const aam_real lim = sm.limit[k], v = c[k] + f * step[4 + k];
        cn[k] = v < -lim ? -lim : (v > lim ? lim : v);
        cf[k] = (float)cn[k];
    }
    aam_make_shape(q, cf, sm.mean_shape, sm.shape_basis, sm.n_points, shape);
    return (float)aam_shape_residuals(im, rm, shape, cf, r, false, outside);
}

#define AAM_N_PARAMS (4 + N_MODES)
#ifndef AAM_RECORD_FIELDS
#define AAM_RECORD_FIELDS 6  /* the host's SEARCH_RECORD_FIELDS, passed by -D: E and five counts */
#endif
#define AAM_RECORD (AAM_N_PARAMS + AAM_RECORD_FIELDS)  /* a search record's fields before its history */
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
inline bool aam_jacobian_raw(const aam_image im, const aam_runs_model rm, __global const float *shape,
                             __global const float *ref, __global const float *shape_basis, const int n_points,
                             const float s, const float b, const float step, __global aam_floatv *scr, const int stride,
                             float *mean, float *inv_sd, float *mj, float *gj)
{
    __global const float *frame = im.frame;
    const int w = im.w, h = im.h, n_pixels = rm.n_pixels, n_tris = rm.n_tris, run_vectors = rm.run_vectors;
    __global const int *tri_vert = rm.tri_vert, *tri_run = rm.tri_run;
    __global const float *run_ab = rm.run_ab;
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
    const aam_image im = AAM_IMAGE();
    const aam_runs_model rm = AAM_RUNS_MODEL();
    const aam_shape_model sm = {n_points, mean_shape, shape_basis, limit};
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
    aam_real E = (float)aam_shape_residuals(im, rm, shape, cc, r_cur, false, &outside);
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
            aam_real q[4], cn[N_MODES];
            float cf[N_MODES];
            int out_new = 0;
            const aam_real E_new = aam_candidate(im, rm, sm, p, c, damping[d], delta, shape, q, cn, cf, r_new, &out_new);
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
        const bool flat = aam_jacobian_raw(im, rm, shape, ref, shape_basis, n_points, (float)(1 + p[0]), (float)p[1], step,
                                           jac, stride, &mean, &inv_sd, mj, gj);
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
            aam_real q[4], cn[N_MODES];
            float cf[N_MODES];
            int out_new = 0;
            const aam_real E_new = aam_candidate(im, rm, sm, p, c, 1, x, shape, q, cn, cf, r_new, &out_new);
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
 * aamtrack.backends.host_search.reference_jacobian on the device, J^T [4 + N_MODES][n_pixels]
 * per state.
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
    const aam_image im = AAM_IMAGE();
    const aam_runs_model rm = AAM_RUNS_MODEL();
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
    const bool flat = aam_jacobian_raw(im, rm, shape, ref, shape_basis, n_points, (float)(1 + p[0]), (float)p[1], step,
                                       scr, S, &mean, &inv_sd, mj, gj);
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
#endif /* AAM_RUNS */
