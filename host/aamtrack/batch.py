"""Many videos at once on Dask's distributed scheduler: ``aamtrack batch``.

Each video is one Dask task that runs :func:`aamtrack.runner.track_video`, the same function as
``aamtrack track``, so that its CSV is byte-identical to a ``track`` run with the same options and
seed. Without a scheduler address a :class:`distributed.LocalCluster` of worker *processes* is
started on this machine; with one (``tcp://HOST:8786``) the tasks go to that cluster. Either way
Dask does the scheduling, the retries of tasks whose worker died and the transfers; nothing
here is a pool of our own.

- Each worker process keeps one backend (its OpenCL context and built programs) for all the
  videos it tracks (:func:`worker_backend`), and loads each model file once
  (:func:`worker_model`), so a cluster's workers need the model files at the paths given (and
  the videos and inits): shared or uploaded paths.
- Local worker processes ignore SIGINT (:func:`dask_setup`, a Dask preload), so that Ctrl-C in
  the terminal reaches the client alone, which then stops the videos in progress; a worker's
  threads also block it (:func:`block_interrupts`), since the OpenCL compiler installs handlers
  of its own that would let it interrupt a video's reads.
- PoCL's CPU device starts one thread per core in every process; a local cluster of ``W``
  workers on ``C`` cores gives each ``max(1, C // W)`` (``POCL_MAX_PTHREAD_COUNT``,
  ``POCL_CPU_MAX_CU_NUM``, and the same for the BLAS), so the workers do not oversubscribe
  the cores.
- Outputs (``OUTDIR/<stem>.csv``, ``<stem>.mp4`` with ``overlay``) are written atomically; a
  video whose CSV exists and is newer than its video, init and model files is skipped.
- A video that fails (unreadable, truncated, a bad init) is reported with its error and the
  others go on; a task whose worker dies is rerun once by the scheduler
  (``distributed.scheduler.allowed-failures = 1`` on a local cluster), then reported failed.
- Workers report their frames as Dask events (topic :data:`PROGRESS_TOPIC`), which the client
  turns into a progress bar over videos and frames.

The manifest is a CSV with a header: ``video``, ``init`` (a ``.pts`` path or ``auto``) and
``model`` columns, and optional ``tracker``, ``particles`` and ``seed`` columns; relative paths
are relative to the manifest's folder.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import os
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path

from .errors import AamtrackError, InputError
from .trackers import DEFAULT_TRACKER

log = logging.getLogger("aamtrack")

#: Manifest columns that every row needs, and those a row may add.
REQUIRED_COLUMNS = ("video", "init", "model")
OPTIONAL_COLUMNS = ("tracker", "particles", "seed")
TRACKERS = ("aam", "ac", "ac-aam", "aam-pf")
#: The Dask event topic of the workers' frame counts.
PROGRESS_TOPIC = "aamtrack-progress"
#: Columns of ``summary.csv``.
SUMMARY_COLUMNS = ("video", "status", "frames", "fps", "occluded", "no_estimate", "error", "worker", "output")
#: Seconds between a worker's progress events (and looks at the stop flag) for one video.
PROGRESS_EVERY = 0.5
#: Seconds that Ctrl-C waits for the videos in progress to stop and report.
STOP_WAIT = 30.0


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class Job:
    """One video to track: paths resolved; ``init`` a path or ``"auto"``; ``name`` the stem of
    its outputs in the output folder; ``particles`` and ``seed`` override the tracker's options
    where given (``None``: the batch's options)."""

    video: Path
    init: Path | str
    model: Path
    tracker: str = DEFAULT_TRACKER
    particles: int | None = None
    seed: int | None = None
    name: str = ""

    def __post_init__(self):
        # absolute paths: a worker's working folder need not be the client's
        object.__setattr__(self, "video", Path(self.video).absolute())
        object.__setattr__(self, "model", Path(self.model).absolute())
        if not (isinstance(self.init, str) and self.init == "auto"):
            object.__setattr__(self, "init", Path(self.init).absolute())
        if not self.name:
            object.__setattr__(self, "name", self.video.stem)

    def output(self, outdir) -> Path:
        return Path(outdir) / f"{self.name}.csv"

    def overlay(self, outdir) -> Path:
        return Path(outdir) / f"{self.name}.mp4"

    def inputs(self) -> list[Path]:
        return [Path(p) for p in (self.video, self.model, self.init) if not (isinstance(p, str) and p == "auto")]


@dataclass(frozen=True)
class BatchSettings:
    """What every video of a batch shares: ``options`` by tracker name, each a dict of that
    tracker's option fields (the command line's tracker flags); ``paper``, ``max_iter`` as for
    ``aamtrack track``; the ``backend``, OpenCL ``device``, kernel ``variant`` and ``autotune``
    of each worker (as :func:`aamtrack.backends.get_backend` takes them); ``overlay``: also
    write ``<stem>.mp4``."""

    options: dict = field(default_factory=dict)
    paper: bool = False
    max_iter: int | None = None
    backend: str = "auto"
    device: str | None = None
    overlay: bool = False
    variant: str | None = None
    autotune: bool | None = None


# -- jobs ---------------------------------------------------------------------------------------------
def _int_cell(text: str, column: str, where: str, minimum: int) -> int | None:
    text = text.strip()
    if not text:
        return None
    try:
        v = int(text)
    except ValueError:
        raise InputError(f"{where}: {column} {text!r} is not a whole number") from None
    if v < minimum:
        raise InputError(f"{where}: {column} {v} must be at least {minimum}")
    return v


def read_manifest(path, tracker: str = DEFAULT_TRACKER) -> list[Job]:
    """The jobs of a manifest CSV (the module docstring); ``tracker``: the tracker of rows that
    name none. Errors name the file, the line and the column."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"{path}: no such manifest") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read the manifest ({e})") from None
    rows = csv.DictReader(text.splitlines())
    columns = [c.strip() for c in (rows.fieldnames or [])]
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise InputError(f"{path}: the manifest has no column {', '.join(missing)} (its header must name "
                         f"{', '.join(REQUIRED_COLUMNS)}; optional: {', '.join(OPTIONAL_COLUMNS)})")
    unknown = [c for c in columns if c not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS]
    if unknown:
        raise InputError(f"{path}: unknown manifest column(s) {', '.join(unknown)} (known: "
                         f"{', '.join(REQUIRED_COLUMNS + OPTIONAL_COLUMNS)})")
    base = path.parent
    jobs = []
    for i, raw in enumerate(rows, start=2):
        where = f"{path} line {i}"
        extra = [v for v in (raw.get(None) or []) if v.strip()]
        if extra:  # csv puts the cells past the header's under None
            raise InputError(f"{where}: {len(extra)} more cell(s) than the header's {len(columns)} columns "
                             f"({', '.join(repr(v) for v in extra[:3])}); name their columns in the header")
        row = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}
        if not any(row.values()):
            continue  # a blank line
        for c, v in row.items():
            if "\x00" in v:
                raise InputError(f"{where}: {c} holds a NUL byte")
        for c in REQUIRED_COLUMNS:
            if not row.get(c):
                raise InputError(f"{where}: empty {c}")
        t = row.get("tracker") or tracker
        if t not in TRACKERS:
            raise InputError(f"{where}: unknown tracker {t!r} (one of {', '.join(TRACKERS)})")
        init = "auto" if row["init"] == "auto" else base / row["init"]
        jobs.append(Job(base / row["video"], init, base / row["model"], t,
                        _int_cell(row.get("particles", ""), "particles", where, 1),
                        _int_cell(row.get("seed", ""), "seed", where, 0)))
    if not jobs:
        raise InputError(f"{path}: the manifest lists no video")
    return unique_names(jobs)


def jobs_from_videos(videos, model, init_dir, tracker: str = DEFAULT_TRACKER) -> list[Job]:
    """The shorthand ``aamtrack batch VIDEO... -m MODEL --init-dir DIR``: each video's init is
    ``DIR/<stem>.pts`` (``init_dir="auto"``: the global search for every video)."""
    jobs = []
    for v in videos:
        v = Path(v)
        init = "auto" if str(init_dir) == "auto" else Path(init_dir) / f"{v.stem}.pts"
        jobs.append(Job(v, init, Path(model), tracker))
    return unique_names(jobs)


#: Output stems of the batch itself: a video of such a stem gets ``_video`` after it.
RESERVED_NAMES = ("summary", "report")


def unique_names(jobs: list[Job]) -> list[Job]:
    """The jobs with output stems that do not collide: two videos of the same stem in different
    folders get the folder's name in front (``a/clip.avi``, ``b/clip.avi`` -> ``a_clip``,
    ``b_clip``); a video named like the batch's own outputs (:data:`RESERVED_NAMES`) gets
    ``_video`` after it (``summary.avi`` -> ``summary_video.csv``, not ``summary.csv``); the same
    video twice is an error (one output would overwrite the other)."""
    jobs = [replace(j, name=f"{j.name}_video") if j.name.lower() in RESERVED_NAMES else j for j in jobs]
    seen: dict = {}
    for j in jobs:
        seen.setdefault(j.name, []).append(j)
    out = []
    for j in jobs:
        if len(seen[j.name]) == 1:
            out.append(j)
            continue
        same = [k for k in seen[j.name] if Path(k.video).resolve() == Path(j.video).resolve()]
        if len(same) > 1:
            raise InputError(f"{j.video}: listed {len(same)} times; each video once (its output is OUTDIR/{j.name}.csv)")
        out.append(replace(j, name=f"{Path(j.video).resolve().parent.name}_{j.name}"))
    names = [j.name for j in out]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"two videos would write the same output {dup[0]}.csv; rename one")
    return out


def is_done(job: Job, outdir, overlay: bool = False) -> bool:
    """Whether the job's outputs are complete (they exist: every output is written atomically)
    and newer than each of its input files."""
    outs = [job.output(outdir)] + ([job.overlay(outdir)] if overlay else [])
    try:
        oldest = min(p.stat().st_mtime for p in outs)
        newest_input = max(p.stat().st_mtime for p in job.inputs())
    except OSError:
        return False
    return oldest > newest_input


def stray_parts(outdir, jobs: list[Job]) -> list[Path]:
    """Temporary files a killed run left in ``outdir`` for these jobs (``.<stem>.<hex>.part.*``)."""
    out = []
    for j in jobs:
        out.extend(Path(outdir).glob(f".{j.name}.*.part.*"))
    return out


# -- the task, on a worker ------------------------------------------------------------------------------
_BACKENDS: dict = {}
_MODELS: dict = {}
#: a model file on a backend, prepared once per worker: (id(model), id(backend)) -> DeviceModel
_DEVICE_MODELS: dict = {}


def block_interrupts() -> None:
    """Block SIGINT in the calling thread and in every thread it starts from now on (where the
    platform has thread signal masks).

    Ignoring SIGINT is not enough in a worker: PoCL's kernel compiler (LLVM) installs its own
    handlers for SIGINT and the like when it builds a program, replacing the ignore at the
    process level, and a signal delivered to a handler interrupts the system call its thread is
    in. A read of a video's file that fails so (EINTR) ends its decoding early, and the video
    was reported as truncated after a Ctrl-C. A blocked signal is never delivered."""
    import signal

    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})


def dask_setup(worker) -> None:
    """Dask's preload hook, run in each local worker process: ignore SIGINT and block it in the
    worker's threads (:func:`block_interrupts`). A terminal's Ctrl-C goes to the whole process
    group; the client handles it (stopping the videos in progress), and a worker that died of
    it would take its results with it."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    block_interrupts()


