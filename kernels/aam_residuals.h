/*
 * aam_residuals.h: a shape's standardised texture minus its model texture, in triangle runs
 * (the residuals kernel and the search kernels). Include after aam_common.h and aam_runs.h,
 * where AAM_RUNS is 1.
 */
#ifndef AAM_RESIDUALS_H
#define AAM_RESIDUALS_H

/* A frame as the runs kernels take it (their arguments frame, w, h). */
typedef struct {
    __global const float *frame;
    int w, h;
} aam_image;

/* A model's texture pixels in triangle runs as the runs kernels take them (their arguments of
 * these names): made once per work-item, so that the helpers take one argument for eight. */
typedef struct {
    int n_pixels, n_tris, run_vectors;
    __global const int *tri_vert, *tri_run;
    __global const float *run_ab, *run_model;
    __global const int *run_dst;
} aam_runs_model;

#define AAM_IMAGE() {frame, w, h}
#define AAM_RUNS_MODEL() {n_pixels, n_tris, run_vectors, tri_vert, tri_run, run_ab, run_model, run_dst}

/* The residuals of one shape (aam_residuals_runs' two passes), stored in texture order through
 * run_dst (texture_order) or in run order, AAM_VEC-aligned with 0 in the padding (a search's
 * own buffers: no scatter and gather); returns E (the float32 squares, summed per run and then
 * in aam_real) and counts the samples off the image into *outside. */
__attribute__((always_inline))
inline aam_real aam_shape_residuals(const aam_image im, const aam_runs_model rm, __global const float *shape,
                                    const float *cc, __global float *out, const bool texture_order, int *outside)
{
    __global const float *frame = im.frame;
    const int w = im.w, h = im.h, n_pixels = rm.n_pixels, n_tris = rm.n_tris, run_vectors = rm.run_vectors;
    __global const int *tri_vert = rm.tri_vert, *tri_run = rm.tri_run;
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    __global const aam_floatv *ra = (__global const aam_floatv *)rm.run_ab;
    __global const aam_floatv *rb = ra + run_vectors;
    __global const aam_floatv *rmod = (__global const aam_floatv *)rm.run_model;
    __global const aam_intv *dst = (__global const aam_intv *)rm.run_dst;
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

#endif /* AAM_RESIDUALS_H */
