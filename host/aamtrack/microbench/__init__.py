"""``aamtrack bench``: the kernel microbenchmarks, apart from the tracking code.

- :mod:`.kernels`: the fused score kernel's throughput against a float32 NumPy reimplementation
  and against the device's bilinear-gather ceiling (``kernels/aam_ceiling.cl``);
- :mod:`.native`: a C loop of the CPU's gather intrinsics, the host's own ceiling, compiled at
  first use where a C compiler is found.
"""