def worker_model(path):
    """The model at ``path``, loaded once per worker process (again if the file changes)."""
    from .modelfile import load_model

    p = Path(path).resolve()
    st = p.stat() if p.exists() else None
    key = (str(p), st.st_mtime_ns if st else None, st.st_size if st else None)
    if key not in _MODELS:
        _MODELS[key] = load_model(path)
    return _MODELS[key]


def worker_device_model(path, backend):
    """The model at ``path`` on ``backend`` (:class:`~aamtrack.device_model.DeviceModel`),
    prepared once per worker process for every video it tracks with that model (again if the
    file changes)."""
    from .device_model import DeviceModel

    model = worker_model(path)
    key = (id(model), id(backend))
    got = _DEVICE_MODELS.get(key)
    if got is None or got.model is not model or got.backend is not backend:
        got = _DEVICE_MODELS[key] = DeviceModel(model, backend)
    return got


def worker_backend(kind: str = "auto", device: str | None = None, variant: str | None = None,
                   autotune: bool | None = None):
    """This process's backend of that kind, device and kernel variant, made on first use and
    kept: the OpenCL context and programs are built once per worker, not once per video."""
    from .backends import get_backend

    key = (kind, device, variant, autotune)
    if key not in _BACKENDS:
        _BACKENDS[key] = get_backend(kind, device=device, variant=variant, autotune=autotune)
    return _BACKENDS[key]


