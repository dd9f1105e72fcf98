"""OpenCL devices: discovery, the choice of one, and the PoCL environment asked for before PoCL starts.

Device selection follows pyopencl's conventions: ``device`` (the command line's ``--device``)
or, when it is not given, ``$PYOPENCL_CTX`` (``"0"``, ``"0:1"``: platform, then device), else
the first device found; never an interactive prompt.

Every change this package makes to the process's environment is made here, before PoCL starts
in the process, and is marked so that child processes can tell it from the user's:

- ``POCL_DEVICES="pthread basic"`` (:func:`request_host_thread_device`), so that small launches
  can run in the calling thread (``AAMTRACK_HOST_QUEUE=0`` turns it off);
- ``POCL_AFFINITY=1`` (:func:`request_pinned_pocl_threads`), PoCL's worker threads one to a core
  (``AAMTRACK_PIN_THREADS=0`` turns it off);

and, beside a CPU device, the host's BLAS limited to one thread (:func:`limit_host_blas`;
``OpenCLBackend(blas_threads=None)`` leaves it alone).
"""

from __future__ import annotations

import importlib.util
import os
import re
from pathlib import Path

from ...errors import BackendUnavailable


NO_PLATFORM_HELP = ('install an OpenCL platform: pip install "pyopencl[pocl]" gives a CPU device; '
                    "choose a device with PYOPENCL_CTX (e.g. PYOPENCL_CTX=0:0) or the device argument, "
                    "or use the NumPy reference backend")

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
    the threaded one: small launches then run in the calling thread, where the threaded
    driver's hand-over to its worker threads and back costs more than the work
    (bench/sample.py; docs/measurements.md).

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
    one core after the host thread has been busy there, and a launch then runs on one core at
    half speed (docs/measurements.md).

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
    the kernels run on, and slow them by half (docs/measurements.md)."""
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

