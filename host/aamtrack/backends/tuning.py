"""The score kernel's variant chosen by measurement, once per device, driver and kernel source.

The rule of :func:`aamtrack.backends.opencl.choose_variant` picks a variant from what the device
is; it was right on PyPI's PoCL 3.0 and wrong by 2.2x on Debian's PoCL 3.1 on the same CPU. So
when a model is prepared on a backend whose variant was not asked for, the variants that compute
the same bits as the rule's (the runs kernel's two ways of loading the frame) are timed on a
synthetic workload of the model's size (:data:`TUNE_PARTICLES` particles, for about
:data:`TUNE_SECONDS` each after a warm-up call that builds its program), the fastest is kept
for the prepared model, and the choice and its times are cached on disk
(:func:`cache_path`; one process measures at a time, :func:`locked`), keyed by the platform, device, driver version, the kernel sources' hash
and the size (texture pixels to the nearest power of two, modes, particles to the nearest
power of ten). Later processes read the choice and build one program only.

``AAMTRACK_AUTOTUNE=0`` (or ``OpenCLBackend(autotune=False)``, the command line's
``--no-autotune``) turns it off: the rule decides. Since the tuner only chooses among variants
that give the same bits, a track is the same with the tuning on or off, the cache empty or warm.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger(__name__)

#: The particles of a timing call (the first call's, up to this many).
TUNE_PARTICLES = 1000
#: Seconds each variant is timed for, after its warm-up call (in turns with the others).
TUNE_SECONDS = 0.15
#: The environment variable that turns the tuning off (``0``, ``off``, ``false``, ``no``).
AUTOTUNE_ENV = "AAMTRACK_AUTOTUNE"
CACHE_FILE = "kernel-variants.json"


def autotune_default() -> bool:
    """Whether tuning is on unless a backend says otherwise (``$AAMTRACK_AUTOTUNE``)."""
    return os.environ.get(AUTOTUNE_ENV, "1").strip().lower() not in ("0", "off", "false", "no")


def cache_path() -> Path:
    """``$AAMTRACK_CACHE/kernel-variants.json``, else under ``$XDG_CACHE_HOME/aamtrack`` or
    ``~/.cache/aamtrack``."""
    root = os.environ.get("AAMTRACK_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME") or
                                                            os.path.join(os.path.expanduser("~"), ".cache"), "aamtrack")
    return Path(root) / CACHE_FILE


def size_class(n_pixels: int, n_modes: int, n_particles: int) -> str:
    m = 2 ** round(math.log2(max(n_pixels, 1)))
    n = 10 ** round(math.log10(max(n_particles, 1)))
    return f"m{m}-k{n_modes}-n{n}"


def tuning_key(device, source_hash: str, n_pixels: int, n_modes: int, n_particles: int) -> str:
    p = device.platform
    return " | ".join((p.name.strip(), p.version.strip(), device.name.strip(), device.driver_version.strip(),
                       source_hash[:16], size_class(n_pixels, n_modes, n_particles)))


#: Seconds a process waits for the cache's lock (another process measuring, or one stopped
#: while it held it) before it goes on without the cache.
LOCK_WAIT_SECONDS = 20.0
#: ... and after how long it says that it is waiting.
LOCK_NOTICE_SECONDS = 2.0


@contextmanager
def locked(wait: float | None = None):
    """Hold the cache's lock file: one process on a machine measures at a time, and the others
    then read its choice, so that processes sharing the cache run the same variant (their
    results then agree to the bit). Yields whether the lock is held: ``False`` where locking is
    not available, or where another process held it for ``wait`` seconds
    (:data:`LOCK_WAIT_SECONDS`; said in warnings, after :data:`LOCK_NOTICE_SECONDS` and at the
    end): the caller then goes on without the cache."""
    wait = LOCK_WAIT_SECONDS if wait is None else float(wait)
    path = cache_path()
    lock = path.with_name(path.name + ".lock")
    try:
        import fcntl

        path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(lock, "a")
    except (ImportError, OSError):
        yield False
        return
    try:
        t0, said = time.monotonic(), False
        while True:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                waited = time.monotonic() - t0
                if waited >= wait:
                    log.warning("the kernel variant cache's lock %s has been held by another process for %.0f s; "
                                "going on without the cache", lock, waited)
                    yield False
                    return
                if not said and waited >= LOCK_NOTICE_SECONDS:
                    log.warning("waiting for the kernel variant cache's lock %s (another process holds it; at most "
                                "%.0f s)", lock, wait)
                    said = True
                time.sleep(0.05)
        yield True
    finally:
        fh.close()  # releases the lock


def read_cache() -> dict:
    """The cached choices (``{}`` where the file is missing or unreadable: it is only a cache)."""
    try:
        data = json.loads(cache_path().read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def valid_entry(entry, names) -> bool:
    """Whether a cache entry can be used: a table naming one of ``names`` as the variant, with
    its times in milliseconds (anything else, a string or a list say, is measured again)."""
    if not isinstance(entry, dict) or entry.get("variant") not in names:
        return False
    times = entry.get("times_ms")
    return isinstance(times, dict) and all(isinstance(k, str) and isinstance(t, (int, float)) and
                                           not isinstance(t, bool) for k, t in times.items())


def write_cache(key: str, entry: dict) -> None:
    """Add one choice to the cache file (atomically; a cache that cannot be written is skipped)."""
    path = cache_path()
    data = read_cache()
    data[key] = entry
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.part")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
        os.replace(tmp, path)
    except OSError:
        pass


def cached_for(device) -> dict:
    """The cached choices of one device (for ``aamtrack devices``), ``{size class: entry}``."""
    head = " | ".join((device.platform.name.strip(), device.platform.version.strip(), device.name.strip(),
                       device.driver_version.strip()))
    out = {}
    for key, entry in read_cache().items():
        if key.startswith(head + " | "):
            out[key.rsplit(" | ", 1)[-1]] = entry
    return out


def time_interleaved(calls: dict, seconds: float = TUNE_SECONDS, max_rounds: int = 50) -> dict:
    """Median seconds of each of ``calls`` (``{name: call}``): one warm-up call each (it builds
    the program), then rounds that call each once in turn, for about ``seconds`` per call in
    all (at least 3 rounds): taking turns, a shared machine's slow moments fall on all of them."""
    for call in calls.values():
        call()
    times: dict = {name: [] for name in calls}
    t_end = time.perf_counter() + seconds * len(calls)
    rounds = 0
    while rounds < 3 or (time.perf_counter() < t_end and rounds < max_rounds):
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - t0)
        rounds += 1
    return {name: sorted(ts)[len(ts) // 2] for name, ts in times.items()}