def _current_worker():
    """The Dask worker whose task this is, or ``None`` outside one."""
    try:
        from distributed import get_worker

        return get_worker()
    except (ImportError, ValueError):
        return None


def _worker_name() -> str:
    worker = _current_worker()
    return worker.address if worker is not None else f"pid {os.getpid()}"


class Cancelled(Exception):
    """The batch was stopped (Ctrl-C on the client) while this video was being tracked."""


def _stop_event(name: str | None):
    """The batch's stop flag (a :class:`distributed.Event`), or ``None``."""
    if name is None:
        return None
    from distributed import Event

    return Event(name)


def _is_set(flag) -> bool:
    """Whether the batch's stop flag is set (``False`` without one, or where the scheduler can no
    longer say)."""
    if flag is None:
        return False
    try:
        return bool(flag.is_set())
    except Exception:  # noqa: BLE001 - the cluster is closing
        return False


def _progress_reporter(name: str, stop=None):
    """A ``progress(done, total)`` callback that sends the frame count as a Dask event and looks
    at the batch's stop flag, each at most every :data:`PROGRESS_EVERY` seconds (nothing outside
    a Dask worker); it raises :class:`Cancelled` once the flag is set."""
    worker = _current_worker()
    if worker is None:
        return None
    last = [0.0]

    def report(done, total):
        now = time.monotonic()
        if now - last[0] >= PROGRESS_EVERY:
            last[0] = now
            worker.log_event(PROGRESS_TOPIC, {"video": name, "frames": done, "total": total})
            if stop is not None and stop.is_set():
                raise Cancelled(f"cancelled after {done} frames")

    return report


