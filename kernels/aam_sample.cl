/*
 * aam_sample.cl: textures of many shapes (training, fitting, the update step).
 */
#include "aam_common.h"

/*
 * \brief Sample the texture of every shape: textures[i][j] = frame at the warp of pixel j of shape i.
 *
 * Global size (LOCAL_SIZE, n_shapes), local size (LOCAL_SIZE, 1): one work-group per shape, its
 * work-items stride over the N_PIXELS pixels.
 *
 * :param frame:     [h][w] float, row-major, grey levels (global).
 * :param shapes:    [n_shapes][N_POINTS][2] float, (x, y) image pixels (global).
 * :param pix_vert:  [3][N_PIXELS] int, vertex index k of each pixel's triangle (global).
 * :param pix_w:     [3][N_PIXELS] float, barycentric coordinate k of each pixel (global).
 * :param textures:  [n_shapes][N_PIXELS] float, out: raw grey levels (global).
 * :param n_outside: [n_shapes] int, out: samples whose position was off the image (global).
 */
__kernel __attribute__((reqd_work_group_size(LOCAL_SIZE, 1, 1)))
void aam_sample(__global const float *frame, const int w, const int h,
                __global const float *shapes, const int n_shapes,
                __global const int *pix_vert, __global const float *pix_w,
                __global float *textures, __global int *n_outside)
{
    const int lid = get_local_id(0);
    const int sid = get_group_id(1);
    __local int counts[LOCAL_SIZE];
    int outside = 0;
    if (sid < n_shapes) {
        __global const float *shape = shapes + (size_t)sid * 2 * N_POINTS;
        __global float *out = textures + (size_t)sid * N_PIXELS;
        for (int j = lid; j < N_PIXELS; j += LOCAL_SIZE) {
            const float2 pos = aam_warp(shape, pix_vert, pix_w, j);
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
