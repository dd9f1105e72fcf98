"""What a prepared warp or model holds on the device: frozen records of its kernels and
buffers, each buffer under the name of the kernel argument it is passed as
(:meth:`~.programs.DeviceKernel.launch` binds arguments by those names)."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType

from ..base import ModelTables, PreparedWarp, WarpTables
from .programs import DeviceKernel
from .runs import TriangleRuns
from .variants import KernelVariant


@dataclass(frozen=True)
class WarpBuffers:
    """A warp on the device (a :class:`~aamtrack.backends.PreparedWarp`'s data).

    kernel : the sample kernel (``aam_sample_runs`` or ``aam_sample``).
    runs : the triangle runs (``None`` for the group kernel's per-pixel tables).
    tables : by kernel argument name: ``n_points``, ``n_pixels`` and, for the runs kernel,
        ``n_tris``, ``run_vectors``, ``tri_vert``, ``tri_run``, ``run_ab``, ``run_dst``; for the
        group kernel ``pix_vert``, ``pix_w``.
    """

    warp_tables: WarpTables
    kernel: DeviceKernel
    runs: TriangleRuns | None
    tables: MappingProxyType


@dataclass(frozen=True)
class ModelBuffers:
    """A model's texture tables on the device (a :class:`~aamtrack.backends.PreparedModel`'s
    data), for one kernel variant, fixed when it is prepared.

    variant : the :class:`~.variants.KernelVariant`.
    score_kernel, robust_kernel : the score kernels of eq. 4's error and of the robust error.
    residual_kernel, search_kernel, jacobian_kernel : the runs variant's (``None`` for the
        group kernel, whose searches run the reference's host loop; the search kernels also
        ``None`` for tables without :class:`~aamtrack.backends.SearchTables`).
    tables : by kernel argument name, what the score kernels read: ``n_points``, ``n_pixels``
        and, for the runs kernel, ``n_tris``, ``run_vectors``, ``tri_vert``, ``tri_run``,
        ``run_ab``, ``run_model``, ``est_runs``, ``run_dst``; for the group kernel
        ``pix_vert``, ``pix_w``, ``mean_tex``, ``basis``.
    search : by kernel argument name, the search tables (``mean_shape``, ``shape_basis``,
        ``run_update``, ``limit``), empty where there are none.
    field_kernel : the score with the illumination field's sums (``aam_score_runs_field`` or
        ``aam_score_group_field``; ``None`` where the tables have no ``field_coords``), which
        reads ``run_uv`` or ``pix_uv`` of ``tables`` too.
    cache : buffers made at their first use: a fitter's damping factors as constant buffers,
        the host's float32 copy of the model texture (the group variant's residuals).
    """

    model_tables: ModelTables
    warp: PreparedWarp
    variant: KernelVariant
    options: tuple
    runs: TriangleRuns | None
    score_kernel: DeviceKernel
    robust_kernel: DeviceKernel
    residual_kernel: DeviceKernel | None
    search_kernel: DeviceKernel | None
    jacobian_kernel: DeviceKernel | None
    tables: MappingProxyType
    search: MappingProxyType
    field_kernel: DeviceKernel | None = None
    cache: dict = field(default_factory=dict, compare=False, repr=False)

    def __repr__(self):
        t = self.model_tables
        return f"ModelBuffers({t.n_points} points, {t.n_pixels} pixels, {t.n_modes} modes, variant {self.variant.name})"
