"""The OpenCL backend: device selection, program builds, constant uploads and kernel launches.

Device selection follows pyopencl's conventions: ``device`` (the CLI's ``--device``) or, when it
is not given, ``$PYOPENCL_CTX`` (``"0"``, ``"0:1"``: platform, then device), else the first
device found; never an interactive prompt. Programs are built once per (source, options,
device) and their kernel objects kept. Model constants are uploaded once per model
(:meth:`OpenCLBackend.prepare`), frames once per frame (:meth:`OpenCLBackend.upload`).

The kernel variant is chosen per device type: ``aam_score_runs`` (one work-item per particle,
the texture pixels triangle by triangle in explicit vectors) on CPU devices,
``aam_score_group`` (one work-group per particle) elsewhere.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import BackendUnavailable
from .base import Backend, EdgeResult, ModelTables, SampleResult, ScoreResult

log = logging.getLogger(__name__)

NO_PLATFORM_HELP = ('install an OpenCL platform: pip install "pyopencl[pocl]" gives a CPU device; '
                    "choose a device with --device or PYOPENCL_CTX (e.g. PYOPENCL_CTX=0:0), "
                    "or run the NumPy reference with --backend numpy")

KERNEL_FILES = ("aam_sample.cl", "aam_score.cl", "aam_edges.cl")


def kernel_dir() -> Path:
    """The folder of the ``.cl`` sources: inside the installed package (wheel), else the
    repository's top-level ``kernels/`` (editable install)."""
    here = Path(__file__).resolve().parent.parent
    for cand in (here / "kernels", here.parent.parent / "kernels"):
        if (cand / "aam_common.h").is_file():
            return cand
    raise BackendUnavailable(f"the OpenCL kernel sources are missing (looked in {here / 'kernels'} and {here.parent.parent / 'kernels'})")


def _cl():
    try:
        import pyopencl as cl
    except ImportError as e:
        raise BackendUnavailable(f"pyopencl is not installed ({e}); {NO_PLATFORM_HELP}") from None
    return cl


def list_devices():
    """``[(platform_index, device_index, platform, device)]`` of every OpenCL device found."""
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.Error as e:
        raise BackendUnavailable(f"no OpenCL platform found ({e}); {NO_PLATFORM_HELP}") from None
    out = []
    for pi, p in enumerate(platforms):
        try:
            devs = p.get_devices()
        except cl.Error:
            continue
        for di, d in enumerate(devs):
            out.append((pi, di, p, d))
    if not out:
        raise BackendUnavailable(f"no OpenCL device found; {NO_PLATFORM_HELP}")
    return out


def choose_device(spec: str | None = None):
    """The device named by ``spec`` (``"P"`` or ``"P:D"``), else by ``$PYOPENCL_CTX``, else the first."""
    devices = list_devices()
    spec = spec if spec is not None else os.environ.get("PYOPENCL_CTX")
    if not spec:
        return devices[0][3]
    parts = str(spec).split(":")
    try:
        pi = int(parts[0]) if parts[0] else 0
        di = int(parts[1]) if len(parts) > 1 and parts[1] else 0
    except ValueError:
        # pyopencl also accepts a platform name fragment: match it
        frag = parts[0].lower()
        for _, _, p, d in devices:
            if frag in p.name.lower() or frag in d.name.lower():
                return d
        raise BackendUnavailable(f"no OpenCL device matches {spec!r}; found: " + "; ".join(f"{a}:{b} {d.name}" for a, b, _, d in devices)) from None
    for a, b, _, d in devices:
        if a == pi and b == di:
            return d
    raise BackendUnavailable(f"no OpenCL device {pi}:{di}; found: " + "; ".join(f"{a}:{b} {d.name}" for a, b, _, d in devices))


def vector_width(device) -> int:
    """Pixels per vector of ``aam_score_runs``: 8 on CPU devices, else 1 (the kernel is not
    built). bench/kernels.py measured float16 slower than float8 on PoCL 3.1, and PyPI's PoCL 3.0
    hung compiling float16 kernels."""
    cl = _cl()
    return 8 if device.type & cl.device_type.CPU else 1


