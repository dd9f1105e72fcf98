/*
 * aam_sample.cl: textures of many shapes (training, fitting, the update step).
 *
 * Two kernels sample the same function: aam_sample (one work-group per shape, pixels in
 * texture order: GPUs) and aam_sample_runs (built where AAM_RUNS is 1: one work-item per
 * shape, pixels in triangle runs, as aam_score_runs: CPU devices).
 */
#include "aam_common.h"

/*
 * \brief Sample the texture of every shape: textures[i][j] = frame at the warp of pixel j of shape i.
 *
 * Global size (LOCAL_SIZE, n_shapes), local size (LOCAL_SIZE, 1): one work-group per shape, its
 * work-items stride over the n_pixels pixels.
 *
 * :param frame:     [h][w] float, row-major, grey levels (global).
 * :param shapes:    [n_shapes][n_points][2] float, (x, y) image pixels (global).
 * :param pix_vert:  [3][n_pixels] int, vertex index k of each pixel's triangle (global).
 * :param pix_w:     [3][n_pixels] float, barycentric coordinate k of each pixel (global).
 * :param textures:  [n_shapes][n_pixels] float, out: raw grey levels (global).
 * :param n_outside: [n_shapes] int, out: samples whose position was off the image (global).
 */
__kernel __attribute__((reqd_work_group_size(LOCAL_SIZE, 1, 1)))
void aam_sample(__global const float *frame, const int w, const int h,
                __global const float *shapes, const int n_shapes, const int n_points, const int n_pixels,
                __global const int *pix_vert, __global const float *pix_w,
                __global float *textures, __global int *n_outside)
{
    const int lid = get_local_id(0);
    const int sid = get_group_id(1);
    __local int counts[LOCAL_SIZE];
    int outside = 0;
    if (sid < n_shapes) {
        __global const float *shape = shapes + (size_t)sid * 2 * n_points;
        __global float *out = textures + (size_t)sid * n_pixels;
        for (int j = lid; j < n_pixels; j += LOCAL_SIZE) {
            const float2 pos = aam_warp(shape, pix_vert, pix_w, j, n_pixels);
            out[j] = aam_bilinear(frame, w, h, pos.x, pos.y, &outside);
        }
    }
    counts[lid] = outside;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int s = LOCAL_SIZE / 2; s > 0; s >>= 1) {
        if (lid < s)
            counts[lid] += counts[lid + s];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0 && sid < n_shapes)
        n_outside[sid] = counts[0];
}

#if AAM_RUNS
#include "aam_runs.h"

/*
 * \brief Sample the texture of every shape in triangle runs (CPU devices).
 *
 * Work-item i samples shape i. Global size: n_shapes rounded up to a multiple of any local
 * size; work-items past it return at once. (Splitting a shape's triangles over several
 * work-items, so that one shape fills every core, was measured slower on PoCL: waking its
 * threads costs more than the 0.07 ms one shape of 5000 pixels takes.)
 *
 * :param frame:     [h][w] float, row-major, grey levels (global).
 * :param shapes:    [n_shapes][n_points][2] float, (x, y) image pixels (global).
 * :param n_tris:    triangles with a run; run_vectors: run pixels (each run padded to AAM_VEC)
 *                   over AAM_VEC.
 * :param tri_vert:  [n_tris][3] int, the vertices of each run's triangle (global).
 * :param tri_run:   [n_tris][2] int, (first pixel, pixel count) of each run (global).
 * :param run_ab:    [2][run_vectors * AAM_VEC] float, barycentric coordinates 1 and 2 (global, 32-byte rows).
 * :param run_dst:   [run_vectors * AAM_VEC] int, the texture pixel of each run pixel (any value in the
 *                   padding, which is not stored) (global, 32-byte rows).
 * :param textures:  [n_shapes][n_pixels] float, out: raw grey levels in texture order
 *                   (global). Each sample is stored where it belongs, so the host need not
 *                   reorder: on a CPU the stores land in the shape's row, in cache.
 * :param n_outside: [n_shapes] int, out: samples whose position was off the image (global).
 */
__kernel void aam_sample_runs(__global const float *frame, const int w, const int h,
                              __global const float *shapes, const int n_shapes, const int n_points,
                              const int n_pixels, const int n_tris, const int run_vectors,
                              __global const int *tri_vert, __global const int *tri_run,
                              __global const float *run_ab, __global const int *run_dst,
                              __global float *textures, __global int *n_outside)
{
    const int sid = get_global_id(0);
    if (sid >= n_shapes)
        return;
    __global const float *shape = shapes + (size_t)sid * 2 * n_points;
    __global float *out = textures + (size_t)sid * n_pixels;
    __global const aam_floatv *ra = (__global const aam_floatv *)run_ab;
    __global const aam_floatv *rb = ra + run_vectors;
    __global const aam_intv *dst = (__global const aam_intv *)run_dst;
    const float wm = (float)(w - 1), hm = (float)(h - 1);
    const bool inside = aam_shape_inside(shape, n_points, wm, hm);
    float ox, oy, ux, uy, vx, vy;
    aam_intv minus_outside = 0;
    for (int t = 0; t < n_tris; ++t) {
        const bool interior = aam_run_triangle(shape, tri_vert, t, wm, hm, inside, &ox, &oy, &ux, &uy, &vx, &vy);
        const int first = tri_run[2 * t] / AAM_VEC, count = tri_run[2 * t + 1];
        for (int jv = first, left = count; left > 0; ++jv, left -= AAM_VEC) {
            const aam_floatv v = aam_run_samples(frame, w, h, ra, rb, jv, ox, oy, ux, uy, vx, vy, 0.0f, interior, true,
                                                 left, &minus_outside);
            const aam_intv d = dst[jv];
#define AAM_STORE(i) if (i < left) out[d.s##i] = v.s##i;
            AAM_EACH(AAM_STORE)
#undef AAM_STORE
        }
    }
    n_outside[sid] = -aam_hsumi(minus_outside);
}
#endif /* AAM_RUNS */
