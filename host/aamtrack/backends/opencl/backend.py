"""The OpenCL backend: uploads, buffer pools and the kernel launches.

Model constants are uploaded by :meth:`OpenCLBackend.prepare`, which returns a handle; nothing
about a model is kept on the backend itself. The kernel variant of a prepared model is decided
when it is prepared and never changes (:meth:`OpenCLBackend.decide_variant`).
"""

from __future__ import annotations

import logging
import time
import weakref
from types import MappingProxyType

import numpy as np

from ...errors import BackendUnavailable
from ...illumination import FIELD_SUMS
from ...texture import residuals as texture_residuals
from .. import tuning
from ..base import (Backend, EdgeResult, ModelTables, PreparedModel, PreparedWarp, ResidualResult, SampleResult,
                    ScoreResult, SearchResult, UploadedImage, WarpTables)
from ..host_search import reference_jacobian, reference_search
from .handles import ModelBuffers, WarpBuffers
from .device import NO_PLATFORM_HELP, _cl, choose_device, host_thread_companion, limit_host_blas
from .programs import SEARCH_RECORD_FIELDS, DeviceKernel, ProgramCache, build_options, kernel_sources_hash
from .runs import estimate_runs, runs_sizes, triangle_runs
from .variants import KernelVariant, choose_variant, interchangeable_variants

log = logging.getLogger(__name__)


#: Work-items (particles) per work-group of aam_score_runs: on a CPU device a work-group runs on
#: one core, so a small one spreads 1000 particles evenly over the cores.
RUNS_LOCAL_SIZE = 8

#: Searches of at least this many states run on the threaded device, one state per work-group:
#: a state's search costs tens of microseconds, more than the hand-over (docs/measurements.md).
SEARCH_SPREAD_STATES = 8

#: Launches of at most this many bilinear samples (shapes x texture pixels; points x steps of an
#: edge search) run on the host-thread device where there is one (:func:`host_thread_companion`):
#: up to about here its one core beats the threaded driver's two, whose hand-over costs more
#: than the work (bench/sample.py measures both).
SMALL_LAUNCH_SAMPLES = 1_000_000
#: The same for the fused score, whose samples cost more (a model texture and a Lorentzian
#: each): from about here its two cores win (bench/kernels.py; docs/measurements.md).
SMALL_SCORE_SAMPLES = 300_000

#: The same for the edge search, in probes (points x steps): its work-items walk their normals
#: one by one and stop at an edge, scalar code whose probes cost more than a sample's share of
#: the hand-over (docs/measurements.md).
SMALL_EDGE_SAMPLES = 20_000

#: Inputs of at least this many bytes are read by a CPU device where they lie in host memory
#: (a buffer of the host pointer) rather than copied into a scratch buffer, whose copy delays the
#: kernel's start (bench/kernels.py --linearity; docs/measurements.md).
HOST_PTR_BYTES = 1 << 20

#: Work-items per work-group of the edge search (one point each).
EDGE_LOCAL_SIZE = 64

