#!/usr/bin/env bash
# The kernels on a GPU, in one short run: the kernel tests (against the NumPy reference, on every
# OpenCL device found, the GPUs among them), then for each GPU device the kernel benchmark with
# the linearity sweep and the two GPU targets (10^5 particles x 2000 pixels x 10 modes in at most
# 10 ms a frame, 10^6 in at most 100 ms). Needs the GPU vendor's OpenCL driver (its ICD) and the
# README's install.
#
#   bash bench/gpu.sh            # with .venv/bin/python, or PYTHON=... bash bench/gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-.venv/bin/python}

gpus=$("$py" - <<'PY'
import pyopencl as cl
for pi, p in enumerate(cl.get_platforms()):
    for di, d in enumerate(p.get_devices()):
        if d.type & cl.device_type.GPU:
            print(f"{pi}:{di}")
PY
)
if [ -z "$gpus" ]; then
  echo "bench/gpu.sh: no OpenCL GPU device found (aamtrack devices lists what is); install the GPU's OpenCL driver" >&2
  exit 2
fi
"$py" -m aamtrack devices
"$py" -m pytest -q -p no:cacheprovider tests/test_kernels.py
for g in $gpus; do
  echo "== $g: bench/kernels.py --linearity"
  "$py" bench/kernels.py --linearity --device "$g"
  echo "== $g: the GPU targets (group kernel)"
  "$py" - "$g" <<'PY'
import sys
from aamtrack.microbench.kernels import run
res = run(sizes=((100000, 2000, 10), (1000000, 2000, 10)), devices=[sys.argv[1]], variants=("group",),
          baseline_particles=100, repeats=5, log=lambda *a: None)
for r in res["rows"]:
    if r["method"].startswith("opencl") and "group" in r["method"]:
        target = 10.0 if r["N"] == 100000 else 100.0
        print(f"{r['N']} x {r['m']} x {r['k']}: {r['ms']:.2f} ms a frame (target <= {target:.0f} ms: "
              f"{'met' if r['ms'] <= target else 'not met'})")
PY
done
