"""The score kernel's variant: the rule of what the device is (:func:`choose_variant`).

The tuner (:func:`aamtrack.backends.opencl.backend.OpenCLBackend.decide_variant`, with the
cache of :mod:`aamtrack.backends.tuning`) measures among the variants that compute the same
bits (:func:`interchangeable_variants`), so that a track never depends on the tuning.
"""

from __future__ import annotations

from dataclasses import dataclass

from ...errors import BackendUnavailable
from .device import _cl, pocl_version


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
    the shape that wins on CPU devices; which frame load wins depends on PoCL's LLVM
    (bench/variants.py, bench/kernels.py; docs/measurements.md).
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



def interchangeable_variants(device, variant: KernelVariant) -> list[str]:
    """The variants ``device`` can run that compute the same bits as ``variant``: the runs
    kernel's two ways of loading the frame (the same values, loaded as pairs or one by one, into
    the same arithmetic), or the group kernel alone. A tuner that chooses among these changes a
    track's speed, never its result (``tests/test_kernels.py`` compares them bit for bit)."""
    if variant.kernel != "runs":
        return ["group"]
    return [name for name in applicable_variants(device) if name.startswith("runs-")]
