/*
 * aam_ceiling.cl: the benchmark's gather ceiling (bench/kernels.py, aamtrack bench), not used by
 * the trackers.
 *
 * Gather ceiling: bilinear samples (four 4-byte loads, or with CEILING_PAIRS two 8-byte loads
 * of pixel pairs) at pseudo-random positions of a cache-resident frame, 8 lanes per
 * work-item, summed so that nothing is optimised away.
 * Operators only, no builtins: PoCL 3.0 calls builtins as functions rather than inlining them. */
#ifndef CEILING_PAIRS
#define CEILING_PAIRS 0  /* 1: two 8-byte loads of pixel pairs per sample, 0: four 4-byte loads */
#endif

typedef float2 __attribute__((aligned(4))) f2u;  /* a pixel and its right neighbour, 4-byte aligned */
__kernel void aam_gather_ceiling(__global const float *frame, const int w, const int h,
                                 const int n_samples, __global float *out)
{
    const int gid = get_global_id(0);
    uint8 s = (uint8)(gid * 8 + 1, gid * 8 + 2, gid * 8 + 3, gid * 8 + 4, gid * 8 + 5, gid * 8 + 6, gid * 8 + 7, gid * 8 + 8) * 2654435761u;
    const float sx = (float)(w - 2) / 4294967296.0f, sy = (float)(h - 2) / 4294967296.0f;
    float8 acc = 0.0f;
    for (int j = 0; j < n_samples; j += 8) {
        s = s * 1664525u + 1013904223u;
        const float8 x = convert_float8(s) * sx;
        const float8 y = convert_float8(s ^ (s >> 13)) * sy;
        const int8 x0 = convert_int8(x), y0 = convert_int8(y);
        const float8 fx = x - convert_float8(x0), fy = y - convert_float8(y0);
        const int8 o = y0 * w + x0;
#if CEILING_PAIRS
#define P(i) const f2u t##i = *(__global const f2u *)(frame + o.s##i), b##i = *(__global const f2u *)(frame + o.s##i + w);
        P(0) P(1) P(2) P(3) P(4) P(5) P(6) P(7)
#undef P
        const float8 tl = (float8)(t0.x, t1.x, t2.x, t3.x, t4.x, t5.x, t6.x, t7.x);
        const float8 tr = (float8)(t0.y, t1.y, t2.y, t3.y, t4.y, t5.y, t6.y, t7.y);
        const float8 bl = (float8)(b0.x, b1.x, b2.x, b3.x, b4.x, b5.x, b6.x, b7.x);
        const float8 br = (float8)(b0.y, b1.y, b2.y, b3.y, b4.y, b5.y, b6.y, b7.y);
#else
#define P(i) const float tl##i = frame[o.s##i], tr##i = frame[o.s##i + 1], bl##i = frame[o.s##i + w], br##i = frame[o.s##i + w + 1];
        P(0) P(1) P(2) P(3) P(4) P(5) P(6) P(7)
#undef P
        const float8 tl = (float8)(tl0, tl1, tl2, tl3, tl4, tl5, tl6, tl7);
        const float8 tr = (float8)(tr0, tr1, tr2, tr3, tr4, tr5, tr6, tr7);
        const float8 bl = (float8)(bl0, bl1, bl2, bl3, bl4, bl5, bl6, bl7);
        const float8 br = (float8)(br0, br1, br2, br3, br4, br5, br6, br7);
#endif
        const float8 t = fx * (tr - tl) + tl, b = fx * (br - bl) + bl;
        acc += fy * (b - t) + t;
    }
    out[gid] = acc.s0 + acc.s1 + acc.s2 + acc.s3 + acc.s4 + acc.s5 + acc.s6 + acc.s7;
}
