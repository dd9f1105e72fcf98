"""The OpenCL backend: device selection, the kernel variant, program builds, uploads and launches.

Device selection follows pyopencl's conventions: ``device`` (the CLI's ``--device``) or, when it
is not given, ``$PYOPENCL_CTX`` (``"0"``, ``"0:1"``: platform, then device), else the first
device found; never an interactive prompt. Each backend owns one context; its programs are
built once per (source, options, device), for a device at a kernel's first launch there
(:class:`DeviceKernel`), and cached on the backend, so they live and die with its context. The
options carry a model's appearance modes and the variant, not its table sizes (kernel
arguments), so one program per device serves a model's every table and both errors
(:func:`build_options`). Model constants are uploaded by :meth:`OpenCLBackend.prepare`, which
returns a handle; nothing about a model is kept on the backend itself.

The kernel variant is one decision, :func:`choose_variant`.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import re
import time
import weakref
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..errors import BackendUnavailable
from ..texture import residuals as texture_residuals
from . import tuning
from .base import (Backend, EdgeResult, ModelTables, PreparedModel, PreparedWarp, ResidualResult, SampleResult,
                   SearchResult,
                   ScoreResult, UploadedImage, WarpTables, group_by_triangle)

log = logging.getLogger(__name__)

NO_PLATFORM_HELP = ('install an OpenCL platform: pip install "pyopencl[pocl]" gives a CPU device; '
                    "choose a device with PYOPENCL_CTX (e.g. PYOPENCL_CTX=0:0) or the device argument, "
                    "or use the NumPy reference backend")

KERNEL_FILES = ("aam_sample.cl", "aam_score.cl", "aam_edges.cl", "aam_ceiling.cl")
KERNEL_HEADERS = ("aam_common.h", "aam_runs.h")

#: Pixels per vector of ``aam_score_runs`` (fixed in the kernel: its lane macros spell out 8).
RUNS_VECTOR = 8

#: Work-items (particles) per work-group of aam_score_runs: on a CPU device a work-group runs on
#: one core, so a small one spreads 1000 particles evenly over the cores.
RUNS_LOCAL_SIZE = 8

#: Searches of at least this many states run on the threaded device, one state per work-group:
#: a state's search costs tens of microseconds, more than the hand-over. One damped step of a
#: 5000-pixel model on a 2-vCPU AMD EPYC (medians, in turns with the calling thread's 8 to a
#: group): 10 states 0.47 against 0.61 ms, 20 0.81 against 1.09, 64 2.37 against 3.71; 6
#: states 0.35 against 0.31, 5 the same.
SEARCH_SPREAD_STATES = 8

#: Launches of at most this many bilinear samples (shapes x texture pixels; points x steps of an
#: edge search) run on the host-thread device where there is one (:func:`host_thread_companion`):
#: up to about here its one core beats the threaded driver's two, whose hand-over costs more
#: than the work (bench/sample.py measures both).
SMALL_LAUNCH_SAMPLES = 1_000_000
#: The same for the fused score, whose samples cost more (a model texture and a Lorentzian
#: each): from about here its two cores win. On this project's 2-vCPU AMD EPYC, best of three
#: interleaved: 0.2M samples 0.50 ms in the calling thread against 0.57 ms threaded, 0.5M 1.12
#: against 0.94 ms, 1M 2.11 against 1.47 ms.
SMALL_SCORE_SAMPLES = 300_000

#: The same for the edge search, in probes (points x steps): its work-items walk their normals
#: one by one and stop at an edge, scalar code whose probes cost more than a sample's share of
#: the hand-over. On a 2-vCPU AMD EPYC, PoCL's threads pinned, 28 points x 8 steps a particle:
#: 50 particles 0.31 ms in the calling thread against 0.40 ms threaded, 100 0.55 against 0.51,
#: 500 2.41 against 1.53.
SMALL_EDGE_SAMPLES = 20_000

#: Inputs of at least this many bytes are read by a CPU device where they lie in host memory
#: (a buffer of the host pointer) rather than copied into a scratch buffer: 100,000 shapes of
#: 68 points (54 MB) took 8.3 ms to copy on a 2-vCPU AMD EPYC, before the kernel could start.
HOST_PTR_BYTES = 1 << 20

#: Work-items per work-group of the edge search (one point each).
EDGE_LOCAL_SIZE = 64

#: Image buffers kept for reuse, at most this many of one size: a tracker holds a frame, its
#: coarser level and an edge map at a time.
IMAGE_POOL_PER_SIZE = 4

#: OpenCL C scalar types of kernel arguments and the NumPy types pyopencl packs them as.
SCALAR_TYPES = {"int": np.int32, "uint": np.uint32, "float": np.float32}


def kernel_scalar_dtypes(source: str, name: str) -> list:
    """The argument types of kernel ``name`` in OpenCL C ``source``, as pyopencl's
    ``Kernel.set_scalar_arg_dtypes`` takes them: ``None`` for a pointer (a buffer), else the
    NumPy type of the scalar. Declared, pyopencl packs a call's scalars in one step (about 1 us
    on a 2-vCPU machine) instead of inspecting each (about 11 us per scalar argument).
    Read from the source so that the kernels' signatures stay their only statement."""
    found = re.search(r"__kernel\b[^;{]*?\bvoid\s+" + re.escape(name) + r"\s*\(([^)]*)\)", source)
    if found is None:
        raise ValueError(f"kernel {name} not found in the source")
    out = []
    for param in found.group(1).split(","):
        if "*" in param:
            out.append(None)
            continue
        words = param.replace("const", " ").split()
        if len(words) != 2 or words[0] not in SCALAR_TYPES:
            raise ValueError(f"kernel {name}: argument {param.strip()!r} is neither a pointer nor one of "
                             f"{', '.join(SCALAR_TYPES)}")
        out.append(SCALAR_TYPES[words[0]])
    return out


@lru_cache(maxsize=1)
def kernel_dir() -> Path:
    """The folder of the ``.cl`` sources: inside the installed package (wheel), else the
    repository's top-level ``kernels/`` (editable install)."""
    here = Path(__file__).resolve().parent.parent
    for cand in (here / "kernels", here.parent.parent / "kernels"):
        if (cand / "aam_common.h").is_file():
            return cand
    raise BackendUnavailable(f"the OpenCL kernel sources are missing (looked in {here / 'kernels'} and {here.parent.parent / 'kernels'})")


@lru_cache(maxsize=1)
def kernel_sources_hash() -> str:
    """SHA-256 of every kernel source and header (the variant tuning's cache key)."""
    return _files_hash((".cl", ".h"))


def _files_hash(suffixes) -> str:
    """SHA-256 of the files of ``kernels/`` with these suffixes, names and contents, in name order."""
    h = hashlib.sha256()
    for f in sorted(kernel_dir().iterdir()):
        if f.suffix in suffixes:
            h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


