"""Kernel sources, their hashes, build options, and kernels built per device.

Each backend owns one context; its programs are built once per (source, options, device), for
a device at a kernel's first launch there (:class:`DeviceKernel`), and cached on the backend,
so they live and die with its context. The options carry a model's appearance modes and the
variant, not its table sizes (kernel arguments), so one program per device serves a model's
every table and both errors (:func:`build_options`).
"""

from __future__ import annotations

import hashlib
import re
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ...errors import BackendUnavailable
from ...illumination import FIELD_SUMS
from ...texture import FLAT_TEXTURE_STD
from ..base import ModelTables, WarpTables
from .runs import RUNS_VECTOR

if TYPE_CHECKING:
    from .variants import KernelVariant

KERNEL_FILES = ("aam_sample.cl", "aam_score.cl", "aam_search.cl", "aam_edges.cl", "aam_ceiling.cl")
KERNEL_HEADERS = ("aam_common.h", "aam_runs.h", "aam_residuals.h")


#: A search record's fields after the state's p and c (``aam_search_runs``): E and five counts.
SEARCH_RECORD_FIELDS = 6


def shared_defines() -> list[str]:
    """The constants the kernels share with the host, each defined once in Python and passed to
    every build by ``-D`` (the kernels' ``#ifndef`` defaults only serve a build by hand): the
    runs kernels' vector width (:data:`~.runs.RUNS_VECTOR`, ``AAM_VEC``), the flat-texture
    limit (:data:`aamtrack.texture.FLAT_TEXTURE_STD`, ``AAM_FLAT_STD``), the search record's
    fields (:data:`SEARCH_RECORD_FIELDS`, ``AAM_RECORD_FIELDS``) and the field score's
    (:data:`aamtrack.illumination.FIELD_SUMS`, ``AAM_FIELD_SUMS``)."""
    return [f"-DAAM_VEC={RUNS_VECTOR}", f"-DAAM_FLAT_STD={float(FLAT_TEXTURE_STD)!r}f",
            f"-DAAM_RECORD_FIELDS={SEARCH_RECORD_FIELDS}", f"-DAAM_FIELD_SUMS={FIELD_SUMS}"]


#: OpenCL C scalar types of kernel arguments and the NumPy types pyopencl packs them as.
SCALAR_TYPES = {"int": np.int32, "uint": np.uint32, "float": np.float32}


def kernel_params(source: str, name: str) -> list[tuple[str, object]]:
    """The arguments of kernel ``name`` in OpenCL C ``source``, in order: ``(name, type)``, the
    type ``None`` for a pointer (a buffer), else the NumPy type pyopencl packs the scalar as.
    Read from the source so that the kernels' signatures stay their only statement."""
    found = re.search(r"__kernel\b[^;{]*?\bvoid\s+" + re.escape(name) + r"\s*\(([^)]*)\)", source)
    if found is None:
        raise ValueError(f"kernel {name} not found in the source")
    out = []
    for param in found.group(1).split(","):
        words = param.replace("*", " * ").replace("const", " ").split()
        if not words:
            raise ValueError(f"kernel {name}: an empty argument in its signature")
        if "*" in words:
            out.append((words[-1], None))
            continue
        if len(words) != 2 or words[0] not in SCALAR_TYPES:
            raise ValueError(f"kernel {name}: argument {param.strip()!r} is neither a pointer nor one of "
                             f"{', '.join(SCALAR_TYPES)}")
        out.append((words[1], SCALAR_TYPES[words[0]]))
    return out


def kernel_scalar_dtypes(source: str, name: str) -> list:
    """The argument types of kernel ``name`` in OpenCL C ``source``, as pyopencl's
    ``Kernel.set_scalar_arg_dtypes`` takes them: ``None`` for a pointer (a buffer), else the
    NumPy type of the scalar. Declared, pyopencl packs a call's scalars in one step (about 1 us
    on a 2-vCPU machine) instead of inspecting each (about 11 us per scalar argument)."""
    return [t for _, t in kernel_params(source, name)]