def summary_row(job: Job, status: str, **values) -> dict:
    """A row of the summary (:data:`SUMMARY_COLUMNS`, and ``bad_input``: a failure on bad input)."""
    row = {"video": str(job.video), "status": status, "frames": 0, "fps": "", "occluded": 0, "no_estimate": 0,
           "error": "", "worker": "", "output": "", "bad_input": False}
    row.update(values)
    return row


def job_options(job: Job, settings: BatchSettings) -> dict:
    """The tracker options of one job: the batch's for its tracker, with the row's particles and seed."""
    from .trackers import TRACKER_OPTIONS

    opts = dict(settings.options.get(job.tracker, {}))
    cls = TRACKER_OPTIONS.get(job.tracker)
    names = {f.name for f in dataclasses.fields(cls)} if cls else set()
    if job.particles is not None and "n_particles" in names:
        opts["n_particles"] = job.particles
    if job.seed is not None and "seed" in names:
        opts["seed"] = job.seed
    return opts


def run_job(job: Job, outdir, settings: BatchSettings, stop: str | None = None) -> dict:
    """Track one job's video into ``outdir``; runs on a worker. Returns its summary row (the
    keys of :data:`SUMMARY_COLUMNS` and ``bad_input``). A failure of the video (bad input, or an
    error of ours) is returned as a failed row, so that it is not retried; only a worker that
    dies makes the scheduler run the task again. ``stop``: the name of the batch's stop flag
    (a :class:`distributed.Event`); once it is set the video stops (its rows so far kept as
    ``<stem>.incomplete.csv``) and the row says ``cancelled``."""
    from .runner import track_video

    row = summary_row(job, "failed", worker=_worker_name())
    if _current_worker() is not None:
        block_interrupts()  # this task thread's, and its reader's and OpenCL's threads'
    flag = None
    try:
        flag = _stop_event(stop)
        if flag is not None and flag.is_set():
            raise Cancelled("cancelled before it started")
        backend = worker_backend(settings.backend, settings.device, settings.variant, settings.autotune)
        model = worker_device_model(job.model, backend)
        run = track_video(job.video, model, job.init, job.output(outdir), job.tracker, backend,
                          options=job_options(job, settings), paper=settings.paper, max_iter=settings.max_iter,
                          overlay=job.overlay(outdir) if settings.overlay else None, force=True,
                          progress=_progress_reporter(job.name, flag))
    except (Cancelled, KeyboardInterrupt) as e:
        # the batch's stop flag, or a terminal's Ctrl-C that reached the worker's process too
        # (it is in the terminal's process group) before the flag did
        kept = job.output(outdir).with_name(f"{job.name}.incomplete.csv")
        why = str(e) if isinstance(e, Cancelled) else "stopped"
        row.update(status="cancelled", error=f"{why} (Ctrl-C)" + (f"; the rows so far are in {kept}" if kept.exists() else ""))
        return row
    except Exception as e:  # noqa: BLE001 - reported in the summary, the other videos go on
        if _is_set(flag):  # it ended while the batch was being stopped: Ctrl-C's doing until a rerun says otherwise
            kept = job.output(outdir).with_name(f"{job.name}.incomplete.csv")
            row.update(status="cancelled", error=f"stopped (Ctrl-C) with: {e}" +
                       (f"; the rows so far are in {kept}" if kept.exists() else ""))
        elif isinstance(e, AamtrackError):
            row.update(error=str(e), bad_input=isinstance(e, InputError))
        else:
            row.update(error=f"internal error: {type(e).__name__}: {e}")
        return row
    partial = job.output(outdir).with_name(f"{job.name}.incomplete.csv")
    output, error = Path(run.output), ""
    if run.stopped_early and _is_set(flag):
        # reading ended early while the batch was being stopped: the rows kept apart, the video
        # cancelled (a rerun tracks it again, and says whether the file itself is cut short)
        os.replace(output, partial)
        row.update(status="cancelled", frames=run.frames, output=str(partial.absolute()),
                   error=f"reading stopped after {run.frames} frames while the batch was stopped (Ctrl-C); "
                         f"the rows so far are in {partial}")
        return row
    if run.stopped_early:
        # a part of the video is not a result: kept apart, so that a rerun tracks it again (and
        # fails again) until it is tracked whole
        os.replace(output, partial)
        output = partial
        error = (f"reading stopped after {run.frames} of {run.reported_frames} frames (corrupt or truncated file); "
                 f"the frames read are in {partial}")
    else:
        partial.unlink(missing_ok=True)  # an earlier run's, stopped or cut short
    row.update(status="failed" if run.stopped_early else "done", frames=run.frames, fps=round(run.fps, 2),
               occluded=run.occluded, no_estimate=run.no_estimate, error=error, output=str(output.absolute()),
               bad_input=run.stopped_early)
    return row


