/*
 * aam_edges.cl: the active-contour measurement (Hoffmann, Herbst, Hunter 2007, section 3.2.3).
 *
 * For every particle and measurement point, search along the normal, both ways, one-pixel steps
 * up to `length`, on an edge map, for the nearest edge pixel it accepts. Step k visits the positions
 * p + k n and then p - k n; a position is rounded to the nearest pixel (floor(x + 0.5)); pixels
 * off the map are not edges. Mirrored exactly (same float32 operations, no contraction) by
 * aamtrack.backends.numpy_backend.edge_search.
 *
 * Edge codes: 0 is no edge; 1-8 an edge whose gradient direction lies in bin code - 1 (eight
 * bins of 45 degrees, aamtrack.edgemap.oriented_edge_map); any other non-zero value an edge of
 * no known direction (a binary map's 255). Each point accepts the direction bins set in its
 * mask (bit b: bin b); an edge of no known direction is accepted by every point.
 */
#pragma OPENCL FP_CONTRACT OFF

/*
 * \brief Edge search, one work-item per (particle, point).
 *
 * Global size: n_particles * n_points rounded up to a multiple of the local size (1-D); any
 * local size; work-items past `total` return at once.
 *
 * :param edges:   [h][w] uchar, edge codes (above) (global).
 * :param points:  [total][2] float, (x, y) image pixels, particle-major (global).
 * :param normals: [total][2] float, unit normals (x, y) (global).
 * :param accept:  [total] uchar, the direction bins each point accepts (global).
 * :param dist:    [total] float, out: distance to the nearest edge in steps, `length` if none.
 * :param found:   [total] int, out: 1 if an edge was found, else 0.
 */
__kernel void aam_edge_search(__global const uchar *edges, const int w, const int h,
                              __global const float *points, __global const float *normals,
                              __global const uchar *accept, const int total, const int length,
                              __global float *dist, __global int *found)
{
    const int gid = get_global_id(0);
    if (gid >= total)
        return;
    const float px = points[2 * gid], py = points[2 * gid + 1];
    const float nx = normals[2 * gid], ny = normals[2 * gid + 1];
    const float wf = (float)w, hf = (float)h;
    const uint mask = accept[gid];
    int hit = -1;
    for (int k = 0; k <= length && hit < 0; ++k) {
        for (int side = 0; side < 2 && hit < 0; ++side) {
            if (k == 0 && side == 1)
                break;
            const float sk = side == 0 ? (float)k : -(float)k;
            const float x = px + sk * nx + 0.5f;
            const float y = py + sk * ny + 0.5f;
            if (x >= 0.0f && x < wf && y >= 0.0f && y < hf) {
                const int ix = (int)floor(x), iy = (int)floor(y);
                const uint e = edges[iy * w + ix];
                if (e != 0u && (e > 8u || ((mask >> (e - 1u)) & 1u)))
                    hit = k;
            }
        }
    }
    dist[gid] = hit < 0 ? (float)length : (float)hit;
    found[gid] = hit >= 0;
}