@lru_cache(maxsize=1)
def kernel_dir() -> Path:
    """The folder of the ``.cl`` sources: inside the installed package (wheel), else the
    repository's top-level ``kernels/`` (editable install)."""
    here = Path(__file__).resolve().parents[2]  # the package: aamtrack/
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
    (tens of milliseconds each even from PoCL's cache; docs/measurements.md)."""
    opts = [f"-DLOCAL_SIZE={local_size}", f"-DAAM_HEADER_HASH=0x{header_hash()}", f"-I{kernel_dir()}", *shared_defines()]
    if isinstance(tables, ModelTables):
        opts.append(f"-DN_MODES={tables.n_modes}")
    if variant is not None:
        opts += [f"-DAAM_RUNS={int(variant.kernel == 'runs')}", f"-DAAM_PAIR_LOADS={int(bool(variant.pair_loads))}"]
    return opts


class DeviceKernel:
    """Kernel ``name`` of a backend's program ``(filename, options)``, built for each device of
    the backend's context at its first launch there, its scalar arguments declared
    (:func:`kernel_scalar_dtypes`). A program costs tens of milliseconds a device to build even
    from PoCL's cache, and most of them run on one of a backend's two devices
    only (the host-thread device for small launches, the threaded one for large), some on
    neither (a pixel subset's sample kernel). Called like a pyopencl kernel, queue first."""

    def __init__(self, programs: "ProgramCache", filename: str, options: list[str], name: str):
        self.programs = programs
        self.filename = filename
        self.options = list(options)
        self.name = name
        params = kernel_params((kernel_dir() / filename).read_text(), name)
        #: the arguments' names, in the signature's order
        self.param_names = tuple(n for n, _ in params)
        self._param_set = frozenset(self.param_names)
        self.scalar_dtypes = [t for _, t in params]
        self._by_device: dict = {}

    def on(self, device):
        """The pyopencl kernel built for ``device``."""
        knl = self._by_device.get(device)
        if knl is None:
            knl = self.programs.cl.Kernel(self.programs.program(self.filename, self.options, [device]), self.name)
            knl.set_scalar_arg_dtypes(self.scalar_dtypes)
            self._by_device[device] = knl
        return knl

    @property
    def num_args(self) -> int:
        return self.on(self.programs.context.devices[0]).num_args

    def launch(self, queue, global_size, local_size, tables=None, **named):
        """Enqueue the kernel with its arguments bound by the signature's names: each from
        ``named`` (every name there must be an argument of the kernel) or else from ``tables``
        (a mapping, a prepared table's record, which may hold more than this kernel takes).
        An argument found in neither is an error that names it."""
        unknown = named.keys() - self._param_set
        if unknown:
            raise TypeError(f"kernel {self.name} has no argument {', '.join(sorted(unknown))}")
        tables = tables if tables is not None else {}
        try:
            args = [named[n] if n in named else tables[n] for n in self.param_names]
        except KeyError as e:
            raise TypeError(f"kernel {self.name}: no value for its argument {e.args[0]}") from None
        return self.on(queue.device)(queue, global_size, local_size, *args)



class ProgramCache:
    """The programs and kernels of one context: each program built once per source, options and
    devices (:meth:`program`), each kernel made once (:meth:`kernel`). Nothing is kept at
    module level: the programs live and die with their context."""

    def __init__(self, cl, context):
        self.cl = cl
        self.context = context
        self._programs: dict = {}  # (source hash, options, devices) -> Program
        self._kernels: dict = {}  # (file, options, name) -> DeviceKernel

    def kernel(self, filename: str, options: list[str], name: str) -> DeviceKernel:
        """Kernel ``name`` of :meth:`program` ``(filename, options)``, made once and kept (each
        retrieval would make a new kernel object); built for a device at its first launch there."""
        key = (filename, tuple(options), name)
        knl = self._kernels.get(key)
        if knl is None:
            knl = self._kernels[key] = DeviceKernel(self, filename, options, name)
        return knl

    def program(self, filename: str, options: list[str], devices=None):
        """Build one ``.cl`` file of ``kernels/`` for ``devices`` (default: every device of the
        context), once per source, options and devices; errors name the file, the options and
        the device, with the compiler's log."""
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
