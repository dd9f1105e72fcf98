"""Where the residual of a frame lies: light against occluders, at the true shape.

For every frame of some of ``bench/real.py``'s sequences, the texture is sampled at the
ground-truth landmarks and the model's best appearance there (the texture's projection, as a
fit's start), and its residual is measured several ways, each as a fraction of the texture's
pixels ``m`` (the trackers' occlusion threshold is ``E = 0.8 m``):

- ``E/m``: eq. 4, the error every tracker scores today (global gain and offset removed by the
  standardisation);
- ``tri``: the error left after a gain and an offset per mesh triangle, fitted in closed form
  (a shadow edge is a step in gain across the object, flat on either side; an occluder's
  texture does not correlate with the model's, so a gain cannot explain it);
- ``field``: the error left after a smooth gain and offset field, quadratic in the reference
  frame's coordinates (12 numbers, least squares; Hager and Belhumeur 1998's illumination
  subspace in its simplest form);
- ``out``: the share of pixels whose residual is an outlier (``|r| > 1``, about 2.5 times the
  spread of a good fit's), and ``blob``: the share of the largest 8-connected region of them in
  the reference frame (an occluder is one region; light and blur are spread thin).

Frames are grouped as *steady* (no occluder, no light change: ``poster-steady``'s unoccluded
frames), *light* (no occluder, the light changing: ``poster-light-clear``), *partial* (25-90%
covered) and *occluded* (>= 90% covered). A measure that separates *light* from *partial* and
*occluded* is a candidate for the trackers' error or their occlusion decision. Not run by CI.

    python bench/light.py [--sequences poster-light-clear poster-steady poster-light face-shadow]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import table, write_json  # noqa: E402
from real import sequence  # noqa: E402

from aamtrack.backends import get_backend  # noqa: E402
from aamtrack.fitting import Fitter  # noqa: E402
from aamtrack.modelfile import load_model  # noqa: E402
from aamtrack.texture import standardise  # noqa: E402

#: a residual beyond this (standardised grey levels) is an outlier
OUTLIER = 1.0


def per_triangle_error(g: np.ndarray, model_tex: np.ndarray, tri: np.ndarray) -> float:
    """``sum (a_t g + b_t - model_tex)^2`` with each triangle's ``(a_t, b_t)`` fitted in closed
    form (``g``, ``model_tex (m,)``; ``tri (m,)`` the triangle of each pixel)."""
    n = np.bincount(tri).astype(np.float64)
    keep = n > 0
    sg, sm = np.bincount(tri, g), np.bincount(tri, model_tex)
    sgg, smm, sgm = np.bincount(tri, g * g), np.bincount(tri, model_tex * model_tex), np.bincount(tri, g * model_tex)
    n, sg, sm, sgg, smm, sgm = (v[keep] for v in (n, sg, sm, sgg, smm, sgm))
    vg, vm, cgm = sgg - sg * sg / n, smm - sm * sm / n, sgm - sg * sm / n
    left = vm - np.where(vg > 1e-9, cgm * cgm / np.maximum(vg, 1e-9), 0.0)
    return float(np.sum(np.maximum(left, 0.0)))


def field_error(g: np.ndarray, model_tex: np.ndarray, xy: np.ndarray) -> float:
    """The error left after ``g ~ (sum_j alpha_j B_j) model_tex + sum_j beta_j B_j``, ``B`` the
    quadratic monomials of the reference coordinates ``xy (m, 2)`` (scaled to [-1, 1])."""
    u = (xy - xy.mean(axis=0)) / np.maximum(np.abs(xy - xy.mean(axis=0)).max(axis=0), 1e-9)
    x, y = u[:, 0], u[:, 1]
    B = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)
    A = np.hstack([B * model_tex[:, None], B])
    coef, *_ = np.linalg.lstsq(A, g, rcond=None)
    return float(np.sum((A @ coef - g) ** 2))


def largest_region(outlier: np.ndarray, xy: np.ndarray, size) -> float:
    """The share of the pixels in the largest 8-connected region of outliers."""
    if not outlier.any():
        return 0.0
    img = np.zeros((size[1], size[0]), np.uint8)
    img[xy[outlier, 1], xy[outlier, 0]] = 1
    n, labels = cv2.connectedComponents(img, connectivity=8)
    counts = np.bincount(labels[xy[:, 1], xy[:, 0]][outlier])
    counts[0] = 0
    return float(counts.max()) / len(xy)


def group(name: str, fraction: float) -> str | None:
    if fraction >= 0.9:
        return "occluded"
    if fraction >= 0.25:
        return "partial"
    if fraction > 0.0:
        return None  # the edges of an occlusion: neither
    return {"poster-steady": "steady", "poster-light-clear": "light"}.get(name, "visible, " + name)


def measure(name: str, backend) -> list[dict]:
    d = sequence(name)
    model = load_model(d / "model.npz")
    fitter = Fitter(model, backend)
    tt = model.texture_table
    occ, lm = np.load(d / "occluded_fraction.npy"), np.load(d / "landmarks.npy")
    cap = cv2.VideoCapture(str(d / "sequence.avi"))
    rows, t = [], 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        g_name = group(name, float(occ[t]))
        if g_name is not None:
            p, c = fitter.initial_state(frame, lm[t])
            tex = backend.sample(fitter.prepared, frame, model.image_shape(p, c)[None]).textures[0]
            g = standardise(np.asarray(tex, np.float64))
            mt = model.model_texture(c)
            r = g - mt
            m = len(r)
            out = np.abs(r) > OUTLIER
            rows.append({"sequence": name, "frame": t, "group": g_name, "E": float(r @ r) / m,
                         "tri": per_triangle_error(g, mt, tt.pixel_triangle) / m,
                         "field": field_error(g, mt, tt.pixel_xy.astype(np.float64)) / m,
                         "out": float(out.mean()), "blob": largest_region(out, tt.pixel_xy, tt.image_size)})
        t += 1
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequences", nargs="+",
                    default=["poster-steady", "poster-light-clear", "poster-light", "face-shadow"])
    args = ap.parse_args()
    backend = get_backend("auto")
    rows = [r for name in args.sequences for r in measure(name, backend)]
    keys = ("E", "tri", "field", "out", "blob")
    out = []
    for g_name in dict.fromkeys(r["group"] for r in rows):
        sel = [r for r in rows if r["group"] == g_name]
        for q, label in ((50, "median"), (90, "p90"), (10, "p10")):
            out.append([g_name, len(sel), label] + [f"{np.percentile([r[k] for r in sel], q):.3f}" for k in keys])
    print(table(["frames", "n", "", "E/m", "tri", "field", "out", "blob"], out))
    print("written:", write_json("light", {"rows": rows}))


if __name__ == "__main__":
    main()