#: Image buffers kept for reuse, at most this many of one size: a tracker holds a frame, its
#: coarser level and an edge map at a time.
IMAGE_POOL_PER_SIZE = 4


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
        #: the rule's variant, or the one asked for (:func:`choose_variant`): never changed; a
        #: prepared model's own is decided when it is prepared (:meth:`decide_variant`)
        self.variant = choose_variant(self.device, variant)
        #: the sample kernel's: in triangle runs wherever the score's runs kernel can run (with
        #: its loads), unless the group kernel was asked for
        self.sample_variant = self.variant
        #: time the variants when a model is prepared and keep the fastest (:mod:`..tuning`);
        #: only where no variant was asked for and the device runs more than one variant that
        #: computes the same bits as the rule's (:func:`interchangeable_variants`)
        self.autotune = ((tuning.autotune_default() if autotune is None else bool(autotune)) and variant is None
                         and len(interchangeable_variants(self.device, self.variant)) > 1)
        #: the decisions made, by tuning key: ``{"variant", "times_ms", "source": "measured" |
        #: "cache", "key"}`` (:meth:`decide_variant`)
        self.tunings: dict = {}
        self.programs = ProgramCache(cl, self.context)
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

    @property
    def tuning(self) -> dict | None:
        """The last variant decision made by tuning (measured or read from the cache), or ``None``."""
        return next(reversed(self.tunings.values()), None)

    # -- programs ------------------------------------------------------------------------------
    def kernel(self, filename: str, options: list[str], name: str) -> DeviceKernel:
        """Kernel ``name`` of ``kernels/filename`` built with ``options`` (:class:`ProgramCache`)."""
        return self.programs.kernel(filename, options, name)

    def program(self, filename: str, options: list[str], devices=None):
        """``kernels/filename`` built with ``options`` for ``devices`` (:class:`ProgramCache`)."""
        return self.programs.program(filename, options, devices)

    def _const(self, a, dtype):
        mf = self.cl.mem_flags
        return self.cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a, dtype=dtype))

    # -- handles -------------------------------------------------------------------------------
    def _prepare_warp(self, warp: WarpTables) -> WarpBuffers:
        sizes = {"n_points": np.int32(warp.n_points), "n_pixels": np.int32(warp.n_pixels)}
        if self.sample_variant.kernel == "runs":
            runs = triangle_runs(warp)
            opts = build_options(warp, self.sample_variant, local_size=self.local_size)
            return WarpBuffers(warp, self.kernel("aam_sample.cl", opts, "aam_sample_runs"), runs, MappingProxyType(
                {**sizes, **self._run_tables(runs), "run_dst": self._const(runs.run_dst, np.int32)}))
        opts = build_options(warp, None, local_size=self.local_size)
        return WarpBuffers(warp, self.kernel("aam_sample.cl", opts, "aam_sample"), None, MappingProxyType(
            {**sizes, "pix_vert": self._const(warp.pixel_vertices.T, np.int32),  # [3][m]
             "pix_w": self._const(warp.pixel_weights.T, np.float32)}))  # [3][m]

    def _run_tables(self, runs) -> dict:
        """The runs kernels' triangle tables of ``runs`` on the device, by argument name."""
        n_tris, run_vectors = runs_sizes(runs)
        return {"n_tris": n_tris, "run_vectors": run_vectors, "tri_vert": self._const(runs.tri_vert, np.int32),
                "tri_run": self._const(runs.tri_run, np.int32), "run_ab": self._const(runs.run_ab, np.float32)}

    def _prepare_model(self, tables: ModelTables, warp: PreparedWarp, variant=None) -> ModelBuffers:
        """A prepared model's kernels and tables; its variant is ``variant`` (a
        :class:`KernelVariant`, as :meth:`decide_variant` gives) or, where ``None``, decided here
        for these tables, and never changes."""
        if variant is None:
            variant = self.decide_variant(tables)
        elif not isinstance(variant, KernelVariant):
            raise TypeError(f"variant must be a KernelVariant (OpenCLBackend.decide_variant), got {type(variant).__name__}")
        return self._model_buffers(tables, warp, variant)

    def _model_buffers(self, tables: ModelTables, warp: PreparedWarp, variant: KernelVariant) -> ModelBuffers:
        """The kernels and device tables of ``tables`` for ``variant`` (:class:`ModelBuffers`)."""
        runs = triangle_runs(tables) if variant.kernel == "runs" else None
        opts = build_options(tables, variant, local_size=self.local_size)
        name = "aam_score_runs" if runs is not None else "aam_score_group"
        score, robust = self.kernel("aam_score.cl", opts, name), self.kernel("aam_score.cl", opts, name + "_robust")
        sizes = {"n_points": np.int32(tables.n_points), "n_pixels": np.int32(tables.n_pixels)}
        has_field = tables.field_coords is not None
        field = self.kernel("aam_score.cl", opts, name + "_field") if has_field else None
        if runs is None:
            table = {**sizes, "pix_vert": warp.data.tables["pix_vert"], "pix_w": warp.data.tables["pix_w"],
                     "mean_tex": self._const(tables.mean_texture, np.float32),
                     "basis": self._const(tables.texture_basis.T, np.float32)}  # [k][m]
            if has_field:
                table["pix_uv"] = self._const(np.asarray(tables.field_coords).T, np.float32)  # [2][m]
            return ModelBuffers(tables, warp, variant, tuple(opts), None, score, robust, None, None, None,
                                MappingProxyType(table), MappingProxyType({}), field)
        run_dst = warp.data.tables.get("run_dst")  # the warp's: the same grouping of the same pixels
        table = {**sizes, **self._run_tables(runs), "run_model": self._const(runs.run_model(), np.float32),
                 "est_runs": np.int32(estimate_runs(runs))}
        if has_field:
            table["run_uv"] = self._const(runs.run_uv, np.float32)
        residual = search_kernel = jacobian = None
        search = {}
        if run_dst is not None:  # the runs kernels of residuals and searches need the warp's runs too
            table["run_dst"] = run_dst
            residual = self.kernel("aam_score.cl", opts, "aam_residuals_runs")
            s = tables.search
            if s is not None:
                search_kernel = self.kernel("aam_search.cl", opts, "aam_search_runs")
                jacobian = self.kernel("aam_search.cl", opts, "aam_jacobian_runs")
                search = {"mean_shape": self._const(s.mean_shape, np.float32),
                          "shape_basis": self._const(s.shape_basis, np.float32),
                          "run_update": self._const(runs.run_columns(s.update_matrix), np.float32),
                          "limit": self._const(s.appearance_limit, np.float32)}
        return ModelBuffers(tables, warp, variant, tuple(opts), runs, score, robust, residual, search_kernel, jacobian,
                            MappingProxyType(table), MappingProxyType(search), field)

    def decide_variant(self, tables: ModelTables) -> KernelVariant:
        """The score kernel variant of a model of ``tables``' size, decided once per size on this
        backend: the one asked for, or the rule's (:func:`choose_variant`) where tuning is off;
        else the cached choice for this device, driver, kernel source and size
        (:mod:`..tuning`); else the fastest of the variants that compute the same bits
        (:func:`interchangeable_variants`), timed on a synthetic workload of the tables' size
        (:meth:`_time_variants`), and cached. A cache entry that cannot be read is measured
        again, with a warning."""
        if not self.autotune:
            return self.variant
        key = tuning.tuning_key(self.device, kernel_sources_hash(), tables.n_pixels, tables.n_modes,
                                tuning.TUNE_PARTICLES)
        entry = self.tunings.get(key)
        if entry is None:
            names = interchangeable_variants(self.device, self.variant)
            with tuning.locked() as held:  # another process measuring the same key: wait for its choice
                entry = tuning.read_cache().get(key) if held else None
                if not held:
                    # no cache to share: the rule's variant (it computes the same bits as any the
                    # other processes would choose), for every model of this size in this process
                    entry, source = {"variant": self.variant.name, "times_ms": {}}, "rule"
                elif tuning.valid_entry(entry, names):
                    source = "cache"
                else:
                    if entry is not None:
                        log.warning("the kernel variant cache's entry for %s cannot be used (%r); measuring again",
                                    key, entry)
                    times = {name: 1e3 * t for name, t in self._time_variants(tables, names).items()}
                    entry = {"variant": min(times, key=times.get), "times_ms": {k: round(t, 4) for k, t in times.items()},
                             "particles": tuning.TUNE_PARTICLES, "when": time.strftime("%Y-%m-%d %H:%M:%S")}
                    tuning.write_cache(key, entry)
                    source = "measured"
            entry = self.tunings[key] = {**entry, "source": source, "key": key}
        if entry["source"] == "rule":
            return self.variant
        best = choose_variant(self.device, entry["variant"])
        times = ", ".join(f"{k} {t:.2f} ms" for k, t in entry["times_ms"].items())
        return KernelVariant(best.kernel, best.pair_loads, f"the fastest measured here ({times}; {entry['source']})")

    def _time_variants(self, tables: ModelTables, names) -> dict:
        """Median seconds of one score of :data:`tuning.TUNE_PARTICLES` particles with each
        variant of ``names``, in turns (:func:`tuning.time_interleaved`), on a synthetic workload
        of ``tables``' size: a noise frame, and the search tables' mean shape (random points
        where the tables have none) jittered by a few pixels."""
        rng = np.random.default_rng(0)
        n, k = tuning.TUNE_PARTICLES, tables.n_modes
        frame = self.upload(rng.uniform(0, 255, (360, 480)).astype(np.float32))
        if tables.search is not None:
            ref = np.asarray(tables.search.mean_shape, np.float64)
            ref = ref - ref.mean(axis=0)
            ref *= min(1.0, 300.0 / max(float(np.ptp(ref, axis=0).max()), 1e-9))
        else:
            ref = rng.uniform(-100, 100, (tables.n_points, 2))
        shapes = (ref[None] + [240.0, 180.0] + rng.normal(0, 2.0, (n, 1, 2))).astype(np.float32)
        c = rng.normal(0, 0.1, (n, k)).astype(np.float32)
        warp = self.prepare_warp(tables.warp)
        calls = {}
        for name in names:
            d = self._model_buffers(tables, warp, choose_variant(self.device, name))
            calls[name] = (lambda d=d: self._run_score(d, frame, shapes, c, 1.0, None, record=False))
        return tuning.time_interleaved(calls)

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
        as it is filled."""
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
        On the threaded device each blocking copy is a hand-over to its threads and back, ten
        times the host-thread device's (docs/measurements.md)."""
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
        """Host arrays and scratch buffers for outputs ``(argument name, shape, dtype)``,
        NaN/-1-prefilled when :attr:`prefill_outputs` is set: ``(pairs, buffers)``, the
        ``(host, buffer)`` pairs for :meth:`_finish` and the buffers by argument name."""
        pairs, named = [], {}
        for name, shape, dtype in specs:
            host = np.empty(shape, dtype=dtype)
            buf = self._buffer(name, host.nbytes)
            if self.prefill_outputs:
                pattern = np.int32(-1) if np.issubdtype(dtype, np.integer) else np.float32(np.nan)
                self.cl.enqueue_fill_buffer(queue, buf, pattern, 0, host.nbytes)
            pairs.append((host, buf))
            named[name] = buf
        return pairs, named

    @staticmethod
    def _image(image: UploadedImage, name: str = "frame") -> dict:
        """An uploaded image's kernel arguments: its buffer and size."""
        return {name: image.data, "w": np.int32(image.width), "h": np.int32(image.height)}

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
        pairs, outs = self._outputs(q, ("textures", (n, m), np.float32), ("n_outside", n, np.int32))
        if d.runs is not None:  # it stores the samples in texture order
            gs, ls = (-(-n // RUNS_LOCAL_SIZE) * RUNS_LOCAL_SIZE,), (RUNS_LOCAL_SIZE,)
        else:
            gs, ls = (self.local_size, n), (self.local_size, 1)
        ev = d.kernel.launch(q, gs, ls, d.tables, **self._image(frame), shapes=sbuf, n_shapes=np.int32(n), **outs)
        return SampleResult(*self._finish("sample", ev, pairs, q))

    def _residuals(self, model: PreparedModel, frame: UploadedImage, shapes, c) -> ResidualResult:
        """``aam_residuals_runs`` (a kernel of the score program) where the runs kernels run,
        else the samples and the host's float32 arithmetic (:func:`aamtrack.texture.residuals`,
        the model's float32 tables made at the first call)."""
        d = model.data
        n, m = len(shapes), model.tables.n_pixels
        if d.residual_kernel is None:
            host = d.cache.get("host_model")
            if host is None:
                host = d.cache["host_model"] = (np.asarray(model.tables.mean_texture, np.float32),
                                                np.ascontiguousarray(model.tables.texture_basis.T, dtype=np.float32))
            mean, basis_t = host
            res = self._sample(model.warp, frame, shapes)
            model_tex = np.asarray(c, dtype=np.float32) @ basis_t
            model_tex += mean
            r, E = texture_residuals(res.textures, model_tex, np.float32)
            return ResidualResult(r, E, res.n_outside)
        q = self.queue_for(n * m)
        sbuf = self._to_device("shapes", shapes, np.float32, q)
        cbuf = self._to_device("c", c, np.float32, q)
        pairs, outs = self._outputs(q, ("r_out", (n, m), np.float32), ("E_out", n, np.float32),
                                    ("n_outside", n, np.int32))
        gs = -(-n // RUNS_LOCAL_SIZE) * RUNS_LOCAL_SIZE
        ev = d.residual_kernel.launch(q, (gs,), (RUNS_LOCAL_SIZE,), d.tables, **self._image(frame), shapes=sbuf,
                                      c=cbuf, n=np.int32(n), **outs)
        r, E, n_outside = self._finish("residuals", ev, pairs, q)
        return ResidualResult(r, E.astype(np.float64), n_outside)

    def _search(self, model: PreparedModel, frame: UploadedImage, P, C, damping, tol, max_iter, lm_steps, lm_damping,
                gradient_step) -> SearchResult:
        """``aam_search_runs`` (``kernels/aam_search.cl``: each state's whole regression phase
        and its Levenberg-Marquardt steps in one work-item, no host round trip per step) where
        the runs kernels run, else the reference's host loop over :meth:`_residuals`."""
        d = model.data
        if d.search_kernel is None:
            return reference_search(self, model, frame, P, C, damping, tol, max_iter, lm_steps, lm_damping, gradient_step)
        tables = model.tables
        n, m, k, n_pts = len(P), tables.n_pixels, tables.n_modes, tables.n_points
        # the search samples a state's texture at least once an iteration; a state's whole
        # search is one work-item, each in its own work-group, so that a few states spread over
        # the threaded device's cores (where 8 to a group put 20 states on one core as 16 and 4)
        q = self.queue_for(n * m * (max_iter + 1 + 5 * lm_steps)) if n < SEARCH_SPREAD_STATES else self.queue
        local = 1 if q is self.queue else RUNS_LOCAL_SIZE
        sbuf = self._to_device("states", np.hstack([P, C]), np.float32, q)
        n_rec = 4 + k + SEARCH_RECORD_FIELDS  # the kernel's AAM_RECORD: p, c, E and five ints, then the history
        n_hist = max_iter + 1 + lm_steps
        # two copies back (residuals, records) where each result in its own buffer took nine
        pairs, outs = self._outputs(q, ("r_out", (n, m), np.float32), ("record", (n, n_rec + n_hist), np.float32))
        gs = -(-n // local) * local
        ev = d.search_kernel.launch(
            q, (gs,), (local,), d.tables, **self._image(frame), **d.search, states=sbuf, n=np.int32(n),
            damping=self._factors(d, damping), n_damping=np.int32(len(damping)), tol=np.float32(tol),
            max_iter=np.int32(max_iter), lm_steps=np.int32(lm_steps), lm_damping=self._factors(d, lm_damping),
            n_lm=np.int32(len(lm_damping)), step=np.float32(gradient_step), **self._search_scratch(d, n, k, n_pts),
            r_scratch=self._buffer("r_scratch", 4 * n * 3 * d.runs.n_run_pixels), **outs)
        r, rec = self._finish("search", ev, pairs, q)
        # n_outside, iterations, steps, converged, lm steps: one copy, its columns taken apart
        ints = rec[:, 4 + k + 1:n_rec].view(np.int32).T.copy()
        # the slots past a state's last step hold whatever the buffer held (signalling-NaN bit
        # patterns among it): masked before the cast, which would raise an invalid-value warning
        hist = rec[:, n_rec:]
        hist[np.arange(n_hist)[None, :] > (ints[2] + ints[4])[:, None]] = np.nan
        state = rec[:, :4 + k + 1].astype(np.float64)  # p, c and E in one cast
        return SearchResult(state[:, :4], state[:, 4:4 + k], r, state[:, 4 + k], ints[0], ints[1], ints[2],
                            ints[3] != 0, ints[4], hist.astype(np.float64))

    def _search_scratch(self, d: ModelBuffers, n: int, k: int, n_points: int) -> dict:
        """The search and Jacobian kernels' work space for ``n`` states, by argument name: two
        shapes each (image and reference), and the Jacobian's slots per vector of run pixels (t0,
        then the rows rounded up to 4: the kernels' ``1 + AAM_KP``)."""
        kp = -(-(4 + k) // 4) * 4
        return {"shape_scratch": self._buffer("shape_scratch", 4 * n * 2 * n_points * 2),
                "jac_scratch": self._buffer("jac_scratch", 4 * n * d.runs.n_run_pixels * (1 + kp))}

    def _factors(self, d: ModelBuffers, values):
        """A constant buffer of float32 ``values`` (a fitter's damping factors), one per distinct
        set and prepared model: no upload per search."""
        key = ("factors",) + tuple(np.asarray(values, np.float32).tolist())
        buf = d.cache.get(key)
        if buf is None:
            buf = d.cache[key] = self._const(np.array(key[1:], np.float32), np.float32)
        return buf

    def _jacobian(self, model: PreparedModel, frame: UploadedImage, P, C, step) -> np.ndarray:
        """``aam_jacobian_runs`` (``kernels/aam_search.cl``: the five textures, the chain rule
        and the standardisation in one pass and a second) where the runs kernels run, else the
        reference's samples and host arithmetic in float32."""
        d = model.data
        if d.jacobian_kernel is None:
            return reference_jacobian(self, model, frame, P, C, step)
        tables = model.tables
        n, m, k, n_pts = len(P), tables.n_pixels, tables.n_modes, tables.n_points
        q = self.queue_for(5 * n * m)
        sbuf = self._to_device("states", np.hstack([P, C]), np.float32, q)
        pairs, outs = self._outputs(q, ("jt_out", (n, 4 + k, m), np.float32))
        gs = -(-n // RUNS_LOCAL_SIZE) * RUNS_LOCAL_SIZE
        ev = d.jacobian_kernel.launch(q, (gs,), (RUNS_LOCAL_SIZE,), d.tables, **self._image(frame), states=sbuf,
                                      n=np.int32(n), mean_shape=d.search["mean_shape"],
                                      shape_basis=d.search["shape_basis"], step=np.float32(step),
                                      **self._search_scratch(d, n, k, n_pts), **outs)
        return self._finish("jacobian", ev, pairs, q)[0]

    def _score(self, model: PreparedModel, frame: UploadedImage, shapes, c, sigma_s, robust_scale=None) -> ScoreResult:
        return self._run_score(model.data, frame, shapes, c, sigma_s, robust_scale)

    def _run_score(self, d: ModelBuffers, frame: UploadedImage, shapes, c, sigma_s, robust_scale,
                   record: bool = True) -> ScoreResult:
        knl = d.score_kernel if robust_scale is None else d.robust_kernel  # the robust error: a kernel of the same program
        inv_sp2 = np.float32(0.0 if robust_scale is None else 1.0 / robust_scale**2)
        return ScoreResult(*self._launch_score(d, knl, frame, shapes, c, sigma_s, "score" if record else None,
                                               inv_sp2=inv_sp2))

    def _field_score(self, model: PreparedModel, frame: UploadedImage, shapes, c, sigma_s) -> ScoreResult:
        """``aam_score_*_field``: the score and each particle's field sums, the field fitted
        from them on the host (:meth:`aamtrack.illumination.FieldMoments.error`)."""
        d = model.data
        E, rho, n_outside, sums = self._launch_score(d, d.field_kernel, frame, shapes, c, sigma_s, "field_score",
                                                     extra=(("field_out", (len(shapes), FIELD_SUMS), np.float32),))
        return ScoreResult(E, rho, n_outside, d.model_tables.field_moments.error(sums, c))

    def _launch_score(self, d: ModelBuffers, knl, frame: UploadedImage, shapes, c, sigma_s, label, extra=(), **named):
        """One launch of score kernel ``knl`` over ``shapes``: its outputs ``E``, ``rho``,
        ``n_outside`` and the ``extra`` ones (``(argument name, shape, dtype)``), copied back;
        ``label``: the profiling label (``None``: not recorded)."""
        n = len(shapes)
        q = self.queue_for(n * d.model_tables.n_pixels, SMALL_SCORE_SAMPLES)
        sbuf = self._to_device("shapes", shapes, np.float32, q)
        cbuf = self._to_device("c", c, np.float32, q)
        pairs, outs = self._outputs(q, ("E_out", n, np.float32), ("rho_out", n, np.float32), ("n_outside", n, np.int32),
                                    *extra)
        if d.runs is not None:
            gs, ls = (-(-n // RUNS_LOCAL_SIZE) * RUNS_LOCAL_SIZE,), (RUNS_LOCAL_SIZE,)
        else:
            gs, ls = (self.local_size, n), (self.local_size, 1)
        ev = knl.launch(q, gs, ls, d.tables, **self._image(frame), shapes=sbuf, c=cbuf, n=np.int32(n),
                        inv_two_s2=np.float32(1.0 / (2.0 * sigma_s**2)), **named, **outs)
        return self._finish(label, ev, pairs, q)

    def _edge_search(self, edges: UploadedImage, points, normals, length, accept=None) -> EdgeResult:
        knl = self.kernel("aam_edges.cl", build_options(None, None, local_size=EDGE_LOCAL_SIZE), "aam_edge_search")
        shape = points.shape[:-1]
        total = int(np.prod(shape))
        q = self.queue_for(total * int(length), SMALL_EDGE_SAMPLES)
        pairs, outs = self._outputs(q, ("dist", shape, np.float32), ("found", shape, np.int32))
        gs = -(-total // EDGE_LOCAL_SIZE) * EDGE_LOCAL_SIZE
        ev = knl.launch(q, (gs,), (EDGE_LOCAL_SIZE,), **self._image(edges, "edges"),
                        points=self._to_device("edge_points", points, np.float32, q),
                        normals=self._to_device("edge_normals", normals, np.float32, q),
                        accept=self._to_device("edge_accept", np.full(shape, 0xFF) if accept is None else accept,
                                               np.uint8, q),
                        total=np.int32(total), length=np.int32(length), **outs)
        dist, found = self._finish("edge_search", ev, pairs, q)
        return EdgeResult(dist, found.astype(bool))