#: ``0`` turns the host-thread queue off (:func:`request_host_thread_device`).
HOST_QUEUE_ENV = "AAMTRACK_HOST_QUEUE"
#: What ``POCL_DEVICES`` is set to when the host-thread device is asked for: PoCL's threaded CPU
#: driver, and its single-threaded one, which runs each command in the thread that waits for it.
POCL_DEVICES_WITH_HOST_THREAD = "pthread basic"
#: Set beside ``POCL_DEVICES`` when this module set it, so that child processes know the extra
#: device is this module's (hidden from the device list) and not one the user asked for.
_MARK_ENV = "AAMTRACK_POCL_DEVICES_SET"


def request_host_thread_device() -> None:
    """Before PoCL starts, ask PyPI's PoCL for its single-threaded CPU device ("basic") beside
    the threaded one: small launches then run in the calling thread. On this project's 2-core
    test machine a sample of 4 shapes took 0.085 ms there against 0.47 ms through the threaded
    driver, whose hand-over to its worker threads and back costs more than the work.

    Only where the one OpenCL platform is PyPI's ``pocl-binary-distribution`` (CPU drivers
    only): not where the user set ``POCL_DEVICES``, ``OCL_ICD_VENDORS`` or
    ``OPENCL_VENDOR_PATH``, nor where a system ICD is installed (``/etc/OpenCL/vendors``),
    whose PoCL might also drive a GPU that ``POCL_DEVICES`` would hide. ``AAMTRACK_HOST_QUEUE=0``
    turns it off. Has no effect once PoCL has started in this process.
    """
    if os.environ.get(HOST_QUEUE_ENV, "1").strip().lower() in ("0", "false", "no", "off"):
        return
    if any(k in os.environ for k in ("POCL_DEVICES", "OCL_ICD_VENDORS", "OPENCL_VENDOR_PATH")):
        return
    vendors = Path("/etc/OpenCL/vendors")
    if vendors.is_dir() and any(vendors.glob("*.icd")):
        return
    if importlib.util.find_spec("pocl_binary_distribution") is None:
        return
    os.environ["POCL_DEVICES"] = os.environ[_MARK_ENV] = POCL_DEVICES_WITH_HOST_THREAD


#: ``0`` leaves PoCL's worker threads unpinned (:func:`request_pinned_pocl_threads`).
PIN_THREADS_ENV = "AAMTRACK_PIN_THREADS"
#: Set beside ``POCL_AFFINITY`` when this module set it.
_PIN_MARK_ENV = "AAMTRACK_POCL_AFFINITY_SET"


def request_pinned_pocl_threads() -> None:
    """Before PoCL starts, ask its threaded CPU driver to pin its worker thread i to core i
    (``POCL_AFFINITY=1``). Unpinned, Linux often wakes both workers of a 2-core machine on the
    one core after the host thread has been busy there, and a launch then runs on one core:
    on a 2-vCPU AMD EPYC a score launch of 1000 particles x 623 pixels took 1.6-1.95 ms after
    3-10 ms of host work and 1.0 ms after a sleep; pinned, 0.97-1.09 ms after either (inside
    aam-pf at 1000 particles: 1.99 against 1.03 ms median).

    Only where pinning cannot crowd the threads: not where the user set ``POCL_AFFINITY``; not
    where this process may not run on every core (``taskset``, a cpuset: core i need not be
    ours); and not where PoCL starts fewer threads than there are cores
    (``POCL_MAX_PTHREAD_COUNT``, ``POCL_CPU_MAX_CU_NUM``), as ``aamtrack batch``'s workers do,
    which would all pin theirs to the first cores. ``AAMTRACK_PIN_THREADS=0`` turns it off. Has
    no effect once PoCL has started in this process."""
    ours = pocl_threads_pinned()  # set here, or by the process this one was started from
    if "POCL_AFFINITY" in os.environ and not ours:
        return  # the user's
    if _pinning_is_safe():
        os.environ["POCL_AFFINITY"] = os.environ[_PIN_MARK_ENV] = "1"
    elif ours:  # inherited, but not safe here (a batch worker with one thread of its own)
        del os.environ["POCL_AFFINITY"], os.environ[_PIN_MARK_ENV]