def pocl_version(device) -> tuple[int, int] | None:
    """``(major, minor)`` of a PoCL platform, else ``None``."""
    import re

    m = re.search(r"PoCL (\d+)\.(\d+)", device.platform.version)
    return (int(m.group(1)), int(m.group(2))) if m else None


def default_pair_loads(device) -> bool:
    """Whether aam_score_runs reads each pixel with its right neighbour as one 8-byte load
    (else as two 4-byte loads). bench/kernels.py measured pair loads 1.2x faster on PoCL 3.1
    (LLVM 15) and 4-byte loads 1.15x faster on the PoCL 3.0 (LLVM 14) that PyPI ships."""
    v = pocl_version(device)
    return v is None or v >= (3, 1)


#: Work-items (particles) per work-group of aam_score_runs: on a CPU device a work-group runs on
#: one core, so a small one spreads 1000 particles evenly over the cores.
RUNS_LOCAL_SIZE = 8


def build_options(tables: ModelTables, device, runs: "TriangleRuns | None", local_size: int = 64,
                  pair_loads: bool = True) -> list[str]:
    """The ``-D`` list of a model on a device; it is the program cache key (with the sources)."""
    d = kernel_dir()
    # The header's hash among the options: a changed header is a new cache key for every cache
    # (ours, pyopencl's and PoCL's), so no stale build of it is ever reused.
    header_hash = hashlib.sha256((d / "aam_common.h").read_bytes()).hexdigest()[:16]
    opts = [f"-DN_POINTS={tables.n_points}", f"-DN_PIXELS={tables.n_pixels}", f"-DN_MODES={tables.n_modes}",
            f"-DLOCAL_SIZE={local_size}", f"-DAAM_VEC={vector_width(device)}", f"-DAAM_PAIR_LOADS={int(bool(pair_loads))}",
            f"-DAAM_HEADER_HASH=0x{header_hash}", f"-I{d}"]
    if runs is not None:  # the runs kernel's sizes (it is built only on devices with vectors)
        opts += [f"-DN_TRIS={len(runs.tri_vert)}", f"-DN_RUN_PIXELS={runs.n_run_pixels}"]
    return opts


@dataclass(frozen=True)
class TriangleRuns:
    """The texture pixels grouped by triangle for ``aam_score_runs``, each group (run) padded
    to a multiple of the vector width.

    tri_vert ``(T, 3) int32``: each run's triangle; tri_run ``(T, 2) int32``: (first pixel,
    pixel count); run_ab ``(2, M) float32``: barycentric coordinates 1 and 2 of each run pixel;
    run_mean ``(M,)`` and run_basis ``(k, M)``: the model texture per run pixel (0 in padding);
    order ``(m,)``: the texture pixel of each run pixel that is not padding, in run order.
    """

    tri_vert: np.ndarray
    tri_run: np.ndarray
    run_ab: np.ndarray
    run_mean: np.ndarray
    run_basis: np.ndarray
    order: np.ndarray

    @property
    def n_run_pixels(self) -> int:
        return int(self.run_mean.shape[0])


