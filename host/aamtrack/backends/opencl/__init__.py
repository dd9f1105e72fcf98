"""The OpenCL backend, by concern:

- :mod:`.device`: device discovery and choice, and the PoCL environment asked for before PoCL
  starts (the one place this package changes the process's environment);
- :mod:`.variants`: the score kernel's variant, by the rule of what the device is; the tuner
  (:meth:`OpenCLBackend.decide_variant`) chooses among the ones that compute the same bits;
- :mod:`.runs`: the texture pixels grouped by triangle, as the runs kernels read them;
- :mod:`.programs`: kernel sources, hashes, build options and the per-context program cache;
- :mod:`.backend`: :class:`OpenCLBackend`, its uploads, buffers and launches.
"""

from __future__ import annotations

from .handles import ModelBuffers, WarpBuffers
from .backend import (EDGE_LOCAL_SIZE, HOST_PTR_BYTES, IMAGE_POOL_PER_SIZE, RUNS_LOCAL_SIZE, SEARCH_SPREAD_STATES,
                      SMALL_EDGE_SAMPLES, SMALL_LAUNCH_SAMPLES, SMALL_SCORE_SAMPLES, OpenCLBackend)
from .device import (HOST_QUEUE_ENV, NO_PLATFORM_HELP, PIN_THREADS_ENV, POCL_DEVICES_WITH_HOST_THREAD, choose_device,
                     host_thread_companion, limit_host_blas, list_devices, pocl_threads_pinned, pocl_version,
                     request_host_thread_device, request_pinned_pocl_threads)
from .programs import (KERNEL_FILES, KERNEL_HEADERS, DeviceKernel, ProgramCache, build_options, header_hash,
                       kernel_dir, kernel_params, kernel_scalar_dtypes, kernel_sources_hash, shared_defines)
from .runs import ESTIMATE_RUNS, RUNS_VECTOR, TriangleRuns, estimate_runs, runs_sizes, triangle_runs
from .report import device_report
from .variants import VARIANTS, KernelVariant, applicable_variants, choose_variant, interchangeable_variants

__all__ = [
    "EDGE_LOCAL_SIZE", "HOST_PTR_BYTES", "IMAGE_POOL_PER_SIZE", "RUNS_LOCAL_SIZE", "SEARCH_SPREAD_STATES",
    "SMALL_EDGE_SAMPLES", "SMALL_LAUNCH_SAMPLES", "SMALL_SCORE_SAMPLES", "OpenCLBackend", "ModelBuffers", "WarpBuffers",
    "HOST_QUEUE_ENV", "NO_PLATFORM_HELP", "PIN_THREADS_ENV", "POCL_DEVICES_WITH_HOST_THREAD", "choose_device",
    "host_thread_companion", "limit_host_blas", "list_devices", "pocl_threads_pinned", "pocl_version",
    "request_host_thread_device", "request_pinned_pocl_threads",
    "KERNEL_FILES", "KERNEL_HEADERS", "DeviceKernel", "ProgramCache", "build_options", "header_hash", "kernel_dir",
    "kernel_params", "kernel_scalar_dtypes", "kernel_sources_hash", "shared_defines",
    "ESTIMATE_RUNS", "RUNS_VECTOR", "TriangleRuns", "estimate_runs", "runs_sizes", "triangle_runs",
    "VARIANTS", "KernelVariant", "applicable_variants", "choose_variant", "interchangeable_variants", "device_report",
]
