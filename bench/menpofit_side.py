"""menpofit's side of ``bench/fit_real.py``: run with the Python of a virtual environment that
holds menpofit pinned (it installs only so: ``menpo==0.11.1 menpofit==0.7.1 numpy==1.26.4
scipy==1.13.1 scikit-learn==1.5.2 opencv-python-headless==4.10.0.84``), never with aamtrack's.

    PYTHON bench/menpofit_side.py IN.npz OUT.npz

IN holds ``train_images (T, h, w)``, ``train_points (T, n, 2)``, ``test_images (U, h, w)``
(grey levels 0..255), ``starts (S, n, 2)`` and ``start_image (S,)`` (the test image of each
start); points are (x, y) pixels. A holistic AAM on intensities (menpofit's defaults: two
scales) is trained on the training images and fitted from every start by menpofit's
LucasKanadeAAMFitter (Wiberg inverse compositional, its default). OUT holds
``wiberg_shapes (S, n, 2)`` (x, y) and ``wiberg_seconds (S,)`` per fit. (menpofit's
SupervisedDescentAAMFitter, trained here on the same images, reported a training error of 0 and
diverged by hundreds of pixels from every start, so it is left out.)
"""

import sys
import time

import numpy as np
from menpo.image import Image
from menpo.shape import PointCloud
from menpofit.aam import HolisticAAM, LucasKanadeAAMFitter


def image_of(pixels, points=None):
    img = Image(np.asarray(pixels, dtype=np.float64)[None] / 255.0)
    if points is not None:
        img.landmarks["PTS"] = PointCloud(np.asarray(points, dtype=np.float64)[:, ::-1])  # menpo: (y, x)
    return img


def main():
    data = np.load(sys.argv[1])
    train = [image_of(i, p) for i, p in zip(data["train_images"], data["train_points"])]
    tests = [image_of(i) for i in data["test_images"]]
    aam = HolisticAAM(train, group="PTS", verbose=False)
    fitters = {"wiberg": LucasKanadeAAMFitter(aam)}
    out = {}
    for name, fitter in fitters.items():
        shapes, seconds = [], []
        for start, which in zip(data["starts"], data["start_image"]):
            t0 = time.perf_counter()
            res = fitter.fit_from_shape(tests[int(which)], PointCloud(np.asarray(start, dtype=np.float64)[:, ::-1]))
            seconds.append(time.perf_counter() - t0)
            shapes.append(res.final_shape.points[:, ::-1])
        out[f"{name}_shapes"] = np.array(shapes)
        out[f"{name}_seconds"] = np.array(seconds)
    np.savez(sys.argv[2], **out)


if __name__ == "__main__":
    main()