def _pinning_is_safe() -> bool:
    if os.environ.get(PIN_THREADS_ENV, "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    cores = os.cpu_count() or 1
    try:
        allowed = os.sched_getaffinity(0)
    except (AttributeError, OSError):  # not Linux: PoCL pins only there
        return False
    if allowed != set(range(cores)):
        return False
    for name in ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_NUM"):
        try:
            if int(os.environ.get(name, cores)) < cores:
                return False
        except ValueError:
            return False
    return True


def pocl_threads_pinned() -> bool:
    """Whether :func:`request_pinned_pocl_threads` pinned PoCL's worker threads."""
    return os.environ.get(_PIN_MARK_ENV) == os.environ.get("POCL_AFFINITY") == "1"


def _host_thread_device_is_ours() -> bool:
    return os.environ.get(_MARK_ENV) == os.environ.get("POCL_DEVICES") == POCL_DEVICES_WITH_HOST_THREAD


def _is_host_thread_device(device) -> bool:
    return "Portable Computing Language" in device.platform.name and device.name.startswith("basic")


def limit_host_blas(threads: int) -> None:
    """Limit the host's BLAS (NumPy's OpenBLAS, or MKL) to ``threads`` threads, for the rest of
    the process (``threadpoolctl``). Beside a CPU device this is what keeps the device's own
    threads at full speed: OpenBLAS's threads keep spinning for a while after each threaded
    product (the host's image shapes of 10^4 particles, the search's ``J^T J``), on the cores
    the kernels run on. Measured on a 2-vCPU machine, aam-pf at 10^4 particles: its score
    kernels 18-20 ms each with two BLAS threads, 9.7-10 ms with one (and the same calls replayed
    back to back, 9.7-10 ms either way)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=int(threads), user_api="blas")


def _cl():
    request_host_thread_device()
    request_pinned_pocl_threads()
    try:
        import pyopencl as cl
    except ImportError as e:
        raise BackendUnavailable(f"pyopencl is not installed ({e}); {NO_PLATFORM_HELP}") from None
    return cl


def host_thread_companion(device):
    """The single-threaded PoCL device this module added beside ``device`` (a PoCL threaded CPU
    device), or ``None``: small launches go there (:meth:`OpenCLBackend.queue_for`)."""
    if not _host_thread_device_is_ours() or not device.name.startswith("pthread"):
        return None
    return next((d for d in device.platform.get_devices() if _is_host_thread_device(d)), None)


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
        if _host_thread_device_is_ours():  # the added host-thread device is not the user's to pick
            devs = [d for d in devs if not _is_host_thread_device(d)]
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


def pocl_version(device) -> tuple[int, int] | None:
    """``(major, minor)`` of a PoCL platform, else ``None``."""
    m = re.search(r"PoCL (\d+)\.(\d+)", device.platform.version)
    return (int(m.group(1)), int(m.group(2))) if m else None


@dataclass(frozen=True)
class KernelVariant:
    """Which score kernel runs, and how it reads the frame.

    kernel : ``"runs"`` (``aam_score_runs``) or ``"group"`` (``aam_score_group``).
    pair_loads : for ``runs``: each pixel with its right neighbour as one 8-byte load (else
        two 4-byte loads); ``None`` for ``group``.
    reason : why it was chosen, for ``aamtrack devices``.
    """

    kernel: str
    pair_loads: bool | None
    reason: str

    @property
    def name(self) -> str:
        """``runs-pairs``, ``runs-4byte`` or ``group``: the names ``variant=`` takes."""
        return "group" if self.kernel == "group" else "runs-pairs" if self.pair_loads else "runs-4byte"


VARIANTS = ("runs", "runs-pairs", "runs-4byte", "group")


def applicable_variants(device) -> list[str]:
    """The variants ``device`` can run (the runs kernel needs a CPU device with 32-byte aligned buffers)."""
    cl = _cl()
    if bool(device.type & cl.device_type.CPU) and device.mem_base_addr_align >= 256:
        return ["runs-pairs", "runs-4byte", "group"]
    return ["group"]


def choose_variant(device, variant: str | None = None) -> KernelVariant:
    """The score kernel for ``device``, by one table (``variant`` as :data:`VARIANTS`, or ``None``).

    ======================================  =================  ==============================
    device                                  variant asked      result
    ======================================  =================  ==============================
    CPU, buffers aligned to >= 32 bytes     ``None``/``runs``  runs; pair loads on PoCL >= 3.1
                                                               and on other CPU platforms,
                                                               4-byte loads on PoCL < 3.1
    CPU, buffers aligned to >= 32 bytes     ``runs-pairs``,    runs, with the loads asked
                                            ``runs-4byte``
    any other device                        ``None``           group
    any other device                        ``runs*``          :class:`BackendUnavailable`
    any                                     ``group``          group
    ======================================  =================  ==============================

    The runs kernel reads its tables as ``float8`` (32-byte aligned rows) in 8-wide vectors:
    the shape that wins on CPU devices. bench/kernels.py measured 8-byte pair loads 1.2x faster
    on PoCL 3.1 (LLVM 15) and 4-byte loads 1.15x faster on PyPI's PoCL 3.0 (LLVM 14).
    """
    if variant is not None and variant not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    cl = _cl()
    is_cpu = bool(device.type & cl.device_type.CPU)
    aligned = device.mem_base_addr_align >= 256  # bits
    if variant == "group":
        return KernelVariant("group", None, "asked for")
    runs_ok = is_cpu and aligned
    if variant is None and not runs_ok:
        return KernelVariant("group", None, "one work-group per particle: not a CPU device" if not is_cpu
                             else "the device's buffers are not 32-byte aligned")
    if not runs_ok:
        why = "it is not a CPU device" if not is_cpu else "its buffers are not 32-byte aligned"
        raise BackendUnavailable(f"kernel variant {variant!r} cannot run on {device.name}: {why}; use 'group'")
    if variant in ("runs-pairs", "runs-4byte"):
        return KernelVariant("runs", variant == "runs-pairs", "asked for")
    v = pocl_version(device)
    pairs = v is None or v >= (3, 1)
    why = f"CPU device; {'8-byte pair' if pairs else '4-byte'} loads on " + (f"PoCL {v[0]}.{v[1]}" if v else device.platform.name)
    return KernelVariant("runs", pairs, why + (" (asked for runs)" if variant == "runs" else ""))


@dataclass(frozen=True)
class TriangleRuns:
    """The texture pixels grouped by triangle for the runs kernels (``aam_score_runs``,
    ``aam_sample_runs``), each group (run) padded to a multiple of the vector width.

    tri_vert ``(T, 3) int32``: each run's triangle; tri_run ``(T, 2) int32``: (first pixel,
    pixel count); run_ab ``(2, M) float32``: barycentric coordinates 1 and 2 of each run pixel;
    run_mean ``(M,)`` and run_basis ``(k, M)``: the model texture per run pixel (0 in padding;
    ``None`` for the runs of a warp alone); order ``(m,)``: the texture pixel of each run pixel
    that is not padding, in run order; run_dst ``(M,) int32``: the texture pixel of each run
    pixel (-1 in the padding), where the sample kernel stores it.
    """

    tri_vert: np.ndarray
    tri_run: np.ndarray
    run_ab: np.ndarray
    run_mean: np.ndarray | None
    run_basis: np.ndarray | None
    order: np.ndarray
    run_dst: np.ndarray

    @property
    def n_run_pixels(self) -> int:
        return int(self.run_ab.shape[1])

    def run_model(self, vec: int = RUNS_VECTOR) -> np.ndarray:
        """``aam_score_runs``'s model table ``(M / vec, k + 1, vec) float32``: per vector of run
        pixels, the mean texture then the k basis columns, side by side (one stream in the
        kernel's loop where separate rows are k + 1)."""
        rows = np.concatenate([self.run_mean[None], self.run_basis], axis=0)  # (k + 1, M)
        return np.ascontiguousarray(rows.reshape(len(rows), -1, vec).transpose(1, 0, 2), dtype=np.float32)


    def run_columns(self, rows: np.ndarray, vec: int = RUNS_VECTOR) -> np.ndarray:
        """Per-pixel rows ``(P, m)`` (texture order) as a runs kernel reads them: ``(M / vec, P,
        vec) float32``, per vector of run pixels each row's values side by side, 0 in the
        padding (``aam_search_runs``' update matrix)."""
        rows = np.asarray(rows)
        out = np.zeros((len(rows), self.n_run_pixels), np.float32)
        pixels = self.run_dst >= 0
        out[:, pixels] = rows[:, self.run_dst[pixels]]
        return np.ascontiguousarray(out.reshape(len(rows), -1, vec).transpose(1, 0, 2))


def triangle_runs(tables: ModelTables | WarpTables, vec: int = RUNS_VECTOR) -> TriangleRuns:
    """Group a model's (or a warp's) texture pixels by triangle (see :class:`TriangleRuns`)."""
    vec = max(int(vec), 1)
    verts = np.asarray(tables.pixel_vertices, dtype=np.int64)
    wsum = np.asarray(tables.pixel_weights, dtype=np.float64).sum(axis=1)
    if not np.allclose(wsum, 1.0, atol=1e-6):
        # the kernel computes positions as v0 + w1 (v1 - v0) + w2 (v2 - v0)
        raise ValueError(f"barycentric weights must sum to 1 (worst: {wsum[np.argmax(np.abs(wsum - 1))]:.6g})")
    tris, order, counts = group_by_triangle(verts)
    padded = -(-counts // vec) * vec
    starts = np.concatenate([[0], np.cumsum(padded)[:-1]])
    M = int(padded.sum())
    dest = np.concatenate([starts[t] + np.arange(counts[t]) for t in range(len(tris))])
    run_dst = np.full(M, -1, np.int32)
    run_dst[dest] = order
    run_ab = np.zeros((2, M), np.float32)
    run_ab[:, dest] = np.asarray(tables.pixel_weights, dtype=np.float64)[order, 1:].T
    run_mean = run_basis = None
    if isinstance(tables, ModelTables):
        run_mean = np.zeros(M, np.float32)
        run_mean[dest] = tables.mean_texture[order]
        run_basis = np.zeros((tables.n_modes, M), np.float32)
        run_basis[:, dest] = np.asarray(tables.texture_basis)[order].T
    return TriangleRuns(tris.astype(np.int32), np.stack([starts, counts], axis=1).astype(np.int32), run_ab, run_mean,
                        run_basis, order, run_dst)


#: The most runs whose middle vector estimates a particle's mean and sd in ``aam_score_runs``
#: (its pass 1, a shift and scale that keep the float32 sums of a good fit small): sixteen
#: vectors where the texture has 128 or more, down to four for a small one, so that the estimate
#: costs at most an eighth of the pass over the texture. A pixel subset's pass (78 vectors of a
#: 68-point model at 1 in 8, 20 at its coarse level) spent 14 and 10 vectors on it with sixteen.
ESTIMATE_RUNS = 16


def estimate_runs(runs: TriangleRuns) -> int:
    """The runs of pass 1 of ``aam_score_runs`` for a table of ``runs``: :data:`ESTIMATE_RUNS`,
    but at most an eighth of its vectors (at least 4)."""
    vectors = runs.n_run_pixels // RUNS_VECTOR
    return int(min(ESTIMATE_RUNS, max(4, vectors // 8)))


def runs_sizes(runs: TriangleRuns) -> tuple:
    """The runs kernels' size arguments: ``(n_tris, run_vectors)``, the triangles with a run and
    the run pixels over :data:`RUNS_VECTOR`, as ``int32``."""
    return np.int32(len(runs.tri_vert)), np.int32(runs.n_run_pixels // RUNS_VECTOR)


@lru_cache(maxsize=1)
def header_hash() -> str:
    """The shared headers' hash. It goes into every build's options: a changed header is a new
    cache key for every cache (ours, pyopencl's and PoCL's), so no stale build is ever reused.
    Read once per process: the options are built on every edge search, once a frame."""
    return _files_hash((".h",))[:16]


def build_options(tables: ModelTables | WarpTables | None, variant: KernelVariant | None, *,
                  local_size: int = 64) -> list[str]:
    """The ``-D`` list of a build: a model's appearance modes (none for a warp, the edge and
    ceiling kernels), the work-group size and the kernel variant. With the sources it is the
    program cache key. The table sizes (landmarks, pixels, triangles) and the robust error are
    kernel arguments: one program per device serves a model's every table (its pixel subset,
    its pyramid levels of as many modes) and both errors, where each was a build of its own
    (30-80 ms each even from PoCL's cache, most of it PoCL preprocessing its OpenCL C header
    to hash the source; 2-vCPU AMD EPYC, PoCL 3.0)."""
    opts = [f"-DLOCAL_SIZE={local_size}", f"-DAAM_HEADER_HASH=0x{header_hash()}", f"-I{kernel_dir()}"]
    if isinstance(tables, ModelTables):
        opts.append(f"-DN_MODES={tables.n_modes}")
    if variant is not None:
        opts += [f"-DAAM_RUNS={int(variant.kernel == 'runs')}", f"-DAAM_PAIR_LOADS={int(bool(variant.pair_loads))}"]
    return opts


class DeviceKernel:
    """Kernel ``name`` of a backend's program ``(filename, options)``, built for each device of
    the backend's context at its first launch there, its scalar arguments declared
    (:func:`kernel_scalar_dtypes`). A program costs about 30 ms a device to build even from
    PoCL's cache (2-vCPU AMD EPYC), and most of them run on one of a backend's two devices
    only (the host-thread device for small launches, the threaded one for large), some on
    neither (a pixel subset's sample kernel). Called like a pyopencl kernel, queue first."""

    def __init__(self, backend: "OpenCLBackend", filename: str, options: list[str], name: str):
        self.backend = backend
        self.filename = filename
        self.options = list(options)
        self.name = name
        self.scalar_dtypes = kernel_scalar_dtypes((kernel_dir() / filename).read_text(), name)
        self._by_device: dict = {}

    def on(self, device):
        """The pyopencl kernel built for ``device``."""
        knl = self._by_device.get(device)
        if knl is None:
            knl = self.backend.cl.Kernel(self.backend.program(self.filename, self.options, [device]), self.name)
            knl.set_scalar_arg_dtypes(self.scalar_dtypes)
            self._by_device[device] = knl
        return knl

    @property
    def num_args(self) -> int:
        return self.on(self.backend.device).num_args

    def __call__(self, queue, *args, **kwargs):
        return self.on(queue.device)(queue, *args, **kwargs)


class OpenCLBackend(Backend):
    """Backend running the kernels of ``kernels/`` on one OpenCL device (see the module docstring).

    ``variant``: one of :data:`VARIANTS` or ``None`` (:func:`choose_variant`); a variant that
    cannot run on the device raises :class:`BackendUnavailable`. ``profile``: record kernel
    events (:meth:`profile_times`). Results are float32. ``blas_threads``: on a CPU device, the
    host's BLAS is limited to this many threads from here on in the process
    (:func:`limit_host_blas`; ``None`` leaves it as it is).
    """

    name = "opencl"
    result_dtype = np.float32

    def __init__(self, device: str | None = None, profile: bool = False, local_size: int = 64,
                 variant: str | None = None, autotune: bool | None = None, blas_threads: int | None = 1):
        cl = _cl()
        self.cl = cl
        self.device = choose_device(device)
        if blas_threads is not None and self.device.type & cl.device_type.CPU:
            limit_host_blas(blas_threads)
        props = cl.command_queue_properties.PROFILING_ENABLE if profile else 0
        #: PoCL's single-threaded device beside a threaded one, for small launches (or None)
        self.host_thread_device = host_thread_companion(self.device)
        devices = [self.device] + ([self.host_thread_device] if self.host_thread_device is not None else [])
        try:
            self.context = cl.Context(devices)
            self.queue = cl.CommandQueue(self.context, self.device, properties=props)
            #: where launches of at most SMALL_LAUNCH_SAMPLES samples run
            self.small_queue = (cl.CommandQueue(self.context, self.host_thread_device, properties=props)
                                if self.host_thread_device is not None else self.queue)
        except cl.Error as e:
            raise BackendUnavailable(f"cannot open OpenCL device {self.device.name}: {e}; {NO_PLATFORM_HELP}") from None
        self.profile = profile
        self.events: list = []
        if local_size < 1 or local_size & (local_size - 1):
            raise ValueError(f"local_size must be a power of two, got {local_size}")
        self.local_size = min(local_size, self.device.max_work_group_size)
        self.variant = choose_variant(self.device, variant)
        #: the sample kernel: in triangle runs wherever the score's runs kernel can run (with
        #: its loads), unless the group kernel was asked for; fixed here, while ``variant`` may
        #: still change when the first score is tuned
        self.sample_variant = self.variant
        #: time the variants at the first ``score`` and keep the fastest (:mod:`.tuning`); only
        #: where no variant was asked for and the device runs more than one
        self.autotune = ((tuning.autotune_default() if autotune is None else bool(autotune)) and variant is None
                         and len(applicable_variants(self.device)) > 1)
        #: once decided: ``{"variant", "times_ms", "source": "measured" | "cache", "key"}``
        self.tuning: dict | None = None
        self._programs: dict = {}  # (source hash, options, devices) -> Program, for this backend's context only
        self._kernels: dict = {}  # (file, options, name) -> DeviceKernel
        self._bufs: dict = {}
        #: image buffers no handle holds, by size in bytes (:meth:`_image_buffer`)
        self._free_images: dict = {}
        #: events of the copies not yet waited for, and host arrays a launch reads in place
        #: (:meth:`_to_device`, :meth:`_finish`)
        self._in_flight: list = []
        #: whether the device's memory is the host's (a CPU device): large inputs are then read
        #: where they are (:data:`HOST_PTR_BYTES`)
        self.host_memory = bool(self.device.type & cl.device_type.CPU)
        #: Tests set this: outputs are pre-filled with NaN (ints with -1) so an unwritten one shows.
        self.prefill_outputs = False

    def __repr__(self):
        return f"OpenCLBackend({self.device.name!r}, {self.device.platform.name!r}, variant={self.variant.name!r})"

    # -- programs ------------------------------------------------------------------------------
    def kernel(self, filename: str, options: list[str], name: str) -> "DeviceKernel":
        """Kernel ``name`` of :meth:`program` ``(filename, options)``, made once and kept (each
        retrieval would make a new kernel object); built for a device at its first launch there
        (:class:`DeviceKernel`)."""
        key = (filename, tuple(options), name)
        knl = self._kernels.get(key)
        if knl is None:
            knl = self._kernels[key] = DeviceKernel(self, filename, options, name)
        return knl

    def program(self, filename: str, options: list[str], devices=None):
        """Build one ``.cl`` file of ``kernels/`` for ``devices`` (default: every device of the
        context), once per source, options and devices on this backend's context; errors name
        the file, the options and the device, with the compiler's log."""
        cl = self.cl
        path = kernel_dir() / filename
        src = path.read_text()
        devices = list(self.context.devices) if devices is None else list(devices)
        key = (hashlib.sha256(src.encode()).hexdigest(), tuple(options), tuple(devices))
        prg = self._programs.get(key)
        if prg is None:
            try:
                prg = cl.Program(self.context, src).build(options=list(options), devices=devices)
            except cl.RuntimeError as e:
                names = ", ".join(d.name for d in devices)
                raise BackendUnavailable(f"building {path} failed on {names} with options {' '.join(options)}:\n{e}") from None
            self._programs[key] = prg
        return prg

    def _const(self, a, dtype):
        mf = self.cl.mem_flags
        return self.cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a, dtype=dtype))

    # -- handles -------------------------------------------------------------------------------
    def _prepare_warp(self, warp: WarpTables):
        handle = SimpleNamespace(runs=None, pix_vert=self._const(warp.pixel_vertices.T, np.int32),  # [3][m]
                                 pix_w=self._const(warp.pixel_weights.T, np.float32))  # [3][m]
        if self.sample_variant.kernel == "runs":
            runs = triangle_runs(warp)
            opts = build_options(warp, self.sample_variant, local_size=self.local_size)
            handle.runs = runs
            handle.kernel = self.kernel("aam_sample.cl", opts, "aam_sample_runs")
            handle.tri_vert = self._const(runs.tri_vert, np.int32)
            handle.tri_run = self._const(runs.tri_run, np.int32)
            handle.run_ab = self._const(runs.run_ab, np.float32)
            handle.run_dst = self._const(runs.run_dst, np.int32)
            handle.run_sizes = runs_sizes(runs)
        else:
            handle.kernel = self.kernel("aam_sample.cl", build_options(warp, None, local_size=self.local_size), "aam_sample")
        handle.sizes = (np.int32(warp.n_points), np.int32(warp.n_pixels))
        return handle

    def _prepare_model(self, tables: ModelTables, warp: PreparedWarp):
        # the tables of each variant are made when it is first run; the variant is the
        # backend's, decided at the first score where it is to be tuned
        handle = SimpleNamespace(tables=tables, warp=warp, by_variant={}, variant=None)
        if not (self.autotune and self.tuning is None):
            handle.variant = self.variant
            self._variant_data(handle, self.variant)
        return handle

    def _variant_data(self, handle, variant: KernelVariant):
        """The score kernel and tables of one variant for a prepared model (made once)."""
        key = (variant.kernel, variant.pair_loads)
        data = handle.by_variant.get(key)
        if data is not None:
            return data
        tables = handle.tables
        runs = triangle_runs(tables) if variant.kernel == "runs" else None
        opts = build_options(tables, variant, local_size=self.local_size)
        name = "aam_score_runs" if runs is not None else "aam_score_group"
        kernels = dict(options=opts, kernel=self.kernel("aam_score.cl", opts, name),
                       robust_kernel=self.kernel("aam_score.cl", opts, name + "_robust"))
        if runs is not None:
            data = SimpleNamespace(**kernels, runs=runs, run_sizes=runs_sizes(runs), search_kernel=None, damping={},
                                   est_runs=np.int32(estimate_runs(runs)),
                                   residual_kernel=self.kernel("aam_score.cl", opts, "aam_residuals_runs"),
                                   tri_vert=self._const(runs.tri_vert, np.int32), tri_run=self._const(runs.tri_run, np.int32),
                                   run_ab=self._const(runs.run_ab, np.float32), run_model=self._const(runs.run_model(), np.float32))
        else:
            data = SimpleNamespace(**kernels,
                                   mean_tex=self._const(tables.mean_texture, np.float32),
                                   basis=self._const(tables.texture_basis.T, np.float32))  # [k][m]
        handle.by_variant[key] = data
        return data

    def upload(self, frame) -> UploadedImage:
        return self._pooled(super().upload(frame))

    def upload_edges(self, edges) -> UploadedImage:
        return self._pooled(super().upload_edges(edges))

    def _upload(self, frame):
        return self._image_buffer(frame, np.float32)

    def _upload_edges(self, edges):
        return self._image_buffer(edges, np.uint8)

    def _image_buffer(self, a, dtype):
        """A buffer holding image ``a``: one of this size that no handle holds any more, else a
        new one. A kept buffer is only copied into, where a new one is allocated and paged in
        as it is filled (the whole command on a 1440 x 1080 video: aam-pf 1.03x as fast)."""
        a = np.ascontiguousarray(a, dtype=dtype)
        free = self._free_images.get(a.nbytes)
        if not free:
            return self._const(a, dtype)
        buf = free.pop()
        # blocking, so that a launch on either queue reads the frame (3.5 us on the host-thread device)
        self.cl.enqueue_copy(self.small_queue, buf, a)
        return buf

    def _pooled(self, image: UploadedImage) -> UploadedImage:
        """``image``, its buffer handed back for reuse once nothing holds the handle."""
        weakref.finalize(image, self._release_image, image.data).atexit = False
        return image

    def _release_image(self, buf) -> None:
        free = self._free_images.setdefault(buf.size, [])
        if len(free) < IMAGE_POOL_PER_SIZE:
            free.append(buf)

    # -- scratch and profiling ------------------------------------------------------------------
    def _buffer(self, name: str, nbytes: int):
        """A grow-only scratch buffer (every operation ends with a blocking copy back, so one at a time
        suffices)."""
        buf = self._bufs.get(name)
        if buf is None or buf.size < nbytes:
            buf = self.cl.Buffer(self.context, self.cl.mem_flags.READ_WRITE, size=max(nbytes, 4))
            self._bufs[name] = buf
        return buf

    def queue_for(self, samples: int, limit: int = SMALL_LAUNCH_SAMPLES):
        """The queue of a launch of ``samples`` bilinear samples: the host-thread device's where
        there is one and the launch is at most ``limit`` (:data:`SMALL_LAUNCH_SAMPLES`; the
        score's :data:`SMALL_SCORE_SAMPLES`, the edge search's :data:`SMALL_EDGE_SAMPLES`), else
        the device's. Every operation ends with a
        blocking copy back, so the two queues never overlap."""
        return self.small_queue if samples <= limit else self.queue

    def _to_device(self, name: str, a, dtype, queue):
        """``a`` as ``dtype`` in scratch buffer ``name``, copied without waiting: the operation's
        last copy back (:meth:`_finish`) waits for the whole chain, the queue being in order.
        On the threaded device each blocking copy is a hand-over to its threads and back (about
        35 us on a 2-vCPU AMD EPYC, against 3.5 us on the host-thread device)."""
        a = np.ascontiguousarray(a, dtype=dtype)
        if self.host_memory and a.nbytes >= HOST_PTR_BYTES:
            # the device reads host memory: the array itself, no copy (kept until _finish)
            buf = self.cl.Buffer(self.context, self.cl.mem_flags.READ_ONLY | self.cl.mem_flags.USE_HOST_PTR, hostbuf=a)
            self._in_flight.append((buf, a))
            return buf
        buf = self._buffer(name, a.nbytes)
        # the event holds `a` until the copy is done (pyopencl's NannyEvent)
        self._in_flight.append(self.cl.enqueue_copy(queue, buf, a, is_blocking=False))
        return buf

    def _outputs(self, queue, *specs):
        """Host arrays and scratch buffers for outputs ``(name, shape, dtype)``, NaN/-1-prefilled
        when :attr:`prefill_outputs` is set."""
        out = []
        for name, shape, dtype in specs:
            host = np.empty(shape, dtype=dtype)
            buf = self._buffer(name, host.nbytes)
            if self.prefill_outputs:
                pattern = np.int32(-1) if np.issubdtype(dtype, np.integer) else np.float32(np.nan)
                self.cl.enqueue_fill_buffer(queue, buf, pattern, 0, host.nbytes)
            out.append((host, buf))
        return out

    def _finish(self, label, event, outputs, queue):
        """Copy the outputs back; the kernel's event is recorded under ``label`` when profiling
        (``label=None``: not recorded, as for the variant timings)."""
        if self.profile and label is not None:
            self.events.append((label, event))
        # only the last copy blocks: on an in-order queue every command before it is then done
        for i, (host, buf) in enumerate(outputs):
            last = i == len(outputs) - 1
            ev = self.cl.enqueue_copy(queue, host, buf, is_blocking=last)
            if not last:
                self._in_flight.append(ev)
        self._in_flight.clear()
        return [host for host, _ in outputs]

    def profile_times(self) -> dict:
        """Seconds per kernel label from the recorded events (profiling must be on)."""
        out: dict = {}
        for label, ev in self.events:
            ev.wait()
            out.setdefault(label, []).append(1e-9 * (ev.profile.end - ev.profile.start))
        self.events.clear()
        return out

    # -- operations ----------------------------------------------------------------------------------
    def _sample(self, warp: PreparedWarp, frame: UploadedImage, shapes) -> SampleResult:
        n, m = len(shapes), warp.tables.n_pixels
        q = self.queue_for(n * m)
        sbuf = self._to_device("shapes", shapes, np.float32, q)
        d = warp.data
        if d.runs is not None:
            return self._sample_runs(d, frame, sbuf, n, q)
        outs = self._outputs(q, ("textures", (n, m), np.float32), ("n_outside", n, np.int32))
        ev = d.kernel(q, (self.local_size, n), (self.local_size, 1), frame.data, np.int32(frame.width),
                      np.int32(frame.height), sbuf, np.int32(n), *d.sizes, d.pix_vert, d.pix_w, outs[0][1], outs[1][1])
        return SampleResult(*self._finish("sample", ev, outs, q))

    def _sample_runs(self, d, frame: UploadedImage, sbuf, n: int, q) -> SampleResult:
        """``aam_sample_runs`` on queue ``q`` (it stores the samples in texture order)."""
        outs = self._outputs(q, ("textures", (n, d.runs.order.size), np.float32), ("n_outside", n, np.int32))
        gs = -(-n // RUNS_LOCAL_SIZE) * RUNS_LOCAL_SIZE
        ev = d.kernel(q, (gs,), (RUNS_LOCAL_SIZE,), frame.data, np.int32(frame.width), np.int32(frame.height), sbuf,
                      np.int32(n), *d.sizes, *d.run_sizes, d.tri_vert, d.tri_run, d.run_ab, d.run_dst, outs[0][1],
                      outs[1][1])
        return SampleResult(*self._finish("sample", ev, outs, q))

    def _residuals(self, model: PreparedModel, frame: UploadedImage, shapes, c) -> ResidualResult:
        """``aam_residuals_runs`` (a kernel of the score program) where the runs kernels run,
        else the samples and the host's float32 arithmetic (:func:`aamtrack.texture.residuals`,
        the model's float32 tables made at the first call)."""
        handle, warp = model.data, model.warp.data
        n, m = len(shapes), model.tables.n_pixels
        variant = handle.variant or self.variant
        if variant.kernel != "runs" or warp.runs is None:
            if getattr(handle, "host_model", None) is None:
                handle.host_model = (np.asarray(model.tables.mean_texture, np.float32),
                                     np.ascontiguousarray(model.tables.texture_basis.T, dtype=np.float32))
            mean, basis_t = handle.host_model
            res = self._sample(model.warp, frame, shapes)
            model_tex = np.asarray(c, dtype=np.float32) @ basis_t
            model_tex += mean
            r, E = texture_residuals(res.textures, model_tex, np.float32)
            return ResidualResult(r, E, res.n_outside)
        d = self._variant_data(handle, variant)
        q = self.queue_for(n * m)
        sbuf = self._to_device("shapes", shapes, np.float32, q)
        cbuf = self._to_device("c", c, np.float32, q)
        outs = self._outputs(q, ("residuals", (n, m), np.float32), ("E", n, np.float32), ("n_outside", n, np.int32))
        gs = -(-n // RUNS_LOCAL_SIZE) * RUNS_LOCAL_SIZE
        ev = d.residual_kernel(q, (gs,), (RUNS_LOCAL_SIZE,), frame.data, np.int32(frame.width), np.int32(frame.height),
                               sbuf, cbuf, np.int32(n), *warp.sizes, *d.run_sizes, d.tri_vert, d.tri_run, d.run_ab,
                               d.run_model, warp.run_dst, *(buf for _, buf in outs))
        r, E, n_outside = self._finish("residuals", ev, outs, q)
        return ResidualResult(r, E.astype(np.float64), n_outside)

    def _search(self, model: PreparedModel, frame: UploadedImage, P, C, damping, tol, max_iter, lm_steps, lm_damping,
                gradient_step) -> SearchResult:
        """``aam_search_runs`` (a kernel of the score program: each state's whole regression
        phase in one work-item, no host round trip per step) where the runs kernels run, else
        the reference's host loop over :meth:`_residuals`."""
        d = self._search_data(model)
        if d is None:
            return super()._search(model, frame, P, C, damping, tol, max_iter, lm_steps, lm_damping, gradient_step)
        tables, warp = model.tables, model.warp.data
        n, m, k, n_pts = len(P), tables.n_pixels, tables.n_modes, tables.n_points
        # the search samples a state's texture at least once an iteration; a state's whole
        # search is one work-item, each in its own work-group, so that a few states spread over
        # the threaded device's cores (where 8 to a group put 20 states on one core as 16 and 4)
        q = self.queue_for(n * m * (max_iter + 1 + 5 * lm_steps)) if n < SEARCH_SPREAD_STATES else self.queue
        local = 1 if q is self.queue else RUNS_LOCAL_SIZE
        sbuf = self._to_device("states", np.hstack([P, C]), np.float32, q)
        dbuf, lm_buf = self._factors(d, damping), self._factors(d, lm_damping)
        shape_scratch, jac_scratch = self._search_scratch(d, n, k, n_pts)
        r_scratch = self._buffer("search_residuals", 4 * n * 3 * d.runs.n_run_pixels)
        n_rec = 4 + k + 6  # the kernel's AAM_RECORD: p, c, E and five ints, then the history
        n_hist = max_iter + 1 + lm_steps
        # two copies back (residuals, records) where each result in its own buffer took nine
        outs = self._outputs(q, ("residuals", (n, m), np.float32), ("search_records", (n, n_rec + n_hist), np.float32))
        gs = -(-n // local) * local
        ev = d.search_kernel(q, (gs,), (local,), frame.data, np.int32(frame.width), np.int32(frame.height),
                             sbuf, np.int32(n), *warp.sizes, *d.run_sizes, d.tri_vert, d.tri_run, d.run_ab,
                             d.run_model, warp.run_dst, *d.search_tables, dbuf, np.int32(len(damping)),
                             np.float32(tol), np.int32(max_iter), np.int32(lm_steps), lm_buf, np.int32(len(lm_damping)),
                             np.float32(gradient_step), shape_scratch, r_scratch, jac_scratch, *(buf for _, buf in outs))
        r, rec = self._finish("search", ev, outs, q)
        # n_outside, iterations, steps, converged, lm steps: one copy, its columns taken apart
        ints = rec[:, 4 + k + 1:n_rec].view(np.int32).T.copy()
        # the slots past a state's last step hold whatever the buffer held (signalling-NaN bit
        # patterns among it): masked before the cast, which would raise an invalid-value warning
        hist = rec[:, n_rec:]
        hist[np.arange(n_hist)[None, :] > (ints[2] + ints[4])[:, None]] = np.nan
        state = rec[:, :4 + k + 1].astype(np.float64)  # p, c and E in one cast
        return SearchResult(state[:, :4], state[:, 4:4 + k], r, state[:, 4 + k], ints[0], ints[1], ints[2],
                            ints[3] != 0, ints[4], hist.astype(np.float64))

    def _search_scratch(self, d, n: int, k: int, n_points: int):
        """The search and Jacobian kernels' work space for ``n`` states: two shapes each (image and
        reference), and the Jacobian's slots per vector of run pixels (t0, then the rows rounded
        up to 4: the kernels' ``1 + AAM_KP``)."""
        kp = -(-(4 + k) // 4) * 4
        return (self._buffer("search_shapes", 4 * n * 2 * n_points * 2),
                self._buffer("jacobian_scratch", 4 * n * d.runs.n_run_pixels * (1 + kp)))

    def _factors(self, d, values):
        """A constant buffer of float32 ``values`` (a fitter's damping factors), one per distinct
        set and prepared model: no upload per search."""
        key = tuple(np.asarray(values, np.float32).tolist())
        buf = d.damping.get(key)
        if buf is None:
            buf = d.damping[key] = self._const(np.array(key, np.float32), np.float32)
        return buf

    def _search_data(self, model: PreparedModel):
        """The runs variant's data of a prepared model with its search kernels and tables
        (made at the first search or Jacobian), or ``None`` where the runs kernels do not run."""
        handle, warp = model.data, model.warp.data
        variant = handle.variant or self.variant
        if variant.kernel != "runs" or warp.runs is None:
            return None
        d = self._variant_data(handle, variant)
        if d.search_kernel is None:
            s = model.tables.search
            d.search_kernel = self.kernel("aam_score.cl", d.options, "aam_search_runs")
            d.jacobian_kernel = self.kernel("aam_score.cl", d.options, "aam_jacobian_runs")
            d.search_tables = (self._const(s.mean_shape, np.float32), self._const(s.shape_basis, np.float32),
                               self._const(d.runs.run_columns(s.update_matrix), np.float32),
                               self._const(s.appearance_limit, np.float32))
        return d

    def _jacobian(self, model: PreparedModel, frame: UploadedImage, P, C, step) -> np.ndarray:
        """``aam_jacobian_runs`` (a kernel of the score program: the five textures, the chain
        rule and the standardisation in one pass and a second) where the runs kernels run, else
        the reference's samples and host arithmetic in float32."""
        d = self._search_data(model)
        if d is None:
            return super()._jacobian(model, frame, P, C, step)
        tables, warp = model.tables, model.warp.data
        n, m, k, n_pts = len(P), tables.n_pixels, tables.n_modes, tables.n_points
        q = self.queue_for(5 * n * m)
        sbuf = self._to_device("states", np.hstack([P, C]), np.float32, q)
        shape_scratch, jac_scratch = self._search_scratch(d, n, k, n_pts)
        outs = self._outputs(q, ("jacobian", (n, 4 + k, m), np.float32))
        gs = -(-n // RUNS_LOCAL_SIZE) * RUNS_LOCAL_SIZE
        ev = d.jacobian_kernel(q, (gs,), (RUNS_LOCAL_SIZE,), frame.data, np.int32(frame.width), np.int32(frame.height),
                               sbuf, np.int32(n), *warp.sizes, *d.run_sizes, d.tri_vert, d.tri_run, d.run_ab,
                               d.run_model, warp.run_dst, *d.search_tables[:2], np.float32(step), shape_scratch,
                               jac_scratch, *(buf for _, buf in outs))
        return self._finish("jacobian", ev, outs, q)[0]

    def _score(self, model: PreparedModel, frame: UploadedImage, shapes, c, sigma_s, robust_scale=None) -> ScoreResult:
        handle = model.data
        if handle.variant is None:
            if self.tuning is None:
                self._tune(handle, frame, shapes, c, sigma_s)
            handle.variant = self.variant
        return self._run_score(handle, handle.variant, frame, shapes, c, sigma_s, robust_scale)

    def _run_score(self, handle, variant: KernelVariant, frame: UploadedImage, shapes, c, sigma_s, robust_scale,
                   record: bool = True) -> ScoreResult:
        n = len(shapes)
        q = self.queue_for(n * handle.tables.n_pixels, SMALL_SCORE_SAMPLES)
        sbuf = self._to_device("shapes", shapes, np.float32, q)
        cbuf = self._to_device("c", c, np.float32, q)
        outs = self._outputs(q, ("E", n, np.float32), ("rho", n, np.float32), ("n_outside", n, np.int32))
        inv = np.float32(1.0 / (2.0 * sigma_s**2))
        inv_sp2 = np.float32(0.0 if robust_scale is None else 1.0 / robust_scale**2)
        w = handle.warp.data
        head = (frame.data, np.int32(frame.width), np.int32(frame.height), sbuf, cbuf, np.int32(n), *w.sizes)
        out_bufs = tuple(buf for _, buf in outs)
        d = self._variant_data(handle, variant)
        knl = d.kernel if robust_scale is None else d.robust_kernel  # the robust error: a kernel of the same program
        if variant.kernel == "runs":
            gs = -(-n // RUNS_LOCAL_SIZE) * RUNS_LOCAL_SIZE
            ev = knl(q, (gs,), (RUNS_LOCAL_SIZE,), *head, *d.run_sizes, d.tri_vert, d.tri_run, d.run_ab, d.run_model,
                     inv, inv_sp2, d.est_runs, *out_bufs)
        else:
            ev = knl(q, (self.local_size, n), (self.local_size, 1), *head, w.pix_vert, w.pix_w, d.mean_tex, d.basis,
                     inv, inv_sp2, *out_bufs)
        return ScoreResult(*self._finish("score" if record else None, ev, outs, q))

    def _tune(self, handle, frame: UploadedImage, shapes, c, sigma_s) -> None:
        """Decide the backend's variant: the cached choice for this device, driver, source and
        size, else the fastest of the variants timed on this call's frame and particles."""
        tables = handle.tables
        n = min(len(shapes), tuning.TUNE_PARTICLES)
        key = tuning.tuning_key(self.device, kernel_sources_hash(), tables.n_pixels, tables.n_modes, n)
        names = applicable_variants(self.device)
        with tuning.locked():  # another process measuring the same key: wait for its choice
            entry = tuning.read_cache().get(key)
            if isinstance(entry, dict) and entry.get("variant") in names:
                source = "cache"
            else:
                calls = {name: (lambda v=choose_variant(self.device, name):
                                self._run_score(handle, v, frame, shapes[:n], c[:n], sigma_s, None, record=False))
                         for name in names}
                times = {name: 1e3 * t for name, t in tuning.time_interleaved(calls).items()}
                entry = {"variant": min(times, key=times.get), "times_ms": {k: round(t, 4) for k, t in times.items()},
                         "particles": int(n), "when": time.strftime("%Y-%m-%d %H:%M:%S")}
                tuning.write_cache(key, entry)
                source = "measured"
        best = choose_variant(self.device, entry["variant"])
        times = ", ".join(f"{k} {t:.2f} ms" for k, t in entry.get("times_ms", {}).items())
        self.variant = KernelVariant(best.kernel, best.pair_loads,
                                     f"the fastest measured here ({times}; {source})")
        self.tuning = {**entry, "source": source, "key": key}

    def _edge_search(self, edges: UploadedImage, points, normals, length, accept=None) -> EdgeResult:
        knl = self.kernel("aam_edges.cl", build_options(None, None, local_size=EDGE_LOCAL_SIZE), "aam_edge_search")
        shape = points.shape[:-1]
        total = int(np.prod(shape))
        q = self.queue_for(total * int(length), SMALL_EDGE_SAMPLES)
        pb = self._to_device("edge_points", points, np.float32, q)
        nb = self._to_device("edge_normals", normals, np.float32, q)
        ab = self._to_device("edge_accept", np.full(shape, 0xFF) if accept is None else accept, np.uint8, q)
        outs = self._outputs(q, ("edge_dist", shape, np.float32), ("edge_found", shape, np.int32))
        gs = -(-total // EDGE_LOCAL_SIZE) * EDGE_LOCAL_SIZE
        ev = knl(q, (gs,), (EDGE_LOCAL_SIZE,), edges.data, np.int32(edges.width), np.int32(edges.height), pb, nb,
                 ab, np.int32(total), np.int32(length), *(buf for _, buf in outs))
        dist, found = self._finish("edge_search", ev, outs, q)
        return EdgeResult(dist, found.astype(bool))
