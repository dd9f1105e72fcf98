"""The kernel benchmark behind ``bench/kernels.py`` and ``aamtrack bench``.

Times the fused ``score`` per frame after warm-up (median of repeats) side by side, in one run,
with (a) a float32 NumPy reimplementation of the score, vectorised and chunked over particles
(what a NumPy user would write; the project's float64 NumPy backend is slower still), and (b) what an
OpenCV user would write: a per-particle loop of ``cv2.remap`` with maps built from the
barycentric table, plus NumPy for the rest. It also measures the machine's ceiling for the same
work, bilinear samples per second from a cache-resident frame: the OpenCL kernel
``kernels/aam_ceiling.cl`` (gather only, the faster of two load styles) and, on CPU devices where
a C compiler is found, a C loop with the ISA's gather intrinsics (:mod:`aamtrack.native_ceiling`);
the fraction of the better of the two that ``score`` reaches, and which it was. Not a test:
nothing here asserts.

Both baselines are timed on at most ``baseline_particles`` particles; at larger N their times
are scaled linearly to N (the rows say so), since the per-particle cost of either is constant.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from ..backends.base import ModelTables, WarpTables
from ..errors import BackendUnavailable
from ..mesh import build_texture_table, delaunay, drop_outside
from ..synthetic import TEMPLATE

def make_tables(n_pixels: int, n_modes: int, rng: np.random.Generator):
    """A head-and-shoulders mesh with about ``n_pixels`` texture pixels and random modes."""
    tris = drop_outside(TEMPLATE, delaunay(TEMPLATE), np.arange(len(TEMPLATE)))
    t1 = build_texture_table(TEMPLATE, tris)
    ref = TEMPLATE * np.sqrt(n_pixels / t1.n_pixels)
    table = build_texture_table(ref, tris)
    m = table.n_pixels
    q, _ = np.linalg.qr(rng.normal(size=(m, n_modes)))
    tables = ModelTables(WarpTables(table.pixel_vertices, table.pixel_weights, len(ref)), rng.normal(size=m), q * np.sqrt(m) * 0.3)
    return ref, tables


def make_particles(ref, n, w, h, n_modes, rng):
    centre = np.array([w / 2, h / 2])
    shapes = ref[None] - ref.mean(axis=0) + centre + rng.normal(0, 3, size=(n, 1, 2)) + rng.normal(0, 1, size=(n, len(ref), 2))
    return shapes.astype(np.float32), rng.normal(size=(n, n_modes)).astype(np.float32)


def make_frame(w, h, rng):
    img = rng.uniform(0, 255, size=(h, w)).astype(np.float32)
    return cv2.GaussianBlur(img, (0, 0), 2.0)


def numpy_score_float32(frame, shapes, c, tables: ModelTables, sigma_s, chunk=64):
    """What a NumPy user would write: the score reimplemented in float32, vectorised, chunked
    (the same function as the reference backend's, not the backend itself)."""
    f = frame.astype(np.float32)
    h, w = f.shape
    V = tables.pixel_vertices
    W = tables.pixel_weights.astype(np.float32)
    g_bar = tables.mean_texture.astype(np.float32)
    G = tables.texture_basis.astype(np.float32)
    E = np.empty(len(shapes), np.float32)
    for s in range(0, len(shapes), chunk):
        sh = shapes[s:s + chunk]
        pos = np.einsum("nmkd,mk->nmd", sh[:, V, :], W)
        x = np.clip(pos[..., 0], 0, w - 1)
        y = np.clip(pos[..., 1], 0, h - 1)
        x0 = np.minimum(x.astype(np.int32), w - 2)
        y0 = np.minimum(y.astype(np.int32), h - 2)
        fx, fy = x - x0, y - y0
        t = f[y0, x0] * (1 - fx) + f[y0, x0 + 1] * fx
        b = f[y0 + 1, x0] * (1 - fx) + f[y0 + 1, x0 + 1] * fx
        g = t * (1 - fy) + b * fy
        g = (g - g.mean(axis=1, keepdims=True)) / np.maximum(g.std(axis=1, keepdims=True), 1e-3)
        gm = g_bar + c[s:s + chunk] @ G.T
        E[s:s + chunk] = np.sum((gm - g) ** 2, axis=1)
    return E, np.log1p(E / (2 * sigma_s**2))


def remap_score_loop(frame, shapes, c, tables: ModelTables, sigma_s):
    """What an OpenCV user would write: one ``cv2.remap`` per particle, NumPy for the rest."""
    f = frame.astype(np.float32)
    V = tables.pixel_vertices
    W = tables.pixel_weights.astype(np.float32)
    g_bar = tables.mean_texture.astype(np.float32)
    G = tables.texture_basis.astype(np.float32)
    E = np.empty(len(shapes), np.float32)
    for i, sh in enumerate(shapes):
        pos = np.einsum("mkd,mk->md", sh[V], W)
        g = cv2.remap(f, pos[None, :, 0], pos[None, :, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]
        g = (g - g.mean()) / max(float(g.std()), 1e-3)
        gm = g_bar + G @ c[i]
        E[i] = np.dot(gm - g, gm - g)
    return E, np.log1p(E / (2 * sigma_s**2))


def median_time(fn, repeats=5, warmup=1, budget_s=20.0):
    for _ in range(warmup):
        fn()
    times = []
    t_start = time.perf_counter()
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
        if time.perf_counter() - t_start > budget_s:
            break
    return float(np.median(times))


def gather_ceiling(backend, w=320, h=240, n_items=2048, n_samples=8192, repeats=5) -> float:
    """Bilinear samples per second from a cache-resident ``w x h`` frame on the backend's device."""
    import pyopencl as cl

    knls = [backend.kernel("aam_ceiling.cl", [f"-DCEILING_PAIRS={p}"], "aam_gather_ceiling") for p in (0, 1)]
    rng = np.random.default_rng(0)
    fh = backend.upload(make_frame(w, h, rng))
    out = cl.Buffer(backend.context, cl.mem_flags.WRITE_ONLY, size=4 * n_items)

    def timed(knl):
        def run():
            knl.launch(backend.queue, (n_items,), (8,), frame=fh.data, w=np.int32(w), h=np.int32(h),
                       n_samples=np.int32(n_samples), out=out)
            backend.queue.finish()
        return median_time(run, repeats)

    # the faster of two load styles: four 4-byte loads, or two 8-byte loads of pixel pairs
    return n_items * n_samples / min(timed(k) for k in knls)


#: The name of the NumPy baseline's rows: a float32 reimplementation, not the NumPy backend.
NUMPY_BASELINE = "numpy float32 reimpl."


@dataclass
class Row:
    N: int
    m: int
    k: int
    method: str
    ms: float
    samples_per_s: float
    note: str = ""


def run(sizes=((1000, 5000, 15), (10000, 5000, 15), (1000, 20000, 30), (100000, 2000, 10)), devices=None,
        variants=("runs-pairs", "runs-4byte", "group"), baseline_particles=1000, repeats=5, frame_size=(640, 480), log=print):
    """Run the benchmark; returns a dict with rows, ceilings and ratios (see the module docstring)."""
    from ..backends.opencl import OpenCLBackend, choose_variant, list_devices

    rng = np.random.default_rng(0)
    w, h = frame_size
    frame = make_frame(w, h, rng)
    devs = devices if devices is not None else [f"{pi}:{di}" for pi, di, _, _ in list_devices()]
    rows: list[Row] = []
    info = {}
    from . import native as native_ceiling

    native = native_ceiling.measure()
    if native is None:
        log("no C compiler built the C gather loop: the ceiling is the OpenCL kernel's alone")
    else:
        log(f"C gather loop ({native.isa}, {native.threads} threads, {native.compiler}): {native.samples_per_s / 1e9:.2f} G samples/s")
    for spec in devs:
        be0 = OpenCLBackend(device=spec)
        cl_ceiling = gather_ceiling(be0)
        is_cpu = bool(be0.device.type & be0.cl.device_type.CPU)
        # the C loop runs on this machine's CPU: it bounds CPU devices only
        use_native = native is not None and is_cpu and native.samples_per_s > cl_ceiling
        info[spec] = {"device": be0.device.name, "platform": be0.device.platform.version,
                      "ceiling_samples_per_s": native.samples_per_s if use_native else cl_ceiling,
                      "ceiling_opencl_samples_per_s": cl_ceiling,
                      "ceiling_native_samples_per_s": native.samples_per_s if native is not None else None,
                      "ceiling_source": f"the C loop ({native.isa})" if use_native else "the OpenCL ceiling kernel"}
        log(f"device {spec}: {be0.device.name} ({be0.device.platform.version}); gather ceiling "
            f"{info[spec]['ceiling_samples_per_s'] / 1e9:.2f} G samples/s, from {info[spec]['ceiling_source']} "
            f"(OpenCL kernel {cl_ceiling / 1e9:.2f})")
    for N, m, k in sizes:
        ref_pts, tables = make_tables(m, k, rng)
        shapes, c = make_particles(ref_pts, N, w, h, tables.n_modes, rng)
        mm = tables.n_pixels
        nb = min(N, baseline_particles)
        scale = N / nb
        t_np = median_time(lambda: numpy_score_float32(frame, shapes[:nb], c[:nb], tables, 10.0), repeats=3) * scale
        t_cv = median_time(lambda: remap_score_loop(frame, shapes[:nb], c[:nb], tables, 10.0), repeats=3) * scale
        note = f"timed on {nb} particles, scaled x{scale:g}" if scale != 1 else ""
        rows.append(Row(N, mm, k, NUMPY_BASELINE, 1e3 * t_np, N * mm / t_np, note))
        rows.append(Row(N, mm, k, "cv2.remap loop", 1e3 * t_cv, N * mm / t_cv, note))
        for spec in devs:
            default = choose_variant(OpenCLBackend(device=spec).device).name
            for variant in variants:
                try:
                    be = OpenCLBackend(device=spec, variant=variant, profile=True)
                except BackendUnavailable:  # e.g. no vector kernel on this device
                    continue
                is_default = variant == default
                prepared = be.prepare(tables)
                fh = be.upload(frame)
                t = median_time(lambda: be.score(prepared, fh, shapes, c, 10.0), repeats=repeats)
                ev = float(np.median(be.profile_times().get("score", [np.nan])))
                rows.append(Row(N, mm, k, f"opencl {spec} {variant}" + (" (default)" if is_default else ""), 1e3 * t, N * mm / t,
                                f"kernel events {1e3 * ev:.2f} ms"))
        for r in rows[-(2 + len(devs) * len(variants)):]:
            if r.N == N and r.m == mm:
                log(f"  N={N:6d} m={mm:5d} k={k:2d} {r.method:28s} {r.ms:10.2f} ms  {r.samples_per_s / 1e6:8.1f} M samples/s {r.note}")
    return {"rows": [r.__dict__ for r in rows], "devices": info}
