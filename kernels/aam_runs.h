/*
 * aam_runs.h: texture pixels in triangle runs, AAM_VEC-wide vectors (the CPU kernels).
 *
 * The texture pixels are grouped by triangle, each group (run) padded to a multiple of
 * AAM_VEC, so that every vector of pixels lies in one triangle: its positions are
 * origin + alpha * edge1 + beta * edge2 with the triangle's affine map broadcast (four vector
 * FMAs for AAM_VEC pixels, no gathers). Used by aam_score_runs and aam_sample_runs; the host
 * builds the tables with aamtrack.backends.opencl.triangle_runs. Include after aam_common.h,
 * where AAM_RUNS is 1.
 */
#ifndef AAM_RUNS_H
#define AAM_RUNS_H

#ifndef AAM_MARGIN
#define AAM_MARGIN 0.01f   /* pixels: keeps the interior test clear of float32 rounding */
#endif
#ifndef AAM_PAIR_LOADS
#define AAM_PAIR_LOADS 1   /* the runs kernels read pixel pairs as 8-byte loads (0: 4-byte loads) */
#endif

/* Pixels per vector (the host's RUNS_VECTOR, passed by -D): fixed, since the lane macros below
 * spell out 8 lanes. */
#ifndef AAM_VEC
#define AAM_VEC 8
#endif
#if AAM_VEC != 8
#error "AAM_VEC must be 8: the lane macros spell out 8 lanes"
#endif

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

/* Whether every landmark of a shape lies inside the image, clear of its last row and column
 * (aam_run_triangle's test, once per shape: then every triangle's vertices pass it, and the
 * triangles need no test of their own). Bitwise ANDs, no short-circuit: one pass over the
 * points; NaN fails every compare. */
__attribute__((always_inline))
inline bool aam_shape_inside(__global const float *shape, const int n_points, const float wm, const float hm)
{
    int inside = 1;
    for (int q = 0; q < n_points; ++q) {
        const float px = shape[2 * q], py = shape[2 * q + 1];
        inside &= (px >= AAM_MARGIN) & (px <= wm - AAM_MARGIN) & (py >= AAM_MARGIN) & (py <= hm - AAM_MARGIN);
    }
    return inside != 0;
}

/* The affine map of triangle t of a shape (first vertex, edge vectors) and whether its three
 * vertices lie inside the image, clear of its last row and column: every position in the
 * triangle is a convex combination of them, so then every sample is inside (the margin covers
 * float32 rounding). shape_inside: aam_shape_inside of the shape, which answers for every
 * triangle where it holds. */
__attribute__((always_inline))
inline bool aam_run_triangle(__global const float *shape, __global const int *tri_vert, const int t,
                             const float wm, const float hm, const bool shape_inside, float *ox, float *oy,
                             float *ux, float *uy, float *vx, float *vy)
{
    const int a = 2 * tri_vert[3 * t], b = 2 * tri_vert[3 * t + 1], d = 2 * tri_vert[3 * t + 2];
    *ox = shape[a];
    *oy = shape[a + 1];
    *ux = shape[b] - *ox;
    *uy = shape[b + 1] - *oy;
    *vx = shape[d] - *ox;
    *vy = shape[d + 1] - *oy;
    if (shape_inside)
        return true;
    bool interior = true;
    for (int q = 0; q < 3; ++q) {
        const float px = shape[2 * tri_vert[3 * t + q]], py = shape[2 * tri_vert[3 * t + q] + 1];
        interior = interior && px >= AAM_MARGIN && px <= wm - AAM_MARGIN && py >= AAM_MARGIN && py <= hm - AAM_MARGIN;
    }
    return interior;
}

#endif /* AAM_RUNS_H */
