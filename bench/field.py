"""The illumination field's cost per frame: the fused field score (``score(..., field=True)``:
the kernel's sums, the field solved per particle on the host) against the plain score and
against forming every residual (the residuals kernel) and fitting the field to it on the host,
side by side in one run, interleaved, median of repeats. On the face-shadow sequence's model
and a frame where its shadow crosses the face (``bench/real.py``'s cache), the model's fit from
the true shape jittered as a cloud of particles; also checks that the two field paths agree.
Not run by CI.

    python bench/field.py [--particles 4 24 100 1000] [--repeats 15]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import table, write_json  # noqa: E402
from real import sequence  # noqa: E402

from aamtrack import shapes as sh  # noqa: E402
from aamtrack.backends import get_backend  # noqa: E402
from aamtrack.device_model import DeviceModel  # noqa: E402
from aamtrack.illumination import IlluminationField  # noqa: E402
from aamtrack.fitting import Fitter  # noqa: E402
from aamtrack.modelfile import load_model  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequence", default="face-shadow")
    ap.add_argument("--frame", type=int, default=40, help="the frame (face-shadow: the shadow edge crosses the face)")
    ap.add_argument("--particles", nargs="+", type=int, default=[4, 24, 100, 1000])
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    d = sequence(args.sequence)
    model = load_model(d / "model.npz")
    truth = np.load(d / "landmarks.npy")[args.frame]
    cap = cv2.VideoCapture(str(d / "sequence.avi"))
    cap.set(cv2.CAP_PROP_POS_FRAMES, args.frame)
    ok, frame = cap.read()
    cap.release()
    if not ok:
        raise SystemExit(f"{d / 'sequence.avi'}: no frame {args.frame}")
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(np.float32)
    backend = get_backend("auto")
    device = DeviceModel(model, backend)
    field = IlluminationField(model)
    up = backend.upload(grey)
    # the model's best fit from the true shape, as the cloud's centre
    fit = Fitter(device).fit(up, sh.fit_pose(model.mean_shape, truth), np.zeros(model.n_modes))
    rng = np.random.default_rng(0)
    rows, out = [], []
    for n in args.particles:
        P = np.repeat(fit.pose[None], n, 0) + rng.normal(0, 1, (n, 4)) * [0.01, 0.01, 1.0, 1.0]
        C = model.clip_appearance(np.repeat(fit.appearance[None], n, 0)
                                  + rng.normal(0, 0.1, (n, model.n_modes)) * model.appearance_sd)
        shapes = model.image_shape(P, C)
        calls = {
            "plain score": lambda: device.score(up, shapes, C, 10.0),
            "field score": lambda: np.asarray(device.score(up, shapes, C, 10.0, field=True).field_E),
            "residuals + host field": lambda: np.asarray(field(backend.residuals(device.prepared, up, shapes, C).r, C)),
        }
        times = {k: [] for k in calls}
        got = {}
        for _ in range(args.repeats):
            for k, call in calls.items():  # interleaved: the machine's noise falls on all alike
                t = time.perf_counter()
                got[k] = call()
                times[k].append(time.perf_counter() - t)
        a, b = got["field score"], got["residuals + host field"]
        agree = float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12)))
        med = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
        rows.append([n, f"{med['plain score']:.2f}", f"{med['field score']:.2f}", f"{med['residuals + host field']:.2f}",
                     f"{med['field score'] / med['plain score']:.2f}x",
                     f"{med['residuals + host field'] / med['field score']:.1f}x", f"{agree:.1e}",
                     f"{np.median(a) / model.reference_error:.2f}"])
        out.append({"particles": n, "ms": med, "max_relative_difference": agree})
    print(f"{args.sequence} frame {args.frame}, {model.n_points} points, {model.n_pixels} pixels, {model.n_modes} modes, "
          f"{backend!r}; median of {args.repeats}, ms per call")
    print(table(["particles", "plain score", "field score", "residuals + host field", "field / plain",
                 "residuals path / field", "max rel. diff.", "field E / E_ref"], rows))
    print("written:", write_json("field", {"sequence": args.sequence, "frame": args.frame, "rows": out}))


if __name__ == "__main__":
    main()