def triangle_runs(tables: ModelTables, vec: int) -> TriangleRuns:
    """Group a model's texture pixels by triangle (see :class:`TriangleRuns`)."""
    vec = max(int(vec), 1)
    verts = np.asarray(tables.pixel_vertices, dtype=np.int64)
    wsum = np.asarray(tables.pixel_weights, dtype=np.float64).sum(axis=1)
    if not np.allclose(wsum, 1.0, atol=1e-6):
        # the kernel computes positions as v0 + w1 (v1 - v0) + w2 (v2 - v0)
        raise ValueError(f"barycentric weights must sum to 1 (worst: {wsum[np.argmax(np.abs(wsum - 1))]:.6g})")
    tris, tri_of = np.unique(verts, axis=0, return_inverse=True)
    tri_of = tri_of.ravel()
    order = np.argsort(tri_of, kind="stable")
    counts = np.bincount(tri_of, minlength=len(tris))
    padded = -(-counts // vec) * vec
    starts = np.concatenate([[0], np.cumsum(padded)[:-1]])
    M = int(padded.sum())
    dest = np.concatenate([starts[t] + np.arange(counts[t]) for t in range(len(tris))])
    run_ab = np.zeros((2, M), np.float32)
    run_ab[:, dest] = np.asarray(tables.pixel_weights, dtype=np.float64)[order, 1:].T
    run_mean = np.zeros(M, np.float32)
    run_mean[dest] = tables.mean_texture[order]
    run_basis = np.zeros((tables.n_modes, M), np.float32)
    run_basis[:, dest] = np.asarray(tables.texture_basis)[order].T
    return TriangleRuns(tris.astype(np.int32), np.stack([starts, counts], axis=1).astype(np.int32), run_ab, run_mean,
                        run_basis, order)


@dataclass(frozen=True)
class Kernels:
    sample: object
    score_runs: object | None
    score_group: object


_PROGRAMS: dict = {}


def build_program(context, device, filename: str, options: list[str]):
    """Build (once per source, options and device) one ``.cl`` file; errors name the file, the
    options and the device, with the compiler's log."""
    cl = _cl()
    d = kernel_dir()
    src = (d / filename).read_text()
    key = (hashlib.sha256(src.encode()).hexdigest(), tuple(options), device.int_ptr, context.int_ptr)
    prg = _PROGRAMS.get(key)
    if prg is None:
        try:
            prg = cl.Program(context, src).build(options=options, devices=[device])
        except cl.RuntimeError as e:
            raise BackendUnavailable(f"building {d / filename} failed on {device.name} with options {' '.join(options)}:\n{e}") from None
        _PROGRAMS[key] = prg
    return prg


class OpenCLBackend(Backend):
    """Backend running the kernels of ``kernels/`` on one OpenCL device (see the module docstring)."""

    name = "opencl"

    def __init__(self, device: str | None = None, profile: bool = False, local_size: int = 64,
                 variant: str | None = None, pair_loads: bool | None = None):
        cl = _cl()
        self.cl = cl
        self.device = choose_device(device)
        self.context = cl.Context([self.device])
        props = cl.command_queue_properties.PROFILING_ENABLE if profile else 0
        self.queue = cl.CommandQueue(self.context, properties=props)
        self.profile = profile
        self.events: list = []
        if local_size & (local_size - 1):
            raise ValueError(f"local_size must be a power of two, got {local_size}")
        self.local_size = min(local_size, self.device.max_work_group_size)
        is_cpu = bool(self.device.type & cl.device_type.CPU)
        if variant not in (None, "runs", "group"):
            raise ValueError(f"variant must be 'runs' or 'group', got {variant!r}")
        self.variant = variant or ("runs" if is_cpu else "group")
        self.pair_loads = default_pair_loads(self.device) if pair_loads is None else bool(pair_loads)
        self.tables = None
        self._bufs: dict = {}
        #: Tests set this: outputs are pre-filled with NaN (ints with -1) so an unwritten one shows.
        self.prefill_outputs = False
        self._edge_knl = None

    def __repr__(self):
        return f"OpenCLBackend({self.device.name!r}, {self.device.platform.name!r}, variant={self.variant!r})"

    # -- set-up ----------------------------------------------------------------------------------
    def prepare(self, tables: ModelTables) -> None:
        if self.tables is tables:
            return
        cl = self.cl
        # the runs kernel reads its tables as float8: it needs 32-byte aligned buffers
        vec_ok = vector_width(self.device) > 1 and self.device.mem_base_addr_align >= 256
        runs = triangle_runs(tables, vector_width(self.device)) if vec_ok else None
        opts = build_options(tables, self.device, runs, self.local_size, self.pair_loads)
        self.options = opts
        psample = build_program(self.context, self.device, "aam_sample.cl", opts)
        pscore = build_program(self.context, self.device, "aam_score.cl", opts)
        self.kernels = Kernels(
            sample=psample.aam_sample,
            score_runs=pscore.aam_score_runs if vec_ok else None,
            score_group=pscore.aam_score_group,
        )
        if self.kernels.score_runs is None and self.variant == "runs":
            self.variant = "group"
        mf = cl.mem_flags
        ro = mf.READ_ONLY | mf.COPY_HOST_PTR

        def const(a, dt):
            return cl.Buffer(self.context, ro, hostbuf=np.ascontiguousarray(a, dtype=dt))

        self.pix_vert = const(tables.pixel_vertices.T, np.int32)  # [3][m]
        self.pix_w = const(tables.pixel_weights.T, np.float32)  # [3][m]
        self.mean_tex = const(tables.mean_texture, np.float32)
        self.basis = const(tables.texture_basis.T, np.float32)  # [k][m]
        if runs is not None:
            self.tri_vert = const(runs.tri_vert, np.int32)
            self.tri_run = const(runs.tri_run, np.int32)
            self.run_ab = const(runs.run_ab, np.float32)
            self.run_mean = const(runs.run_mean, np.float32)
            self.run_basis = const(runs.run_basis, np.float32)
        self.tables = tables

    def upload(self, frame: np.ndarray):
        f = np.ascontiguousarray(frame, dtype=np.float32)
        if f.ndim != 2 or f.shape[0] < 2 or f.shape[1] < 2:
            raise ValueError(f"frame must be a (rows, cols) array of at least 2 x 2, got {f.shape}")
        buf = self.cl.Buffer(self.context, self.cl.mem_flags.READ_ONLY | self.cl.mem_flags.COPY_HOST_PTR, hostbuf=f)
        return _Frame(buf, f.shape[1], f.shape[0])

    def _buffer(self, name: str, nbytes: int):
        """A grow-only scratch buffer."""
        buf = self._bufs.get(name)
        if buf is None or buf.size < nbytes:
            buf = self.cl.Buffer(self.context, self.cl.mem_flags.READ_WRITE, size=max(nbytes, 4))
            self._bufs[name] = buf
        return buf

    def _prefill(self, *bufs_and_sizes):
        if self.prefill_outputs:
            for buf, nbytes, is_int in bufs_and_sizes:
                pattern = np.int32(-1) if is_int else np.float32(np.nan)
                self.cl.enqueue_fill_buffer(self.queue, buf, pattern, 0, nbytes)

    def _record(self, label, event):
        if self.profile:
            self.events.append((label, event))

    def profile_times(self) -> dict:
        """Seconds per kernel label from the recorded events (profiling must be on)."""
        out: dict = {}
        for label, ev in self.events:
            ev.wait()
            out.setdefault(label, []).append(1e-9 * (ev.profile.end - ev.profile.start))
        self.events.clear()
        return out

    def _upload_shapes(self, shapes):
        s = np.ascontiguousarray(shapes, dtype=np.float32)
        if s.ndim != 3 or s.shape[1:] != (self.tables.n_points, 2):
            raise ValueError(f"shapes must have shape (N, {self.tables.n_points}, 2), got {s.shape}")
        buf = self._buffer("shapes", s.nbytes)
        self.cl.enqueue_copy(self.queue, buf, s)
        return s.shape[0], buf

    # -- operations ----------------------------------------------------------------------------------
    def sample(self, frame, shapes) -> SampleResult:
        cl = self.cl
        n, sbuf = self._upload_shapes(shapes)
        m = self.tables.n_pixels
        if n == 0:
            return SampleResult(np.zeros((0, m)), np.zeros(0, np.int32))
        tex = np.empty((n, m), dtype=np.float32)
        nout = np.empty(n, dtype=np.int32)
        tbuf = self._buffer("textures", tex.nbytes)
        obuf = self._buffer("n_outside", nout.nbytes)
        self._prefill((tbuf, tex.nbytes, False), (obuf, nout.nbytes, True))
        ev = self.kernels.sample(self.queue, (self.local_size, n), (self.local_size, 1), frame.buf, np.int32(frame.w),
                                 np.int32(frame.h), sbuf, np.int32(n), self.pix_vert, self.pix_w, tbuf, obuf)
        self._record("sample", ev)
        cl.enqueue_copy(self.queue, tex, tbuf)
        cl.enqueue_copy(self.queue, nout, obuf)
        return SampleResult(tex, nout)

    def score(self, frame, shapes, c, sigma_s) -> ScoreResult:
        cl = self.cl
        n, sbuf = self._upload_shapes(shapes)
        k = self.tables.n_modes
        cc = np.ascontiguousarray(np.asarray(c, dtype=np.float32).reshape(n, k))
        if n == 0:
            z = np.zeros(0, np.float32)
            return ScoreResult(z, z, np.zeros(0, np.int32))
        cbuf = self._buffer("c", cc.nbytes)
        cl.enqueue_copy(self.queue, cbuf, cc)
        E = np.empty(n, dtype=np.float32)
        rho = np.empty(n, dtype=np.float32)
        nout = np.empty(n, dtype=np.int32)
        ebuf, rbuf, obuf = self._buffer("E", E.nbytes), self._buffer("rho", rho.nbytes), self._buffer("n_outside", nout.nbytes)
        self._prefill((ebuf, E.nbytes, False), (rbuf, rho.nbytes, False), (obuf, nout.nbytes, True))
        inv = np.float32(1.0 / (2.0 * float(sigma_s) ** 2))
        head = (frame.buf, np.int32(frame.w), np.int32(frame.h), sbuf, cbuf, np.int32(n))
        tail = (inv, ebuf, rbuf, obuf)
        if self.variant == "runs":
            ls = RUNS_LOCAL_SIZE
            gs = ((n + ls - 1) // ls) * ls
            ev = self.kernels.score_runs(self.queue, (gs,), (ls,), *head, self.tri_vert, self.tri_run, self.run_ab,
                                         self.run_mean, self.run_basis, *tail)
        else:
            ev = self.kernels.score_group(self.queue, (self.local_size, n), (self.local_size, 1), *head, self.pix_vert,
                                          self.pix_w, self.mean_tex, self.basis, *tail)
        self._record("score", ev)
        cl.enqueue_copy(self.queue, E, ebuf)
        cl.enqueue_copy(self.queue, rho, rbuf)
        cl.enqueue_copy(self.queue, nout, obuf)
        return ScoreResult(E, rho, nout)


    # -- the active-contour measurement ----------------------------------------------------------
    def upload_edges(self, edges):
        e = np.ascontiguousarray(np.asarray(edges) != 0, dtype=np.uint8)
        if e.ndim != 2:
            raise ValueError(f"edges must be a (rows, cols) map, got shape {e.shape}")
        buf = self.cl.Buffer(self.context, self.cl.mem_flags.READ_ONLY | self.cl.mem_flags.COPY_HOST_PTR, hostbuf=e)
        return _Frame(buf, e.shape[1], e.shape[0])

    def edge_search(self, edges, points, normals, length) -> EdgeResult:
        cl = self.cl
        if self._edge_knl is None:  # needs no model sizes: built on first use
            prg = build_program(self.context, self.device, "aam_edges.cl", [f"-I{kernel_dir()}"])
            self._edge_knl = prg.aam_edge_search
        p = np.ascontiguousarray(points, dtype=np.float32)
        nrm = np.ascontiguousarray(normals, dtype=np.float32)
        if p.shape != nrm.shape or p.shape[-1] != 2:
            raise ValueError(f"points and normals must both be (..., 2), got {p.shape} and {nrm.shape}")
        shape = p.shape[:-1]
        total = int(np.prod(shape))
        dist = np.empty(shape, np.float32)
        found = np.empty(shape, np.int32)
        if total == 0:
            return EdgeResult(dist, found.astype(bool))
        pb, nb = self._buffer("edge_points", p.nbytes), self._buffer("edge_normals", nrm.nbytes)
        cl.enqueue_copy(self.queue, pb, p)
        cl.enqueue_copy(self.queue, nb, nrm)
        db, fb = self._buffer("edge_dist", dist.nbytes), self._buffer("edge_found", found.nbytes)
        self._prefill((db, dist.nbytes, False), (fb, found.nbytes, True))
        ls = 64
        gs = ((total + ls - 1) // ls) * ls
        ev = self._edge_knl(self.queue, (gs,), (ls,), edges.buf, np.int32(edges.w), np.int32(edges.h), pb, nb,
                            np.int32(total), np.int32(length), db, fb)
        self._record("edge_search", ev)
        cl.enqueue_copy(self.queue, dist, db)
        cl.enqueue_copy(self.queue, found, fb)
        return EdgeResult(dist, found.astype(bool))


@dataclass(frozen=True)
class _Frame:
    buf: object
    w: int
    h: int

