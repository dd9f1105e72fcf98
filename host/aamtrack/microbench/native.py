"""The machine's bilinear gather ceiling measured by a small C loop, where a C compiler is found.

The OpenCL ceiling kernel (``kernels/aam_ceiling.cl``) measures what the OpenCL device reaches,
which on a CPU can be well below what the machine does: a fraction "of ceiling" against it alone
overstates how close ``score`` is. This module builds the same work in C (bilinear samples at
pseudo-random positions of a cache-resident frame, summed so that nothing is optimised away),
with AVX-512 or AVX2 gather intrinsics where the compiler targets them (``-march=native``), else
the compiler's best, on every core with OpenMP where the compiler has it, and times it. The
benchmark reports fractions against the better of the two ceilings and says which it was.

Only the benchmark uses it; nothing is built at install time. ``measure`` returns ``None`` where
no compiler (``$CC``, ``cc``, ``gcc`` or ``clang``) builds it.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SOURCE = r"""
#include <stdint.h>
#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif
#ifdef _OPENMP
#include <omp.h>
#endif

const char *isa(void) {
#if defined(__AVX512F__)
    return "AVX-512 gathers";
#elif defined(__AVX2__)
    return "AVX2 gathers";
#else
    return "the compiler's best (no gather intrinsics)";
#endif
}

int threads(void) {
#ifdef _OPENMP
    return omp_get_max_threads();
#else
    return 1;
#endif
}

/* n_items work-items of n_samples bilinear samples each (a multiple of 16); out[i] their sum. */
void gather(const float *frame, int w, int h, int n_items, int n_samples, float *out) {
    const float sx = (float)(w - 2) / 4294967296.0f, sy = (float)(h - 2) / 4294967296.0f;
#ifdef _OPENMP
#pragma omp parallel for schedule(static)
#endif
    for (int it = 0; it < n_items; ++it) {
#if defined(__AVX512F__)
        __m512i s = _mm512_mullo_epi32(_mm512_add_epi32(_mm512_set1_epi32(it * 16 + 1),
                    _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15)), _mm512_set1_epi32((int)2654435761u));
        __m512 acc = _mm512_setzero_ps();
        const __m512i wv = _mm512_set1_epi32(w);
        for (int j = 0; j < n_samples; j += 16) {
            s = _mm512_add_epi32(_mm512_mullo_epi32(s, _mm512_set1_epi32(1664525)), _mm512_set1_epi32(1013904223));
            const __m512i s2 = _mm512_xor_si512(s, _mm512_srli_epi32(s, 13));
            const __m512 x = _mm512_mul_ps(_mm512_cvtepu32_ps(s), _mm512_set1_ps(sx));
            const __m512 y = _mm512_mul_ps(_mm512_cvtepu32_ps(s2), _mm512_set1_ps(sy));
            const __m512i x0 = _mm512_cvttps_epi32(x), y0 = _mm512_cvttps_epi32(y);
            const __m512 fx = _mm512_sub_ps(x, _mm512_cvtepi32_ps(x0)), fy = _mm512_sub_ps(y, _mm512_cvtepi32_ps(y0));
            const __m512i o = _mm512_add_epi32(_mm512_mullo_epi32(y0, wv), x0);
            const __m512 tl = _mm512_i32gather_ps(o, frame, 4);
            const __m512 tr = _mm512_i32gather_ps(_mm512_add_epi32(o, _mm512_set1_epi32(1)), frame, 4);
            const __m512 bl = _mm512_i32gather_ps(_mm512_add_epi32(o, wv), frame, 4);
            const __m512 br = _mm512_i32gather_ps(_mm512_add_epi32(o, _mm512_add_epi32(wv, _mm512_set1_epi32(1))), frame, 4);
            const __m512 t = _mm512_fmadd_ps(fx, _mm512_sub_ps(tr, tl), tl);
            const __m512 b = _mm512_fmadd_ps(fx, _mm512_sub_ps(br, bl), bl);
            acc = _mm512_add_ps(acc, _mm512_fmadd_ps(fy, _mm512_sub_ps(b, t), t));
        }
        out[it] = _mm512_reduce_add_ps(acc);
#elif defined(__AVX2__)
        __m256i s = _mm256_mullo_epi32(_mm256_add_epi32(_mm256_set1_epi32(it * 8 + 1), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7)),
                                       _mm256_set1_epi32((int)2654435761u));
        __m256 acc = _mm256_setzero_ps();
        const __m256i wv = _mm256_set1_epi32(w);
        for (int j = 0; j < n_samples; j += 8) {
            s = _mm256_add_epi32(_mm256_mullo_epi32(s, _mm256_set1_epi32(1664525)), _mm256_set1_epi32(1013904223));
            const __m256i s2 = _mm256_xor_si256(s, _mm256_srli_epi32(s, 13));
            /* unsigned to float: the top bit dropped keeps the range (positions are scaled by 2) */
            const __m256 x = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_srli_epi32(s, 1)), _mm256_set1_ps(2.0f * sx));
            const __m256 y = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_srli_epi32(s2, 1)), _mm256_set1_ps(2.0f * sy));
            const __m256i x0 = _mm256_cvttps_epi32(x), y0 = _mm256_cvttps_epi32(y);
            const __m256 fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(x0)), fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(y0));
            const __m256i o = _mm256_add_epi32(_mm256_mullo_epi32(y0, wv), x0);
            const __m256 tl = _mm256_i32gather_ps(frame, o, 4);
            const __m256 tr = _mm256_i32gather_ps(frame, _mm256_add_epi32(o, _mm256_set1_epi32(1)), 4);
            const __m256 bl = _mm256_i32gather_ps(frame, _mm256_add_epi32(o, wv), 4);
            const __m256 br = _mm256_i32gather_ps(frame, _mm256_add_epi32(o, _mm256_add_epi32(wv, _mm256_set1_epi32(1))), 4);
            const __m256 t = _mm256_add_ps(_mm256_mul_ps(fx, _mm256_sub_ps(tr, tl)), tl);
            const __m256 b = _mm256_add_ps(_mm256_mul_ps(fx, _mm256_sub_ps(br, bl)), bl);
            acc = _mm256_add_ps(acc, _mm256_add_ps(_mm256_mul_ps(fy, _mm256_sub_ps(b, t)), t));
        }
        float lanes[8];
        _mm256_storeu_ps(lanes, acc);
        out[it] = lanes[0] + lanes[1] + lanes[2] + lanes[3] + lanes[4] + lanes[5] + lanes[6] + lanes[7];
