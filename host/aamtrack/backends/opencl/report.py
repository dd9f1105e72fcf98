"""What ``aamtrack devices`` prints: every OpenCL device found, how this backend would run on
it, and the tuned variants cached for it."""

from __future__ import annotations

import os

from ...errors import BackendUnavailable
from .. import tuning
from .backend import SMALL_EDGE_SAMPLES, SMALL_LAUNCH_SAMPLES, SMALL_SCORE_SAMPLES
from .device import HOST_QUEUE_ENV, PIN_THREADS_ENV, _cl, choose_device, host_thread_companion, list_devices, pocl_threads_pinned
from .runs import RUNS_VECTOR
from .variants import applicable_variants, choose_variant


def size_text(size_class: str) -> str:
    """A tuning size class (``m1024-k3-n1000``) in words."""
    try:
        m, k, n = (part[1:] for part in size_class.split("-"))
        return f"models of about {int(m):,} texture pixels and {int(k)} modes, {int(n):,} particles"
    except ValueError:
        return size_class


def device_report(spec: str | None = None) -> str:
    """The lines ``aamtrack devices`` prints (``spec``: the ``--device`` asked for, or ``None``)."""
    try:
        devices = list_devices()
    except BackendUnavailable as e:
        return f"no OpenCL device: {e}\nthe NumPy reference backend still runs: --backend numpy"
    cl = _cl()
    chosen = choose_device(spec)
    out = []
    for pi, di, p, d in devices:
        mark = "*" if d == chosen else " "
        kind = cl.device_type.to_string(d.type)
        out.append(f"{mark} {pi}:{di}  {d.name}  [{kind}, {d.max_compute_units} compute units, {d.global_mem_size // 2**20} MiB]")
        out.append(f"        platform: {p.name} ({p.version})")
        v = choose_variant(d)
        if v.kernel == "runs":
            loads = "8-byte pixel-pair loads" if v.pair_loads else "4-byte loads"
            out.append(f"        kernel: aam_score_runs, variant {v.name} (one work-item per particle, {RUNS_VECTOR}-wide "
                       f"vectors, {loads}): {v.reason}")
        else:
            out.append(f"        kernel: aam_score_group, variant {v.name}: {v.reason}")
        companion = host_thread_companion(d)
        if companion is not None:
            out.append(f"        small launches (up to {SMALL_LAUNCH_SAMPLES:,} samples, {SMALL_SCORE_SAMPLES:,} for the "
                       f"score, {SMALL_EDGE_SAMPLES:,} probes for the edge search) run in the calling thread, on PoCL's "
                       f"single-threaded device {companion.name!r} ({HOST_QUEUE_ENV}=0 turns this off)")
        if "Portable Computing Language" in p.name and d.type & cl.device_type.CPU and pocl_threads_pinned():
            out.append(f"        PoCL's worker threads are pinned, one to a core (POCL_AFFINITY=1; {PIN_THREADS_ENV}=0 "
                       f"turns this off)")
        tuned = tuning.cached_for(d)
        if tuned:
            for size, entry in sorted(tuned.items()):
                times = entry.get("times_ms") if isinstance(entry, dict) else None
                if not isinstance(entry, dict) or not isinstance(times, dict) or not all(
                        isinstance(t, (int, float)) and not isinstance(t, bool) for t in times.values()):
                    out.append(f"        measured for {size_text(size)}: an unreadable entry (measured again at next use)")
                    continue
                times = ", ".join(f"{k} {t:.2f} ms" for k, t in sorted(times.items(), key=lambda kv: kv[1]))
                out.append(f"        measured for {size_text(size)} ({entry.get('when', '?')}): {entry.get('variant')} "
                           f"is used ({times})")
        elif len(applicable_variants(d)) > 1:
            out.append("        not measured yet: preparing a model on it times each variant and keeps the fastest "
                       f"({'on' if tuning.autotune_default() else 'off: $AAMTRACK_AUTOTUNE'})")
    out.append(f"variant choices cached in {tuning.cache_path()}; --kernel-variant NAME overrides them, --no-autotune "
               "keeps the rule above")
    why = (("--device " + spec) if spec else ("PYOPENCL_CTX=" + os.environ["PYOPENCL_CTX"])
           if os.environ.get("PYOPENCL_CTX") else "the first device found")
    out.append(f"* would be used ({why}).")
    out.append("choose another with --device P:D or PYOPENCL_CTX=P:D (platform:device as listed), e.g. --device 0:0")
    return "\n".join(out)