# -- the client side ------------------------------------------------------------------------------------
def worker_environment(threads: int, n_cores: int) -> dict:
    """The environment of a local worker process with ``threads`` of the ``n_cores`` cores: PoCL's
    thread count, the same bound for the host's BLAS (the search's matrix products), and PoCL's
    threads left unpinned where there are fewer than cores (pinned, every worker's thread i
    would sit on core i: ``aamtrack.backends.opencl.request_pinned_pocl_threads``)."""
    env = {name: str(threads) for name in ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_NUM", "OMP_NUM_THREADS",
                                           "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    if threads < n_cores:
        env["POCL_AFFINITY"] = "0"
    return env


def local_cluster(workers: int | None = None, **kwargs):
    """A :class:`distributed.LocalCluster` of worker processes, one Dask thread each, as many as
    there are cores unless ``workers`` says; each worker's PoCL gets ``cores // workers`` threads
    (at least 1). Returns ``(cluster, how)``: ``how`` says what was chosen and why."""
    import dask
    from distributed import LocalCluster

    c = cores()
    n = int(workers) if workers else c
    capped = n > c
    if capped:  # each worker is a process with its PoCL threads: more than the cores only crowd them
        log.warning("--workers %d: more than this machine's %d core%s; starting %d", n, c, "s" if c != 1 else "", c)
        n = c
    threads = max(1, c // n)
    env = worker_environment(threads, c)
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, env=env, preload=[__name__],
                               dashboard_address=kwargs.pop("dashboard_address", "127.0.0.1:0"),
                               silence_logs=kwargs.pop("silence_logs", logging.ERROR), **kwargs)
    how = (f"local cluster: {n} worker process{'es' if n != 1 else ''} x {threads} PoCL thread{'s' if threads != 1 else ''} "
           f"on {c} core{'s' if c != 1 else ''} ({'--workers, capped at the cores' if capped else '--workers' if workers else 'one worker per core'}; "
           f"workers x threads <= cores)")
    return cluster, how


#: How long ``--scheduler`` may take to answer.
CONNECT_SECONDS = 8


def connect(address: str):
    """A :class:`distributed.Client` of the scheduler at ``address``; an address Dask cannot
    read, or one where no scheduler answers within :data:`CONNECT_SECONDS`, is an
    :class:`InputError` that says so."""
    from distributed import Client

    try:
        return Client(address, timeout=f"{CONNECT_SECONDS}s")
    except ValueError as e:
        raise InputError(f"--scheduler {address}: not an address Dask can use ({e}); e.g. tcp://127.0.0.1:8786") from None
    except (OSError, TimeoutError) as e:
        raise InputError(f"--scheduler {address}: no scheduler answered within {CONNECT_SECONDS} s "
                         f"({type(e).__name__}); start one with: dask scheduler --host 127.0.0.1") from None


def track_many(jobs, client=None, outdir=".", settings: BatchSettings | None = None, stop: str | None = None) -> list:
    """Submit every job to ``client`` (default: the current Dask client, ``distributed.get_client``)
    and return one Dask future per job, in order, each resolving to the job's summary row (see
    :func:`run_job`). ``stop``: the name of a :class:`distributed.Event` that, once set, stops
    the videos."""
    from distributed import get_client

    client = client or get_client()
    settings = settings or BatchSettings()
    outdir = Path(outdir).resolve()
    outdir.mkdir(parents=True, exist_ok=True)
    return [client.submit(run_job, j, str(outdir), settings, stop, key=f"aamtrack-{i}-{j.name}", pure=False, retries=0)
            for i, j in enumerate(jobs)]


def _skipped_row(job: Job, outdir) -> dict:
    """The summary row of a video whose outputs are already complete (read back from its CSV)."""
    import numpy as np

    from .output import read_track

    row = summary_row(job, "skipped", output=str(job.output(Path(outdir).absolute())))
    try:
        _, occluded, shapes = read_track(job.output(outdir))
        row.update(frames=len(occluded), occluded=int(occluded.sum()),
                   no_estimate=int(np.sum(~np.all(np.isfinite(shapes.reshape(len(shapes), -1)), axis=1))))
    except (AamtrackError, OSError, ValueError) as e:
        row.update(error=f"complete output, but it could not be read back: {e}")
    return row


def _failed_row(job: Job, error: str, status: str = "failed") -> dict:
    return summary_row(job, status, error=error)


def exit_status(rows: list[dict]) -> int:
    """0 when every video is done (or was already), 2 when any failed on bad input, 1 otherwise."""
    if all(r["status"] in ("done", "skipped") for r in rows):
        return 0
    return 2 if any(r["status"] == "failed" and r.get("bad_input") for r in rows) else 1


def write_summary(outdir, rows: list[dict], how: str = "", dashboard: str = "", seconds: float | None = None) -> tuple[Path, Path]:
    """``OUTDIR/summary.csv`` (one row per video, :data:`SUMMARY_COLUMNS`) and ``OUTDIR/report.md``
    (the same as a table, with the totals), both written atomically."""
    import io

    from .output import atomic_output

    outdir = Path(outdir)
    buf = io.StringIO()
    w = csv.DictWriter(buf, SUMMARY_COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    with atomic_output(outdir / "summary.csv") as tmp:
        Path(tmp).write_text(buf.getvalue())
    counts = {s: sum(r["status"] == s for r in rows) for s in ("done", "skipped", "failed", "cancelled")}
    frames = sum(int(r["frames"] or 0) for r in rows if r["status"] == "done")
    lines = ["# aamtrack batch", ""]
    lines.append(", ".join(f"{n} {s}" for s, n in counts.items() if n) + f" of {len(rows)} videos; "
                 f"{frames} frames tracked" + (f" in {seconds:.1f} s ({frames / seconds:.1f} frames/s in total)"
                                               if seconds and frames else "") + ".")
    if how:
        lines += ["", how + (f"; dashboard {dashboard}" if dashboard else "") + "."]
    lines += ["", "| video | status | frames | fps | occluded | no estimate | worker | error |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        err = str(r["error"]).replace("|", "\\|").replace("\n", " ")
        lines.append(f"| {r['video']} | {r['status']} | {r['frames']} | {r['fps']} | {r['occluded']} | "
                     f"{r['no_estimate']} | {r['worker']} | {err} |")
    with atomic_output(outdir / "report.md") as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    return outdir / "summary.csv", outdir / "report.md"


class _BatchProgress:
    """The progress line: videos finished of all, frames tracked of those known (each worker
    reports its video's frame count as it goes)."""

    def __init__(self, n_videos: int, enabled: bool | None):
        from .progress import Progress

        self.bar = Progress("", None, enabled=enabled)
        self.n_videos, self.videos = n_videos, 0
        self.frames: dict = {}
        self.totals: dict = {}

    def _draw(self):
        done = sum(self.frames.values())
        total = sum(self.totals.values()) or None
        self.bar.label = f"batch: {self.videos}/{self.n_videos} videos, frames"
        self.bar.update(done, total)

    def event(self, event):
        _, msg = event
        self.frames[msg["video"]] = int(msg["frames"])
        if msg.get("total"):
            self.totals[msg["video"]] = int(msg["total"])
        self._draw()

    def finished(self, name: str, frames: int):
        self.videos += 1
        if frames:
            self.frames[name] = self.totals[name] = int(frames)
        self._draw()

    def close(self):
        self.bar.close()


def run_batch(jobs: list[Job], outdir, settings: BatchSettings | None = None, scheduler: str | None = None,
              workers: int | None = None, show_progress: bool | None = None, say=print) -> int:
    """``aamtrack batch``: skip the videos already done, track the others on Dask (a local
    cluster, or the scheduler at ``scheduler``), write the summary and the report; returns the
    exit status (:func:`exit_status`; 130 after Ctrl-C, which cancels the pending videos and
    keeps the finished ones). ``say``: where the lines for the user go."""
    from distributed import Client, Event, as_completed, wait

    settings = settings or BatchSettings()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    rows: dict = {}
    todo = []
    for j in jobs:
        if is_done(j, outdir, settings.overlay):
            rows[j.name] = _skipped_row(j, outdir)
        else:
            todo.append(j)
    for p in stray_parts(outdir, todo):
        p.unlink(missing_ok=True)  # what a killed earlier run left half-written
    if rows:
        say(f"aamtrack batch: {len(rows)} of {len(jobs)} videos already done (their outputs are newer than their inputs)")
    how = dashboard = ""
    interrupted = False
    t0 = time.perf_counter()
    if todo:
        cluster = None
        if scheduler:
            client = connect(scheduler)
            n = len(client.scheduler_info().get("workers", {}))
            how = f"scheduler {scheduler}: {n} worker{'s' if n != 1 else ''} connected"
        else:
            cluster, how = local_cluster(workers)
            client = Client(cluster)
        dashboard = client.dashboard_link or ""
        say(f"aamtrack batch: {how}; dashboard {dashboard or 'not available'}")
        bar = _BatchProgress(len(todo), show_progress)
        client.subscribe_topic(PROGRESS_TOPIC, bar.event)
        stop = f"aamtrack-stop-{uuid.uuid4().hex}"
        futures = track_many(todo, client, outdir, settings, stop)
        by_key = {f.key: j for f, j in zip(futures, todo)}

        def collect(fut, after_ctrl_c=False):
            job = by_key[fut.key]
            try:
                row = fut.result()
            except Exception as e:  # noqa: BLE001 - KilledWorker (its worker died twice) and the like
                kind = type(e).__name__
                if after_ctrl_c:  # the Ctrl-C stopped its worker too: not a failure of the video
                    row = _failed_row(job, f"cancelled (Ctrl-C; its worker stopped: {kind})", status="cancelled")
                else:
                    text = "its worker died while tracking it, twice" if kind == "KilledWorker" else f"{kind}: {e}"
                    row = _failed_row(job, text)
            rows[job.name] = row
            bar.finished(job.name, row["frames"] if row["status"] == "done" else 0)

        try:
            try:
                for fut in as_completed(futures):
                    collect(fut)
            except KeyboardInterrupt:
                raise
            except Exception as e:  # noqa: BLE001 - the cluster itself failed: say so for each video left
                for f in futures:
                    if by_key[f.key].name not in rows:
                        rows[by_key[f.key].name] = _failed_row(by_key[f.key], f"{type(e).__name__}: {e}")
        except KeyboardInterrupt:
            interrupted = True
            say("\naamtrack batch: interrupted: stopping the videos in progress, keeping the finished ones")
            try:
                # the running videos stop at their next progress check, the pending ones at their start
                Event(stop, client).set()
                if client.scheduler_info().get("workers"):  # with none, nothing is running to wait for
                    wait(futures, timeout=STOP_WAIT)
            except (KeyboardInterrupt, TimeoutError):  # a second Ctrl-C, or videos that never started
                pass
            client.cancel([f for f in futures if not f.done()])
            for f in futures:
                job = by_key[f.key]
                if job.name in rows:
                    continue
                if f.status in ("finished", "error"):
                    collect(f, after_ctrl_c=True)
                else:
                    rows[job.name] = _failed_row(job, "cancelled (Ctrl-C)", status="cancelled")
        finally:
            bar.close()
            try:
                client.unsubscribe_topic(PROGRESS_TOPIC)
                client.close()
                if cluster is not None:
                    cluster.close()
            except KeyboardInterrupt:  # while closing, after the videos: the summary is still written
                interrupted = True
            except Exception:  # noqa: BLE001 - shutting down after Ctrl-C may race the workers
                pass
    ordered = [rows[j.name] for j in jobs]
    summary, report = write_summary(outdir, ordered, how, dashboard, time.perf_counter() - t0)
    counts = {s: sum(r["status"] == s for r in ordered) for s in ("done", "skipped", "failed", "cancelled")}
    say(f"aamtrack batch: {', '.join(f'{n} {s}' for s, n in counts.items() if n)}; {summary}, {report}")
    for r in ordered:
        if r["status"] == "failed":
            named = str(r["error"]).startswith(r["video"])
            say(f"aamtrack batch: failed: {r['error'] if named else r['video'] + ': ' + r['error']}")
    return 130 if interrupted else exit_status(ordered)