#else
        uint32_t s[16];
        float acc[16];
        for (int l = 0; l < 16; ++l) { s[l] = (uint32_t)(it * 16 + 1 + l) * 2654435761u; acc[l] = 0.0f; }
        for (int j = 0; j < n_samples; j += 16) {
            for (int l = 0; l < 16; ++l) {
                s[l] = s[l] * 1664525u + 1013904223u;
                const float x = (float)s[l] * sx, y = (float)(s[l] ^ (s[l] >> 13)) * sy;
                const int x0 = (int)x, y0 = (int)y;
                const float fx = x - (float)x0, fy = y - (float)y0;
                const float *p = frame + y0 * w + x0;
                const float t = fx * (p[1] - p[0]) + p[0], b = fx * (p[w + 1] - p[w]) + p[w];
                acc[l] += fy * (b - t) + t;
            }
        }
        float sum = 0.0f;
        for (int l = 0; l < 16; ++l) sum += acc[l];
        out[it] = sum;
#endif
    }
}
"""


@dataclass(frozen=True)
class NativeCeiling:
    """samples_per_s : bilinear samples per second; isa : how the loop gathers; threads : the
    OpenMP threads it ran on (1 without OpenMP); compiler : the command that built it."""

    samples_per_s: float
    isa: str
    threads: int
    compiler: str


def _compilers() -> list[str]:
    names = [os.environ["CC"]] if os.environ.get("CC") else []
    return [c for c in names + ["cc", "gcc", "clang"] if shutil.which(c)]


def build(directory: Path):
    """The loop as a loaded library and the command that built it, or ``(None, None)``: with
    ``-O3 -march=native`` and OpenMP where the compiler has it, else without OpenMP."""
    src = directory / "ceiling.c"
    src.write_text(SOURCE)
    for cc in _compilers():
        for omp in (["-fopenmp"], []):
            lib = directory / f"ceiling{len(omp)}.so"
            cmd = [cc, "-O3", "-march=native", "-shared", "-fPIC", *omp, str(src), "-o", str(lib)]
            try:
                done = subprocess.run(cmd, capture_output=True, timeout=120)
            except (OSError, subprocess.TimeoutExpired):
                continue
            if done.returncode == 0:
                try:
                    return ctypes.CDLL(str(lib)), " ".join(cmd[:-3])
                except OSError:
                    continue
    return None, None


def _load(directory: Path):
    lib, how = build(directory)
    if lib is not None:
        lib.isa.restype = ctypes.c_char_p
        lib.gather.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_void_p]
    return lib, how


def gather_sums(frame: np.ndarray, n_items: int, n_samples: int) -> np.ndarray | None:
    """The loop's output on ``frame (h, w)``: per work-item the sum of its ``n_samples`` (a
    multiple of 16) bilinear samples, ``(n_items,) float32``; ``None`` without a compiler."""
    frame = np.ascontiguousarray(frame, dtype=np.float32)
    with tempfile.TemporaryDirectory() as d:
        lib, _ = _load(Path(d))
        if lib is None:
            return None
        out = np.full(n_items, np.nan, np.float32)
        lib.gather(frame.ctypes.data, frame.shape[1], frame.shape[0], n_items, n_samples, out.ctypes.data)
        return out


def measure(w: int = 320, h: int = 240, n_items: int = 2048, n_samples: int = 8192, repeats: int = 5) -> NativeCeiling | None:
    """Time the C loop on a ``w x h`` frame (the OpenCL ceiling's sizes); ``None`` without a
    compiler that builds it."""
    with tempfile.TemporaryDirectory() as d:
        lib, how = _load(Path(d))
        if lib is None:
            return None
        frame = np.ascontiguousarray(np.random.default_rng(0).uniform(0, 255, (h, w)), dtype=np.float32)
        out = np.zeros(n_items, np.float32)
        n_samples = -(-n_samples // 16) * 16

        def run():
            lib.gather(frame.ctypes.data, w, h, n_items, n_samples, out.ctypes.data)

        run()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            run()
            times.append(time.perf_counter() - t0)
        if not np.all(np.isfinite(out)):
            return None
        return NativeCeiling(n_items * n_samples / float(np.median(times)), lib.isa().decode(), int(lib.threads()), how)
